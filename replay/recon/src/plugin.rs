//! The reconstruction model as a replay plugin (`flexrec replay FILE --plugin recon[:MODEL]`):
//! per reference frame, the model's inputs built by [`crate::input`] (the export's code), the
//! predicted mesh to rerun (`world/plugins/recon/mesh`, coloured by its distance to the ground
//! truth when the file has one) and to `/plugins/recon/mesh`, and the per-frame metrics beside
//! the template baseline.

use crate::input::{self, CloudOptions, HISTORY};
use crate::mesh::{Aabb, Mesh, UnitCube};
use crate::metrics::{GroundTruth, MetricOptions, Normalisation};
use crate::model::{Cloud, History, InputKind, PreparedObject, Reconstructor, Template, TriMesh};
use crate::onnx::OnnxModel;
use crate::recording::RecordingHead;
use crate::spatial::MeshIndex;
use crate::{ReconError, Result};
use flexrec_replay::plugin::{Bundle, Frame, Outputs, Plugin, PluginInputs, SampleValue};
use flexrec_schemas::flexrec_msgs::TriangleMesh;
use flexrec_schemas::geometry_msgs::Point;
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::topics;
use nalgebra::Point3;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Name of the plugin (entity `world/plugins/recon/mesh`, topic `/plugins/recon/mesh`).
pub const PLUGIN_NAME: &str = "recon";
/// The predicted mesh's name.
pub const MESH_NAME: &str = "mesh";
/// Per-vertex error mapped to colour up to this distance, m (green at 0, red from it on).
const ERROR_COLOR_RANGE_M: f64 = 0.01;

/// A model the plugin runs: flexrec's own or an ONNX file following the I/O contract.
#[derive(Debug)]
pub enum ModelSource {
    /// A flexrec checkpoint (`.safetensors`).
    Native(Box<Reconstructor>),
    /// An ONNX model following the contract of [`crate::onnx`].
    Onnx(Box<OnnxModel>),
}

impl ModelSource {
    /// Loads `path` (`.onnx` through the ONNX runtime, anything else as a flexrec checkpoint).
    pub fn load(path: &Path, expected: Option<InputKind>) -> Result<Self> {
        if path.extension().is_some_and(|e| e == "onnx") {
            Ok(Self::Onnx(Box::new(OnnxModel::load(path)?)))
        } else {
            Ok(Self::Native(Box::new(Reconstructor::load(path, expected)?)))
        }
    }
    /// The input kind the model reads.
    pub fn kind(&self) -> InputKind {
        match self {
            Self::Native(m) => m.arch().input_kind,
            Self::Onnx(m) => m.kind(),
        }
    }

    /// What the model's selection record says (see [`crate::model::Selection`]): whether it
    /// beat the undeformed template on validation data.
    pub fn validation(&self) -> Validation {
        match self {
            Self::Native(m) => Validation::of(m.selection()),
            Self::Onnx(_) => Validation::Unrecorded,
        }
    }
}

/// What a model's checkpoint says about its validation against the template.
#[derive(Debug, Clone, PartialEq)]
pub enum Validation {
    /// Chosen on validation data, and better than the template there.
    BeatsTemplate(crate::model::Selection),
    /// Chosen on validation data, and not better than the template there: the plugin passes the
    /// template through instead of the model's meshes.
    WorseThanTemplate(crate::model::Selection),
    /// No record (an ONNX model, or a checkpoint from before model selection).
    Unrecorded,
}

impl Validation {
    /// What a selection record (or its absence) says.
    pub fn of(selection: Option<&crate::model::Selection>) -> Self {
        match selection {
            Some(s) if s.beats_template => Validation::BeatsTemplate(s.clone()),
            Some(s) => Validation::WorseThanTemplate(s.clone()),
            None => Validation::Unrecorded,
        }
    }

    /// One line for the plugin's summary.
    pub fn describe(&self) -> String {
        let figures = |s: &crate::model::Selection| {
            format!(
                "epoch {} of {}, {} validation frames: J {:.4} (template {:.4}), CD_UL1 {:.2} mm (template {:.2}); gap closed J {:.1} %, CD_UL1 {:.1} %",
                s.epoch,
                s.candidates,
                s.validation_frames,
                s.j,
                s.template_j,
                s.cd_ul1_mm,
                s.template_cd_ul1_mm,
                100.0 * s.gap_closed_j,
                100.0 * s.gap_closed_cd
            )
        };
        match self {
            Validation::BeatsTemplate(s) => {
                format!("beats the template on validation ({})", figures(s))
            }
            Validation::WorseThanTemplate(s) => format!(
                "does NOT beat the undeformed template on validation ({}): the plugin outputs the template instead",
                figures(s)
            ),
            Validation::Unrecorded => {
                "no validation record in the model file: its meshes are passed on unchecked".into()
            }
        }
    }
}

