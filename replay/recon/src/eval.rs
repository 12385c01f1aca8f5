//! `flexrec eval`: scores a mesh topic of a recording (a plugin's output, or meshes written by a
//! lab's own tool) against the ground truth frame by frame, beside the template baseline; and
//! the `eval` replay plugin that plots the same per-frame metrics live.

use crate::input;
use crate::mesh::{Mesh, UnitCube};
use crate::metrics::{GroundTruth, MeshMetrics, MetricOptions, Normalisation};
use crate::recording::RecordingHead;
use crate::{ReconError, Result};
use flexrec_replay::plugin::{Bundle, Input, Outputs, Plugin, PluginInputs, SampleValue};
use flexrec_schemas::flexrec_msgs::{Contact, TriangleMesh};
use flexrec_schemas::mcap_io::{McapReader, ReadFilter};
use flexrec_schemas::topics;
use nalgebra::Point3;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Options of [`evaluate_files`].
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pred: String,
    gt: String,
    all_frames: bool,
    max_skew_ns: u64,
    metrics: MetricOptions,
}

impl EvalOptions {
    /// Scores topic `pred` against `/mvs/mesh`.
    pub fn new(pred: impl Into<String>) -> Self {
        Self {
            pred: pred.into(),
            gt: topics::MVS_MESH.name().to_string(),
            all_frames: false,
            max_skew_ns: 1_000_000,
            metrics: MetricOptions::default(),
        }
    }
    /// The ground-truth topic. Default: `/mvs/mesh`.
    pub fn gt(mut self, topic: impl Into<String>) -> Self {
        self.gt = topic.into();
        self
    }
    /// Score frames out of contact too. Default: in-contact frames only, as the dataset.
    pub fn all_frames(mut self, on: bool) -> Self {
        self.all_frames = on;
        self
    }
    /// A prediction is matched to the ground truth at most this far in log time, ns. Default: 1 ms.
    pub fn max_skew_ns(mut self, ns: u64) -> Self {
        self.max_skew_ns = ns;
        self
    }
    /// The metric options. Default: [`MetricOptions::default`].
    pub fn metrics(mut self, m: MetricOptions) -> Self {
        self.metrics = m;
        self
    }
}

/// The metrics of one scored frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameScore {
    /// The recording.
    pub file: String,
    /// The object.
    pub object: String,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// Whether the robot was in contact.
    pub in_contact: bool,
    /// The prediction against the ground truth.
    pub prediction: MeshMetrics,
    /// The undeformed template against the ground truth.
    pub template: MeshMetrics,
    /// The ground truth against itself: what a perfect prediction scores (`J` = 1; the sample
    /// metrics' floor, from sampling both surfaces independently).
    pub ideal: MeshMetrics,
}

impl FrameScore {
    /// The frame's deformation level, `d_J = 1 - J(template, GT)`.
    pub fn d_j(&self) -> f64 {
        1.0 - self.template.j
    }
}

/// Mean and standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Standard deviation.
    pub std: f64,
}

impl Stat {
    fn of(values: impl Iterator<Item = f64>) -> Stat {
        let v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        Stat {
            mean,
            std: var.sqrt(),
        }
    }
}

/// The metrics of one object (or of everything), prediction beside template.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Frames scored.
    pub frames: usize,
    /// `J` of the prediction.
    pub j: Stat,
    /// `CD_UL1` of the prediction, mm.
    pub cd_ul1_mm: Stat,
    /// `L_PFD` of the prediction (unit cube).
    pub l_pfd: Stat,
    /// `L_ROI` of the prediction (unit cube).
    pub l_roi: Stat,
    /// `J` of the template.
    pub template_j: Stat,
    /// `CD_UL1` of the template, mm.
    pub template_cd_ul1_mm: Stat,
    /// `L_PFD` of the template.
    pub template_l_pfd: Stat,
    /// `L_ROI` of the template.
    pub template_l_roi: Stat,
    /// `CD_UL1` of a perfect prediction (the ground truth itself), mm: the metric's floor.
    pub ideal_cd_ul1_mm: Stat,
    /// Share of the template's gap to a perfect prediction's `J` (1) the prediction closes.
    pub gap_closed_j: f64,
    /// Share of the template's gap to a perfect prediction's `CD_UL1` (the floor) the
    /// prediction closes.
    pub gap_closed_cd: f64,
}

