//! The local cloud decoder (`local-cloud`): the template moved along its normals to where the
//! observed cloud puts its surface, vertex by vertex, only where the cloud departs from what a
//! cloud of the undeformed template would show.
//!
//! **The per-vertex evidence.** For template vertex `i` (world position `v`, unit normal `n`)
//! and the frame's cloud (the last of the history), the raw offset `o = mean_j (q_j - v)·n`
//! over the [`CLOUD_NEIGHBOURS`] cloud points `q_j` nearest `v`, searched again
//! [`PROJECTION_STEPS`] times around `v + o n` where that first offset departs from the
//! undeformed template's (at a dent the points nearest `v` lie on its rim; the search walks
//! down the normal to its floor), and `d1` the distance from `v + o n` to the nearest point. A cloud of the *undeformed* template gives `o ≠ 0` too: curvature biases it and the
//! sampling scatters it. Both are measured once per object ([`CloudObject::new`]): the
//! template is sampled [`CALIBRATION_DRAWS`] times with the kind's nominal point count, the
//! same offset computed each time, its mean `b_i` and standard deviation `σ_i` kept. A frame's
//! evidence is then `s = o - b_i` (the offset the deformation explains) and `z = s / σ_i` (how
//! far outside the sampling's own scatter it is). A cloud of another size `m` scales `b_i` and
//! `σ_i` by `sqrt(nominal / m)` (the point spacing).
//!
//! **The learned gate.** The vertex moves by `g · λ · s` along `n`, with `g = sigmoid(MLP(|z|,
//! s / h, d1 / h))` (`h` the nominal point spacing, `sqrt(area / nominal)`; each input clipped
//! to ±[`FEATURE_CLIP`]) and `λ` one learned gain. The gate learns to keep consistent offsets
//! (a dent, a bulge) and to drop the sampling's scatter; where the cloud agrees with the
//! template (`s` ≈ 0) the vertex does not move whatever the gate says, and where no point is
//! near (`d1` large: a side no camera sees) the gate learns to close. Every feature is
//! invariant to rotations and translations of the object with its cloud.
//!
//! Training ([`train_cloud`]) fits, per vertex, where the template's normal line meets the
//! ground-truth surface (found from the per-vertex correspondence `(gt_i - v_i)·n_i` by
//! [`TARGET_STEPS`] closest-point steps on the ground-truth mesh): the mean over each frame's
//! vertices of `(g λ s - t_i)²` in mm². The vertex's own normal component `(gt_i - v_i)·n_i`
//! would be the wrong target: at a dent's flank the simulated vertices slide along the poke,
//! and fitting them shrank the offsets the surface needs (a one-off measurement with oracle
//! offsets, see the models README: 89 % of the `J` gap for that target, 97 % for the normal
//! line's). The paper's losses stay as the validation metrics
//! ([`crate::training`]).

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use nalgebra::{DMatrix, Point3};

use super::config::{ArchConfig, CloudCalibration, TrainConfig};
use super::geom::Template;
use super::knn::PointIndex;
use super::local::{
    EpochTrainer, FastMlp, LocalObject, mlp, mlp_forward, run_epochs, sigmoid, sigmoid_t,
    start_training, template_key, vertex_prediction,
};
use super::net::Linear;
use super::params::{Init, Params};
use super::train::{TrainEvent, TrainReport, ValidationPrediction};
use super::{Example, History, InputKind};
use crate::mesh::Mesh;
use crate::{ReconError, Result};

