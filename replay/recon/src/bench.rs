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

/// The rate target of a model kind on one core, frames/s (issue 33: robot 400, dense points
/// 185, Kinect 60; the paper's RTX 4090 rates are 185 robot and 33 dense points).
fn rate_target(kind: InputKind) -> Option<f64> {
    match kind {
        InputKind::Robot => Some(400.0),
        InputKind::Points => Some(185.0),
        InputKind::Kinect => Some(60.0),
        _ => None,
    }
}

/// The accuracy targets of a model kind: shares of the `J` and `CD_UL1` gaps closed on
/// held-out sequences and on the unseen objects, %, and the lowest share any one object may
/// show, % (issue 33).
struct AccuracyTargets {
    held_out: f64,
    unseen: f64,
    worst_object: Option<f64>,
}

fn accuracy_targets(kind: InputKind) -> Option<AccuracyTargets> {
    match kind {
        InputKind::Robot => Some(AccuracyTargets {
            held_out: 80.0,
            unseen: 50.0,
            worst_object: Some(-2.0),
        }),
        InputKind::Points => Some(AccuracyTargets {
            held_out: 75.0,
            unseen: 50.0,
            worst_object: None,
        }),
        InputKind::Kinect => Some(AccuracyTargets {
            held_out: 40.0,
            unseen: 25.0,
            worst_object: None,
        }),
        _ => None,
    }
}

/// Sums of a model's metrics over frames (one object or a whole set).
#[derive(Debug, Clone, Copy, Default)]
struct Accuracy {
    frames: usize,
    j: f64,
    cd: f64,
    pfd: f64,
    roi: f64,
    roi_frames: usize,
    tj: f64,
    tcd: f64,
    icd: f64,
}

/// Means of an [`Accuracy`].
#[derive(Debug, Clone, Copy)]
struct Means {
    frames: usize,
    j: f64,
    cd: f64,
    pfd: f64,
    roi: f64,
    tj: f64,
    tcd: f64,
    icd: f64,
}

impl Accuracy {
    fn merge(&mut self, o: &Accuracy) {
        self.frames += o.frames;
        self.j += o.j;
        self.cd += o.cd;
        self.pfd += o.pfd;
        self.roi += o.roi;
        self.roi_frames += o.roi_frames;
        self.tj += o.tj;
        self.tcd += o.tcd;
        self.icd += o.icd;
    }

    fn means(&self) -> Means {
        let n = self.frames.max(1) as f64;
        Means {
            frames: self.frames,
            j: self.j / n,
            cd: self.cd / n,
            pfd: self.pfd / n,
            roi: self.roi / self.roi_frames.max(1) as f64,
            tj: self.tj / n,
            tcd: self.tcd / n,
            icd: self.icd / n,
        }
    }
}

impl Means {
    /// Shares of the `J` and `CD_UL1` gaps closed, %.
    fn gaps(&self) -> (f64, f64) {
        (
            100.0 * gap_closed(self.j, self.tj, 1.0),
            100.0 * gap_closed(self.cd, self.tcd, self.icd),
        )
    }
}

/// Per object, a model's metrics over at most `max_frames` frames of `examples` (an even
/// spread) whose object `keep` accepts.
fn accuracy(
    model: &Reconstructor,
    examples: &crate::training::DatasetExamples,
    keep: &dyn Fn(&str) -> bool,
    max_frames: usize,
) -> Result<std::collections::BTreeMap<String, Accuracy>> {
    let opts = MetricOptions::default();
    let mut out: std::collections::BTreeMap<String, Accuracy> = std::collections::BTreeMap::new();
    let mut prepared = std::collections::BTreeMap::new();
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
        let acc = out.entry(examples.objects[i].clone()).or_default();
        acc.frames += 1;
        acc.j += m.j;
        acc.cd += m.cd_ul1_mm;
        acc.pfd += m.l_pfd;
        if let Some(r) = m.l_roi {
            acc.roi += r;
            acc.roi_frames += 1;
        }
        acc.tj += b.j;
        acc.tcd += b.cd_ul1_mm;
        acc.icd += ctx.evaluate(&gt, contact)?.cd_ul1_mm;
    }
    Ok(out)
}

/// The dataset arrays a model of `kind` reads.
fn arrays_read(kind: InputKind) -> &'static [&'static str] {
    match kind {
        InputKind::Robot => &["robot_history"],
        InputKind::Points => &["synthetic_dense"],
        InputKind::PointsSparse => &["synthetic_sparse"],
        InputKind::Kinect => &["kinect_points"],
        InputKind::RobotKinect => &["robot_history", "kinect_points"],
    }
}