impl Summary {
    /// The summary of `frames`.
    pub fn of<'a>(frames: impl Iterator<Item = &'a FrameScore> + Clone) -> Summary {
        let s = |f: fn(&FrameScore) -> f64| Stat::of(frames.clone().map(f));
        let j = s(|f| f.prediction.j);
        let tj = s(|f| f.template.j);
        let cd = s(|f| f.prediction.cd_ul1_mm);
        let tcd = s(|f| f.template.cd_ul1_mm);
        let icd = s(|f| f.ideal.cd_ul1_mm);
        Summary {
            frames: frames.clone().count(),
            j,
            cd_ul1_mm: cd,
            l_pfd: s(|f| f.prediction.l_pfd),
            l_roi: s(|f| f.prediction.l_roi.unwrap_or(f64::NAN)),
            template_j: tj,
            template_cd_ul1_mm: tcd,
            template_l_pfd: s(|f| f.template.l_pfd),
            template_l_roi: s(|f| f.template.l_roi.unwrap_or(f64::NAN)),
            ideal_cd_ul1_mm: icd,
            gap_closed_j: gap_closed(j.mean, tj.mean, 1.0),
            gap_closed_cd: gap_closed(cd.mean, tcd.mean, icd.mean),
        }
    }
}

/// `(model - template) / (ideal - template)`: the share of the baseline's gap a model closes,
/// where `ideal` is what a perfect prediction scores (1 for `J`; for the sample metrics the
/// ground truth scored against itself, their floor).
pub fn gap_closed(model: f64, template: f64, ideal: f64) -> f64 {
    let gap = ideal - template;
    if gap.abs() < 1e-12 {
        return f64::NAN;
    }
    (model - template) / gap
}

/// What [`evaluate_files`] measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// The topic scored.
    pub pred: String,
    /// The ground-truth topic.
    pub gt: String,
    /// Per object.
    pub objects: BTreeMap<String, Summary>,
    /// Over every frame.
    pub all: Summary,
    /// Every frame.
    pub frames: Vec<FrameScore>,
    /// Ground-truth frames without a prediction within the skew.
    pub unmatched: usize,
}

fn decode_mesh(m: &flexrec_schemas::mcap_io::RawMessage, what: &str) -> Result<Mesh> {
    let msg: TriangleMesh = m.decode().map_err(|e| ReconError::Input {
        what: format!("{what} at {} ns", m.log_time_ns),
        reason: e.to_string(),
    })?;
    Mesh::from_msg(&msg, &format!("{what} at {} ns", m.log_time_ns))
}

/// Scores `opts.pred` in every file; `progress` gets the frames scored so far.
pub fn evaluate_files(
    files: &[PathBuf],
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<EvalReport> {
    let mut frames = Vec::new();
    let mut unmatched = 0usize;
    for file in files {
        let (scores, missing) = evaluate_file(file, opts, &mut |n| progress(frames.len() + n))?;
        frames.extend(scores);
        unmatched += missing;
    }
    if frames.is_empty() {
        return Err(ReconError::Input {
            what: opts.pred.clone(),
            reason: format!(
                "no prediction matched a ground-truth frame ({} ground-truth frames{}); is the topic right, and the file a plugin's output?",
                unmatched,
                if opts.all_frames { "" } else { " in contact" }
            ),
        });
    }
    let mut objects = BTreeMap::new();
    let names: std::collections::BTreeSet<String> =
        frames.iter().map(|f| f.object.clone()).collect();
    for o in names {
        objects.insert(
            o.clone(),
            Summary::of(frames.iter().filter(|f| f.object == o)),
        );
    }
    Ok(EvalReport {
        pred: opts.pred.clone(),
        gt: opts.gt.clone(),
        all: Summary::of(frames.iter()),
        objects,
        frames,
        unmatched,
    })
}

fn evaluate_file(
    file: &Path,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<(Vec<FrameScore>, usize)> {
    let head = RecordingHead::read(file)?;
    // The head lists the channels declared before the first message: a replay's `--out` file
    // declares its plugin topics when their first output comes, so the prediction topic is
    // checked once the file is read.
    for topic in [&opts.gt] {
        if !head.topics.contains(topic.as_str()) {
            return Err(ReconError::Input {
                what: file.display().to_string(),
                reason: format!(
                    "has no topic {topic} (it has {})",
                    head.topics.iter().cloned().collect::<Vec<_>>().join(", ")
                ),
            });
        }
    }
    let reader = McapReader::open(file)?;
    let contact_def = topics::robot::CONTACT;
    let contact_topic = contact_def.name();
    let mut gts = Vec::new();
    let mut preds = Vec::new();
    let mut contacts: Vec<(u64, Contact)> = Vec::new();
    for m in reader.messages(ReadFilter::new().topics([
        opts.pred.as_str(),
        opts.gt.as_str(),
        contact_topic,
    ]))? {
        let m = m?;
        if m.channel.topic == opts.gt {
            gts.push((m.log_time_ns, decode_mesh(&m, &opts.gt)?));
        } else if m.channel.topic == opts.pred {
            preds.push((m.log_time_ns, decode_mesh(&m, &opts.pred)?));
        } else if let Ok(c) = m.decode::<Contact>() {
            contacts.push((m.log_time_ns, c));
        }
    }
    if preds.is_empty() {
        return Err(ReconError::Input {
            what: file.display().to_string(),
            reason: format!(
                "has no messages on {} (give the topic of the predicted meshes with --pred)",
                opts.pred
            ),
        });
    }
    gts.sort_by_key(|g| g.0);
    preds.sort_by_key(|p| p.0);
    contacts.sort_by_key(|c| c.0);
    let unit = UnitCube::from_mesh(&head.template_world)?;
    let mut scores = Vec::new();
    let mut unmatched = 0;
    for (t, gt) in &gts {
        let contact = nearest(&contacts, *t).map(|c| &c.1);
        let in_contact = contact.is_some_and(|c| c.in_contact);
        if !opts.all_frames && !in_contact {
            continue;
        }
        let Some((tp, pred)) = nearest(&preds, *t) else {
            unmatched += 1;
            continue;
        };
        if tp.abs_diff(*t) > opts.max_skew_ns {
            unmatched += 1;
            continue;
        }
        let point = contact
            .filter(|c| c.in_contact)
            .map(|c| Point3::new(c.point.x, c.point.y, c.point.z));
        let ctx = GroundTruth::new(
            gt,
            &opts
                .metrics
                .clone()
                .normalisation(Normalisation::Fixed(unit)),
        )?;
        scores.push(FrameScore {
            file: file.display().to_string(),
            object: head.object.clone(),
            log_time_ns: *t,
            in_contact,
            prediction: ctx.evaluate(pred, point)?,
            template: ctx.evaluate(&head.template_world, point)?,
            ideal: ctx.evaluate(gt, point)?,
        });
        progress(scores.len());
    }
    Ok((scores, unmatched))
}

fn nearest<T>(items: &[(u64, T)], t: u64) -> Option<&(u64, T)> {
    let i = items.partition_point(|x| x.0 < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|k| items.get(k))
        .min_by_key(|x| x.0.abs_diff(t))
}

/// The `eval` replay plugin: per capture-system frame, the metrics of a mesh topic of the file
/// against the ground truth, beside the template's, as plots (`plugins/eval/...`).
pub struct EvalPlugin {
    pred: String,
    head: RecordingHead,
    unit: UnitCube,
    metrics: MetricOptions,
    scored: Vec<FrameScore>,
}

impl std::fmt::Debug for EvalPlugin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EvalPlugin")
            .field("pred", &self.pred)
            .finish()
    }
}

