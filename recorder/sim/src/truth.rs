//! Ground truth of a simulated session: clock parameters, true capture instants, contact and
//! (optionally) the deformed meshes, for tests and for an opt-in JSON sidecar. The sidecar is
//! never written next to a recording: it must be named `*.truth.json` and its directory must
//! hold no `.mcap` file, so an aligner reading a recording cannot pick it up.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::clock::{FrameTiming, SessionClocks, StreamKind};
use crate::drop::DropPlan;
use crate::error::{Result, SimError};
use crate::objects::ObjectSpec;
use crate::poke::PokePlan;
use crate::scene::CameraId;
use crate::world::{Phase, Protocol, World};

/// Format tag of the sidecar.
pub const TRUTH_FORMAT: &str = "flexrec-sim-truth/1";

/// Options of [`World::ground_truth`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TruthOptions {
    /// Include the deformed object mesh at every frame of `mesh_camera`.
    pub include_meshes: bool,
    /// The camera whose frame instants the meshes are sampled at.
    pub mesh_camera: CameraId,
}

impl Default for TruthOptions {
    fn default() -> Self {
        TruthOptions {
            include_meshes: false,
            mesh_camera: CameraId::Mvs0,
        }
    }
}

impl TruthOptions {
    /// Include deformed meshes. Default false.
    pub fn include_meshes(mut self, v: bool) -> Self {
        self.include_meshes = v;
        self
    }
    /// Camera whose frame instants the meshes follow. Default `mvs_0`.
    pub fn mesh_camera(mut self, v: CameraId) -> Self {
        self.mesh_camera = v;
        self
    }
}

/// True state behind one robot sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotTruth {
    /// Sample index.
    pub index: u64,
    /// True LTC instant, ns.
    pub ltc_time_ns: i64,
    /// Robot PC timestamp the sample carries, ns.
    pub robot_pc_time_ns: i64,
    /// True indentation, metres.
    pub indentation_m: f64,
    /// True contact.
    pub in_contact: bool,
    /// Noise-free force on the stick, world frame, newtons.
    pub force_world_n: [f64; 3],
    /// Stick tip, world frame, metres.
    pub tip_world_m: [f64; 3],
}

/// The deformed object at one frame instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeshFrame {
    /// The frame index of the mesh camera.
    pub frame_index: u64,
    /// LTC instant, ns.
    pub ltc_time_ns: i64,
    /// Phase.
    pub phase: Phase,
    /// Vertex positions, world frame, metres.
    pub vertices_m: Vec<[f64; 3]>,
}

/// Ground truth of one session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// Always [`TRUTH_FORMAT`].
    pub format: String,
    /// World seed.
    pub seed: u64,
    /// The object.
    pub object: ObjectSpec,
    /// Protocol.
    pub protocol: Protocol,
    /// Sequence index.
    pub sequence_index: u32,
    /// LTC instant of the protocol start, ns.
    pub protocol_start_ltc_ns: i64,
    /// Clock parameters and timing model.
    pub clocks: SessionClocks,
    /// Poking plan (poke sessions).
    pub poke: Option<PokePlan>,
    /// Drop plan (drop sessions).
    pub drop: Option<DropPlan>,
    /// Every frame of every camera stream.
    pub frames: Vec<FrameTiming>,
    /// Every robot sample's true state.
    pub robot: Vec<RobotTruth>,
    /// Template triangles (shared by all meshes), when meshes are included.
    pub triangles: Option<Vec<[u32; 3]>>,
    /// Deformed meshes at the mesh camera's frames, when included.
    pub meshes: Option<Vec<MeshFrame>>,
}

