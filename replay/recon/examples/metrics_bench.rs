//! Accuracy and speed of the mesh metrics on simulated poking frames: J against a fine grid for a
//! range of grid resolutions (what the default resolution was chosen from), then the frames per
//! second of each metric on this thread.
//!
//! `cargo run -p flexrec-recon --release --example metrics_bench`

use std::time::Instant;

use flexrec_recon::metrics::{self, EvalFrame, MetricOptions};
use flexrec_recon::{Mesh, Result};
use flexrec_sim::{World, WorldConfig};
use nalgebra::Point3;

/// Deformed meshes with their contact points.
type Deformed = Vec<(Mesh, Point3<f64>)>;

/// The template at rest (world frame), and deformed frames with their contact points: the middle
/// of each poke's hold, the deepest indentations.
fn frames(object: &str) -> anyhow::Result<(Mesh, Deformed)> {
    let world = World::new(WorldConfig::new(object).seed(1))?;
    let rest = world
        .state_at(world.session_start_ltc_ns())
        .object_mesh_world;
    let template = Mesh::new(rest.vertices, rest.triangles, format!("{object} template"))?;
    let plan = world.poke_plan().expect("a poke session");
    let mut out = Vec::new();
    for (i, c) in plan.cycles.iter().enumerate() {
        let t_s = 0.5 * (c.press_end_s + c.hold_end_s);
        let t_ns = world.protocol_start_ltc_ns() + (t_s * 1e9).round() as i64;
        let state = world.state_at(t_ns);
        let contact = state.contact.expect("poke contact").point_world;
        let m = state.object_mesh_world;
        out.push((
            Mesh::new(m.vertices, m.triangles, format!("{object} poke {i}"))?,
            contact,
        ));
    }
    Ok((template, out))
}

fn main() -> anyhow::Result<()> {
    let objects = [
        "sponge",
        "plush_volleyball",
        "foam_cylinder",
        "printed_bunny",
        "plush_octopus",
    ];
    let mut pairs = Vec::new();
    for o in objects {
        let (template, deformed) = frames(o)?;
        for (gt, contact) in deformed {
            pairs.push((template.clone(), gt, contact));
        }
    }
    let (v, t) = (pairs[0].1.vertices().len(), pairs[0].1.triangles().len());
    println!(
        "{} frames (template vs deepest poke) of {} objects, {v} vertices / {t} triangles each",
        pairs.len(),
        objects.len()
    );

    println!("\nJ(template, deformed) against a 4096-column grid:");
    let reference: Vec<f64> = pairs
        .iter()
        .map(|(p, g, _)| metrics::jaccard_index(p, g, 4096))
        .collect::<Result<_>>()?;
    println!(
        "{:>10} {:>14} {:>14} {:>10}",
        "resolution", "mean |ΔJ|/J", "max |ΔJ|/J", "ms/pair"
    );
    for res in [32, 48, 64, 96, 128, 192, 256, 384, 512, 1024] {
        let start = Instant::now();
        let js: Vec<f64> = pairs
            .iter()
            .map(|(p, g, _)| metrics::jaccard_index(p, g, res))
            .collect::<Result<_>>()?;
        let ms = start.elapsed().as_secs_f64() * 1e3 / pairs.len() as f64;
        let rel: Vec<f64> = js
            .iter()
            .zip(&reference)
            .map(|(j, r)| (j - r).abs() / r)
            .collect();
        let mean = rel.iter().sum::<f64>() / rel.len() as f64;
        let max = rel.iter().cloned().fold(0.0, f64::max);
        println!(
            "{res:>10} {:>13.4}% {:>13.4}% {ms:>10.3}",
            100.0 * mean,
            100.0 * max
        );
    }

    let options = MetricOptions::default();
    println!("\nmetrics of the template baseline (default options):");
    for (p, g, c) in pairs.iter().step_by(3) {
        let m = metrics::evaluate(p, g, Some(*c), &options)?;
        println!(
            "  {:<28} J {:.4}  CD_UL1 {:7.3} mm  L_PFD·10³ {:7.4}  L_ROI·10³ {:7.4}",
            g.name(),
            m.j,
            m.cd_ul1_mm,
            1e3 * m.l_pfd,
            1e3 * m.l_roi.unwrap_or(f64::NAN)
        );
    }
    let same = metrics::evaluate(&pairs[0].1, &pairs[0].1, Some(pairs[0].2), &options)?;
    println!(
        "  {:<28} J {:.4}  CD_UL1 {:7.3} mm  L_PFD·10³ {:7.4}  (sampling floor: prediction = ground truth)",
        pairs[0].1.name(),
        same.j,
        same.cd_ul1_mm,
        1e3 * same.l_pfd
    );

    let frames: Vec<EvalFrame<'_>> = pairs
        .iter()
        .map(|(p, g, c)| EvalFrame {
            prediction: p,
            ground_truth: g,
            contact_point: Some(*c),
        })
        .collect();
    let tp = metrics::throughput(&frames, &options, 3)?;
    println!(
        "\nthroughput on one thread, {} frames, default options ({} + {} samples, J grid {}):",
        tp.frames,
        options.get_pred_samples(),
        options.get_gt_samples(),
        options.get_jaccard_resolution()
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
            "  {name:<22} {fps:8.1} frames/s  {:7.2} ms/frame",
            1e3 / fps
        );
    }
    Ok(())
}