impl EvalPlugin {
    /// Scores `pred` (default `/plugins/recon/mesh`) of `file`.
    pub fn for_file(file: &Path, pred: Option<&str>) -> Result<Self> {
        let head = RecordingHead::read(file)?;
        // Not checked against the head: a replay's `--out` file declares its plugin topics when
        // their first output comes. A topic never seen scores no frames (the summary says so).
        let pred = pred.unwrap_or("/plugins/recon/mesh").to_string();
        Ok(Self {
            unit: UnitCube::from_mesh(&head.template_world)?,
            head,
            pred,
            metrics: MetricOptions::default(),
            scored: Vec::new(),
        })
    }
}

impl Plugin for EvalPlugin {
    fn name(&self) -> &str {
        "eval"
    }
    fn inputs(&self) -> PluginInputs {
        PluginInputs::new(topics::MVS_MESH.name())
            .history(0)
            .max_buffered(crate::input::MAX_BUFFERED)
            .input(Input::new(self.pred.clone()))
            .input(Input::new(topics::robot::CONTACT.name()))
            .restrict_to(&self.head.topics)
    }
    fn process(&mut self, bundle: &Bundle<'_>, out: &mut Outputs) -> flexrec_replay::Result<()> {
        let fail = |e: ReconError| flexrec_replay::ReplayError::Plugin {
            plugin: "eval".into(),
            reason: e.to_string(),
        };
        let frame = bundle.frame;
        let (SampleValue::Mesh(gt), Some(pred)) = (&*frame.reference.value, frame.get(&self.pred))
        else {
            return Ok(());
        };
        let SampleValue::Mesh(pred_msg) = &*pred.value else {
            return Ok(());
        };
        if pred.log_time_ns.abs_diff(frame.log_time_ns()) > 1_000_000 {
            return Ok(());
        }
        let gt = Mesh::from_msg(gt, "ground truth").map_err(fail)?;
        let pred_mesh = Mesh::from_msg(pred_msg, &self.pred).map_err(fail)?;
        let contact = input::contact_point(frame);
        let ctx = GroundTruth::new(
            &gt,
            &self
                .metrics
                .clone()
                .normalisation(Normalisation::Fixed(self.unit)),
        )
        .map_err(fail)?;
        let p = ctx.evaluate(&pred_mesh, contact).map_err(fail)?;
        let t = ctx
            .evaluate(&self.head.template_world, contact)
            .map_err(fail)?;
        let ideal = ctx.evaluate(&gt, contact).map_err(fail)?;
        for (name, v) in [
            ("j", p.j),
            ("cd_ul1_mm", p.cd_ul1_mm),
            ("l_pfd", p.l_pfd),
            ("l_roi", p.l_roi.unwrap_or(f64::NAN)),
            ("template_j", t.j),
            ("template_cd_ul1_mm", t.cd_ul1_mm),
            ("d_j", 1.0 - t.j),
        ] {
            out.scalar(name, v);
        }
        self.scored.push(FrameScore {
            file: self.head.path.display().to_string(),
            object: self.head.object.clone(),
            log_time_ns: frame.log_time_ns(),
            in_contact: input::in_contact(frame),
            prediction: p,
            template: t,
            ideal,
        });
        Ok(())
    }
    fn summary(&self) -> BTreeMap<String, String> {
        let contact: Vec<&FrameScore> = self.scored.iter().filter(|f| f.in_contact).collect();
        let s = Summary::of(contact.iter().copied());
        BTreeMap::from([
            ("frames_in_contact".to_string(), s.frames.to_string()),
            ("j_mean".to_string(), format!("{:.4}", s.j.mean)),
            (
                "template_j_mean".to_string(),
                format!("{:.4}", s.template_j.mean),
            ),
            (
                "cd_ul1_mm_mean".to_string(),
                format!("{:.3}", s.cd_ul1_mm.mean),
            ),
            (
                "template_cd_ul1_mm_mean".to_string(),
                format!("{:.3}", s.template_cd_ul1_mm.mean),
            ),
        ])
    }
}

