//! Architecture sizes and training options, each with a builder.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::InputKind;
use crate::{ReconError, Result};

/// What deforms the template. The names ([`Decoder::name`]) are stable: they appear in
/// checkpoints and on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decoder {
    /// The paper's conditional Real-NVP on the decimated template (`real-nvp`): every vertex
    /// moves by a flow conditioned on the per-frame latent.
    #[default]
    RealNvp,
    /// A per-vertex displacement conditioned on the vertex's relation to the contact, exactly
    /// zero outside a window around it (`local-contact`, robot input only; see
    /// [`super::local`]).
    LocalContact,
    /// The template moved along its normals where the frame's cloud departs from a cloud of the
    /// undeformed template, through a learned per-vertex gate (`local-cloud`, point inputs
    /// without the robot; see [`super::cloud`]).
    LocalCloud,
    /// The robot's local-contact prediction moved along the template's normals toward the
    /// Kinect cloud where it sees the surface, through a learned per-vertex gate
    /// (`local-fusion`, robot+kinect only; see [`super::fusion`]).
    LocalFusion,
}

impl Decoder {
    /// Both decoders.
    pub const ALL: [Decoder; 4] = [
        Decoder::RealNvp,
        Decoder::LocalContact,
        Decoder::LocalCloud,
        Decoder::LocalFusion,
    ];

    /// The stable name.
    pub fn name(self) -> &'static str {
        match self {
            Decoder::RealNvp => "real-nvp",
            Decoder::LocalContact => "local-contact",
            Decoder::LocalCloud => "local-cloud",
            Decoder::LocalFusion => "local-fusion",
        }
    }
}

impl std::fmt::Display for Decoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Decoder {
    type Err = ReconError;

    fn from_str(s: &str) -> Result<Self> {
        Decoder::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| ReconError::Config {
                option: "decoder",
                reason: format!(
                    "unknown decoder {s:?}; known: {}",
                    Decoder::ALL.map(Decoder::name).join(", ")
                ),
            })
    }
}

/// How the cloud decoder measures the bias and scatter of its evidence on the undeformed
/// template. The names are stable: they appear in checkpoints and on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CloudCalibration {
    /// Sampled uniformly by area with the kind's point count, as a dense synthetic cloud is
    /// (`uniform`).
    #[default]
    Uniform,
    /// Seen by the template's depth cameras as the Kinects measure it: ray-cast from their
    /// poses, with the sensor's range noise, dropped returns and millimetre depth, fused and
    /// resampled as a recorded frame (`kinect`; the template must carry its cameras).
    Kinect,
}

impl CloudCalibration {
    /// The stable name.
    pub fn name(self) -> &'static str {
        match self {
            CloudCalibration::Uniform => "uniform",
            CloudCalibration::Kinect => "kinect",
        }
    }
}

impl std::str::FromStr for CloudCalibration {
    type Err = ReconError;

    fn from_str(s: &str) -> Result<Self> {
        [CloudCalibration::Uniform, CloudCalibration::Kinect]
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| ReconError::Config {
                option: "cloud_calibration",
                reason: format!("unknown calibration {s:?}; known: uniform, kinect"),
            })
    }
}

fn default_local_hidden() -> usize {
    16
}

fn default_local_window() -> f32 {
    8.0
}

/// The architecture of a model: everything that fixes its parameter shapes and its outputs.
/// Stored in every checkpoint. Build one with [`ArchConfig::builder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArchConfig {
    /// The input modality.
    pub input_kind: InputKind,
    /// Size of the per-step embeddings and of the per-frame latent.
    pub embed: usize,
    /// Attention heads (divides `embed`).
    pub heads: usize,
    /// Hidden size of the attention block's feed-forward layer.
    pub ffn: usize,
    /// Size of the per-object template shape code.
    pub shape_code: usize,
    /// Hidden size of the template shape encoder.
    pub shape_hidden: usize,
    /// Width of the point encoder's first (point-wise) layers.
    pub point_hidden: usize,
    /// Width of the point encoder's graph layer (before the global max-pool).
    pub point_graph: usize,
    /// Neighbours of the point encoder's k-NN graph.
    pub knn: usize,
    /// Points per cloud fed to the point encoder (order-independent hash subset).
    pub cloud_points: usize,
    /// Coupling blocks of the Real-NVP.
    pub flow_blocks: usize,
    /// Hidden size of each coupling MLP.
    pub flow_hidden: usize,
    /// Template vertices the flow runs on (`0`: all vertices).
    pub decimate_to: usize,
    /// Forces are divided by this (N) before the robot encoder.
    pub force_scale: f32,
    /// The decoder. Checkpoints from before the choice existed are Real-NVP.
    #[serde(default)]
    pub decoder: Decoder,
    /// Hidden width of the local decoder's two per-vertex MLPs (two hidden layers each).
    #[serde(default = "default_local_hidden")]
    pub local_hidden: usize,
    /// Radius of the local decoder's window, in predicted spreads: a vertex farther than
    /// `local_window` spreads from the rest contact point does not move at all.
    #[serde(default = "default_local_window")]
    pub local_window: f32,
    /// How the cloud decoder calibrates on the undeformed template. Checkpoints from before
    /// the choice existed are uniform.
    #[serde(default)]
    pub cloud_calibration: CloudCalibration,
}