/// Cloud points averaged per vertex.
pub const CLOUD_NEIGHBOURS: usize = 4;
/// Times the neighbours are searched again around the surface point the last offset gives.
pub const PROJECTION_STEPS: usize = 3;
/// The search down the normal runs for a vertex whose first offset departs from the undeformed
/// template's by more than this many scatters (about a tenth of the vertices of a poked frame;
/// the others keep the first offset, which is as good where nothing moved).
pub const REFINE_Z: f64 = 2.0;
/// Samplings of the undeformed template that measure each vertex's offset bias and scatter.
pub const CALIBRATION_DRAWS: u64 = 16;
/// The calibration's first sampling seed (fixed: a prepared object is the same every time).
const CALIBRATION_SEED: u64 = 0x00C1_0DCA_1100;
/// The gate's inputs are clipped to this magnitude.
pub const FEATURE_CLIP: f32 = 20.0;
/// Inputs of the gate MLP: `|z|`, `s / h`, `d1 / h`.
const GATE_INPUTS: usize = 3;
/// The smallest scatter a vertex is credited with, in point spacings (a vertex whose
/// calibration offsets agree exactly would otherwise turn any offset into an infinite `z`).
const MIN_SCATTER_SPACINGS: f64 = 1e-3;
/// A vertex is seen where the calibration's clouds of the undeformed template see it (in at
/// least half of them) and a cloud point lies within this many point spacings of the vertex
/// or of the surface point its offset gives (at a dent's floor the points lie below the
/// vertex, at the offset); elsewhere (a side no camera sees, a part the deformation hides)
/// it gets no evidence and does not move. A dense cloud sampled from the whole surface sees
/// every vertex; a Kinect cloud only what the two Kinects see.
pub const COVERAGE_SPACINGS: f64 = 3.0;

/// What the cloud decoder needs of one template, computed once per object (world frame).
#[derive(Debug, Clone)]
pub struct CloudObject {
    geometry: Arc<LocalObject>,
    /// The nominal cloud size the calibration was made with.
    nominal_points: usize,
    /// `sqrt(area / nominal_points)`, m.
    spacing_m: f64,
    /// The first search's calibration (the points nearest the vertex).
    first: Calibration,
    /// The offset's calibration (after the search down the normal where it runs).
    refined: Calibration,
    /// Per vertex, whether the calibration's clouds see it.
    seen: Vec<bool>,
}

/// The undeformed template's offset per vertex: its mean and standard deviation over the
/// calibration's samplings, m.
#[derive(Debug, Clone)]
struct Calibration {
    bias_m: Vec<f64>,
    scatter_m: Vec<f64>,
}

impl Calibration {
    /// The mean and scatter of each vertex's offset over the draws that see it (`(offsets,
    /// seen)` per draw); a vertex no draw sees gets no bias and the median scatter of the
    /// others.
    fn of(draws: &[(Vec<f64>, Vec<bool>)], floor_m: f64) -> Self {
        let n = draws.first().map_or(0, |d| d.0.len());
        let mut bias_m = vec![0.0; n];
        let mut scatter_m: Vec<Option<f64>> = vec![None; n];
        for i in 0..n {
            let seen: Vec<f64> = draws.iter().filter(|d| d.1[i]).map(|d| d.0[i]).collect();
            if seen.is_empty() {
                continue;
            }
            let k = seen.len() as f64;
            bias_m[i] = seen.iter().sum::<f64>() / k;
            let var =
                seen.iter().map(|o| (o - bias_m[i]).powi(2)).sum::<f64>() / (k - 1.0).max(1.0);
            scatter_m[i] = Some(var.sqrt().max(floor_m));
        }
        let mut known: Vec<f64> = scatter_m.iter().flatten().copied().collect();
        known.sort_by(f64::total_cmp);
        let typical = known.get(known.len() / 2).copied().unwrap_or(floor_m);
        Self {
            bias_m,
            scatter_m: scatter_m
                .into_iter()
                .map(|s| s.unwrap_or(typical))
                .collect(),
        }
    }

    /// Whether offset `o` of vertex `i` lies more than `z` scatters from its bias (both scaled
    /// by `scale`).
    fn departs(&self, i: usize, o: f64, scale: f64, z: f64) -> bool {
        (o - self.bias_m[i] * scale).abs() > z * self.scatter_m[i] * scale
    }
}