/// Registers the plots' font once per process.
/// Registers the plots' font (for the other plots of this crate).
pub(crate) fn register_plot_font() -> Result<()> {
    register_font()
}

fn register_font() -> Result<()> {
    flexrec_sync::plot::register_font().map_err(|reason| ReconError::Input {
        what: "plot".into(),
        reason,
    })
}

/// Draws `J(prediction, GT)` against the deformation level `d_J` per object, with the template
/// baseline `J = 1 - d_J`, into the PNG `path` (the paper's Figure "metrics").
pub fn plot_j_vs_deformation(report: &EvalReport, path: &Path) -> Result<()> {
    use plotters::prelude::*;
    register_font()?;
    let fail = |e: &dyn std::fmt::Display| ReconError::Input {
        what: path.display().to_string(),
        reason: format!("drawing the plot: {e}"),
    };
    let root = BitMapBackend::new(path, (1200, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let max_dj = report
        .frames
        .iter()
        .map(FrameScore::d_j)
        .fold(0.0f64, f64::max)
        .max(0.01)
        * 1.1;
    let min_j = report
        .frames
        .iter()
        .map(|f| f.prediction.j.min(f.template.j))
        .fold(1.0f64, f64::min)
        .min(1.0 - max_dj)
        .clamp(0.0, 0.99)
        - 0.02;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Reconstruction accuracy against deformation: {} vs {}",
                report.pred, report.gt
            ),
            ("sans-serif", 26),
        )
        .margin(20)
        .x_label_area_size(60)
        .y_label_area_size(80)
        .build_cartesian_2d(0f64..max_dj, min_j.max(0.0)..1.0f64)
        .map_err(|e| fail(&e))?;
    chart
        .configure_mesh()
        .x_desc("deformation level d_J = 1 - J(template, ground truth)  [dimensionless]")
        .y_desc("Jaccard index J(prediction, ground truth)  [dimensionless]")
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| fail(&e))?;
    for (i, (object, summary)) in report.objects.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let points: Vec<(f64, f64)> = report
            .frames
            .iter()
            .filter(|f| &f.object == object)
            .map(|f| (f.d_j(), f.prediction.j))
            .collect();
        chart
            .draw_series(
                points
                    .iter()
                    .map(|&(x, y)| Circle::new((x, y), 3, color.filled())),
            )
            .map_err(|e| fail(&e))?
            .label(format!(
                "{object}: J {:.3} (template {:.3}), {} frames",
                summary.j.mean, summary.template_j.mean, summary.frames
            ))
            .legend(move |(x, y)| Circle::new((x, y), 5, color.filled()));
    }
    chart
        .draw_series(LineSeries::new(
            [(0.0, 1.0), (max_dj, 1.0 - max_dj)],
            BLACK.stroke_width(2),
        ))
        .map_err(|e| fail(&e))?
        .label("template baseline: J = 1 - d_J")
        .legend(|(x, y)| PathElement::new([(x - 10, y), (x + 10, y)], BLACK.stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::LowerLeft)
        .draw()
        .map_err(|e| fail(&e))?;
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
