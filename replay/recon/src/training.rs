//! Training on an exported dataset: its frames as the model's examples, and `flexrec recon
//! train` (the model's training loop with per-epoch validation metrics `J` and `CD_UL1` against
//! the template baseline).

use crate::dataset::{Manifest, Part};
use crate::metrics::{GroundTruth, MetricOptions, Normalisation};
use crate::model::{
    ArchConfig, Cloud, Example, History, InputKind, RobotStep, Template, TrainConfig, TrainEvent,
    TrainReport, TriMesh,
};
use crate::{ReconError, Result};
use nalgebra::Point3;
use ndarray::{Array1, Array2, Array3};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

fn read<A: ndarray_npy::ReadableElement, D: ndarray::Dimension>(
    dir: &Path,
    name: &str,
) -> Result<ndarray::Array<A, D>> {
    let path = dir.join(format!("{name}.npy"));
    ndarray_npy::read_npy(&path).map_err(|e| ReconError::Input {
        what: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// The examples of one part of an exported dataset for a model reading `kind`.
#[derive(Debug, Clone)]
pub struct DatasetExamples {
    /// The examples, in manifest order.
    pub examples: Vec<Example>,
    /// The template baseline of each example: `J` and `CD_UL1` (mm).
    pub baseline: Vec<(f64, f64)>,
    /// The object of each example.
    pub objects: Vec<String>,
}

/// Loads the frames of `part` (restricted to `objects` when given) from the dataset in `dir`.
pub fn load_examples(
    dir: &Path,
    kind: InputKind,
    part: Part,
    objects: Option<&[String]>,
) -> Result<DatasetExamples> {
    let manifest = Manifest::read(dir)?;
    if manifest.history != crate::model::HISTORY {
        return Err(ReconError::Input {
            what: dir.join("manifest.json").display().to_string(),
            reason: format!(
                "histories of {} frames; the model reads {} (export with --history {})",
                manifest.history,
                crate::model::HISTORY,
                crate::model::HISTORY
            ),
        });
    }
    let needed: &[&str] = match kind {
        InputKind::Robot => &["robot_history"],
        InputKind::Points => &["synthetic_dense"],
        InputKind::PointsSparse => &["synthetic_sparse"],
        InputKind::Kinect => &["kinect_points"],
        InputKind::RobotKinect => &["robot_history", "kinect_points"],
    };
    if let Some(missing) = needed.iter().find(|a| !manifest.has_array(a)) {
        return Err(ReconError::Input {
            what: dir.join("manifest.json").display().to_string(),
            reason: format!(
                "holds no `{missing}` array, which a `{kind}` model reads ({})",
                manifest
                    .generator
                    .as_ref()
                    .map(|_| "a simulated set without it: make one with `flexrec dataset sim --dense-points` (points) or `--kinect-points` (kinect, robot+kinect)")
                    .unwrap_or("export the recordings again")
            ),
        });
    }
    let mut templates: BTreeMap<String, Arc<Template>> = BTreeMap::new();
    // The Kinects of the manifest's calibration observe every object (a Kinect-calibrated
    // cloud decoder calibrates on what they see of its template).
    let kinects = if manifest.calibration.is_null() {
        Vec::new()
    } else {
        crate::input::Calibration::parse(
            &serde_json::to_vec(&manifest.calibration).unwrap_or_default(),
        )
        .map_err(|e| ReconError::Input {
            what: dir.join("manifest.json").display().to_string(),
            reason: format!("its calibration: {e}"),
        })?
        .kinect_depth
    };
    let mut out = DatasetExamples {
        examples: Vec::new(),
        baseline: Vec::new(),
        objects: Vec::new(),
    };
    for source in &manifest.sources {
        if objects.is_some_and(|o| !o.contains(&source.object)) {
            continue;
        }
        let sdir = dir.join(&source.dir);
        let split: Array1<u8> = read(&sdir, "split")?;
        let selected: Array1<u8> = read(&sdir, "selected")?;
        let rows: Vec<usize> = (0..split.len())
            .filter(|&r| selected[r] == 1 && Part::from_code(split[r]) == Some(part))
            .collect();
        if rows.is_empty() {
            continue;
        }
        let template = match templates.get(&source.object) {
            Some(t) => t.clone(),
            None => {
                let entry =
                    manifest
                        .objects
                        .get(&source.object)
                        .ok_or_else(|| ReconError::Input {
                            what: dir.join("manifest.json").display().to_string(),
                            reason: format!("lists no object {}", source.object),
                        })?;
                let path = dir.join(&entry.template);
                let text = std::fs::read_to_string(&path).map_err(|e| ReconError::Io {
                    path: path.clone(),
                    source: e,
                })?;
                let mesh = crate::recording::parse_obj(&text, &path.display().to_string())?;
                let (vertices, triangles) = mesh.into_parts();
                let t = Template::with_depth_cameras(
                    source.object.clone(),
                    TriMesh {
                        vertices,
                        triangles,
                    },
                    kinects.clone(),
                )?;
                templates.insert(source.object.clone(), t.clone());
                t
            }
        };
        let gt: Array3<f32> = read(&sdir, "gt_vertices")?;
        let faces: Array2<i32> = read(&sdir, "gt_faces")?;
        let triangles: Vec<[u32; 3]> = faces
            .outer_iter()
            .map(|f| [f[0] as u32, f[1] as u32, f[2] as u32])
            .collect();
        let history: Array2<i32> = read(&sdir, "history_index")?;
        let contact: Array2<f32> = read(&sdir, "contact_point")?;
        let in_contact: Array1<u8> = read(&sdir, "in_contact")?;
        let baseline: Array2<f32> = read(&sdir, "template_baseline")?;
        let robot: Option<Array3<f32>> = if kind.uses_robot() {
            Some(read(&sdir, "robot_history")?)
        } else {
            None
        };
        let cloud_array = match kind {
            InputKind::Points => Some("synthetic_dense"),
            InputKind::PointsSparse => Some("synthetic_sparse"),
            InputKind::Kinect | InputKind::RobotKinect => Some("kinect_points"),
            InputKind::Robot => None,
        };
        let clouds: Option<Array3<f32>> = match cloud_array {
            Some(name) => Some(read(&sdir, name)?),
            None => None,
        };
        // One shared cloud per stored row: a frame's cloud is in five histories.
        let mut cloud_cache: BTreeMap<usize, Cloud> = BTreeMap::new();
        let mut cloud_of = |row: usize| -> Cloud {
            if let Some(c) = cloud_cache.get(&row) {
                return c.clone();
            }
            let a = clouds.as_ref().map(|c| c.index_axis(ndarray::Axis(0), row));
            let pts: Vec<[f32; 3]> = a
                .map(|a| a.outer_iter().map(|p| [p[0], p[1], p[2]]).collect())
                .unwrap_or_default();
            let c: Cloud = Arc::from(pts);
            cloud_cache.insert(row, c.clone());
            c
        };
        for &r in &rows {
            let vertices = gt
                .index_axis(ndarray::Axis(0), r)
                .outer_iter()
                .map(|v| Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])))
                .collect();
            let robot_steps = robot.as_ref().map(|a| {
                let mut steps = [[0f32; crate::model::ROBOT_FEATURES]; crate::model::HISTORY];
                for (k, step) in steps.iter_mut().enumerate() {
                    for (c, x) in step.iter_mut().enumerate() {
                        *x = a[[r, k, c]];
                    }
                }
                steps as [RobotStep; crate::model::HISTORY]
            });
            let clouds: Vec<Cloud> = if clouds.is_some() {
                (0..crate::model::HISTORY)
                    .map(|k| cloud_of(history[[r, k]].max(0) as usize))
                    .collect()
            } else {
                Vec::new()
            };
            out.examples.push(Example {
                template: template.clone(),
                history: History {
                    robot: robot_steps,
                    clouds,
                },
                ground_truth: Arc::new(TriMesh {
                    vertices,
                    triangles: triangles.clone(),
                }),
                contact: (in_contact[r] == 1).then(|| {
                    [
                        f64::from(contact[[r, 0]]),
                        f64::from(contact[[r, 1]]),
                        f64::from(contact[[r, 2]]),
                    ]
                }),
            });
            out.baseline
                .push((f64::from(baseline[[r, 0]]), f64::from(baseline[[r, 1]])));
            out.objects.push(source.object.clone());
        }
    }
    Ok(out)
}