/// Raw offsets `o`, nearest distances `d1` (m, from the surface point the offset gives) and
/// `d0` (m, from the vertex itself) of every vertex of `obj` against `cloud`.
/// With `first` (and the cloud-size `scale`), the search down the normal runs only for the
/// vertices whose first offset departs from that calibration by more than [`REFINE_Z`]
/// scatters: elsewhere the surface is where the template's is, and the first offset stands.
/// Without it, only the first search runs (the calibration's first pass).
fn raw_offsets(
    obj: &LocalObject,
    cloud: &[[f32; 3]],
    first: Option<(&Calibration, f64)>,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let index = PointIndex::new(cloud);
    let mut near = Vec::with_capacity(CLOUD_NEIGHBOURS);
    let n = obj.vertices().len();
    let (mut o, mut d1, mut d0) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let point = |j: u32| {
        let p = cloud[j as usize];
        Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
    };
    for (i, (v, nrm)) in obj.vertices().iter().zip(obj.normals()).enumerate() {
        // The points nearest the vertex, then nearest where their mean offset puts the surface
        // along the normal: at a dent the points nearest the vertex lie on the dent's rim, the
        // ones along the normal on its floor.
        let mut s = 0.0;
        for step in 0..=PROJECTION_STEPS {
            if step == 1 {
                match first {
                    Some((cal, scale)) if cal.departs(i, s, scale, REFINE_Z) => {}
                    _ => break,
                }
            }
            let q = v + nrm * s;
            index.nearest_n(
                &[q.x as f32, q.y as f32, q.z as f32],
                CLOUD_NEIGHBOURS,
                &mut near,
            );
            if near.is_empty() {
                break;
            }
            if step == 0 {
                d0.push((point(near[0]) - v).norm());
            }
            s = near.iter().map(|&j| (point(j) - v).dot(nrm)).sum::<f64>() / near.len() as f64;
        }
        if d0.len() < o.len() + 1 {
            d0.push(f64::INFINITY);
        }
        o.push(s);
        d1.push(match near.first() {
            Some(&j) => (point(j) - (v + nrm * s)).norm(),
            None => f64::INFINITY,
        });
    }
    (o, d1, d0)
}

impl CloudObject {
    /// The template's geometry and its calibration for clouds of `nominal_points` points: the
    /// first search's offsets over [`CALIBRATION_DRAWS`] samplings, then the refined offsets
    /// (which depend on the first calibration) over the same samplings.
    pub fn new(template: &Template, nominal_points: usize) -> Result<Self> {
        Self::calibrated(template, nominal_points, CloudCalibration::Uniform)
    }

    /// The template's geometry and its calibration for clouds of `nominal_points` points, made
    /// as `how` says: uniform samplings ([`CloudObject::new`]), or the clouds the template's
    /// depth cameras measure of it ([`crate::input::MeshDepthView`], with the sensor's noise).
    pub fn calibrated(
        template: &Template,
        nominal_points: usize,
        how: CloudCalibration,
    ) -> Result<Self> {
        let geometry = Arc::new(LocalObject::new(template));
        let mesh = Mesh::new(
            geometry.vertices().to_vec(),
            geometry.triangles().to_vec(),
            format!("template {}", geometry.name()),
        )?;
        let nominal_points = nominal_points.max(1);
        let mut area = 0.0;
        for t in geometry.triangles() {
            let [a, b, c] = t.map(|i| geometry.vertices()[i as usize]);
            area += 0.5 * (b - a).cross(&(c - a)).norm();
        }
        let spacing_m = (area / nominal_points as f64).sqrt();
        let floor_m = MIN_SCATTER_SPACINGS * spacing_m;
        let clouds: Vec<Vec<[f32; 3]>> = match how {
            CloudCalibration::Uniform => (0..CALIBRATION_DRAWS)
                .map(|draw| {
                    let s = crate::sampling::sample_surface(
                        &mesh,
                        nominal_points,
                        CALIBRATION_SEED + draw,
                    )?;
                    Ok(s.points()
                        .iter()
                        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                        .collect::<Vec<_>>())
                })
                .collect::<Result<Vec<_>>>()?,
            CloudCalibration::Kinect => {
                if template.depth_cameras().is_empty() {
                    return Err(ReconError::Input {
                        what: format!("template {}", template.name()),
                        reason: "a Kinect-calibrated cloud model needs the depth cameras that observe the object (the recording's or dataset's calibration)".into(),
                    });
                }
                let view = crate::input::MeshDepthView::new(
                    &mesh,
                    template.depth_cameras(),
                    crate::input::DepthNoise::default(),
                )?;
                let opts = crate::input::CloudOptions::default().points(nominal_points);
                let workspace = opts.workspace(&mesh);
                (0..CALIBRATION_DRAWS)
                    .map(|draw| {
                        Ok(view
                            .cloud(&workspace, &opts, CALIBRATION_SEED + draw)?
                            .points)
                    })
                    .collect::<Result<Vec<_>>>()?
            }
        };
        // What the calibration's clouds cover: a vertex no draw sees gets no bias and the
        // typical scatter (at inference it is unseen too, unless the deformation shows it).
        let first_draws: Vec<(Vec<f64>, Vec<bool>)> = clouds
            .iter()
            .map(|c| {
                let (o, _, d0) = raw_offsets(&geometry, c, None);
                let seen = d0
                    .iter()
                    .map(|&d| d <= COVERAGE_SPACINGS * spacing_m)
                    .collect();
                (o, seen)
            })
            .collect();
        let first = Calibration::of(&first_draws, floor_m);
        let refined_draws: Vec<(Vec<f64>, Vec<bool>)> = clouds
            .iter()
            .zip(&first_draws)
            .map(|(c, (_, seen))| {
                (
                    raw_offsets(&geometry, c, Some((&first, 1.0))).0,
                    seen.clone(),
                )
            })
            .collect();
        let refined = Calibration::of(&refined_draws, floor_m);
        let seen = (0..geometry.vertices().len())
            .map(|i| 2 * first_draws.iter().filter(|d| d.1[i]).count() >= first_draws.len())
            .collect();
        Ok(Self {
            geometry,
            nominal_points,
            spacing_m,
            first,
            refined,
            seen,
        })
    }

