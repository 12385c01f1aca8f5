//! The reconstruction benchmarks: `flexrec bench eval` (how fast the paper's metrics score a
//! stream) and `flexrec bench recon` (each model's inference rate on one and two cores, and its
//! accuracy on held-out sequences and unseen objects against the template baseline, beside the
//! paper's real-data table).

use crate::dataset::{Manifest, Part, SplitKind};
use crate::eval::gap_closed;
use crate::mesh::{Mesh, UnitCube};
use crate::metrics::{EvalFrame, GroundTruth, MetricOptions, Normalisation, throughput};
use crate::model::{InputKind, Reconstructor};
use crate::training::load_examples;
use crate::{ReconError, Result};
use flexrec_base::bench::{Figure, Report, Target};
use flexrec_recorder::sim::{World, WorldConfig};
use nalgebra::Point3;
use std::path::Path;

/// Target: score a 30 fps stream faster than real time on one core.
const EVAL_TARGET_FPS: f64 = 30.0;

/// The objects of the metric benchmark: one of each shape family.
const EVAL_OBJECTS: [&str; 4] = [
    "sponge",
    "plush_volleyball",
    "foam_cylinder",
    "printed_bunny",
];

/// Per object, every poke at its deepest (mid-hold) against the template at rest: the frames
/// the template baseline scores, with real simulated deformations.
pub fn baseline_frames() -> Result<Vec<(Mesh, Mesh, Point3<f64>)>> {
    let mut out = Vec::new();
    for object in EVAL_OBJECTS {
        let sim_err = |e: flexrec_recorder::sim::SimError| ReconError::Input {
            what: format!("simulated {object}"),
            reason: e.to_string(),
        };
        let world = World::new(WorldConfig::new(object).seed(1)).map_err(sim_err)?;
        let rest = world
            .state_at(world.session_start_ltc_ns())
            .object_mesh_world;
        let template = Mesh::new(rest.vertices, rest.triangles, format!("{object} template"))?;
        let Some(plan) = world.poke_plan() else {
            continue;
        };
        for (i, c) in plan.cycles.iter().enumerate() {
            let t_s = 0.5 * (c.press_end_s + c.hold_end_s);
            let state = world.state_at(world.protocol_start_ltc_ns() + (t_s * 1e9).round() as i64);
            let Some(contact) = state.contact.map(|c| c.point_world) else {
                continue;
            };
            let m = state.object_mesh_world;
            let gt = Mesh::new(m.vertices, m.triangles, format!("{object} poke {i}"))?;
            out.push((template.clone(), gt, contact));
        }
    }
    Ok(out)
}

/// Runs `flexrec bench eval`: the metrics' frames per second on the calling thread.
pub fn eval_bench(rounds: usize) -> Result<Report> {
    let pairs = baseline_frames()?;
    let frames: Vec<EvalFrame<'_>> = pairs
        .iter()
        .map(|(t, g, c)| EvalFrame {
            prediction: t,
            ground_truth: g,
            contact_point: Some(*c),
        })
        .collect();
    let opts = MetricOptions::default();
    let tp = throughput(&frames, &opts, rounds.max(1))?;
    let mut report = Report::new("bench eval");
    let sec = report.section(format!(
        "the paper's metrics on one core: {} simulated pokes of {} (2562 vertices, 5120 triangles), template against ground truth, best of {} rounds",
        frames.len(),
        EVAL_OBJECTS.join(", "),
        rounds.max(1)
    ));
    sec.text(format!(
        "defaults: |P| {} and |Q| {} surface samples, J on a {}-column grid",
        opts.get_pred_samples(),
        opts.get_gt_samples(),
        opts.get_jaccard_resolution()
    ));
    sec.figure(
        Figure::new(
            "all four metrics per frame (evaluate)",
            tp.evaluate_fps,
            "frames/s",
        )
        .target(Target::AtLeast(EVAL_TARGET_FPS))
        .note("ground truth prepared per frame, as a stream needs"),
    )
    .figure(Figure::new(
        "all four, ground truth prepared once",
        tp.prepared_fps,
        "frames/s",
    ))
    .figure(
        Figure::new("J alone", tp.jaccard_fps, "frames/s").target(Target::AtLeast(EVAL_TARGET_FPS)),
    )
    .figure(Figure::new("CD_UL1 alone", tp.cd_ul1_fps, "frames/s"))
    .figure(Figure::new("L_PFD alone", tp.l_pfd_fps, "frames/s"))
    .figure(Figure::new("L_ROI alone", tp.l_roi_fps, "frames/s"));
    Ok(report)
}

