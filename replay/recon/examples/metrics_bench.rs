//! Accuracy and speed of the mesh metrics on simulated poking frames — the measurements the
//! defaults were chosen from:
//! 1. `J` and the grid volumes against a fine grid and the exact polyhedral volumes, for a range
//!    of grid resolutions (accuracy against time);
//! 2. the seed-to-seed spread of `CD_UL1` and `L_PFD` for a range of sample counts;
//! 3. the metrics of the template baseline and of stand-in predictions;
//! 4. frames per second of each metric on this thread ([`metrics::throughput`]).
//!
//! `cargo run -p flexrec-recon --release --example metrics_bench`
//!
//! A "prediction" here is a ground-truth frame with a smooth 4 mm displacement field added (a
//! stand-in for a learned model's error, scoring in the paper's range), and the template at
//! rest (the paper's baseline).

use std::time::Instant;

use flexrec_recon::metrics::{self, EvalFrame, MetricOptions};
use flexrec_recon::{Mesh, Result};
use flexrec_sim::{World, WorldConfig};
use nalgebra::{Point3, Vector3};

const OBJECTS: [&str; 5] = [
    "sponge",
    "plush_volleyball",
    "foam_cylinder",
    "printed_bunny",
    "plush_octopus",
];

/// One scored frame: prediction, ground truth, contact point.
struct Frame {
    pred: Mesh,
    gt: Mesh,
    contact: Point3<f64>,
}

/// `gt` displaced by a smooth field of amplitude `a` metres.
fn perturbed(gt: &Mesh, a: f64, phase: f64) -> Result<Mesh> {
    let k = 2.0 * std::f64::consts::PI / 0.05;
    let v = gt
        .vertices()
        .iter()
        .map(|p| {
            p + Vector3::new(
                a * (k * p.y + phase).sin(),
                a * (k * p.z + 1.1 + phase).sin(),
                a * (k * p.x + 2.0 + phase).sin(),
            )
        })
        .collect();
    gt.with_vertices(v, format!("{} + 4 mm noise", gt.name()))
}

/// Per object: the template at rest and the deepest frame of each poke (mid-hold).
fn frames() -> anyhow::Result<(Vec<Frame>, Vec<Frame>)> {
    let (mut baseline, mut noisy) = (Vec::new(), Vec::new());
    for object in OBJECTS {
        let world = World::new(WorldConfig::new(object).seed(1))?;
        let rest = world
            .state_at(world.session_start_ltc_ns())
            .object_mesh_world;
        let template = Mesh::new(rest.vertices, rest.triangles, format!("{object} template"))?;
        let plan = world.poke_plan().expect("a poke session");
        for (i, c) in plan.cycles.iter().enumerate() {
            let t_s = 0.5 * (c.press_end_s + c.hold_end_s);
            let state = world.state_at(world.protocol_start_ltc_ns() + (t_s * 1e9).round() as i64);
            let contact = state.contact.expect("poke contact").point_world;
            let m = state.object_mesh_world;
            let gt = Mesh::new(m.vertices, m.triangles, format!("{object} poke {i}"))?;
            noisy.push(Frame {
                pred: perturbed(&gt, 0.004, i as f64)?,
                gt: gt.clone(),
                contact,
            });
            baseline.push(Frame {
                pred: template.clone(),
                gt,
                contact,
            });
        }
    }
    Ok((baseline, noisy))
}

/// CPU seconds used by this process so far (Linux `/proc/self/stat`, 10 ms ticks), if readable.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat[stat.rfind(')')? + 2..].split(' ').collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0).max(1.0);
    (m, var.sqrt())
}