    /// The template's vertices, world frame.
    pub fn vertices(&self) -> &[Point3<f64>] {
        self.geometry.vertices()
    }

    /// The template's unit vertex normals, world frame.
    pub fn normals(&self) -> &[nalgebra::Vector3<f64>] {
        self.geometry.normals()
    }

    /// The nominal point spacing, m.
    pub fn spacing_m(&self) -> f64 {
        self.spacing_m
    }

    /// Whether the calibration's clouds of the undeformed template see vertex `i`.
    pub fn seen(&self, i: usize) -> bool {
        self.seen[i]
    }

    /// The calibration of vertex `i`: the undeformed template's mean offset and its scatter, m.
    pub fn calibration(&self, i: usize) -> (f64, f64) {
        (self.refined.bias_m[i], self.refined.scatter_m[i])
    }

    /// The evidence of `cloud`: per vertex the offset `s` (m) and the gate's inputs.
    pub fn evidence(&self, cloud: &[[f32; 3]]) -> Evidence {
        let scale = (self.nominal_points as f64 / cloud.len().max(1) as f64).sqrt();
        let (o, d1, d0) = raw_offsets(&self.geometry, cloud, Some((&self.first, scale)));
        let h = self.spacing_m * scale;
        let clip = |x: f64| (x as f32).clamp(-FEATURE_CLIP, FEATURE_CLIP);
        let n = o.len();
        let mut offset_m = Vec::with_capacity(n);
        let mut inputs = Vec::with_capacity(n * GATE_INPUTS);
        for i in 0..n {
            if !self.seen[i] || d0[i].min(d1[i]) > COVERAGE_SPACINGS * h {
                // Not seen: no evidence, whatever the gate makes of it.
                offset_m.push(0.0);
                inputs.extend([0.0, 0.0, FEATURE_CLIP]);
                continue;
            }
            let s = o[i] - self.refined.bias_m[i] * scale;
            let z = s / (self.refined.scatter_m[i] * scale);
            offset_m.push(s);
            inputs.extend([clip(z.abs()), clip(s / h), clip(d1[i] / h)]);
        }
        Evidence { offset_m, inputs }
    }
}

/// A frame's per-vertex evidence ([`CloudObject::evidence`]).
#[derive(Debug, Clone)]
pub struct Evidence {
    /// `s` per vertex, m.
    pub offset_m: Vec<f64>,
    /// The gate's inputs, [`GATE_INPUTS`] per vertex, vertex-major.
    pub inputs: Vec<f32>,
}