/// The paper's real-data table (all 18 objects; Table "performance"): input, `L_PFD`·1e3,
/// `L_ROI`·1e3, `CD_UL1` mm, `J`; and its inference rates on an RTX 4090 (Hz).
type PaperRow = (&'static str, f64, f64, f64, f64, Option<f64>);
const PAPER_TABLE: [PaperRow; 7] = [
    ("images", 7.34, 7.22, 7.547, 0.791, Some(115.0)),
    ("robot data", 8.47, 5.50, 8.283, 0.779, Some(185.0)),
    ("images + robot data", 6.64, 4.99, 7.025, 0.806, Some(110.0)),
    (
        "dense synthetic points (5k)",
        4.34,
        3.64,
        6.185,
        0.825,
        Some(33.0),
    ),
    (
        "sparse synthetic points (100)",
        4.84,
        4.77,
        6.445,
        0.823,
        Some(180.0),
    ),
    ("Kinect point clouds", 5.75, 5.00, 6.498, 0.820, None),
    (
        "Kinect points + robot data",
        5.68,
        4.06,
        6.615,
        0.817,
        Some(33.0),
    ),
];

/// The paper's rate target for a model kind on its GPU, Hz.
fn rate_target(kind: InputKind) -> Option<f64> {
    match kind {
        InputKind::Robot => Some(185.0),
        InputKind::Points => Some(33.0),
        _ => None,
    }
}

/// Mean metrics of a model over examples.
struct Accuracy {
    frames: usize,
    j: f64,
    cd: f64,
    pfd: f64,
    roi: f64,
    tj: f64,
    tcd: f64,
    icd: f64,
}

fn accuracy(
    model: &Reconstructor,
    examples: &crate::training::DatasetExamples,
    keep: &dyn Fn(&str) -> bool,
    max_frames: usize,
) -> Result<Option<Accuracy>> {
    let opts = MetricOptions::default();
    let mut acc = Accuracy {
        frames: 0,
        j: 0.0,
        cd: 0.0,
        pfd: 0.0,
        roi: 0.0,
        tj: 0.0,
        tcd: 0.0,
        icd: 0.0,
    };
    let mut roi_n = 0usize;
    let mut prepared = std::collections::BTreeMap::new();
    // An even spread over the set when it is larger than the budget.
    let idx: Vec<usize> = (0..examples.examples.len())
        .filter(|&i| keep(&examples.objects[i]))
        .collect();
    let step = (idx.len() / max_frames.max(1)).max(1);
    for &i in idx.iter().step_by(step) {
        let ex = &examples.examples[i];
        let obj = prepared
            .entry(examples.objects[i].clone())
            .or_insert_with(|| model.prepare(&ex.template));
        let pred_v = model.predict(obj, &ex.history)?;
        let t = ex.template.mesh();
        let template = Mesh::new(t.vertices.clone(), t.triangles.clone(), "template")?;
        let pred = template.with_vertices(pred_v, "prediction")?;
        let gt = Mesh::new(
            ex.ground_truth.vertices.clone(),
            ex.ground_truth.triangles.clone(),
            "ground truth",
        )?;
        let unit = UnitCube::from_mesh(&template)?;
        let ctx = GroundTruth::new(&gt, &opts.clone().normalisation(Normalisation::Fixed(unit)))?;
        let contact = ex.contact.map(|c| Point3::new(c[0], c[1], c[2]));
        let m = ctx.evaluate(&pred, contact)?;
        let b = ctx.evaluate(&template, contact)?;
        acc.frames += 1;
        acc.j += m.j;
        acc.cd += m.cd_ul1_mm;
        acc.pfd += m.l_pfd;
        if let Some(r) = m.l_roi {
            acc.roi += r;
            roi_n += 1;
        }
        acc.tj += b.j;
        acc.tcd += b.cd_ul1_mm;
        acc.icd += ctx.evaluate(&gt, contact)?.cd_ul1_mm;
    }
    if acc.frames == 0 {
        return Ok(None);
    }
    let n = acc.frames as f64;
    acc.j /= n;
    acc.cd /= n;
    acc.pfd /= n;
    acc.roi /= roi_n.max(1) as f64;
    acc.tj /= n;
    acc.tcd /= n;
    acc.icd /= n;
    Ok(Some(acc))
}

/// Runs `flexrec bench recon` for every model `<kind>.safetensors` in `models`, on the exported
/// dataset `data` (its test part: held-out sequences of the training objects, and, with an
/// object split, the unseen objects), scoring at most `max_frames` frames per set.
pub fn recon_bench(models: &Path, data: &Path, max_frames: usize) -> Result<Report> {
    let manifest = Manifest::read(data)?;
    let unseen: Vec<String> = match &manifest.split.kind {
        SplitKind::Object { holdout } => holdout.clone(),
        SplitKind::Sequence => Vec::new(),
    };
    let mut report = Report::new("bench recon");
    let mut found = 0;
    for kind in InputKind::ALL {
        let path = models.join(format!("{}.safetensors", kind.name().replace('+', "-")));
        if !path.exists() {
            continue;
        }
        found += 1;
        let model = Reconstructor::load(&path, Some(kind))?;
        let test = load_examples(data, kind, Part::Test, None)?;
        let sec = report.section(format!("model `{kind}` ({})", path.display()));
        // Rate: end to end from a bundle's inputs to the full mesh, batch 1.
        if let Some(ex) = test.examples.first() {
            let obj = model.prepare(&ex.template);
            let rates = crate::model::measure_throughput(&model, &obj, &ex.history, 300, &[1, 2])?;
            for r in rates {
                let mut f = Figure::new(
                    format!("inference rate, {} thread(s)", r.threads),
                    r.frames_per_second,
                    "frames/s",
                )
                .note(format!(
                    "median {:.2} ms: encoder {:.2} ms, decoder {:.2} ms",
                    r.median_ms,
                    r.encoder_median_ms,
                    (r.median_ms - r.encoder_median_ms).max(0.0)
                ));
                if let Some(t) = rate_target(kind) {
                    f = f
                        .target(Target::AtLeast(t))
                        .note("the paper's RTX 4090 rate");
                }
                sec.figure(f);
            }
        } else {
            sec.text("no test frames for this input: rate not measured");
        }
        for (label, keep, targeted) in [
            (
                "held-out sequences",
                Box::new(|o: &str| !unseen.iter().any(|u| u == o)) as Box<dyn Fn(&str) -> bool>,
                true,
            ),
            (
                "unseen objects",
                Box::new(|o: &str| unseen.iter().any(|u| u == o)),
                false,
            ),
        ] {
            let Some(a) = accuracy(&model, &test, &*keep, max_frames)? else {
                sec.text(format!("{label}: no frames in the dataset's test part"));
                continue;
            };
            let gj = gap_closed(a.j, a.tj, 1.0);
            let gcd = gap_closed(a.cd, a.tcd, a.icd);
            sec.text(format!(
                "{label} ({} frames): J {:.4} (template {:.4}), CD_UL1 {:.2} mm (template {:.2}, a perfect prediction {:.2}), L_PFD {:.3}e-3, L_ROI {:.3}e-3",
                a.frames,
                a.j,
                a.tj,
                a.cd,
                a.tcd,
                a.icd,
                a.pfd * 1e3,
                a.roi * 1e3
            ));
            let mut fj = Figure::new(
                format!("{label}: share of the J gap closed"),
                gj * 100.0,
                "%",
            );
            let mut fc = Figure::new(
                format!("{label}: share of the CD_UL1 gap closed"),
                gcd * 100.0,
                "%",
            );
            if targeted {
                fj = fj.target(Target::AtLeast(50.0));
                fc = fc.target(Target::AtLeast(50.0));
            } else {
                fj = fj.note("reported, not tuned to");
                fc = fc.note("reported, not tuned to");
            }
            sec.figure(fj).figure(fc);
        }
    }
    if found == 0 {
        return Err(ReconError::Input {
            what: models.display().to_string(),
            reason: "holds no model (<kind>.safetensors)".into(),
        });
    }
    let sec = report.section(
        "the paper's real-data table (different data: 18 real objects, an RTX 4090; not comparable with the simulated figures above)",
    );
    sec.text(format!(
        "{:<32} {:>10} {:>10} {:>10} {:>7} {:>8}",
        "input", "L_PFD e-3", "L_ROI e-3", "CD_UL1 mm", "J", "rate Hz"
    ));
    for (name, pfd, roi, cd, j, hz) in PAPER_TABLE {
        sec.text(format!(
            "{name:<32} {pfd:>10.2} {roi:>10.2} {cd:>10.3} {j:>7.3} {:>8}",
            hz.map(|h| format!("{h:.0}")).unwrap_or_else(|| "-".into())
        ));
    }
    Ok(report)
}
