//! The fusion decoder (`local-fusion`, robot+kinect): the robot's local-contact prediction
//! ([`super::local`]), moved along the template's normals toward where the Kinect cloud puts
//! the surface, vertex by vertex, only where the cloud sees it and the learned gate trusts it.
//!
//! Per template vertex `i` (world position `v`, unit normal `n`): `p_r` the robot decoder's
//! prediction and `r = (p_r - v)·n` its offset along the normal; the cloud decoder's evidence
//! of the frame's Kinect cloud ([`CloudObject::evidence`]: the offset `s` the deformation
//! explains, `z = s / σ`, the nearest point's distance `d1`; no evidence where no point lies
//! within [`super::cloud::COVERAGE_SPACINGS`] spacings). The vertex goes to
//! `p_r + n · w (λ s - r)` with `w = sigmoid(MLP(|z|, s / h, d1 / h, r / h, (s - r) / h) +
//! FUSION_BIAS)` and one learned gain `λ`: where the Kinect does not see the surface or the
//! gate does not trust it (`w` ≈ 0) the prediction is the robot's, where it does the normal
//! component follows the cloud. The gate starts closed ([`FUSION_BIAS`]), so the untrained
//! model is the robot model.
//!
//! The robot decoder is not trained again: its parameters come from a trained local-contact
//! model ([`super::TrainConfig::init_local_from`]) and stay fixed (only the gate and the gain
//! see gradients), so the fused model is chosen on validation against the robot model it
//! starts as. The gate trains on the correction the robot's prediction needs along the
//! normal: `δ_i`, where the line through `p_r` along `n` meets the ground-truth surface
//! (closest-point steps from the per-vertex correspondence, as the cloud decoder's targets):
//! the mean over each frame's vertices of `(w (λ s - r) - δ_i)²`, mm². A robot vertex that
//! lies on the surface already (a dent's flank, where the simulated vertices slide along the
//! poke) needs none, whatever its normal offset.

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use nalgebra::{DMatrix, Point3};

use super::cloud::{CloudObject, Evidence, normal_line_targets_from};
use super::config::{ArchConfig, TrainConfig};
use super::local::{
    EpochTrainer, FastLocal, FastMlp, LocalObject, mlp, mlp_forward, run_epochs, sigmoid,
    sigmoid_t, start_training, template_key, vertex_prediction,
};
use super::net::Linear;
use super::params::{Init, Params};
use super::train::{TrainEvent, TrainReport, ValidationPrediction};
use super::{Example, History, InputKind};
use crate::{ReconError, Result};

/// Inputs of the fusion gate: `|z|`, `s / h`, `d1 / h`, `r / h`, `(s - r) / h`.
const FUSION_INPUTS: usize = 5;
/// Added to the gate's output before the sigmoid: the untrained gate is nearly closed
/// (`sigmoid(-4)` ≈ 0.018), so training starts from the robot model.
pub const FUSION_BIAS: f32 = -4.0;
/// The gate's cloud inputs are clipped to this magnitude (as the cloud decoder's).
const CLIP: f32 = super::cloud::FEATURE_CLIP;

/// The learned parts: the fusion gate and the gain.
#[derive(Debug)]
pub struct FusionNet {
    gate: [Linear; 3],
    /// `λ`, `(1,)`.
    gain: Tensor,
}

impl FusionNet {
    /// Fresh parameters for `arch` in `p`.
    pub(crate) fn new(p: &mut Params, arch: &ArchConfig) -> Result<Self> {
        Ok(Self {
            gate: mlp(p, "fusion.gate", FUSION_INPUTS, arch.local_hidden)?,
            gain: p.add("fusion.gain".into(), &[1], Init::Ones)?,
        })
    }
}