impl ArchConfig {
    /// A builder with the defaults for `kind`.
    pub fn builder(kind: InputKind) -> ArchConfigBuilder {
        ArchConfigBuilder {
            cfg: ArchConfig {
                input_kind: kind,
                embed: 64,
                heads: 4,
                ffn: 128,
                shape_code: 32,
                shape_hidden: 64,
                point_hidden: 32,
                point_graph: 64,
                knn: 8,
                cloud_points: if kind == InputKind::PointsSparse {
                    100
                } else {
                    512
                },
                flow_blocks: 6,
                flow_hidden: 64,
                decimate_to: 600,
                force_scale: 20.0,
                decoder: Decoder::RealNvp,
                local_hidden: default_local_hidden(),
                local_window: default_local_window(),
                cloud_calibration: CloudCalibration::Uniform,
            },
        }
    }

    /// Checks the sizes.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("embed", self.embed),
            ("heads", self.heads),
            ("ffn", self.ffn),
            ("shape_code", self.shape_code),
            ("shape_hidden", self.shape_hidden),
            ("point_hidden", self.point_hidden),
            ("point_graph", self.point_graph),
            ("knn", self.knn),
            ("cloud_points", self.cloud_points),
            ("flow_blocks", self.flow_blocks),
            ("flow_hidden", self.flow_hidden),
            ("local_hidden", self.local_hidden),
        ];
        for (option, v) in positive {
            if v == 0 {
                return Err(ReconError::Config {
                    option,
                    reason: "must be positive".into(),
                });
            }
        }
        if !self.embed.is_multiple_of(self.heads) {
            return Err(ReconError::Config {
                option: "heads",
                reason: format!("{} heads do not divide embed {}", self.heads, self.embed),
            });
        }
        if self.decoder == Decoder::LocalContact && self.input_kind != InputKind::Robot {
            return Err(ReconError::Config {
                option: "decoder",
                reason: format!(
                    "the local-contact decoder reads the robot's contact; a `{}` model needs real-nvp",
                    self.input_kind
                ),
            });
        }
        if self.decoder == Decoder::LocalCloud
            && !matches!(
                self.input_kind,
                InputKind::Points | InputKind::PointsSparse | InputKind::Kinect
            )
        {
            return Err(ReconError::Config {
                option: "decoder",
                reason: format!(
                    "the local-cloud decoder reads one point cloud; a `{}` model needs another",
                    self.input_kind
                ),
            });
        }
        if self.decoder == Decoder::LocalFusion && self.input_kind != InputKind::RobotKinect {
            return Err(ReconError::Config {
                option: "decoder",
                reason: format!(
                    "the local-fusion decoder reads the robot and the Kinect cloud; a `{}` model needs another",
                    self.input_kind
                ),
            });
        }
        if !(self.local_window.is_finite() && self.local_window >= 1.0) {
            return Err(ReconError::Config {
                option: "local_window",
                reason: format!("{} spreads: needs a finite value >= 1", self.local_window),
            });
        }
        if !(self.force_scale.is_finite() && self.force_scale > 0.0) {
            return Err(ReconError::Config {
                option: "force_scale",
                reason: format!("{} is not a positive number", self.force_scale),
            });
        }
        Ok(())
    }
}

/// Builder of [`ArchConfig`].
#[derive(Debug, Clone)]
pub struct ArchConfigBuilder {
    cfg: ArchConfig,
}