/// The learned parts: the gate MLP and the gain.
#[derive(Debug)]
pub struct CloudNet {
    gate: [Linear; 3],
    /// `λ`, `(1,)`.
    gain: Tensor,
}

impl CloudNet {
    /// Fresh parameters for `arch` in `p`.
    pub(crate) fn new(p: &mut Params, arch: &ArchConfig) -> Result<Self> {
        Ok(Self {
            gate: mlp(p, "cloud.gate", GATE_INPUTS, arch.local_hidden)?,
            gain: p.add("cloud.gain".into(), &[1], Init::Ones)?,
        })
    }
}

/// The cloud decoder's inference path (no autograd).
#[derive(Debug, Clone)]
pub struct FastCloud {
    gate: FastMlp,
    gain: f32,
    kind: InputKind,
}

impl FastCloud {
    pub(crate) fn from_net(n: &CloudNet, kind: InputKind) -> Result<Self> {
        Ok(Self {
            gate: FastMlp::from(&n.gate)?,
            gain: n.gain.to_vec1::<f32>()?[0],
            kind,
        })
    }

    /// The gain `λ`.
    pub fn gain(&self) -> f32 {
        self.gain
    }

    /// The deformed template (world, m), in the template's vertex order.
    pub fn predict(&self, obj: &CloudObject, history: &History) -> Result<Vec<Point3<f64>>> {
        history.validate(self.kind, "history")?;
        let cloud = history.clouds.last().ok_or_else(|| ReconError::Input {
            what: "history".into(),
            reason: "a local-cloud model needs a point cloud".into(),
        })?;
        let out = self.displace(obj, &obj.evidence(cloud));
        if let Some(i) = out
            .iter()
            .position(|p| !p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(ReconError::Mesh {
                what: "prediction".into(),
                reason: format!("vertex {i} of {} is not finite", obj.geometry.name()),
            });
        }
        Ok(out)
    }

    fn displace(&self, obj: &CloudObject, ev: &Evidence) -> Vec<Point3<f64>> {
        let n = ev.offset_m.len();
        let x = DMatrix::from_column_slice(GATE_INPUTS, n, &ev.inputs);
        let gate = self.gate.apply(&x);
        obj.vertices()
            .iter()
            .zip(obj.geometry.normals())
            .zip(ev.offset_m.iter().zip(&gate))
            .map(|((v, nrm), (&s, &g))| v + nrm * (f64::from(sigmoid(g) * self.gain) * s))
            .collect()
    }
}

/// Closest-point steps that move a vertex's target from `(gt_i - v_i)·n_i` to where its normal
/// line meets the ground-truth surface (each step shrinks the error by the factor `1 - (m·n)²`
/// for a surface of normal `m`).
const TARGET_STEPS: usize = 4;
/// Vertices that moved less than this (m) skip the closest-point steps.
const TARGET_MIN_MOVE_M: f64 = 1e-4;

/// One example prepared for training: its object, evidence and normal targets.
struct Prepared {
    object: Arc<CloudObject>,
    evidence: Evidence,
    /// Per vertex, where the template's normal line meets the ground-truth surface, mm along
    /// the normal.
    target_mm: Vec<f32>,
}

impl Prepared {
    fn new(object: Arc<CloudObject>, ex: &Example) -> Result<Self> {
        let cloud = ex.history.clouds.last().ok_or_else(|| ReconError::Input {
            what: format!("example of {}", ex.template.name()),
            reason: "a local-cloud model needs a point cloud".into(),
        })?;
        let evidence = object.evidence(cloud);
        let target_mm = normal_line_targets(&object, ex)?;
        Ok(Self {
            object,
            evidence,
            target_mm,
        })
    }
}

/// Per vertex of `object`, where its normal line meets `ex`'s ground-truth surface, mm along
/// the normal (from the per-vertex correspondence by [`TARGET_STEPS`] closest-point steps).
pub(super) fn normal_line_targets(object: &CloudObject, ex: &Example) -> Result<Vec<f32>> {
    normal_line_targets_from(object, object.vertices(), ex)
}

