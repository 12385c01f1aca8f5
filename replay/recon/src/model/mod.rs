//! The reconstruction model: a template mesh deformed by a conditional Real-NVP whose condition
//! comes from a history of robot data and/or point clouds (PokeFlex, "Learning-based Mesh
//! Reconstruction").
//!
//! * [`InputKind`] names the input modality; [`Example`] is one training frame.
//! * [`ArchConfig`] holds the architecture sizes, [`TrainConfig`] the training options;
//!   [`train`] trains, checkpoints every epoch and resumes.
//! * [`Reconstructor`] is the fast CPU inference path (no autograd), loaded from a checkpoint
//!   with [`Reconstructor::load`]; [`measure_throughput`] measures its frames per second.
//!
//! Everything runs in the unit frame of the object's template (see [`UnitFrame`]); the model's
//! outputs are mapped back to world metres.

mod checkpoint;
pub mod cloud;
mod config;
mod fast;
pub mod fusion;
mod geom;
mod knn;
pub mod local;
mod net;
mod params;
pub mod synthetic;
mod targets;
mod train;

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

pub use checkpoint::{
    CheckpointInfo, FORMAT_NAME, FORMAT_VERSION, OBJECT_FORMAT_NAME, Selection,
    read_checkpoint_info, write_selected,
};
pub use config::{
    ArchConfig, ArchConfigBuilder, CloudCalibration, Decoder, TrainConfig, TrainConfigBuilder,
};
pub use fast::{InferenceOptions, PreparedObject, Reconstructor, Throughput, measure_throughput};
pub(crate) use geom::fixed_subset;
pub use geom::{Template, TriMesh, UnitFrame, icosphere};
pub use targets::{KdTargetQueries, TargetQueries};
pub use train::{LossParts, TrainEvent, TrainReport, ValidationPrediction, train};

use crate::{ReconError, Result};

/// Length of the input history: the last entry is the current frame.
pub const HISTORY: usize = 5;

/// Number of features of one robot step ([`RobotStep`]).
pub const ROBOT_FEATURES: usize = 17;

/// One robot step, world frame: force `[0..3]` (N), torque `[3..6]` (N·m), end-effector
/// position `[6..9]` (m), orientation quaternion xyzw `[9..13]`, contact flag `[13]` (1 in
/// contact, 0 not), contact point `[14..17]` (m; zeros when not in contact).
pub type RobotStep = [f32; ROBOT_FEATURES];

/// Offsets of the fields of a [`RobotStep`].
pub mod robot_layout {
    /// Force (N), 3 values.
    pub const FORCE: usize = 0;
    /// Torque (N·m), 3 values.
    pub const TORQUE: usize = 3;
    /// End-effector position (m), 3 values.
    pub const EE_POSITION: usize = 6;
    /// End-effector orientation quaternion xyzw, 4 values.
    pub const EE_ORIENTATION: usize = 9;
    /// Contact flag, 1 value.
    pub const CONTACT_FLAG: usize = 13;
    /// Contact point (m), 3 values.
    pub const CONTACT_POINT: usize = 14;
}

/// The input modality of a model. The names ([`InputKind::name`]) are stable: they appear in
/// checkpoints and on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputKind {
    /// Robot data: force and contact point per step (`robot`).
    Robot,
    /// Dense synthetic point clouds, 5000 points (`points`).
    Points,
    /// Sparse synthetic point clouds, 100 points (`points-sparse`).
    PointsSparse,
    /// Kinect point clouds, 5000 points (`kinect`).
    Kinect,
    /// Robot data and Kinect point clouds, fused by cross-attention (`robot+kinect`).
    #[serde(rename = "robot+kinect")]
    RobotKinect,
}

impl InputKind {
    /// All kinds, in a fixed order.
    pub const ALL: [InputKind; 5] = [
        InputKind::Robot,
        InputKind::Points,
        InputKind::PointsSparse,
        InputKind::Kinect,
        InputKind::RobotKinect,
    ];

    /// The stable name.
    pub fn name(self) -> &'static str {
        match self {
            InputKind::Robot => "robot",
            InputKind::Points => "points",
            InputKind::PointsSparse => "points-sparse",
            InputKind::Kinect => "kinect",
            InputKind::RobotKinect => "robot+kinect",
        }
    }

    /// Whether the model reads the robot history.
    pub fn uses_robot(self) -> bool {
        matches!(self, InputKind::Robot | InputKind::RobotKinect)
    }

    /// Whether the model reads point clouds.
    pub fn uses_points(self) -> bool {
        !matches!(self, InputKind::Robot)
    }

    /// The number of points per cloud the dataset provides for this kind (0 for `robot`).
    pub fn nominal_points(self) -> usize {
        match self {
            InputKind::Robot => 0,
            InputKind::PointsSparse => 100,
            InputKind::Points | InputKind::Kinect | InputKind::RobotKinect => 5000,
        }
    }
}

impl fmt::Display for InputKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for InputKind {
    type Err = ReconError;

    fn from_str(s: &str) -> Result<Self> {
        InputKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| ReconError::Input {
                what: "input kind".into(),
                reason: format!(
                    "unknown name {s:?}; known: {}",
                    InputKind::ALL.map(InputKind::name).join(", ")
                ),
            })
    }
}

/// A point cloud (world, m), shared between the examples whose histories contain it.
pub type Cloud = Arc<[[f32; 3]]>;

/// The inputs of one frame: the last [`HISTORY`] steps of each modality, oldest first.
#[derive(Debug, Clone, Default)]
pub struct History {
    /// Robot steps; needed by `robot` and `robot+kinect`.
    pub robot: Option<[RobotStep; HISTORY]>,
    /// Point clouds; [`HISTORY`] of them for the point kinds, empty otherwise.
    pub clouds: Vec<Cloud>,
}

impl History {
    /// Checks that the history has what `kind` reads, and that it is finite.
    pub fn validate(&self, kind: InputKind, what: &str) -> Result<()> {
        let err = |reason: String| ReconError::Input {
            what: what.to_owned(),
            reason,
        };
        if kind.uses_robot() {
            let Some(robot) = &self.robot else {
                return Err(err(format!("a {kind} model needs the robot history")));
            };
            if !robot.iter().flatten().all(|v| v.is_finite()) {
                return Err(err("robot history is not finite".into()));
            }
        }
        if kind.uses_points() {
            if self.clouds.len() != HISTORY {
                return Err(err(format!(
                    "a {kind} model needs {HISTORY} point clouds, found {}",
                    self.clouds.len()
                )));
            }
            for (i, c) in self.clouds.iter().enumerate() {
                if !c.iter().flatten().all(|v| v.is_finite()) {
                    return Err(err(format!("cloud {i} has a non-finite point")));
                }
            }
        }
        Ok(())
    }
}

/// One training or validation frame.
#[derive(Debug, Clone)]
pub struct Example {
    /// The object's template (world, m), shared by all examples of the object.
    pub template: Arc<Template>,
    /// The input history.
    pub history: History,
    /// The ground-truth deformed mesh (world, m); its topology need not be the template's.
    pub ground_truth: Arc<TriMesh>,
    /// The contact point (world, m), if the robot touches the object.
    pub contact: Option<[f64; 3]>,
}
