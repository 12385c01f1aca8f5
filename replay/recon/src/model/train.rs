//! Losses and the training loop.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use nalgebra::Point3;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{self, CheckpointInfo};
use super::config::{ArchConfig, TrainConfig};
use super::geom::{PreparedGeometry, Template, TriMesh, dist2, surface_samples};
use super::knn::knn_graph;
use super::net::{
    BatchTensors, Net, ROBOT_IN, cloud_input, points_tensor, robot_features, tensor_points,
};
use super::params::AdamW;
use super::targets::{KdTargetQueries, TargetQueries};
use super::{Example, HISTORY};
use crate::{ReconError, Result};

/// The loss and its parts (unit frame): `total = pfd + roi_weight · roi + distance_weight ·
/// distance`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossParts {
    /// Bidirectional mean squared point–face distance, `L_PFD`.
    pub pfd: f64,
    /// Region-of-interest term, `L_ROI`.
    pub roi: f64,
    /// Mean unsquared closest-point distance, both directions (a `CD_UL1` of the samples).
    pub distance: f64,
    /// The weighted total.
    pub total: f64,
}

/// One validation prediction, handed to the [`TrainEvent::Validation`] hook.
#[derive(Debug, Clone)]
pub struct ValidationPrediction {
    /// Index into the validation set.
    pub example: usize,
    /// The predicted mesh (world, m; the template's triangles).
    pub mesh: TriMesh,
    /// This example's loss.
    pub loss: LossParts,
}

/// What [`train`] reports while it runs.
#[derive(Debug)]
pub enum TrainEvent<'a> {
    /// After every optimiser step.
    Step {
        /// Epoch (0-based).
        epoch: usize,
        /// Step within the epoch (0-based).
        step: usize,
        /// Steps per epoch.
        steps_per_epoch: usize,
        /// Steps over the whole run (1-based, including resumed ones).
        global_step: usize,
        /// This step's loss.
        loss: f64,
        /// Mean loss of the epoch so far.
        running_loss: f64,
        /// Learning rate used.
        lr: f64,
    },
    /// After the validation pass of an epoch: the predicted meshes, for the metrics.
    Validation {
        /// Epoch (0-based).
        epoch: usize,
        /// One per validation example, in order.
        predictions: &'a [ValidationPrediction],
    },
    /// At the end of an epoch.
    Epoch {
        /// Epoch (0-based).
        epoch: usize,
        /// Mean training loss of the epoch.
        train_loss: f64,
        /// Mean validation loss (none without a validation set).
        validation: Option<LossParts>,
        /// The checkpoint written, if any.
        checkpoint: Option<&'a Path>,
        /// Wall time of the epoch (s).
        seconds: f64,
    },
}

/// What a training run did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Epochs completed (over the whole run, resumed ones included).
    pub epochs: usize,
    /// Optimiser steps completed (over the whole run).
    pub steps: usize,
    /// The loss of every step this call ran.
    pub step_losses: Vec<f64>,
    /// Mean training loss per epoch this call ran.
    pub epoch_train_loss: Vec<f64>,
    /// Validation loss per epoch this call ran.
    pub epoch_validation: Vec<LossParts>,
    /// Mean wall time of an optimiser step (s).
    pub mean_step_seconds: f64,
    /// Trainable scalars.
    pub parameters: usize,
    /// The last checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
}

impl TrainReport {
    /// The report of a run that starts at `epochs` and `steps` (a resumed run's) with
    /// `parameters` trainable scalars.
    pub(super) fn starting(epochs: usize, steps: usize, parameters: usize) -> Self {
        Self {
            epochs,
            steps,
            step_losses: Vec::new(),
            epoch_train_loss: Vec::new(),
            epoch_validation: Vec::new(),
            mean_step_seconds: 0.0,
            parameters,
            last_checkpoint: None,
        }
    }
}

/// The order of the `n` training examples in `epoch`: a shuffle seeded by the run's seed and the
/// epoch, so a resumed run sees the same batches as an uninterrupted one.
pub(super) fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(
        seed.wrapping_add(epoch as u64 * 7919),
    ));
    order
}