/// The gate's inputs of every vertex, vertex-major, from the cloud evidence and the robot's
/// normal offsets `r` (m).
fn gate_inputs(obj: &CloudObject, ev: &Evidence, r_m: &[f64]) -> Vec<f32> {
    let h = obj.spacing_m();
    let clip = |x: f64| (x as f32).clamp(-CLIP, CLIP);
    let mut out = Vec::with_capacity(r_m.len() * FUSION_INPUTS);
    for (i, &r) in r_m.iter().enumerate() {
        let c = &ev.inputs[i * 3..i * 3 + 3];
        let s = ev.offset_m[i];
        out.extend([c[0], c[1], c[2], clip(r / h), clip((s - r) / h)]);
    }
    out
}

/// The robot prediction's offsets along the template's normals, m.
fn normal_offsets(obj: &CloudObject, robot: &[Point3<f64>]) -> Vec<f64> {
    obj.vertices()
        .iter()
        .zip(obj.normals())
        .zip(robot)
        .map(|((v, n), p)| (p - v).dot(n))
        .collect()
}

/// The fusion decoder's inference path (no autograd).
#[derive(Debug, Clone)]
pub struct FastFusion {
    gate: FastMlp,
    gain: f32,
}

impl FastFusion {
    pub(crate) fn from_net(n: &FusionNet) -> Result<Self> {
        Ok(Self {
            gate: FastMlp::from(&n.gate)?,
            gain: n.gain.to_vec1::<f32>()?[0],
        })
    }

    /// The gain `λ`.
    pub fn gain(&self) -> f32 {
        self.gain
    }

    /// The deformed template (world, m), in the template's vertex order.
    pub fn predict(
        &self,
        robot: &FastLocal,
        lobj: &LocalObject,
        cobj: &CloudObject,
        history: &History,
    ) -> Result<Vec<Point3<f64>>> {
        history.validate(InputKind::RobotKinect, "history")?;
        let cloud = history.clouds.last().ok_or_else(|| ReconError::Input {
            what: "history".into(),
            reason: "a local-fusion model needs a point cloud".into(),
        })?;
        let p_r = robot.predict(lobj, history)?;
        let out = self.fuse(cobj, &cobj.evidence(cloud), p_r);
        if let Some(i) = out
            .iter()
            .position(|p| !p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(ReconError::Mesh {
                what: "prediction".into(),
                reason: format!("vertex {i} of {} is not finite", lobj.name()),
            });
        }
        Ok(out)
    }

    fn fuse(&self, obj: &CloudObject, ev: &Evidence, p_r: Vec<Point3<f64>>) -> Vec<Point3<f64>> {
        let r = normal_offsets(obj, &p_r);
        let inputs = gate_inputs(obj, ev, &r);
        self.fuse_with(obj, &ev.offset_m, &inputs, p_r, &r)
    }

    /// [`FastFusion::fuse`] with the gate's inputs and the robot's normal offsets `r` (m)
    /// already worked out.
    fn fuse_with(
        &self,
        obj: &CloudObject,
        offset_m: &[f64],
        inputs: &[f32],
        p_r: Vec<Point3<f64>>,
        r: &[f64],
    ) -> Vec<Point3<f64>> {
        let x = DMatrix::from_column_slice(FUSION_INPUTS, r.len(), inputs);
        let gate = self.gate.apply(&x);
        p_r.into_iter()
            .zip(obj.normals())
            .enumerate()
            .map(|(i, (p, n))| {
                let w = f64::from(sigmoid(gate[i] + FUSION_BIAS));
                p + n * (w * (f64::from(self.gain) * offset_m[i] - r[i]))
            })
            .collect()
    }
}

/// One example prepared for training (the cloud evidence's own gate inputs dropped: the
/// fusion gate's include them).
struct Prepared {
    object: Arc<CloudObject>,
    evidence: Evidence,
    /// The robot decoder's prediction (world, m), kept for the validation frames only.
    robot: Option<Vec<Point3<f64>>>,
    /// Its offsets along the normals, mm.
    r_mm: Vec<f32>,
    /// The gate's inputs.
    inputs: Vec<f32>,
    /// Per vertex, where the line through the robot's prediction along the template's normal
    /// meets the ground-truth surface, mm from the prediction.
    target_mm: Vec<f32>,
}