/// The reconstruction plugin, set up for one recording.
pub struct ReconPlugin {
    model: ModelSource,
    prepared: Option<PreparedObject>,
    template: Arc<Template>,
    template_mesh: Mesh,
    head: RecordingHead,
    reference: String,
    cloud: CloudOptions,
    workspace: Aabb,
    unit: UnitCube,
    metrics: MetricOptions,
    ground_truth: Option<String>,
    /// The last frames' clouds (synthetic or Kinect), oldest first.
    clouds: VecDeque<Cloud>,
    scored: Vec<(f64, f64, f64, f64)>,
    frames: u64,
    validation: Validation,
}

impl std::fmt::Debug for ReconPlugin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReconPlugin")
            .field("kind", &self.model.kind())
            .field("reference", &self.reference)
            .finish()
    }
}

/// The model a file gets when none is named: by the inputs the file has.
pub fn default_model_kind(head: &RecordingHead) -> InputKind {
    let has_kinect = head
        .calibration
        .kinect_depth
        .iter()
        .any(|c| head.topics.contains(&c.topic));
    let has_robot = head.topics.contains(topics::robot::WRENCH.name());
    // Robot data gets the robot model even where aligned Kinect clouds are there too: the
    // shipped robot+kinect model scores the same (within 0.1 points of J) at a tenth of the
    // rate (`--plugin recon:robot+kinect` picks it).
    match (has_robot, has_kinect && head.aligned) {
        (true, _) => InputKind::Robot,
        (false, true) => InputKind::Kinect,
        (false, false) => InputKind::Points,
    }
}

impl ReconPlugin {
    /// The plugin for `file` running `model`.
    pub fn for_file(file: &Path, model: ModelSource) -> Result<Self> {
        let head = RecordingHead::read(file)?;
        let kind = model.kind();
        // The reference stream: the capture-system frames, or the Kinect frames of an aligned
        // file, or the robot at its frame rate.
        let mvs_topic = topics::MVS_MESH;
        let mvs = mvs_topic.name();
        let kinect_topics = topics::camera(flexrec_schemas::lab::CameraId::Kinect0);
        let kinect_color = kinect_topics.color.name().to_string();
        let reference = if head.topics.contains(mvs) {
            mvs.to_string()
        } else if head.aligned && head.topics.contains(&kinect_color) {
            kinect_color
        } else {
            topics::robot::EE_POSE.name().to_string()
        };
        let needs_gt_clouds = matches!(kind, InputKind::Points | InputKind::PointsSparse);
        if needs_gt_clouds && !head.topics.contains(mvs) {
            return Err(ReconError::Input {
                what: file.display().to_string(),
                reason: format!(
                    "a `{kind}` model samples its clouds from the ground truth, and the file has no {mvs}"
                ),
            });
        }
        if kind.uses_robot() && !head.topics.contains(topics::robot::WRENCH.name()) {
            return Err(ReconError::Input {
                what: file.display().to_string(),
                reason: format!("a `{kind}` model reads the robot data, and the file has none"),
            });
        }
        if matches!(kind, InputKind::Kinect | InputKind::RobotKinect) && !head.aligned {
            return Err(ReconError::Input {
                what: file.display().to_string(),
                reason: format!(
                    "a `{kind}` model reads Kinect clouds at the frame instants: run `flexrec align` first"
                ),
            });
        }
        let template_mesh = head.template_world.clone();
        let (vertices, triangles) = template_mesh.clone().into_parts();
        let template = Template::with_depth_cameras(
            head.object.clone(),
            TriMesh {
                vertices,
                triangles,
            },
            head.calibration.kinect_depth.clone(),
        )?;
        let prepared = match &model {
            ModelSource::Native(m) => Some(m.prepare(&template)),
            ModelSource::Onnx(_) => None,
        };
        let cloud = CloudOptions::default();
        let validation = model.validation();
        match &validation {
            Validation::WorseThanTemplate(_) => tracing::warn!(
                model_kind = %kind,
                "the recon model {}",
                validation.describe()
            ),
            Validation::Unrecorded => {
                tracing::info!(model_kind = %kind, "{}", validation.describe())
            }
            Validation::BeatsTemplate(_) => {}
        }
        Ok(Self {
            validation,
            workspace: cloud.workspace(&template_mesh),
            unit: UnitCube::from_mesh(&template_mesh)?,
            ground_truth: head.topics.contains(mvs).then(|| mvs.to_string()),
            cloud,
            model,
            prepared,
            template,
            template_mesh,
            reference,
            metrics: MetricOptions::default().pred_samples(3000).gt_samples(5000),
            clouds: VecDeque::new(),
            scored: Vec::new(),
            frames: 0,
            head,
        })
    }