impl World {
    /// Collects the session's ground truth.
    pub fn ground_truth(&self, options: &TruthOptions) -> GroundTruth {
        let mut frames = Vec::new();
        for camera in CameraId::ALL {
            let streams: &[StreamKind] = if camera.has_depth() {
                &[StreamKind::Color, StreamKind::Depth]
            } else {
                &[StreamKind::Color]
            };
            for &stream in streams {
                for i in 0..self.frame_count(camera) {
                    if let Ok(f) = self.frame_timing(camera, stream, i) {
                        frames.push(f);
                    }
                }
            }
        }
        let robot = (0..self.robot_sample_count())
            .filter_map(|i| self.robot_sample(i).ok())
            .map(|s| {
                let st = self.state_at(s.ltc_time_ns);
                let c = st.contact;
                RobotTruth {
                    index: s.index,
                    ltc_time_ns: s.ltc_time_ns,
                    robot_pc_time_ns: s.robot_pc_time_ns,
                    indentation_m: c.map_or(0.0, |c| c.indentation_m),
                    in_contact: c.is_some_and(|c| c.in_contact),
                    force_world_n: c.map_or([0.0; 3], |c| c.force_on_stick_world_n.into()),
                    tip_world_m: st
                        .robot
                        .map_or([0.0; 3], |r| r.stick.tip_world.coords.into()),
                }
            })
            .collect();
        let (triangles, meshes) = if options.include_meshes {
            let meshes = (0..self.frame_count(options.mesh_camera))
                .filter_map(|i| {
                    self.state_for_frame(options.mesh_camera, StreamKind::Color, i)
                        .ok()
                })
                .map(|(f, st)| MeshFrame {
                    frame_index: f.index,
                    ltc_time_ns: f.mid_exposure_ltc_ns,
                    phase: st.phase,
                    vertices_m: st
                        .object_mesh_world
                        .vertices
                        .iter()
                        .map(|v| v.coords.into())
                        .collect(),
                })
                .collect();
            (Some(self.template().triangles.clone()), Some(meshes))
        } else {
            (None, None)
        };
        GroundTruth {
            format: TRUTH_FORMAT.to_string(),
            seed: self.config().seed,
            object: self.object().clone(),
            protocol: self.config().protocol,
            sequence_index: self.config().sequence_index,
            protocol_start_ltc_ns: self.protocol_start_ltc_ns(),
            clocks: self.clocks().clone(),
            poke: self.poke_plan().cloned(),
            drop: self.drop_plan().cloned(),
            frames,
            robot,
            triangles,
            meshes,
        }
    }
}

impl GroundTruth {
    /// Writes the sidecar as JSON to `path`, which must end in `.truth.json`, must not exist yet,
    /// and must be in a directory holding no `.mcap` recording.
    pub fn write_json_sidecar(&self, path: &Path) -> Result<()> {
        let err = |message: String| SimError::Sidecar {
            path: path.to_path_buf(),
            message,
        };
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if !name.ends_with(".truth.json") {
            return Err(err("file name must end in .truth.json".into()));
        }
        if path.exists() {
            return Err(err("file exists; refusing to overwrite".into()));
        }
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => std::path::PathBuf::from("."),
        };
        let entries = std::fs::read_dir(&dir)
            .map_err(|e| err(format!("cannot list {}: {e}", dir.display())))?;
        for entry in entries.flatten() {
            if entry
                .path()
                .extension()
                .is_some_and(|x| x.eq_ignore_ascii_case("mcap"))
            {
                return Err(err(format!(
                    "directory holds the recording {}; write ground truth elsewhere",
                    entry.path().display()
                )));
            }
        }
        let json = serde_json::to_vec(self).map_err(|e| err(format!("serialise: {e}")))?;
        std::fs::write(path, json).map_err(|e| err(format!("write: {e}")))
    }

    /// Reads a sidecar written by [`GroundTruth::write_json_sidecar`].
    pub fn read_json(path: &Path) -> Result<GroundTruth> {
        let err = |message: String| SimError::Sidecar {
            path: path.to_path_buf(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| err(format!("read: {e}")))?;
        let gt: GroundTruth =
            serde_json::from_slice(&bytes).map_err(|e| err(format!("parse: {e}")))?;
        if gt.format != TRUTH_FORMAT {
            return Err(err(format!(
                "format {:?}, expected {TRUTH_FORMAT:?}",
                gt.format
            )));
        }
        Ok(gt)
    }
}