struct FusionTrainer<'a> {
    net: &'a FusionNet,
    prepared: Vec<Prepared>,
    train_set: &'a [Example],
    val_set: &'a [Example],
}

impl EpochTrainer for FusionTrainer<'_> {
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
        let (mut inputs, mut offset, mut robot, mut target, mut weight) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &i in ids {
            let p = &self.prepared[i];
            let nv = p.target_mm.len();
            inputs.extend_from_slice(&p.inputs);
            offset.extend(p.evidence.offset_m.iter().map(|&s| (s * 1e3) as f32));
            robot.extend_from_slice(&p.r_mm);
            target.extend_from_slice(&p.target_mm);
            weight.extend(std::iter::repeat_n(1.0 / (nv * ids.len()) as f32, nv));
        }
        let n = offset.len();
        let dev = &Device::Cpu;
        let col = |v: Vec<f32>| Tensor::from_vec(v, (n, 1), dev);
        let x = Tensor::from_vec(inputs, (n, FUSION_INPUTS), dev)?;
        let w = sigmoid_t(&mlp_forward(&self.net.gate, &x)?.affine(1.0, f64::from(FUSION_BIAS))?)?;
        let r = col(robot)?;
        let kinect = col(offset)?.broadcast_mul(&self.net.gain)?;
        let pred = w.mul(&(kinect - &r)?)?;
        let err = (pred - col(target)?)?.sqr()?;
        let loss = err.mul(&col(weight)?)?.sum_all()?;
        let value = f64::from(loss.to_scalar::<f32>()?);
        Ok(Some((loss, value)))
    }

    fn validate(&self) -> Result<Vec<ValidationPrediction>> {
        let fast = FastFusion::from_net(self.net)?;
        let offset = self.train_set.len();
        self.val_set
            .iter()
            .enumerate()
            .map(|(i, ex)| {
                let p = &self.prepared[offset + i];
                let robot = p.robot.clone().ok_or_else(|| ReconError::Input {
                    what: format!("validation example {i}"),
                    reason: "was prepared without its robot prediction".into(),
                })?;
                let r = normal_offsets(&p.object, &robot);
                let vertices =
                    fast.fuse_with(&p.object, &p.evidence.offset_m, &p.inputs, robot, &r);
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

/// Trains a local-fusion model (see [`super::train`], which calls this for such an `arch`):
/// the robot decoder's parameters from `cfg.init_local_from` (a local-contact model with the
/// same `local_hidden` and `local_window`), fixed; AdamW on the fusion gate and gain in the
/// epoch loop the local decoders share. `resume_from` continues a run (its robot decoder is
/// the checkpoint's).
pub(crate) fn train_fusion(
    arch: &ArchConfig,
    cfg: &TrainConfig,
    train_set: &[Example],
    val_set: &[Example],
    progress: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<TrainReport> {
    if cfg.weight_decay > 0.0 {
        return Err(ReconError::Config {
            option: "weight_decay",
            reason: "the local-fusion decoder keeps its robot decoder fixed, which weight decay would shrink; train it with 0".into(),
        });
    }
    let (net, mut opt, start_epoch, global_step) = start_training(arch, cfg, train_set, val_set)?;
    if cfg.resume_from.is_none() {
        let path = cfg
            .init_local_from
            .as_ref()
            .ok_or_else(|| ReconError::Config {
                option: "init_local_from",
                reason: "a local-fusion model starts from a trained local-contact robot model (`--robot-model`)".into(),
            })?;
        let (robot, _, info) = super::checkpoint::load(path, Some(InputKind::Robot))?;
        if info.arch.decoder != super::Decoder::LocalContact
            || info.arch.local_hidden != arch.local_hidden
            || info.arch.local_window != arch.local_window
        {
            return Err(ReconError::Checkpoint {
                path: path.clone(),
                expected: format!(
                    "a local-contact robot model with local_hidden {} and local_window {}",
                    arch.local_hidden, arch.local_window
                ),
                found: format!(
                    "a {} model with local_hidden {} and local_window {}",
                    info.arch.decoder, info.arch.local_hidden, info.arch.local_window
                ),
            });
        }
        let theirs: HashMap<&str, &candle_core::Var> = robot
            .params
            .entries()
            .iter()
            .map(|(n, v)| (n.as_str(), v))
            .collect();
        for (name, var) in net.params.entries() {
            if !name.starts_with("local.") {
                continue;
            }
            let src = theirs
                .get(name.as_str())
                .ok_or_else(|| ReconError::Checkpoint {
                    path: path.clone(),
                    expected: format!("tensor {name}"),
                    found: "no such tensor".into(),
                })?;
            var.set(src.as_tensor())?;
        }
        tracing::info!(robot = %path.display(), "the robot decoder comes from this model, fixed");
    }
    let local = net.local.as_ref().ok_or_else(|| ReconError::Config {
        option: "decoder",
        reason: "the network has no local decoder".into(),
    })?;
    let fusion = net.fusion.as_ref().ok_or_else(|| ReconError::Config {
        option: "decoder",
        reason: "the network has no fusion gate".into(),
    })?;
    let robot = FastLocal::from_net(local)?;
    let nominal = arch.input_kind.nominal_points();
    let mut objects: HashMap<usize, (Arc<LocalObject>, Arc<CloudObject>)> = HashMap::new();
    let all: Vec<&Example> = train_set.iter().chain(val_set).collect();
    let mut object_of = Vec::with_capacity(all.len());
    let n_train = train_set.len();
    for ex in &all {
        let o = match objects.get(&template_key(&ex.template)) {
            Some(o) => o.clone(),
            None => {
                let o = (
                    Arc::new(LocalObject::new(&ex.template)),
                    Arc::new(CloudObject::calibrated(
                        &ex.template,
                        nominal,
                        arch.cloud_calibration,
                    )?),
                );
                objects.insert(template_key(&ex.template), o.clone());
                o
            }
        };
        object_of.push(o);
    }
    let threads = cfg.threads.max(1);
    let chunk = all.len().div_ceil(threads).max(1);
    let robot = &robot;
    let parts: Vec<Result<Vec<Prepared>>> = std::thread::scope(|s| {
        let handles: Vec<_> = all
            .chunks(chunk)
            .zip(object_of.chunks(chunk))
            .enumerate()
            .map(|(k, (exs, objs))| {
                std::thread::Builder::new()
                    .name(format!("recon-fusion-prep-{k}"))
                    .spawn_scoped(s, move || {
                        exs.iter()
                            .zip(objs)
                            .enumerate()
                            .map(|(j, (ex, (lobj, cobj)))| {
                                let validation = k * chunk + j >= n_train;
                                let cloud =
                                    ex.history.clouds.last().ok_or_else(|| ReconError::Input {
                                        what: format!("example of {}", ex.template.name()),
                                        reason: "a local-fusion model needs a point cloud".into(),
                                    })?;
                                let mut evidence = cobj.evidence(cloud);
                                let p_r = robot.predict(lobj, &ex.history)?;
                                let r_m = normal_offsets(cobj, &p_r);
                                let inputs = gate_inputs(cobj, &evidence, &r_m);
                                evidence.inputs = Vec::new();
                                Ok(Prepared {
                                    object: cobj.clone(),
                                    target_mm: normal_line_targets_from(cobj, &p_r, ex)?,
                                    evidence,
                                    robot: validation.then_some(p_r),
                                    r_mm: r_m.iter().map(|&r| (r * 1e3) as f32).collect(),
                                    inputs,
                                })
                            })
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
        "training the fusion decoder"
    );
    let trainer = FusionTrainer {
        net: fusion,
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