    fn frame_cloud(&self, frame: &Frame, seed: u64) -> Result<Cloud> {
        match self.model.kind() {
            InputKind::Points | InputKind::PointsSparse => {
                let n = if self.model.kind() == InputKind::Points {
                    input::DENSE_POINTS
                } else {
                    input::SPARSE_POINTS
                };
                let gt = self
                    .ground_truth_mesh(frame)?
                    .ok_or_else(|| ReconError::Input {
                        what: self.head.path.display().to_string(),
                        reason: "no ground-truth mesh at the frame to sample the cloud from".into(),
                    })?;
                let s = crate::sampling::sample_surface(&gt, n, seed)?;
                Ok(Arc::from(
                    s.points()
                        .iter()
                        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                        .collect::<Vec<_>>(),
                ))
            }
            _ => {
                let c = input::kinect_cloud(
                    frame,
                    &self.head.calibration,
                    &self.workspace,
                    &self.cloud,
                    seed,
                )?;
                Ok(Arc::from(c.points))
            }
        }
    }

    fn ground_truth_mesh(&self, frame: &Frame) -> Result<Option<Mesh>> {
        let Some(topic) = &self.ground_truth else {
            return Ok(None);
        };
        let Some(sample) = frame.get(topic) else {
            return Ok(None);
        };
        let SampleValue::Mesh(m) = &*sample.value else {
            return Ok(None);
        };
        if sample.log_time_ns.abs_diff(frame.log_time_ns()) > 1_000_000 {
            return Ok(None);
        }
        Ok(Some(Mesh::from_msg(m, "ground truth")?))
    }

    fn predict(&mut self, bundle: &Bundle<'_>) -> Result<Option<Vec<Point3<f64>>>> {
        let kind = self.model.kind();
        let frames = input::history_frames(bundle, HISTORY);
        let robot = if kind.uses_robot() {
            let steps: Option<Vec<_>> = frames.iter().map(|f| input::robot_step(f)).collect();
            let Some(steps) = steps else {
                return Ok(None);
            };
            let mut arr = [[0f32; input::ROBOT_FEATURES]; HISTORY];
            for (dst, s) in arr.iter_mut().zip(steps) {
                *dst = s;
            }
            Some(arr)
        } else {
            None
        };
        if kind.uses_points() {
            let seed = bundle.frame.log_time_ns();
            let c = self.frame_cloud(bundle.frame, seed)?;
            self.clouds.push_back(c);
            while self.clouds.len() > HISTORY {
                self.clouds.pop_front();
            }
        }
        let mut clouds: Vec<Cloud> = self.clouds.iter().cloned().collect();
        while kind.uses_points() && clouds.len() < HISTORY {
            clouds.insert(0, clouds[0].clone());
        }
        let history = History { robot, clouds };
        if matches!(self.validation, Validation::WorseThanTemplate(_)) {
            // Candidate zero won the model selection: the template is the better prediction.
            return Ok(Some(self.template_mesh.vertices().to_vec()));
        }
        let vertices = match &self.model {
            ModelSource::Native(m) => {
                let prepared = self.prepared.as_ref().ok_or_else(|| ReconError::Input {
                    what: "recon plugin".into(),
                    reason: "the model was not prepared for the object".into(),
                })?;
                m.predict(prepared, &history)?
            }
            ModelSource::Onnx(m) => m.predict(&self.template, &history)?,
        };
        Ok(Some(vertices))
    }
}

/// RGB of a distance to the ground truth: green at 0, yellow at half the range, red beyond.
fn error_color(d: f64) -> [u8; 3] {
    let x = (d / ERROR_COLOR_RANGE_M).clamp(0.0, 1.0);
    if x < 0.5 {
        [(510.0 * x) as u8, 200, 40]
    } else {
        [255, (200.0 * (2.0 - 2.0 * x)) as u8, 40]
    }
}

impl Plugin for ReconPlugin {
    fn name(&self) -> &str {
        PLUGIN_NAME
    }

    fn inputs(&self) -> PluginInputs {
        let mut inputs = input::plugin_inputs(&self.reference, &self.head.calibration, HISTORY);
        if let Some(gt) = &self.ground_truth
            && *gt != self.reference
        {
            inputs = inputs.input(flexrec_replay::plugin::Input::new(gt.clone()));
        }
        inputs.restrict_to(&self.head.topics)
    }