/// Options of [`train_model`].
#[derive(Debug, Clone)]
pub struct TrainOptions {
    arch: ArchConfig,
    train: TrainConfig,
    objects: Option<Vec<String>>,
    metrics_every: usize,
}

impl TrainOptions {
    /// Training a `kind` model with `train` (the checkpoint path and every hyperparameter).
    pub fn new(arch: ArchConfig, train: TrainConfig) -> Self {
        Self {
            arch,
            train,
            objects: None,
            metrics_every: 1,
        }
    }
    /// Train on these objects only. Default: every object of the dataset.
    pub fn objects(mut self, objects: Option<Vec<String>>) -> Self {
        self.objects = objects;
        self
    }
}

/// The validation metrics of one epoch.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EpochMetrics {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Validation frames scored.
    pub frames: usize,
    /// Mean `J` of the predictions.
    pub j: f64,
    /// Mean `CD_UL1` of the predictions, mm.
    pub cd_ul1_mm: f64,
    /// Mean `J` of the template.
    pub template_j: f64,
    /// Mean `CD_UL1` of the template, mm.
    pub template_cd_ul1_mm: f64,
    /// Mean `CD_UL1` of a perfect prediction (the ground truth against itself), mm.
    pub ideal_cd_ul1_mm: f64,
}