/// A template prepared for training: geometry plus the loss samples as combinations of
/// decimated vertices.
#[derive(Debug)]
pub(crate) struct TrainTemplate {
    pub geom: PreparedGeometry,
    /// The loss samples as a dense `(S, V_dec)` matrix over the decimated vertices (each row
    /// has at most 9 non-zeros: 3 corners, each carried by 3 decimated vertices).
    sample_matrix: Tensor,
    /// `(S, 3)` constant offsets of the samples.
    sample_off: Tensor,
    dec_tensor: Tensor,
}

impl TrainTemplate {
    fn new(t: &Template, arch: &ArchConfig, samples: usize, seed: u64) -> Result<Self> {
        let geom = PreparedGeometry::new(t, arch.decimate_to);
        let bary = surface_samples(&geom.full, &geom.triangles, samples, seed);
        let s = bary.len();
        let nd = geom.dec.len();
        let mut matrix = vec![0f32; s * nd];
        let mut off = vec![[0f32; 3]; s];
        for (i, &(tri, w)) in bary.iter().enumerate() {
            let corners = geom.triangles[tri as usize];
            for (c, &v) in corners.iter().enumerate() {
                let carry = geom.carry[v as usize];
                for j in 0..3 {
                    matrix[i * nd + carry.idx[j] as usize] += w[c] * carry.w[j];
                }
                for (o, co) in off[i].iter_mut().zip(carry.offset) {
                    *o += w[c] * co;
                }
            }
        }
        Ok(Self {
            sample_matrix: Tensor::from_vec(matrix, (s, nd), &Device::Cpu)?,
            sample_off: points_tensor(&off)?,
            dec_tensor: points_tensor(&geom.dec)?,
            geom,
        })
    }
}

/// Squared epsilon of the unsquared distance term (unit frame: 1e-5 of the object's size).
const DISTANCE_EPS2: f64 = 1e-10;

/// Per-example loss targets, computed outside autograd.
struct Targets {
    /// Closest GT point to each predicted sample.
    closest: Vec<[f32; 3]>,
    /// Per GT surface sample: the closest point of the predicted mesh (its full-resolution
    /// triangle and barycentric coordinates there) and the GT sample itself.
    gt_to_pred: Vec<(u32, [f32; 3], [f32; 3])>,
    /// ROI samples and the closest GT point to each.
    roi: Vec<(u32, [f32; 3])>,
    parts: LossParts,
}