/// Per vertex of `object`, where the line through `starts[i]` along the template's normal
/// meets `ex`'s ground-truth surface, mm along the normal from `starts[i]` (from the
/// per-vertex correspondence by [`TARGET_STEPS`] closest-point steps).
pub(super) fn normal_line_targets_from(
    object: &CloudObject,
    starts: &[Point3<f64>],
    ex: &Example,
) -> Result<Vec<f32>> {
    let gt = Mesh::new(
        ex.ground_truth.vertices.clone(),
        ex.ground_truth.triangles.clone(),
        format!("ground truth of {}", ex.template.name()),
    )?;
    let index = crate::spatial::MeshIndex::new(&gt)?;
    Ok(starts
        .iter()
        .zip(object.geometry.normals())
        .zip(&ex.ground_truth.vertices)
        .map(|((v, n), g)| {
            let mut t = (g - v).dot(n);
            // A vertex that moved less than this keeps its own normal component: the
            // closest-point steps could change it by less than a tenth of that.
            let steps = if (g - v).norm() < TARGET_MIN_MOVE_M {
                0
            } else {
                TARGET_STEPS
            };
            for _ in 0..steps {
                t = (index.closest_point(&(v + n * t)).point - v).dot(n);
            }
            (t * 1e3) as f32
        })
        .collect())
}

struct CloudTrainer<'a> {
    net: &'a CloudNet,
    kind: InputKind,
    /// The training frames' then the validation frames'.
    prepared: Vec<Prepared>,
    train_set: &'a [Example],
    val_set: &'a [Example],
}

impl EpochTrainer for CloudTrainer<'_> {
    fn train_len(&self) -> usize {
        self.train_set.len()
    }

    fn has_validation(&self) -> bool {
        !self.val_set.is_empty()
    }

    fn batch_loss(&self, ids: &[usize]) -> Result<Option<(Tensor, f64)>> {
        if ids.is_empty() {
            return Ok(None);
        }
        let (mut inputs, mut offset, mut target, mut weight) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &i in ids {
            let p = &self.prepared[i];
            let nv = p.target_mm.len();
            inputs.extend_from_slice(&p.evidence.inputs);
            offset.extend(p.evidence.offset_m.iter().map(|&s| (s * 1e3) as f32));
            target.extend_from_slice(&p.target_mm);
            weight.extend(std::iter::repeat_n(1.0 / (nv * ids.len()) as f32, nv));
        }
        let n = offset.len();
        let dev = &Device::Cpu;
        let x = Tensor::from_vec(inputs, (n, GATE_INPUTS), dev)?;
        let gate = sigmoid_t(&mlp_forward(&self.net.gate, &x)?)?;
        let pred = gate
            .mul(&Tensor::from_vec(offset, (n, 1), dev)?)?
            .broadcast_mul(&self.net.gain)?;
        let err = (pred - Tensor::from_vec(target, (n, 1), dev)?)?.sqr()?;
        let loss = err
            .mul(&Tensor::from_vec(weight, (n, 1), dev)?)?
            .sum_all()?;
        let value = f64::from(loss.to_scalar::<f32>()?);
        Ok(Some((loss, value)))
    }

    fn validate(&self) -> Result<Vec<ValidationPrediction>> {
        let fast = FastCloud::from_net(self.net, self.kind)?;
        let offset = self.train_set.len();
        self.val_set
            .iter()
            .enumerate()
            .map(|(i, ex)| {
                let p = &self.prepared[offset + i];
                let vertices = fast.displace(&p.object, &p.evidence);
                Ok(vertex_prediction(i, ex, vertices))
            })
            .collect()
    }

    fn summary(&self) -> String {
        format!(
            "gain {:?}",
            self.net.gain.to_vec1::<f32>().unwrap_or_default()
        )
    }
}