/// What happened during [`train_model`], for progress display.
#[derive(Debug)]
pub enum TrainProgress<'a> {
    /// The model's own event (steps, epochs, checkpoints).
    Model(&'a TrainEvent<'a>),
    /// Validation metrics of an epoch.
    Metrics(EpochMetrics),
}

/// Trains a model on the dataset in `dir` (training part; validation part for the per-epoch
/// metrics).
pub fn train_model(
    dir: &Path,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(TrainProgress<'_>),
) -> Result<(TrainReport, Vec<EpochMetrics>)> {
    let kind = opts.arch.input_kind;
    let objects = opts.objects.as_deref();
    let train = load_examples(dir, kind, Part::Train, objects)?;
    let val = load_examples(dir, kind, Part::Val, objects)?;
    if train.examples.is_empty() {
        return Err(ReconError::Input {
            what: dir.display().to_string(),
            reason: "has no training frames (export more sequences per object)".into(),
        });
    }
    // The dataset's template baseline was scored with the default options: so are these.
    let metric_opts = MetricOptions::default();
    let mut metrics = Vec::new();
    let report = crate::model::train(
        &opts.arch,
        &opts.train,
        &train.examples,
        &val.examples,
        &mut |event| {
            if let TrainEvent::Validation { epoch, predictions } = &event
                && epoch % opts.metrics_every.max(1) == 0
                && let Some(m) = validation_metrics(*epoch, predictions, &val, &metric_opts)
            {
                metrics.push(m);
                progress(TrainProgress::Metrics(m));
            }
            progress(TrainProgress::Model(&event));
        },
    )?;
    Ok((report, metrics))
}

/// Validation frames the per-epoch metrics score at most (about 15 ms each, three times).
const VALIDATION_METRIC_FRAMES: usize = 300;

fn validation_metrics(
    epoch: usize,
    predictions: &[crate::model::ValidationPrediction],
    val: &DatasetExamples,
    metric_opts: &MetricOptions,
) -> Option<EpochMetrics> {
    let (mut j, mut cd, mut tj, mut tcd, mut icd, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0usize);
    // At most VALIDATION_METRIC_FRAMES frames, spread evenly over the validation set.
    let step = predictions.len().div_ceil(VALIDATION_METRIC_FRAMES).max(1);
    for p in predictions.iter().step_by(step) {
        let ex = val.examples.get(p.example)?;
        let gt = crate::mesh::Mesh::new(
            ex.ground_truth.vertices.clone(),
            ex.ground_truth.triangles.clone(),
            "validation ground truth",
        )
        .ok()?;
        let t = ex.template.mesh();
        let template =
            crate::mesh::Mesh::new(t.vertices.clone(), t.triangles.clone(), "template").ok()?;
        let pred = template
            .with_vertices(p.mesh.vertices.clone(), "prediction")
            .ok()?;
        let unit = crate::mesh::UnitCube::from_mesh(&template).ok()?;
        let ctx = GroundTruth::new(
            &gt,
            &metric_opts
                .clone()
                .normalisation(Normalisation::Fixed(unit)),
        )
        .ok()?;
        let contact = ex.contact.map(|c| nalgebra::Point3::new(c[0], c[1], c[2]));
        let m = ctx.evaluate(&pred, contact).ok()?;
        j += m.j;
        cd += m.cd_ul1_mm;
        let (bj, bcd) = val.baseline.get(p.example).copied()?;
        tj += bj;
        tcd += bcd;
        icd += ctx.evaluate(&gt, contact).ok()?.cd_ul1_mm;
        n += 1;
    }
    if n == 0 {
        return None;
    }
    let frames = n;
    let n = n as f64;
    Some(EpochMetrics {
        epoch,
        frames,
        j: j / n,
        cd_ul1_mm: cd / n,
        template_j: tj / n,
        template_cd_ul1_mm: tcd / n,
        ideal_cd_ul1_mm: icd / n,
    })
}

/// Model selection over the epochs' validation metrics: the undeformed template is candidate
/// zero, each epoch a candidate; the epoch that closes the largest share of the template's
/// validation `J` gap is kept (ties: the larger `CD_UL1` share). The record says whether it
/// beats the template at all (both shares above 0); `None` without validation metrics.
pub fn select_epoch(metrics: &[EpochMetrics]) -> Option<crate::model::Selection> {
    let score = |m: &EpochMetrics| {
        (
            crate::eval::gap_closed(m.j, m.template_j, 1.0),
            crate::eval::gap_closed(m.cd_ul1_mm, m.template_cd_ul1_mm, m.ideal_cd_ul1_mm),
        )
    };
    // An undefined share (no gap) never wins.
    let rank = |x: f64| if x.is_nan() { f64::NEG_INFINITY } else { x };
    let best = metrics.iter().max_by(|a, b| {
        let (sa, sb) = (score(a), score(b));
        rank(sa.0)
            .total_cmp(&rank(sb.0))
            .then(rank(sa.1).total_cmp(&rank(sb.1)))
    })?;
    let (gj, gcd) = score(best);
    Some(crate::model::Selection {
        epoch: best.epoch + 1,
        candidates: metrics.len(),
        validation_frames: best.frames,
        j: best.j,
        template_j: best.template_j,
        cd_ul1_mm: best.cd_ul1_mm,
        template_cd_ul1_mm: best.template_cd_ul1_mm,
        ideal_cd_ul1_mm: best.ideal_cd_ul1_mm,
        gap_closed_j: gj,
        gap_closed_cd: gcd,
        beats_template: gj > 0.0 && gcd > 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(epoch: usize, j: f64, cd: f64) -> EpochMetrics {
        EpochMetrics {
            epoch,
            frames: 10,
            j,
            cd_ul1_mm: cd,
            template_j: 0.98,
            template_cd_ul1_mm: 2.4,
            ideal_cd_ul1_mm: 2.0,
        }
    }

    #[test]
    fn selection_keeps_the_best_epoch_and_flags_a_model_worse_than_the_template() {
        // The best epoch is the middle one, not the last.
        let s = select_epoch(&[m(0, 0.981, 2.35), m(1, 0.995, 2.1), m(2, 0.99, 2.2)])
            .expect("a selection");
        assert_eq!(s.epoch, 2);
        assert_eq!(s.candidates, 3);
        assert!((s.gap_closed_j - 0.75).abs() < 1e-9, "{s:?}");
        assert!(s.beats_template);
        // Every epoch worse than the template (candidate zero): flagged.
        let s = select_epoch(&[m(0, 0.97, 2.6), m(1, 0.975, 2.5)]).expect("a selection");
        assert_eq!(s.epoch, 2);
        assert!(s.gap_closed_j < 0.0);
        assert!(!s.beats_template);
        // Better in J but worse in CD_UL1: not a model that beats the template.
        let s = select_epoch(&[m(0, 0.99, 2.5)]).expect("a selection");
        assert!(!s.beats_template);
        assert!(select_epoch(&[]).is_none());
    }
}