fn main() -> anyhow::Result<()> {
    let (baseline, noisy) = frames()?;
    let g = &baseline[0].gt;
    println!(
        "{} frames of {} objects, {} vertices / {} triangles a mesh",
        baseline.len(),
        OBJECTS.len(),
        g.vertices().len(),
        g.triangles().len()
    );

    // 1. J against a fine grid, volumes against the polyhedra.
    let shifted: Vec<(Mesh, Mesh)> = baseline
        .iter()
        .step_by(2)
        .map(|f| {
            let ext = f.pred.bounding_box().extent();
            let by = Vector3::new(0.08 * ext.x, -0.05 * ext.y, 0.03 * ext.z);
            let moved = f.pred.vertices().iter().map(|p| p + by).collect();
            (
                f.pred.with_vertices(moved, "shifted").unwrap(),
                f.gt.clone(),
            )
        })
        .collect();
    let pairs: Vec<(&Mesh, &Mesh)> = baseline
        .iter()
        .chain(&noisy)
        .map(|f| (&f.pred, &f.gt))
        .chain(shifted.iter().map(|(a, b)| (a, b)))
        .collect();
    println!(
        "\n1. J of {} pairs (template vs frame, noisy prediction vs frame, shifted template vs frame)\n   against a 1024-column grid, grid volumes against the exact polyhedral volumes:",
        pairs.len()
    );
    let reference: Vec<f64> = pairs
        .iter()
        .map(|(p, g)| metrics::jaccard_index(p, g, 1024))
        .collect::<Result<_>>()?;
    println!(
        "   {:>10} {:>12} {:>12} {:>14} {:>10}",
        "resolution", "mean |ΔJ|/J", "max |ΔJ|/J", "max |ΔV|/V", "ms/pair"
    );
    for res in [32, 64, 96, 128, 192, 256, 384, 512] {
        let start = Instant::now();
        let overlaps: Vec<_> = pairs
            .iter()
            .map(|(p, g)| metrics::volume_overlap(p, g, res))
            .collect::<Result<_>>()?;
        let ms = start.elapsed().as_secs_f64() * 1e3 / pairs.len() as f64;
        let rel: Vec<f64> = overlaps
            .iter()
            .zip(&reference)
            .map(|(o, r)| (o.jaccard() - r).abs() / r)
            .collect();
        let vol = overlaps
            .iter()
            .zip(&pairs)
            .map(|(o, (p, g))| {
                ((o.volume_a - p.volume()).abs() / p.volume())
                    .max((o.volume_b - g.volume()).abs() / g.volume())
            })
            .fold(0.0, f64::max);
        println!(
            "   {res:>10} {:>11.4}% {:>11.4}% {:>13.4}% {ms:>10.2}",
            100.0 * rel.iter().sum::<f64>() / rel.len() as f64,
            100.0 * rel.iter().cloned().fold(0.0, f64::max),
            100.0 * vol
        );
    }

    // 2. Sampling spread.
    let f = &noisy[0];
    println!(
        "\n2. spread over 8 seeds of the metrics of {} against {} (mean ± sd):",
        f.pred.name(),
        f.gt.name()
    );
    println!(
        "   {:>6} {:>6} {:>22} {:>24} {:>9}",
        "|P|", "|Q|", "CD_UL1 mm", "L_PFD·10³", "ms"
    );
    for (np, nq) in [
        (2_500, 10_000),
        (5_000, 5_000),
        (5_000, 10_000),
        (5_000, 20_000),
        (10_000, 10_000),
        (20_000, 20_000),
    ] {
        let (mut cd, mut pfd) = (Vec::new(), Vec::new());
        let start = Instant::now();
        for seed in 0..8 {
            let o = MetricOptions::default()
                .pred_samples(np)
                .gt_samples(nq)
                .seed(seed);
            let m = metrics::evaluate(&f.pred, &f.gt, Some(f.contact), &o)?;
            cd.push(m.cd_ul1_mm);
            pfd.push(1e3 * m.l_pfd);
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / 8.0;
        let ((cm, cs), (pm, ps)) = (mean_sd(&cd), mean_sd(&pfd));
        println!("   {np:>6} {nq:>6} {cm:>13.4} ± {cs:<6.4} {pm:>14.5} ± {ps:<7.5} {ms:>9.2}");
    }
    let floor = metrics::evaluate(&f.gt, &f.gt, None, &MetricOptions::default())?;
    println!(
        "   sampling floor at the defaults (prediction = ground truth): CD_UL1 {:.3} mm, L_PFD·10³ {:.5}, J {}",
        floor.cd_ul1_mm,
        1e3 * floor.l_pfd,
        floor.j
    );

    // 3. The metrics at the defaults.
    let options = MetricOptions::default();
    println!("\n3. metrics at the default options:");
    for f in baseline.iter().step_by(3).chain(noisy.iter().step_by(3)) {
        let m = metrics::evaluate(&f.pred, &f.gt, Some(f.contact), &options)?;
        println!(
            "   {:<34} vs {:<20} J {:.4}  CD_UL1 {:6.3} mm  L_PFD·10³ {:7.4}  L_ROI·10³ {:7.4}",
            f.pred.name(),
            f.gt.name(),
            m.j,
            m.cd_ul1_mm,
            1e3 * m.l_pfd,
            1e3 * m.l_roi.unwrap_or(f64::NAN)
        );
    }

    // 4. Throughput.
    for (label, set) in [
        ("noisy predictions", &noisy),
        ("template baseline", &baseline),
    ] {
        let frames: Vec<EvalFrame<'_>> = set
            .iter()
            .map(|f| EvalFrame {
                prediction: &f.pred,
                ground_truth: &f.gt,
                contact_point: Some(f.contact),
            })
            .collect();
        let (wall, cpu) = (Instant::now(), cpu_seconds());
        let tp = metrics::throughput(&frames, &options, 5)?;
        let share = cpu
            .zip(cpu_seconds())
            .map(|(a, b)| (b - a) / wall.elapsed().as_secs_f64());
        println!(
            "\n4. throughput on one thread, {label}: {} frames × 5 rounds (best round), |P| {}, |Q| {}, J grid {}{}:",
            frames.len(),
            options.get_pred_samples(),
            options.get_gt_samples(),
            options.get_jaccard_resolution(),
            share
                .map(|s| format!("; this process had {:.0} % of a CPU", 100.0 * s))
                .unwrap_or_default()
        );
        for (name, fps) in [
            ("J", tp.jaccard_fps),
            ("CD_UL1", tp.cd_ul1_fps),
            ("L_PFD", tp.l_pfd_fps),
            ("L_ROI", tp.l_roi_fps),
            ("evaluate (all four)", tp.evaluate_fps),
            ("all four, GT prepared", tp.prepared_fps),
        ] {
            println!(
                "   {name:<22} {fps:8.1} frames/s  {:7.2} ms/frame",
                1e3 / fps
            );
        }
    }
    Ok(())
}