    fn output_topics(&self) -> Vec<flexrec_replay::plugin::OutputTopic> {
        Vec::new()
    }

    fn process(&mut self, bundle: &Bundle<'_>, out: &mut Outputs) -> flexrec_replay::Result<()> {
        let fail = |e: ReconError| flexrec_replay::ReplayError::Plugin {
            plugin: PLUGIN_NAME.into(),
            reason: e.to_string(),
        };
        // Robot-only files: one prediction per capture-rate frame (every 4th robot sample).
        if self.reference == topics::robot::EE_POSE.name() {
            self.frames += 1;
            if self.frames % 4 != 1 {
                return Ok(());
            }
        }
        let Some(vertices) = self.predict(bundle).map_err(fail)? else {
            return Ok(());
        };
        let gt = self.ground_truth_mesh(bundle.frame).map_err(fail)?;
        let pred = self
            .template_mesh
            .with_vertices(vertices, "prediction")
            .map_err(fail)?;
        let mut colors = Vec::new();
        if let Some(gt) = &gt {
            let index = MeshIndex::new(gt).map_err(fail)?;
            for v in pred.vertices() {
                colors.extend(error_color(index.distance_squared(v).sqrt()));
            }
            let contact = input::contact_point(bundle.frame);
            let ctx = GroundTruth::new(
                gt,
                &self
                    .metrics
                    .clone()
                    .normalisation(Normalisation::Fixed(self.unit)),
            )
            .map_err(fail)?;
            let p = ctx.evaluate(&pred, contact).map_err(fail)?;
            let t = ctx.evaluate(&self.template_mesh, contact).map_err(fail)?;
            for (name, v) in [
                ("j", p.j),
                ("template_j", t.j),
                ("cd_ul1_mm", p.cd_ul1_mm),
                ("template_cd_ul1_mm", t.cd_ul1_mm),
                ("l_pfd", p.l_pfd),
                ("template_l_pfd", t.l_pfd),
            ] {
                out.scalar(name, v);
            }
            if input::in_contact(bundle.frame) {
                self.scored.push((p.j, t.j, p.cd_ul1_mm, t.cd_ul1_mm));
            }
        }
        let t = bundle.frame.log_time_ns() as i64;
        out.mesh(
            MESH_NAME,
            TriangleMesh {
                header: Header::new(t, flexrec_schemas::lab::WORLD_FRAME),
                vertices: pred
                    .vertices()
                    .iter()
                    .map(|v| Point {
                        x: v.x,
                        y: v.y,
                        z: v.z,
                    })
                    .collect(),
                triangles: pred.triangles().iter().flatten().copied().collect(),
                vertex_colors: colors,
            },
        );
        Ok(())
    }

    fn summary(&self) -> BTreeMap<String, String> {
        let n = self.scored.len();
        let mean = |f: fn(&(f64, f64, f64, f64)) -> f64| {
            self.scored.iter().map(f).sum::<f64>() / n.max(1) as f64
        };
        let mut m = BTreeMap::from([
            ("model_kind".to_string(), self.model.kind().to_string()),
            ("reference".to_string(), self.reference.clone()),
            ("frames_scored_in_contact".to_string(), n.to_string()),
            ("model_validation".to_string(), self.validation.describe()),
        ]);
        if n > 0 {
            m.insert("j_mean".into(), format!("{:.4}", mean(|s| s.0)));
            m.insert("template_j_mean".into(), format!("{:.4}", mean(|s| s.1)));
            m.insert("cd_ul1_mm_mean".into(), format!("{:.3}", mean(|s| s.2)));
            m.insert(
                "template_cd_ul1_mm_mean".into(),
                format!("{:.3}", mean(|s| s.3)),
            );
        }
        m
    }
}

/// The shipped models' directory: `FLEXREC_MODELS` when set, else `replay/recon/models` of the
/// source tree this flexrec was built from.
pub fn shipped_models_dir() -> PathBuf {
    std::env::var_os("FLEXREC_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models"))
}

/// The shipped model of `kind` (`<models>/<kind>.safetensors`).
pub fn shipped_model(kind: InputKind) -> Result<PathBuf> {
    let dir = shipped_models_dir();
    let path = dir.join(format!("{}.safetensors", kind.name().replace('+', "-")));
    if !path.exists() {
        return Err(ReconError::Input {
            what: path.display().to_string(),
            reason: format!(
                "no shipped `{kind}` model (set FLEXREC_MODELS to the models directory, or give --plugin recon:MODEL)"
            ),
        });
    }
    Ok(path)
}