/// The loss targets of one example. Both directions of `L_PFD` use exact closest points on a
/// surface (predicted samples to the GT surface; GT samples to the predicted surface, as a
/// differentiable barycentric point of it), and the ROI term the exact closest GT point: a
/// prediction equal to the ground truth scores exactly 0. (Pairing samples with samples or with
/// the nearest sample's face leaves a floor of the sample spacing, and on a convex surface a
/// bias that inflates the mesh by a fraction of a millimetre: as much as the deformations.)
fn compute_targets(
    ex: &Example,
    tt: &TrainTemplate,
    pred: &[[f32; 3]],
    pred_full: &[[f32; 3]],
    cfg: &TrainConfig,
    seed: u64,
) -> Targets {
    let frame = tt.geom.frame;
    let gt: Vec<[f32; 3]> = ex
        .ground_truth
        .vertices
        .iter()
        .map(|p| frame.to_unit([p.x, p.y, p.z]))
        .collect();
    let q = KdTargetQueries::new(gt, ex.ground_truth.triangles.clone(), cfg.gt_samples, seed);
    let closest: Vec<[f32; 3]> = pred.iter().map(|&p| q.closest_point(p)).collect();
    let on_pred = KdTargetQueries::new(pred_full.to_vec(), tt.geom.triangles.clone(), 0, seed);
    let gt_to_pred: Vec<(u32, [f32; 3], [f32; 3])> = q
        .samples()
        .iter()
        .map(|&g| {
            let (tri, bary, _) = on_pred.closest_on_surface(g);
            (tri, bary, g)
        })
        .collect();
    let s = pred.len() as f64;
    let p2f_d2: Vec<f64> = pred
        .iter()
        .zip(&closest)
        .map(|(p, c)| f64::from(dist2(*p, *c)))
        .collect();
    let f2p_d2: Vec<f64> = gt_to_pred
        .iter()
        .map(|&(tri, bary, g)| {
            let t = tt.geom.triangles[tri as usize];
            let mut x = [0f32; 3];
            for (c, &v) in t.iter().enumerate() {
                for (k, xk) in x.iter_mut().enumerate() {
                    *xk += bary[c] * pred_full[v as usize][k];
                }
            }
            f64::from(dist2(x, g))
        })
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let root_mean = |v: &[f64]| v.iter().map(|d| d.sqrt()).sum::<f64>() / v.len().max(1) as f64;
    let (p2f, f2p) = (mean(&p2f_d2), mean(&f2p_d2));
    let distance = root_mean(&p2f_d2) + root_mean(&f2p_d2);
    let mut roi = Vec::new();
    if let Some(c) = ex.contact {
        let t = frame.to_unit(c);
        let r2 = cfg.roi_radius * cfg.roi_radius;
        let floor = tt.geom.z_min + cfg.roi_floor;
        for (i, &p) in pred.iter().enumerate() {
            if dist2(p, t) <= r2 && p[2] > floor {
                roi.push((i as u32, q.closest_point(p)));
            }
        }
    }
    let roi_loss = roi
        .iter()
        .map(|&(i, c)| f64::from(dist2(pred[i as usize], c)))
        .sum::<f64>()
        / s;
    let pfd = p2f + f2p;
    Targets {
        closest,
        gt_to_pred,
        roi,
        parts: LossParts {
            pfd,
            roi: roi_loss,
            distance,
            total: pfd
                + f64::from(cfg.roi_weight) * roi_loss
                + f64::from(cfg.distance_weight) * distance,
        },
    }
}

/// Runs `f` over `items` on up to `threads` named scoped threads, keeping the order.
pub(crate) fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    name: &str,
    f: impl Fn(usize, &T) -> R + Sync,
) -> Vec<R> {
    if threads <= 1 || items.len() <= 1 {
        return items.iter().enumerate().map(|(i, t)| f(i, t)).collect();
    }
    let chunk = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .enumerate()
            .map(|(c, part)| {
                std::thread::Builder::new()
                    .name(format!("{name}-{c}"))
                    .spawn_scoped(s, move || {
                        part.iter()
                            .enumerate()
                            .map(|(i, t)| f(c * chunk + i, t))
                            .collect::<Vec<R>>()
                    })
                    .expect("spawning a worker thread")
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a worker thread panicked"))
            .collect()
    })
}

/// The trainer's state shared by training and validation.
struct Trainer<'a> {
    net: &'a Net,
    cfg: &'a TrainConfig,
    templates: HashMap<usize, Arc<TrainTemplate>>,
}

fn template_key(t: &Arc<Template>) -> usize {
    Arc::as_ptr(t) as usize
}

struct StepOutput {
    loss: Tensor,
    parts: Vec<LossParts>,
    /// Flow outputs per example (decimated vertices, unit frame), for validation.
    outputs: Vec<Vec<[f32; 3]>>,
}