macro_rules! setters {
    ($builder:ident, $( $(#[$doc:meta])* $name:ident : $ty:ty ),* $(,)?) => {
        impl $builder {
            $(
                $(#[$doc])*
                pub fn $name(mut self, v: $ty) -> Self {
                    self.cfg.$name = v;
                    self
                }
            )*
        }
    };
}

setters!(ArchConfigBuilder,
    /// Embedding and latent size. Default 64.
    embed: usize,
    /// Attention heads. Default 4.
    heads: usize,
    /// Feed-forward width of the attention block. Default 128.
    ffn: usize,
    /// Template shape code size. Default 32.
    shape_code: usize,
    /// Template shape encoder width. Default 64.
    shape_hidden: usize,
    /// Point encoder point-wise width. Default 32.
    point_hidden: usize,
    /// Point encoder graph-layer width. Default 64.
    point_graph: usize,
    /// k of the point encoder's k-NN graph. Default 8.
    knn: usize,
    /// Points per cloud seen by the encoder. Default 512 (100 for `points-sparse`).
    cloud_points: usize,
    /// Real-NVP coupling blocks. Default 6.
    flow_blocks: usize,
    /// Coupling MLP width. Default 64.
    flow_hidden: usize,
    /// Decimated template size the flow runs on, 0 for none. Default 600.
    decimate_to: usize,
    /// Force normalisation (N). Default 20.
    force_scale: f32,
    /// The decoder. Default Real-NVP (`flexrec recon train --input robot` picks local-contact).
    decoder: Decoder,
    /// Hidden width of the local decoder's MLPs. Default 16.
    local_hidden: usize,
    /// Window radius of the local decoder, in predicted spreads. Default 8 (the bulge around a
    /// dent reaches about 5 spreads in the simulated lab).
    local_window: f32,
    /// How the cloud decoder calibrates on the undeformed template. Default uniform.
    cloud_calibration: CloudCalibration,
);

impl ArchConfigBuilder {
    /// The checked configuration.
    pub fn build(self) -> Result<ArchConfig> {
        self.cfg.validate()?;
        Ok(self.cfg)
    }
}

/// Training options. Stored in every checkpoint. Build with [`TrainConfig::builder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Epochs to train (an epoch is one pass over the training set).
    pub epochs: usize,
    /// Examples per optimiser step.
    pub batch_size: usize,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    /// Final learning rate of the cosine schedule.
    pub lr_min: f64,
    /// Linear warm-up steps at the start.
    pub warmup_steps: usize,
    /// Decoupled weight decay of AdamW.
    pub weight_decay: f64,
    /// Gradient-norm clip (0: none).
    pub grad_clip: f64,
    /// Seed of the initialisation, the shuffling and the loss samples.
    pub seed: u64,
    /// Samples on the predicted mesh for the losses.
    pub loss_samples: usize,
    /// Samples on the ground-truth mesh for the ROI loss.
    pub gt_samples: usize,
    /// ROI radius around the contact point (unit frame).
    pub roi_radius: f32,
    /// ROI vertical threshold above the template's lowest point (unit frame).
    pub roi_floor: f32,
    /// Weight of the ROI loss.
    pub roi_weight: f32,
    /// Weight of the mean (unsquared) closest-point distance, both directions, added to the
    /// paper's squared losses. Checkpoints from before it train with 0.
    #[serde(default)]
    pub distance_weight: f32,
    /// Threads for the loss targets and the k-NN graphs.
    pub threads: usize,
    /// Stop after this many optimiser steps in total (0: no limit); the learning-rate schedule
    /// still spans `epochs`, so a run stopped early and resumed equals an uninterrupted one.
    pub max_steps: usize,
    /// Directory of the per-epoch checkpoints (none: no checkpoints).
    pub checkpoint_dir: Option<PathBuf>,
    /// Checkpoint to resume from.
    pub resume_from: Option<PathBuf>,
    /// The trained local-contact robot model a local-fusion model starts from (its robot
    /// decoder, kept fixed). Checkpoints from before it have none.
    #[serde(default)]
    pub init_local_from: Option<PathBuf>,
}

impl TrainConfig {
    /// A builder with the defaults.
    pub fn builder() -> TrainConfigBuilder {
        TrainConfigBuilder {
            cfg: TrainConfig {
                epochs: 6,
                batch_size: 32,
                lr: 1e-3,
                lr_min: 1e-6,
                warmup_steps: 50,
                weight_decay: 0.0,
                grad_clip: 1.0,
                seed: 0,
                loss_samples: 2000,
                gt_samples: 2000,
                roi_radius: 0.15,
                roi_floor: 0.05,
                roi_weight: 0.5,
                distance_weight: 0.01,
                threads: 2,
                max_steps: 0,
                checkpoint_dir: None,
                resume_from: None,
                init_local_from: None,
            },
        }
    }

    /// Checks the options.
    pub fn validate(&self) -> Result<()> {
        let bad = |option, reason: &str| {
            Err(ReconError::Config {
                option,
                reason: reason.into(),
            })
        };
        if self.epochs == 0 {
            return bad("epochs", "must be positive");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be positive");
        }
        if !(self.lr > 0.0 && self.lr.is_finite() && self.lr_min >= 0.0 && self.lr_min <= self.lr) {
            return bad("lr", "needs 0 < lr and 0 <= lr_min <= lr");
        }
        if self.loss_samples == 0 || self.gt_samples == 0 {
            return bad(
                "loss_samples",
                "loss_samples and gt_samples must be positive",
            );
        }
        if !(self.distance_weight >= 0.0 && self.distance_weight.is_finite()) {
            return bad("distance_weight", "must be finite and >= 0");
        }
        if self.threads == 0 {
            return bad("threads", "must be positive");
        }
        Ok(())
    }
}

/// Builder of [`TrainConfig`].
#[derive(Debug, Clone)]
pub struct TrainConfigBuilder {
    cfg: TrainConfig,
}

setters!(TrainConfigBuilder,
    /// Epochs. Default 6 (measured: about what fits one hour for 10k examples on two shared cores).
    epochs: usize,
    /// Batch size. Default 32 (the paper's).
    batch_size: usize,
    /// Peak learning rate. Default 1e-3 (the paper's 1e-4 trains too slowly in the epochs that
    /// fit one hour on two cores).
    lr: f64,
    /// Final cosine learning rate. Default 1e-6.
    lr_min: f64,
    /// Linear warm-up steps. Default 50.
    warmup_steps: usize,
    /// AdamW weight decay. Default 0 (the paper's).
    weight_decay: f64,
    /// Gradient-norm clip, 0 for none. Default 1.0.
    grad_clip: f64,
    /// Seed. Default 0.
    seed: u64,
    /// Predicted-mesh loss samples. Default 2000.
    loss_samples: usize,
    /// Ground-truth samples for the ROI term. Default 2000.
    gt_samples: usize,
    /// ROI radius (unit frame). Default 0.15.
    roi_radius: f32,
    /// ROI height above the template's lowest point (unit frame). Default 0.05.
    roi_floor: f32,
    /// ROI loss weight. Default 0.5 (the paper's).
    roi_weight: f32,
    /// Weight of the unsquared distance term (unit frame), 0 for the paper's losses alone.
    /// Default 0.01: the squared losses hardly see errors of a fraction of a millimetre, and
    /// models trained on them alone lowered `L_PFD` while scoring below the undeformed
    /// template in `J` and `CD_UL1` (measured on the simulated set); at 0.01 the term's
    /// gradient outweighs the squared one for errors below 0.5 % of the object's size.
    distance_weight: f32,
    /// Worker threads for loss targets and k-NN graphs. Default 2.
    threads: usize,
    /// Step limit over the whole run, 0 for none. Default 0.
    max_steps: usize,
);

impl TrainConfigBuilder {
    /// Directory for the per-epoch checkpoints `epoch-NNNN.safetensors`. Default: none.
    pub fn checkpoint_dir(mut self, dir: impl Into<PathBuf>) -> Self {
        self.cfg.checkpoint_dir = Some(dir.into());
        self
    }

    /// The local-contact robot model a local-fusion model starts from. Default: none.
    pub fn init_local_from(mut self, path: impl Into<PathBuf>) -> Self {
        self.cfg.init_local_from = Some(path.into());
        self
    }

    /// Resume from this checkpoint (parameters, optimiser moments, epoch). Default: none.
    pub fn resume_from(mut self, path: impl Into<PathBuf>) -> Self {
        self.cfg.resume_from = Some(path.into());
        self
    }

    /// The checked options.
    pub fn build(self) -> Result<TrainConfig> {
        self.cfg.validate()?;
        Ok(self.cfg)
    }
}