/// Runs `flexrec bench recon` for every model `<kind>.safetensors` in `models`, on the exported
/// dataset `data` (its test part: held-out sequences of the training objects, and, with an
/// object split, the unseen objects), scoring at most `max_frames` frames per set: per model its
/// rate on one and two cores, and per set and per object template against model `J` and
/// `CD_UL1` and the share of the gap to a perfect prediction closed.
pub fn recon_bench(
    models: &Path,
    data: &Path,
    max_frames: usize,
    plot: Option<&Path>,
) -> Result<Report> {
    let mut bars: Vec<PlotBar> = Vec::new();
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
        let sec = report.section(format!(
            "model `{kind}`, {} decoder ({})",
            model.arch().decoder,
            path.display()
        ));
        if let Some(missing) = arrays_read(kind).iter().find(|a| !manifest.has_array(a)) {
            sec.text(format!(
                "skipped: the dataset holds no `{missing}` array for this input"
            ));
            continue;
        }
        sec.text(format!(
            "model selection: {}",
            crate::plugin::Validation::of(model.selection()).describe()
        ));
        let test = load_examples(data, kind, Part::Test, None)?;
        // Rate: end to end from a bundle's inputs to the full mesh, batch 1, on a frame in
        // contact (the local decoder returns the template out of contact at once).
        if let Some(ex) = test
            .examples
            .iter()
            .find(|e| e.contact.is_some())
            .or(test.examples.first())
        {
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
                if r.threads == 1
                    && let Some(t) = rate_target(kind)
                {
                    f = f
                        .target(Target::AtLeast(t))
                        .note("issue 33's one-core target");
                }
                sec.figure(f);
            }
        } else {
            sec.text("no test frames for this input: rate not measured");
        }
        let targets = accuracy_targets(kind);
        let mut worst: Option<(String, f64)> = None;
        for (label, keep, unseen_set) in [
            (
                "held-out sequences",
                Box::new(|o: &str| !unseen.iter().any(|u| u == o)) as Box<dyn Fn(&str) -> bool>,
                false,
            ),
            (
                "unseen objects",
                Box::new(|o: &str| unseen.iter().any(|u| u == o)),
                true,
            ),
        ] {
            let per_object = accuracy(&model, &test, &*keep, max_frames)?;
            if per_object.is_empty() {
                sec.text(format!("{label}: no frames in the dataset's test part"));
                continue;
            }
            let mut all = Accuracy::default();
            for a in per_object.values() {
                all.merge(a);
            }
            let a = all.means();
            let (gj, gcd) = a.gaps();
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
            sec.text(format!(
                "  {:<20} {:>6} {:>8} {:>10} {:>9} {:>11} {:>9} {:>8} {:>8}",
                "object",
                "frames",
                "J",
                "template J",
                "CD mm",
                "template CD",
                "ideal CD",
                "gap J",
                "gap CD"
            ));
            for (object, acc) in &per_object {
                let m = acc.means();
                let (oj, ocd) = m.gaps();
                sec.text(format!(
                    "  {:<20} {:>6} {:>8.4} {:>10.4} {:>9.3} {:>11.3} {:>9.3} {:>7.1}% {:>7.1}%",
                    object, m.frames, m.j, m.tj, m.cd, m.tcd, m.icd, oj, ocd
                ));
                bars.push(PlotBar {
                    model: kind.to_string(),
                    set: if unseen_set { "unseen" } else { "held-out" },
                    object: object.clone(),
                    gap_j: oj,
                    gap_cd: ocd,
                });
                let low = oj.min(ocd);
                if worst.as_ref().is_none_or(|(_, w)| low < *w) {
                    worst = Some((object.clone(), low));
                }
            }
            let mut fj = Figure::new(format!("{label}: share of the J gap closed"), gj, "%");
            let mut fc = Figure::new(format!("{label}: share of the CD_UL1 gap closed"), gcd, "%");
            if let Some(t) = &targets {
                let want = if unseen_set { t.unseen } else { t.held_out };
                fj = fj.target(Target::AtLeast(want));
                fc = fc.target(Target::AtLeast(want));
            }
            sec.figure(fj).figure(fc);
        }
        if let Some((object, low)) = worst {
            let mut f = Figure::new("lowest share of a gap closed by any one object", low, "%")
                .note(format!("{object}, J or CD_UL1"));
            if let Some(w) = targets.as_ref().and_then(|t| t.worst_object) {
                f = f.target(Target::AtLeast(w));
            }
            sec.figure(f);
        }
    }
    if found == 0 {
        return Err(ReconError::Input {
            what: models.display().to_string(),
            reason: "holds no model (<kind>.safetensors)".into(),
        });
    }
    if let Some(path) = plot {
        plot_gaps(&bars, path)?;
        report
            .section("plot")
            .text(format!("wrote {}", path.display()));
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

/// One object's bars in the [`recon_bench`] plot.
#[derive(Debug, Clone)]
struct PlotBar {
    model: String,
    set: &'static str,
    object: String,
    gap_j: f64,
    gap_cd: f64,
}

/// The shares of the `J` and `CD_UL1` gaps each model closes, per object (held-out places, then
/// the unseen objects), as a labelled bar chart: one panel per model, the template at 0 % and a
/// perfect prediction at 100 %.
fn plot_gaps(bars: &[PlotBar], path: &Path) -> Result<()> {
    use plotters::prelude::*;
    crate::eval::register_plot_font()?;
    let fail = |e: &dyn std::fmt::Display| ReconError::Input {
        what: path.display().to_string(),
        reason: format!("drawing the plot: {e}"),
    };
    let mut models: Vec<&str> = Vec::new();
    for b in bars {
        if !models.contains(&b.model.as_str()) {
            models.push(&b.model);
        }
    }
    if models.is_empty() {
        return Err(ReconError::Input {
            what: path.display().to_string(),
            reason: "no model was scored: nothing to plot".into(),
        });
    }
    let root = BitMapBackend::new(path, (1400, 1000 * models.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let panels = root.split_evenly((models.len(), 1));
    for (model, area) in models.iter().zip(&panels) {
        let rows: Vec<&PlotBar> = bars.iter().filter(|b| b.model == *model).collect();
        let n = rows.len();
        let lo = rows
            .iter()
            .map(|b| b.gap_j.min(b.gap_cd))
            .fold(0.0f64, f64::min)
            .max(-200.0);
        let hi = rows
            .iter()
            .map(|b| b.gap_j.max(b.gap_cd))
            .fold(100.0f64, f64::max)
            .min(200.0);
        // Three segments per object: its J bar, its CD_UL1 bar, a space.
        let segments = 3 * n as i32;
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("`{model}` model: share of the gap from the undeformed template to a perfect prediction closed, per object"),
                ("sans-serif", 24),
            )
            .margin(20)
            .x_label_area_size(70)
            .y_label_area_size(250)
            .build_cartesian_2d((lo - 5.0)..(hi + 45.0), (0..segments).into_segmented())
            .map_err(|e| fail(&e))?;
        let labels: Vec<String> = rows
            .iter()
            .map(|b| format!("{} ({})", b.object, b.set))
            .collect();
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(segments as usize)
            .y_label_formatter(&|x| match x {
                SegmentValue::CenterOf(k) if k % 3 == 0 => {
                    labels.get((k / 3) as usize).cloned().unwrap_or_default()
                }
                _ => String::new(),
            })
            .y_desc("object (held-out: test places of a training object; unseen: never trained on)")
            .x_desc(
                "gap closed  [%]   (0 % = the undeformed template, 100 % = a perfect prediction)",
            )
            .axis_desc_style(("sans-serif", 17))
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| fail(&e))?;
        let j_color = RGBColor(31, 119, 180);
        let cd_color = RGBColor(255, 127, 14);
        let bar = |k: i32, v: f64, color: RGBColor| {
            Rectangle::new(
                [
                    (0.0, SegmentValue::Exact(k)),
                    (v.clamp(lo, hi), SegmentValue::Exact(k + 1)),
                ],
                color.filled(),
            )
        };
        chart
            .draw_series(
                rows.iter()
                    .enumerate()
                    .map(|(i, b)| bar(3 * i as i32, b.gap_j, j_color)),
            )
            .map_err(|e| fail(&e))?
            .label("share of the J gap closed")
            .legend(move |(x, y)| {
                Rectangle::new([(x - 8, y - 6), (x + 8, y + 6)], j_color.filled())
            });
        chart
            .draw_series(
                rows.iter()
                    .enumerate()
                    .map(|(i, b)| bar(3 * i as i32 + 1, b.gap_cd, cd_color)),
            )
            .map_err(|e| fail(&e))?
            .label("share of the CD_UL1 gap closed")
            .legend(move |(x, y)| {
                Rectangle::new([(x - 8, y - 6), (x + 8, y + 6)], cd_color.filled())
            });
        chart
            .draw_series(LineSeries::new(
                [
                    (0.0, SegmentValue::Exact(0)),
                    (0.0, SegmentValue::Exact(segments)),
                ],
                BLACK.stroke_width(2),
            ))
            .map_err(|e| fail(&e))?
            .label("the undeformed template (0 %)")
            .legend(|(x, y)| PathElement::new([(x - 10, y), (x + 10, y)], BLACK.stroke_width(2)));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