impl Trainer<'_> {
    fn prepare_templates(&mut self, examples: &[Example]) -> Result<()> {
        for ex in examples {
            let key = template_key(&ex.template);
            if !self.templates.contains_key(&key) {
                let tt = TrainTemplate::new(
                    &ex.template,
                    &self.net.arch,
                    self.cfg.loss_samples,
                    self.cfg.seed ^ 0xA11CE,
                )?;
                tracing::debug!(
                    template = ex.template.name(),
                    vertices = tt.geom.full.len(),
                    decimated = tt.geom.dec.len(),
                    "prepared template"
                );
                self.templates.insert(key, Arc::new(tt));
            }
        }
        Ok(())
    }

    fn batch_tensors(
        &self,
        batch: &[&Example],
    ) -> Result<(BatchTensors, Vec<Arc<TrainTemplate>>, Vec<usize>)> {
        let arch = &self.net.arch;
        let mut uniq: Vec<usize> = Vec::new();
        let mut template_of = Vec::with_capacity(batch.len());
        let mut tts = Vec::with_capacity(batch.len());
        let mut y0 = Vec::new();
        let mut example_of = Vec::new();
        let mut offsets = Vec::with_capacity(batch.len());
        for (e, ex) in batch.iter().enumerate() {
            let key = template_key(&ex.template);
            let u = match uniq.iter().position(|&k| k == key) {
                Some(u) => u,
                None => {
                    uniq.push(key);
                    uniq.len() - 1
                }
            };
            template_of.push(u as u32);
            let tt = self.templates[&key].clone();
            offsets.push(y0.len());
            y0.extend_from_slice(&tt.geom.dec);
            example_of.extend(std::iter::repeat_n(e, tt.geom.dec.len()));
            tts.push(tt);
        }
        let templates = uniq
            .iter()
            .map(|k| self.templates[k].dec_tensor.clone())
            .collect();
        let robot = if arch.input_kind.uses_robot() {
            let mut flat = Vec::with_capacity(batch.len() * HISTORY * ROBOT_IN);
            for (ex, tt) in batch.iter().zip(&tts) {
                let steps = ex.history.robot.as_ref().ok_or_else(|| ReconError::Input {
                    what: "example".into(),
                    reason: "no robot history".into(),
                })?;
                for f in robot_features(steps, &tt.geom.frame, arch.force_scale) {
                    flat.extend_from_slice(&f);
                }
            }
            Some(Tensor::from_vec(
                flat,
                (batch.len(), HISTORY, ROBOT_IN),
                &Device::Cpu,
            )?)
        } else {
            None
        };
        let clouds = if arch.input_kind.uses_points() {
            let m = arch.cloud_points;
            let jobs: Vec<(&[[f32; 3]], &TrainTemplate)> = batch
                .iter()
                .zip(&tts)
                .flat_map(|(ex, tt)| ex.history.clouds.iter().map(move |c| (&c[..], &**tt)))
                .collect();
            let prepared = par_map(&jobs, self.cfg.threads, "recon-knn", |_, (c, tt)| {
                let pts = cloud_input(c, &tt.geom.frame, m);
                let g = knn_graph(&pts, arch.knn);
                (pts, g)
            });
            let mut flat: Vec<f32> = Vec::with_capacity(jobs.len() * m * 3);
            let mut knn = Vec::with_capacity(jobs.len() * m * arch.knn);
            for (c, (pts, g)) in prepared.iter().enumerate() {
                flat.extend(pts.iter().flatten());
                knn.extend(g.iter().map(|&i| i + (c * m) as u32));
            }
            let n = knn.len();
            Some((
                Tensor::from_vec(flat, (jobs.len(), m, 3), &Device::Cpu)?,
                Tensor::from_vec(knn, n, &Device::Cpu)?,
            ))
        } else {
            None
        };
        let nb = template_of.len();
        let ny = example_of.len();
        let mut onehot = vec![0f32; ny * nb];
        for (i, &e) in example_of.iter().enumerate() {
            onehot[i * nb + e] = 1.0;
        }
        Ok((
            BatchTensors {
                robot,
                clouds,
                templates,
                template_of: Tensor::from_vec(template_of, nb, &Device::Cpu)?,
                y0: points_tensor(&y0)?,
                example_of: Tensor::from_vec(onehot, (ny, nb), &Device::Cpu)?,
            },
            tts,
            offsets,
        ))
    }

    /// Forward pass, loss targets and the differentiable loss of a batch. `ids` seeds the GT
    /// samples of each example.
    fn step(&self, batch: &[&Example], ids: &[usize]) -> Result<StepOutput> {
        let (bt, tts, offsets) = self.batch_tensors(batch)?;
        let y = self.net.forward(&bt)?;
        // Loss samples on the predicted meshes: a fixed linear map of each example's outputs.
        let s = self.cfg.loss_samples;
        let b = batch.len();
        let per = tts
            .iter()
            .enumerate()
            .map(|(e, tt)| {
                let ye = y.narrow(0, offsets[e], tt.geom.dec.len())?;
                Ok(tt.sample_matrix.matmul(&ye)?.add(&tt.sample_off)?)
            })
            .collect::<Result<Vec<_>>>()?;
        let p = Tensor::cat(&per, 0)?;
        let pv = tensor_points(&p)?;
        let yv = tensor_points(&y)?;
        let outputs: Vec<Vec<[f32; 3]>> = tts
            .iter()
            .enumerate()
            .map(|(e, tt)| yv[offsets[e]..offsets[e] + tt.geom.dec.len()].to_vec())
            .collect();
        let jobs: Vec<usize> = (0..b).collect();
        let targets = par_map(&jobs, self.cfg.threads, "recon-loss", |_, &e| {
            let seed = self.cfg.seed ^ (ids[e] as u64).wrapping_mul(0x9E37_79B9);
            let full = tts[e].geom.carry_vertices(&outputs[e]);
            compute_targets(
                batch[e],
                &tts[e],
                &pv[e * s..(e + 1) * s],
                &full,
                self.cfg,
                seed,
            )
        });
        // The sample terms are each a weighted squared distance from one sample to a constant
        // target, so they equal sum_i w_i |p_i - T_i|^2 plus a constant, with w_i the sample's
        // total weight and T_i the weighted mean of its targets: same gradient, no gather.
        let mut wsum = vec![0f32; b * s];
        let mut tsum = vec![[0f32; 3]; b * s];
        let mut add = |i: usize, w: f32, t: [f32; 3]| {
            wsum[i] += w;
            for k in 0..3 {
                tsum[i][k] += w * t[k];
            }
        };
        let point_w = 1.0 / (b * s) as f32;
        let roi_w = self.cfg.roi_weight / (b * s) as f32;
        for (e, t) in targets.iter().enumerate() {
            for (i, &c) in t.closest.iter().enumerate() {
                add(e * s + i, point_w, c);
            }
            for &(i, c) in &t.roi {
                add(e * s + i as usize, roi_w, c);
            }
        }
        let tgt: Vec<[f32; 3]> = tsum
            .iter()
            .zip(&wsum)
            .map(|(t, &w)| if w > 0.0 { t.map(|v| v / w) } else { [0.0; 3] })
            .collect();
        let n = b * s;
        let d2 = (&p - points_tensor(&tgt)?)?.sqr()?.sum(1)?;
        let mut sample_loss = (d2 * Tensor::from_vec(wsum, n, &Device::Cpu)?)?.sum_all()?;
        // The unsquared distance term (eps keeps its gradient finite at a distance of 0).
        let dw = f64::from(self.cfg.distance_weight);
        let root = |d2: Tensor| -> Result<Tensor> { Ok((d2 + DISTANCE_EPS2)?.sqrt()?) };
        if dw > 0.0 {
            let closest: Vec<[f32; 3]> = targets
                .iter()
                .flat_map(|t| t.closest.iter().copied())
                .collect();
            let d = root((&p - points_tensor(&closest)?)?.sqr()?.sum(1)?)?;
            sample_loss = (sample_loss + (d.sum_all()? * (dw / n as f64))?)?;
        }
        // GT samples to the predicted surface: each closest point is a fixed barycentric
        // combination of three full vertices, each carried from three decimated outputs, so a
        // gather of nine output rows with constant weights, plus the carry offsets.
        let mut idx = Vec::new();
        let mut w = Vec::new();
        let mut konst = Vec::new();
        let mut gts = Vec::new();
        let mut term_w = Vec::new();
        for (e, t) in targets.iter().enumerate() {
            let tt = &tts[e];
            let tw = 1.0 / (b * t.gt_to_pred.len().max(1)) as f32;
            for &(tri, bary, g) in &t.gt_to_pred {
                let mut c0 = [0f32; 3];
                for (c, &v) in tt.geom.triangles[tri as usize].iter().enumerate() {
                    let carry = &tt.geom.carry[v as usize];
                    for j in 0..3 {
                        idx.push((offsets[e] + carry.idx[j] as usize) as u32);
                        w.push(bary[c] * carry.w[j]);
                    }
                    for (k, ck) in c0.iter_mut().enumerate() {
                        *ck += bary[c] * carry.offset[k];
                    }
                }
                konst.push(c0);
                gts.push(g);
                term_w.push(tw);
            }
        }
        let loss = if gts.is_empty() {
            sample_loss
        } else {
            let m = gts.len();
            let gathered = y.index_select(&Tensor::from_vec(idx, m * 9, &Device::Cpu)?, 0)?;
            let weighted =
                gathered.broadcast_mul(&Tensor::from_vec(w, (m * 9, 1), &Device::Cpu)?)?;
            let x = (weighted.reshape((m, 9, 3))?.sum(1)? + points_tensor(&konst)?)?;
            let d2 = (x - points_tensor(&gts)?)?.sqr()?.sum(1)?;
            let tw = Tensor::from_vec(term_w, m, &Device::Cpu)?;
            let mut face_loss = (&d2 * &tw)?.sum_all()?;
            if dw > 0.0 {
                face_loss = (face_loss + ((root(d2)? * tw)?.sum_all()? * dw)?)?;
            }
            (sample_loss + face_loss)?
        };
        Ok(StepOutput {
            loss,
            parts: targets.into_iter().map(|t| t.parts).collect(),
            outputs,
        })
    }
}