/// Trains a local-cloud model (see [`super::train`], which calls this for such an `arch`):
/// AdamW on the normal component of the per-vertex error (mm²) in the epoch loop the local
/// decoders share. `resume_from` continues a run.
pub(crate) fn train_cloud(
    arch: &ArchConfig,
    cfg: &TrainConfig,
    train_set: &[Example],
    val_set: &[Example],
    progress: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<TrainReport> {
    let (net, mut opt, start_epoch, global_step) = start_training(arch, cfg, train_set, val_set)?;
    let cloud = net.cloud.as_ref().ok_or_else(|| ReconError::Config {
        option: "decoder",
        reason: "the network has no cloud decoder".into(),
    })?;
    let nominal = arch.input_kind.nominal_points();
    let mut objects: HashMap<usize, Arc<CloudObject>> = HashMap::new();
    let all: Vec<&Example> = train_set.iter().chain(val_set).collect();
    let mut object_of = Vec::with_capacity(all.len());
    for ex in &all {
        let object = match objects.get(&template_key(&ex.template)) {
            Some(o) => o.clone(),
            None => {
                let o = Arc::new(CloudObject::calibrated(
                    &ex.template,
                    nominal,
                    arch.cloud_calibration,
                )?);
                objects.insert(template_key(&ex.template), o.clone());
                o
            }
        };
        object_of.push(object);
    }
    // The evidence and targets, on `cfg.threads` threads.
    let threads = cfg.threads.max(1);
    let chunk = all.len().div_ceil(threads).max(1);
    let parts: Vec<Result<Vec<Prepared>>> = std::thread::scope(|s| {
        let handles: Vec<_> = all
            .chunks(chunk)
            .zip(object_of.chunks(chunk))
            .enumerate()
            .map(|(k, (exs, objs))| {
                std::thread::Builder::new()
                    .name(format!("recon-cloud-prep-{k}"))
                    .spawn_scoped(s, move || {
                        exs.iter()
                            .zip(objs)
                            .map(|(ex, o)| Prepared::new(o.clone(), ex))
                            .collect::<Result<Vec<_>>>()
                    })
                    .expect("spawning a preparation thread")
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a preparation thread panicked"))
            .collect()
    });
    let mut prepared = Vec::with_capacity(all.len());
    for p in parts {
        prepared.extend(p?);
    }
    tracing::info!(
        objects = objects.len(),
        frames = prepared.len(),
        "training the local cloud decoder"
    );
    let trainer = CloudTrainer {
        net: cloud,
        kind: arch.input_kind,
        prepared,
        train_set,
        val_set,
    };
    run_epochs(
        &net,
        &mut opt,
        arch,
        cfg,
        (start_epoch, global_step),
        &trainer,
        progress,
    )
}

#[cfg(test)]
mod tests {
    use super::super::geom::TriMesh;
    use super::super::local::vertex_mse_mm2;
    use super::*;
    use crate::model::synthetic;

    #[test]
    fn the_calibration_centres_an_undeformed_cloud_and_a_dent_stands_out() {
        let t = synthetic::ellipsoid_template("ellipsoid", [0.05, 0.04, 0.03], 3).expect("t");
        let obj = CloudObject::new(&t, 2000).expect("object");
        // A fresh sampling of the undeformed template: the evidence stays within the scatter.
        let mesh = Mesh::new(
            t.mesh().vertices.clone(),
            t.mesh().triangles.clone(),
            "template",
        )
        .expect("mesh");
        let s = crate::sampling::sample_surface(&mesh, 2000, 7).expect("samples");
        let cloud: Vec<[f32; 3]> = s
            .points()
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let ev = obj.evidence(&cloud);
        let z: Vec<f32> = ev.inputs.chunks(GATE_INPUTS).map(|c| c[0]).collect();
        let mean_z = z.iter().sum::<f32>() / z.len() as f32;
        assert!(mean_z < 1.5, "mean |z| {mean_z} on an undeformed cloud");
        // A synthetic dent: the vertices near the contact see offsets far beyond the scatter.
        let ex = &synthetic::examples(&t, [0.05, 0.04, 0.03], 3, InputKind::Points, 1, 2000, 3)[0];
        let ev = obj.evidence(ex.history.clouds.last().expect("cloud"));
        let c = ex.contact.expect("contact");
        let c = Point3::new(c[0], c[1], c[2]);
        let nearest = obj
            .vertices()
            .iter()
            .enumerate()
            .min_by(|a, b| (a.1 - c).norm().total_cmp(&(b.1 - c).norm()))
            .map(|(i, _)| i)
            .expect("a vertex");
        assert!(
            ev.inputs[nearest * GATE_INPUTS] > 5.0,
            "|z| {} at the dent",
            ev.inputs[nearest * GATE_INPUTS]
        );
        assert!(
            ev.offset_m[nearest] < -1e-3,
            "offset {}",
            ev.offset_m[nearest]
        );
    }

    /// Frames of `template` dented by a Gaussian bump at a random place (the ground truth keeps
    /// the template's topology), each with a dense cloud sampled from its deformed surface.
    fn dented(template: &Arc<Template>, n: usize, seed: u64) -> Vec<Example> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mesh = template.mesh();
        (0..n)
            .map(|k| {
                let c = mesh.vertices[rng.random_range(0..mesh.vertices.len())];
                let centre = Point3::new(0.0, 0.0, 0.03);
                let inward = (centre - c).normalize();
                let depth = rng.random_range(0.002..0.012);
                let sigma = 0.012;
                let vertices: Vec<Point3<f64>> = mesh
                    .vertices
                    .iter()
                    .map(|&p| {
                        let g = (-(p - c).norm_squared() / (2.0 * sigma * sigma)).exp();
                        p + inward * (depth * g)
                    })
                    .collect();
                let gt = TriMesh {
                    vertices: vertices.clone(),
                    triangles: mesh.triangles.clone(),
                };
                let m = Mesh::new(vertices, mesh.triangles.clone(), "gt").expect("mesh");
                let s = crate::sampling::sample_surface(&m, 5000, seed * 1000 + k as u64)
                    .expect("samples");
                let cloud: crate::model::Cloud = s
                    .points()
                    .iter()
                    .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                    .collect::<Vec<_>>()
                    .into();
                Example {
                    template: template.clone(),
                    history: History {
                        robot: None,
                        clouds: vec![cloud; crate::model::HISTORY],
                    },
                    ground_truth: Arc::new(gt),
                    contact: Some([c.x, c.y, c.z]),
                }
            })
            .collect()
    }

    #[test]
    fn training_learns_to_follow_the_dent_and_to_ignore_the_scatter() {
        let t = synthetic::ellipsoid_template("ellipsoid", [0.05, 0.04, 0.03], 3).expect("t");
        let train = dented(&t, 24, 1);
        let val = dented(&t, 6, 2);
        let arch = ArchConfig::builder(InputKind::Points)
            .decoder(super::super::Decoder::LocalCloud)
            .build()
            .expect("arch");
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = TrainConfig::builder()
            .checkpoint_dir(dir.path())
            .epochs(8)
            .batch_size(4)
            .lr(0.02)
            .warmup_steps(4)
            .build()
            .expect("cfg");
        let mut last = Vec::new();
        let report = crate::model::train(&arch, &cfg, &train, &val, &mut |e| {
            if let TrainEvent::Validation { predictions, .. } = e {
                last = predictions.iter().map(|p| p.loss.total).collect();
            }
        })
        .expect("training");
        assert_eq!(report.epochs, 8);
        // Scored as the template: the mean squared vertex error of predicting no deformation.
        let template_mse: f64 = val
            .iter()
            .map(|ex| vertex_mse_mm2(&t.mesh().vertices, &ex.ground_truth))
            .sum::<f64>()
            / val.len() as f64;
        let model_mse = last.iter().sum::<f64>() / last.len() as f64;
        assert!(
            model_mse < 0.5 * template_mse,
            "model {model_mse} mm² against the template's {template_mse} mm²"
        );
        // The checkpoint, loaded as the plugin loads it, predicts what validation scored.
        let path = report.last_checkpoint.expect("a checkpoint");
        let model =
            crate::model::Reconstructor::load(&path, Some(InputKind::Points)).expect("load");
        let obj = model.prepare(&t);
        let out = model.predict(&obj, &val[0].history).expect("prediction");
        let mse = vertex_mse_mm2(&out, &val[0].ground_truth);
        assert!(
            (mse - last[0]).abs() <= 1e-6 * last[0].max(1e-9),
            "{mse} vs {}",
            last[0]
        );
    }
}