pub(crate) fn lr_at(cfg: &TrainConfig, step: usize, total: usize) -> f64 {
    if step < cfg.warmup_steps {
        return cfg.lr * (step + 1) as f64 / cfg.warmup_steps as f64;
    }
    let span = total.saturating_sub(cfg.warmup_steps).max(1);
    let t = ((step - cfg.warmup_steps) as f64 / span as f64).min(1.0);
    cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + (std::f64::consts::PI * t).cos())
}

fn check_examples(set: &[Example], arch: &ArchConfig, what: &str) -> Result<()> {
    for (i, ex) in set.iter().enumerate() {
        let name = format!("{what} example {i}");
        ex.history.validate(arch.input_kind, &name)?;
        ex.ground_truth
            .validate(&format!("ground truth of {name}"))?;
    }
    Ok(())
}

/// Trains a model of architecture `arch` on `train_set`, validates on `val_set` after every
/// epoch, writes `epoch-NNNN.safetensors` into the checkpoint directory after every epoch and
/// reports through `progress`. With `resume_from`, the parameters, the AdamW moments and the
/// epoch counter come from that checkpoint (whose architecture must equal `arch`), and
/// training goes on with the next epoch; the shuffling of epoch `e` depends only on the seed
/// and `e`, so a resumed run sees the same batches as an uninterrupted one.
///
/// The same inputs on the same number of threads give the same result.
pub fn train(
    arch: &ArchConfig,
    cfg: &TrainConfig,
    train_set: &[Example],
    val_set: &[Example],
    progress: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<TrainReport> {
    arch.validate()?;
    cfg.validate()?;
    if train_set.is_empty() {
        return Err(ReconError::Input {
            what: "training set".into(),
            reason: "is empty".into(),
        });
    }
    check_examples(train_set, arch, "training")?;
    check_examples(val_set, arch, "validation")?;
    match arch.decoder {
        super::Decoder::LocalContact => {
            return super::local::train_local(arch, cfg, train_set, val_set, progress);
        }
        super::Decoder::LocalCloud => {
            return super::cloud::train_cloud(arch, cfg, train_set, val_set, progress);
        }
        super::Decoder::LocalFusion => {
            return super::fusion::train_fusion(arch, cfg, train_set, val_set, progress);
        }
        super::Decoder::RealNvp => {}
    }
    let (net, mut opt, start_epoch, mut global_step) = resume_or_start(arch, cfg)?;
    if let Some(dir) = &cfg.checkpoint_dir {
        std::fs::create_dir_all(dir).map_err(|source| ReconError::Io {
            path: dir.clone(),
            source,
        })?;
    }
    let mut trainer = Trainer {
        net: &net,
        cfg,
        templates: HashMap::new(),
    };
    trainer.prepare_templates(train_set)?;
    trainer.prepare_templates(val_set)?;
    let steps_per_epoch = train_set.len().div_ceil(cfg.batch_size);
    // The schedule spans all epochs; `max_steps` only stops early.
    let total_steps = steps_per_epoch * cfg.epochs;
    let stop_at = if cfg.max_steps > 0 {
        total_steps.min(cfg.max_steps)
    } else {
        total_steps
    };
    tracing::info!(
        kind = %arch.input_kind,
        parameters = net.params.count(),
        steps_per_epoch,
        total_steps,
        "training"
    );
    let mut report = TrainReport::starting(start_epoch, global_step, net.params.count());
    let mut step_time = 0.0;
    for epoch in start_epoch..cfg.epochs {
        if global_step >= stop_at {
            break;
        }
        let t_epoch = Instant::now();
        let order = epoch_order(train_set.len(), cfg.seed, epoch);
        let mut sum = 0.0;
        let mut count = 0usize;
        for (step, ids) in order.chunks(cfg.batch_size).enumerate() {
            if global_step >= stop_at {
                break;
            }
            let t0 = Instant::now();
            let batch: Vec<&Example> = ids.iter().map(|&i| &train_set[i]).collect();
            let out = trainer.step(&batch, ids)?;
            // The exact loss (the tensor differs from it by a constant).
            let loss = out.parts.iter().map(|p| p.total).sum::<f64>() / out.parts.len() as f64;
            if !loss.is_finite() {
                return Err(ReconError::Diverged {
                    epoch,
                    step: global_step,
                    reason: format!("loss {loss}"),
                });
            }
            let grads = out.loss.backward()?;
            let lr = lr_at(cfg, global_step, total_steps);
            let gnorm = opt.step(&net.params, &grads, lr, cfg.weight_decay, cfg.grad_clip)?;
            if !gnorm.is_finite() {
                return Err(ReconError::Diverged {
                    epoch,
                    step: global_step,
                    reason: format!("gradient norm {gnorm}"),
                });
            }
            step_time += t0.elapsed().as_secs_f64();
            global_step += 1;
            sum += loss;
            count += 1;
            report.step_losses.push(loss);
            progress(TrainEvent::Step {
                epoch,
                step,
                steps_per_epoch,
                global_step,
                loss,
                running_loss: sum / count as f64,
                lr,
            });
        }
        let train_loss = sum / count.max(1) as f64;
        let validation = if val_set.is_empty() {
            None
        } else {
            let preds = validate(&trainer, val_set)?;
            let n = preds.len() as f64;
            let mean = LossParts {
                pfd: preds.iter().map(|p| p.loss.pfd).sum::<f64>() / n,
                roi: preds.iter().map(|p| p.loss.roi).sum::<f64>() / n,
                distance: preds.iter().map(|p| p.loss.distance).sum::<f64>() / n,
                total: preds.iter().map(|p| p.loss.total).sum::<f64>() / n,
            };
            progress(TrainEvent::Validation {
                epoch,
                predictions: &preds,
            });
            report.epoch_validation.push(mean);
            Some(mean)
        };
        report.epochs = epoch + 1;
        report.steps = global_step;
        report.epoch_train_loss.push(train_loss);
        let ckpt = match &cfg.checkpoint_dir {
            Some(dir) => {
                let path = dir.join(format!("epoch-{:04}.safetensors", epoch + 1));
                let info = CheckpointInfo {
                    format_version: checkpoint::FORMAT_VERSION,
                    arch: arch.clone(),
                    train: Some(cfg.clone()),
                    epoch: epoch + 1,
                    global_step,
                    seed: cfg.seed,
                    selection: None,
                };
                checkpoint::save(&path, &net, Some(&opt), &info)?;
                Some(path)
            }
            None => None,
        };
        tracing::info!(epoch, train_loss, val = ?validation.map(|v| v.total), "epoch done");
        progress(TrainEvent::Epoch {
            epoch,
            train_loss,
            validation,
            checkpoint: ckpt.as_deref(),
            seconds: t_epoch.elapsed().as_secs_f64(),
        });
        if ckpt.is_some() {
            report.last_checkpoint = ckpt;
        }
    }
    let ran = report.step_losses.len();
    report.mean_step_seconds = if ran > 0 { step_time / ran as f64 } else { 0.0 };
    Ok(report)
}

fn validate(trainer: &Trainer<'_>, val_set: &[Example]) -> Result<Vec<ValidationPrediction>> {
    let mut preds = Vec::with_capacity(val_set.len());
    let ids: Vec<usize> = (0..val_set.len()).collect();
    for chunk in ids.chunks(trainer.cfg.batch_size) {
        let batch: Vec<&Example> = chunk.iter().map(|&i| &val_set[i]).collect();
        let out = trainer.step(&batch, chunk)?;
        for (k, &i) in chunk.iter().enumerate() {
            let tt = &trainer.templates[&template_key(&val_set[i].template)];
            let full = tt.geom.carry_vertices(&out.outputs[k]);
            let vertices: Vec<Point3<f64>> =
                full.iter().map(|&u| tt.geom.frame.to_world(u)).collect();
            preds.push(ValidationPrediction {
                example: i,
                mesh: TriMesh {
                    vertices,
                    triangles: tt.geom.triangles.clone(),
                },
                loss: out.parts[k],
            });
        }
    }
    Ok(preds)
}

/// The candle forward of `examples` (full-resolution unit-frame vertices), for checking the
/// fast path against it.
#[cfg(test)]
pub(crate) fn candle_predict(
    net: &Net,
    cfg: &TrainConfig,
    examples: &[Example],
) -> Result<Vec<Vec<[f32; 3]>>> {
    let mut trainer = Trainer {
        net,
        cfg,
        templates: HashMap::new(),
    };
    trainer.prepare_templates(examples)?;
    let batch: Vec<&Example> = examples.iter().collect();
    let ids: Vec<usize> = (0..examples.len()).collect();
    let out = trainer.step(&batch, &ids)?;
    Ok(examples
        .iter()
        .zip(&out.outputs)
        .map(|(ex, o)| {
            trainer.templates[&template_key(&ex.template)]
                .geom
                .carry_vertices(o)
        })
        .collect())
}

/// The network, its optimiser state, the epoch and the step training starts from: the
/// checkpoint `cfg` resumes from (refused when its architecture is not `arch`), or fresh
/// parameters from `cfg`'s seed.
pub(super) fn resume_or_start(
    arch: &ArchConfig,
    cfg: &TrainConfig,
) -> Result<(Net, AdamW, usize, usize)> {
    Ok(match &cfg.resume_from {
        Some(path) => {
            let (net, opt, info) = checkpoint::load(path, Some(arch.input_kind))?;
            if &info.arch != arch {
                return Err(ReconError::Checkpoint {
                    path: path.clone(),
                    expected: format!(
                        "architecture {}",
                        serde_json::to_string(arch).unwrap_or_default()
                    ),
                    found: format!(
                        "architecture {}",
                        serde_json::to_string(&info.arch).unwrap_or_default()
                    ),
                });
            }
            let opt = match opt {
                Some(o) => o,
                None => AdamW::new(&net.params)?,
            };
            tracing::info!(path = %path.display(), epoch = info.epoch, "resuming");
            (net, opt, info.epoch, info.global_step)
        }
        None => {
            let net = Net::new(arch, cfg.seed)?;
            let opt = AdamW::new(&net.params)?;
            (net, opt, 0, 0)
        }
    })
}
