//! The simulated world: one session's object, protocol, robot and clocks, sampled as a pure
//! function of LTC time so every sensor at every instant observes the same state.

use nalgebra::{Isometry3, Point3, Vector3};

use crate::mesh::TriMesh;
use crate::scene::{ScreenPlacement, TablePlane};

/// What the world is doing at an instant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Phase {
    /// Before the protocol starts or after it ends; nothing moves.
    Idle,
    /// The stick moves from its stand-off toward the surface.
    Approach,
    /// The stick pushes into the object.
    Press,
    /// The stick holds its deepest position.
    Hold,
    /// The stick retracts to its stand-off.
    Release,
    /// The object falls freely.
    Falling,
    /// The object touches the support and squashes.
    Impact,
    /// The object is airborne after a bounce.
    Rebound,
    /// The object rests on the support.
    Settled,
}

/// The transparent acrylic poking stick at an instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StickState {
    /// `world_from_stick`: origin at the stick's base (the end-effector flange), `z` along the
    /// stick toward the tip. Equal to the end-effector pose.
    pub pose: Isometry3<f64>,
    /// Base centre (on the flange), world frame.
    pub base_world: Point3<f64>,
    /// Tip centre, world frame (`pose * (0, 0, length_m)`).
    pub tip_world: Point3<f64>,
    /// Stick radius, metres (0.010).
    pub radius_m: f64,
    /// Stick length, metres (0.192).
    pub length_m: f64,
    /// Refractive index of the acrylic, for renderers that model refraction (1.49).
    pub refractive_index: f64,
}

/// The robot at an instant (present in poke sessions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotState {
    /// `world_from_ee`: the end-effector flange pose; tool `z` points along the stick.
    pub ee_pose: Isometry3<f64>,
    /// End-effector linear velocity, world frame, m/s.
    pub ee_velocity_mps: Vector3<f64>,
    /// The stick attached to the end effector.
    pub stick: StickState,
}

/// The true contact between stick and object at an instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactState {
    /// Whether the stick tip is pressed into the object (indentation > 0).
    pub in_contact: bool,
    /// The contact point on the deformed surface (the stick tip centre), world frame.
    pub point_world: Point3<f64>,
    /// The tip centre's position when the stick's end first touched the undeformed surface (the
    /// zero of the indentation), world frame.
    pub rest_point_world: Point3<f64>,
    /// Outward unit surface normal of the undeformed surface at `rest_point_world`.
    pub rest_normal_world: Vector3<f64>,
    /// Indentation depth along the poke direction, metres (0 when not in contact).
    pub indentation_m: f64,
    /// Indentation rate, m/s.
    pub indentation_rate_mps: f64,
    /// Noise-free force the object exerts on the stick, world frame, newtons.
    pub force_on_stick_world_n: Vector3<f64>,
}

/// A snapshot of everything observable at one LTC instant. Renderers draw the object mesh,
/// the (transparent) stick, the table and the screen showing `ltc_time_ns`.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldState {
    /// The LTC instant of this snapshot, ns since the Unix epoch.
    pub ltc_time_ns: i64,
    /// Seconds since the protocol's motion started (negative during the lead-in).
    pub protocol_time_s: f64,
    /// What the world is doing.
    pub phase: Phase,
    /// The deformed object in the world frame; same topology (triangles) as the template.
    pub object_mesh_world: TriMesh,
    /// `world_from_object`: the rigid part of the object's motion (the rest pose while poking,
    /// the falling pose when dropping); the deformation is already applied in
    /// `object_mesh_world`.
    pub object_pose: Isometry3<f64>,
    /// The robot and stick (`None` in drop sessions, where the robot is out of the scene).
    pub robot: Option<RobotState>,
    /// Contact between stick and object: present in poke sessions (with `in_contact` false
    /// between pokes), `None` in drop sessions.
    pub contact: Option<ContactState>,
    /// The sync screen.
    pub screen: ScreenPlacement,
    /// The table.
    pub table: TablePlane,
}

use nalgebra::Translation3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::clock::{ClockConfig, FrameTiming, SessionClocks, StreamKind};
use crate::drop::{DropDeformer, DropPlan};
use crate::error::{Result, SimError};
use crate::noise::{Stream, derive_seed, normal_at};
use crate::objects::{self, ObjectSpec};
use crate::poke::{PokeDeformer, PokePlan};
use crate::robot::{RobotSample, STICK_LENGTH_M, STICK_RADIUS_M, SlowBias, ee_pose_for_tip};
use crate::scene::{CameraId, SceneLayout};

/// The two PokeFlex protocols.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// Poking with the robot-held stick (capture system at 30 Hz).
    Poke,
    /// Dropping onto the support (capture system at 60 Hz).
    Drop,
}

impl Protocol {
    /// `poke` or `drop`.
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::Poke => "poke",
            Protocol::Drop => "drop",
        }
    }
}

/// How many sequences an object gets under a protocol: 4–8 poking sequences (drawn from the
/// seed), 3 drops.
pub fn sequences_per_object(seed: u64, object: &str, protocol: Protocol) -> u32 {
    match protocol {
        Protocol::Poke => 4 + (derive_seed(seed, &format!("sequence-count/{object}")) % 5) as u32,
        Protocol::Drop => 3,
    }
}

/// Options of a simulated session.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldConfig {
    /// Object name (one of the 18).
    pub object: String,
    /// Seed of everything random.
    pub seed: u64,
    /// Protocol.
    pub protocol: Protocol,
    /// Which sequence of the object under the protocol.
    pub sequence_index: u32,
    /// Clock and exposure parameters.
    pub clocks: ClockConfig,
    /// Still time before the protocol starts, seconds.
    pub lead_in_s: f64,
    /// Still time after the protocol ends, seconds.
    pub lead_out_s: f64,
    /// Nominal drop height of the object's lowest point above the support, metres.
    pub drop_height_m: f64,
    /// Capture window start before the first impact, seconds.
    pub drop_pre_impact_s: f64,
    /// Force sensor noise per axis (standard deviation), newtons.
    pub force_noise_n: f64,
    /// Torque sensor noise per axis (standard deviation), N·m.
    pub torque_noise_nm: f64,
    /// Amplitude of the slowly varying force bias, newtons.
    pub force_bias_n: f64,
    /// End-effector position noise per axis (standard deviation), metres.
    pub ee_position_noise_m: f64,
    /// The lab layout.
    pub layout: SceneLayout,
}

impl WorldConfig {
    /// A configuration for `object` with all defaults (poke protocol, sequence 0, seed 0).
    pub fn new(object: impl Into<String>) -> Self {
        WorldConfig {
            object: object.into(),
            seed: 0,
            protocol: Protocol::Poke,
            sequence_index: 0,
            clocks: ClockConfig::default(),
            lead_in_s: 0.5,
            lead_out_s: 0.5,
            drop_height_m: 2.0,
            drop_pre_impact_s: 0.25,
            force_noise_n: 0.05,
            torque_noise_nm: 0.005,
            force_bias_n: 0.08,
            ee_position_noise_m: 20e-6,
            layout: SceneLayout::default(),
        }
    }
    /// Seed of everything random. Default 0.
    pub fn seed(mut self, v: u64) -> Self {
        self.seed = v;
        self
    }
    /// Protocol. Default [`Protocol::Poke`].
    pub fn protocol(mut self, v: Protocol) -> Self {
        self.protocol = v;
        self
    }
    /// Sequence index (below [`sequences_per_object`]). Default 0.
    pub fn sequence_index(mut self, v: u32) -> Self {
        self.sequence_index = v;
        self
    }
    /// Clock parameters. Default [`ClockConfig::default`].
    pub fn clocks(mut self, v: ClockConfig) -> Self {
        self.clocks = v;
        self
    }
    /// Still time before the protocol. Default 0.5 s.
    pub fn lead_in_s(mut self, v: f64) -> Self {
        self.lead_in_s = v;
        self
    }
    /// Still time after the protocol. Default 0.5 s.
    pub fn lead_out_s(mut self, v: f64) -> Self {
        self.lead_out_s = v;
        self
    }
    /// Nominal drop height. Default 2.0 m.
    pub fn drop_height_m(mut self, v: f64) -> Self {
        self.drop_height_m = v;
        self
    }
    /// Capture window start before the first impact. Default 0.25 s.
    pub fn drop_pre_impact_s(mut self, v: f64) -> Self {
        self.drop_pre_impact_s = v;
        self
    }
    /// Force noise (sd per axis). Default 0.05 N.
    pub fn force_noise_n(mut self, v: f64) -> Self {
        self.force_noise_n = v;
        self
    }
    /// Torque noise (sd per axis). Default 0.005 N·m.
    pub fn torque_noise_nm(mut self, v: f64) -> Self {
        self.torque_noise_nm = v;
        self
    }
    /// Slow force bias amplitude. Default 0.08 N.
    pub fn force_bias_n(mut self, v: f64) -> Self {
        self.force_bias_n = v;
        self
    }
    /// End-effector position noise (sd per axis). Default 20 µm.
    pub fn ee_position_noise_m(mut self, v: f64) -> Self {
        self.ee_position_noise_m = v;
        self
    }
    /// Lab layout. Default [`SceneLayout::default`].
    pub fn layout(mut self, v: SceneLayout) -> Self {
        self.layout = v;
        self
    }
}

#[derive(Debug, Clone)]
enum Motion {
    Poke {
        plan: PokePlan,
        deformer: PokeDeformer,
        force_bias: SlowBias,
        torque_bias: SlowBias,
    },
    Drop {
        plan: DropPlan,
        deformer: DropDeformer,
    },
}

/// One simulated session. Every query is a pure function of its arguments.
#[derive(Debug, Clone)]
pub struct World {
    config: WorldConfig,
    object: ObjectSpec,
    template: TriMesh,
    clocks: SessionClocks,
    motion: Motion,
    noise_seed: u64,
    protocol_duration_s: f64,
}

impl World {
    /// Builds the session described by `config`.
    pub fn new(config: WorldConfig) -> Result<World> {
        let object = objects::object(&config.object)?;
        let count = sequences_per_object(config.seed, &object.name, config.protocol);
        if config.sequence_index >= count {
            return Err(SimError::InvalidConfig {
                field: "sequence_index",
                value: config.sequence_index.to_string(),
                message: format!(
                    "{} has {count} {} sequences for seed {}",
                    object.name,
                    config.protocol.as_str(),
                    config.seed
                ),
            });
        }
        for (field, v) in [
            ("lead_in_s", config.lead_in_s),
            ("lead_out_s", config.lead_out_s),
        ] {
            if !(v.is_finite() && (0.0..=60.0).contains(&v)) {
                return Err(SimError::InvalidConfig {
                    field,
                    value: v.to_string(),
                    message: "expected 0 ..= 60 s".into(),
                });
            }
        }
        if !(config.drop_pre_impact_s.is_finite() && (0.0..1.0).contains(&config.drop_pre_impact_s))
        {
            return Err(SimError::InvalidConfig {
                field: "drop_pre_impact_s",
                value: config.drop_pre_impact_s.to_string(),
                message: "expected 0 ..< 1 s".into(),
            });
        }
        for (field, v) in [
            ("force_noise_n", config.force_noise_n),
            ("torque_noise_nm", config.torque_noise_nm),
            ("force_bias_n", config.force_bias_n),
            ("ee_position_noise_m", config.ee_position_noise_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::InvalidConfig {
                    field,
                    value: v.to_string(),
                    message: "expected a finite value >= 0".into(),
                });
            }
        }
        let label = format!(
            "{}/{}/{}",
            object.name,
            config.protocol.as_str(),
            config.sequence_index
        );
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(config.seed, &label));
        let noise_seed = derive_seed(config.seed, &format!("{label}/noise"));
        let template = object.template_mesh();
        let (motion, protocol_duration_s, mvs_fps) = match config.protocol {
            Protocol::Poke => {
                let rest_world = template.transformed(&config.layout.object_rest_pose);
                let plan = PokePlan::generate(&object, &rest_world, &mut rng)?;
                let deformer = PokeDeformer::new(&rest_world, &plan);
                let force_bias = SlowBias::generate(&mut rng, config.force_bias_n);
                let torque_bias = SlowBias::generate(&mut rng, config.force_bias_n * 0.05);
                let d = plan.duration_s;
                (
                    Motion::Poke {
                        plan,
                        deformer,
                        force_bias,
                        torque_bias,
                    },
                    d,
                    30,
                )
            }
            Protocol::Drop => {
                let plan = DropPlan::generate(
                    &object,
                    &mut rng,
                    config.drop_height_m,
                    config.drop_pre_impact_s,
                    1.0,
                )?;
                let deformer = DropDeformer::new(&template);
                let d = plan.duration_s;
                (Motion::Drop { plan, deformer }, d, 60)
            }
        };
        let phases: [f64; 4] = std::array::from_fn(|_| rng.random_range(0.0..1.0));
        let duration_ns =
            ((config.lead_in_s + protocol_duration_s + config.lead_out_s) * 1e9).round() as i64;
        let clocks = SessionClocks::new(
            config.clocks.clone(),
            duration_ns,
            mvs_fps,
            phases,
            noise_seed,
        )?;
        tracing::debug!(object = %object.name, protocol = config.protocol.as_str(), sequence = config.sequence_index, "simulated session built");
        Ok(World {
            config,
            object,
            template,
            clocks,
            motion,
            noise_seed,
            protocol_duration_s,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &WorldConfig {
        &self.config
    }
    /// The object.
    pub fn object(&self) -> &ObjectSpec {
        &self.object
    }
    /// The template mesh in the object frame.
    pub fn template(&self) -> &TriMesh {
        &self.template
    }
    /// The lab layout.
    pub fn layout(&self) -> &SceneLayout {
        &self.config.layout
    }
    /// The clock and camera timing model.
    pub fn clocks(&self) -> &SessionClocks {
        &self.clocks
    }
    /// The poking plan (poke sessions).
    pub fn poke_plan(&self) -> Option<&PokePlan> {
        match &self.motion {
            Motion::Poke { plan, .. } => Some(plan),
            Motion::Drop { .. } => None,
        }
    }
    /// The drop plan (drop sessions).
    pub fn drop_plan(&self) -> Option<&DropPlan> {
        match &self.motion {
            Motion::Drop { plan, .. } => Some(plan),
            Motion::Poke { .. } => None,
        }
    }
    /// Seed of the sensor-noise streams.
    pub fn noise_seed(&self) -> u64 {
        self.noise_seed
    }
    /// First LTC instant of the session, ns.
    pub fn session_start_ltc_ns(&self) -> i64 {
        self.clocks.session_start_ltc_ns()
    }
    /// One past the last LTC instant of the session, ns.
    pub fn session_end_ltc_ns(&self) -> i64 {
        self.clocks.session_end_ltc_ns()
    }
    /// LTC instant at which the protocol's motion (or drop capture window) starts, ns.
    pub fn protocol_start_ltc_ns(&self) -> i64 {
        self.session_start_ltc_ns() + (self.config.lead_in_s * 1e9).round() as i64
    }
    /// Protocol length (5–6 s poking, 1 s dropping), seconds.
    pub fn protocol_duration_s(&self) -> f64 {
        self.protocol_duration_s
    }

    /// Protocol time (seconds since the protocol start) of an LTC instant.
    pub fn protocol_time_s(&self, ltc_time_ns: i64) -> f64 {
        (ltc_time_ns - self.protocol_start_ltc_ns()) as f64 * 1e-9
    }

    /// The poke kinematics at protocol time `t`: tip travel, rate, phase, and EE pose.
    fn poke_kinematics(plan: &PokePlan, t: f64) -> (f64, f64, Phase, Isometry3<f64>) {
        let (s, ds, phase) = plan.tip_travel(t);
        let u = plan.direction();
        let tip = plan.rest_contact() + u * s;
        (s, ds, phase, ee_pose_for_tip(tip, u))
    }

    /// The state of the world at LTC instant `ltc_time_ns` (any instant; outside the session the
    /// world is at rest).
    pub fn state_at(&self, ltc_time_ns: i64) -> WorldState {
        let t = self.protocol_time_s(ltc_time_ns);
        let screen = self.config.layout.screen;
        let table = self.config.layout.table;
        match &self.motion {
            Motion::Poke { plan, deformer, .. } => {
                let (s, ds, phase, ee_pose) = Self::poke_kinematics(plan, t);
                let u = plan.direction();
                let d = s.max(0.0);
                let d_dot = if s > 0.0 { ds } else { 0.0 };
                let axial = plan.axial_force_n(d, d_dot);
                let stick = StickState {
                    pose: ee_pose,
                    base_world: ee_pose * Point3::origin(),
                    tip_world: ee_pose * Point3::new(0.0, 0.0, STICK_LENGTH_M),
                    radius_m: STICK_RADIUS_M,
                    length_m: STICK_LENGTH_M,
                    refractive_index: 1.49,
                };
                let contact = ContactState {
                    in_contact: s > 0.0,
                    point_world: stick.tip_world,
                    rest_point_world: plan.rest_contact(),
                    rest_normal_world: Vector3::from(plan.rest_normal_world),
                    indentation_m: d,
                    indentation_rate_mps: d_dot,
                    force_on_stick_world_n: plan.force_on_stick_n(axial),
                };
                WorldState {
                    ltc_time_ns,
                    protocol_time_s: t,
                    phase,
                    object_mesh_world: deformer.deformed(d),
                    object_pose: self.config.layout.object_rest_pose,
                    robot: Some(RobotState {
                        ee_pose,
                        ee_velocity_mps: u * ds,
                        stick,
                    }),
                    contact: Some(contact),
                    screen,
                    table,
                }
            }
            Motion::Drop { plan, deformer } => {
                let (z, _v, phase) = plan.bottom_at(t);
                let pose = plan.rigid_pose(z + table.top_z_m);
                let mut mesh = deformer.deformed((-z).max(0.0));
                mesh.transform(&pose);
                WorldState {
                    ltc_time_ns,
                    protocol_time_s: t,
                    phase,
                    object_mesh_world: mesh,
                    object_pose: pose,
                    robot: None,
                    contact: None,
                    screen,
                    table,
                }
            }
        }
    }

    /// The state a camera frame depicts (at its true mid-exposure).
    pub fn state_for_frame(
        &self,
        camera: CameraId,
        stream: StreamKind,
        index: u64,
    ) -> Result<(FrameTiming, WorldState)> {
        let f = self.clocks.frame_timing(camera, stream, index)?;
        Ok((f, self.state_at(f.mid_exposure_ltc_ns)))
    }

    /// Number of frames a camera captures in the session.
    pub fn frame_count(&self, camera: CameraId) -> u64 {
        self.clocks.frame_count(camera)
    }

    /// Timing of one camera frame.
    pub fn frame_timing(
        &self,
        camera: CameraId,
        stream: StreamKind,
        index: u64,
    ) -> Result<FrameTiming> {
        self.clocks.frame_timing(camera, stream, index)
    }

    /// Number of robot samples (120 Hz) in the session; zero in drop sessions.
    pub fn robot_sample_count(&self) -> u64 {
        match self.motion {
            Motion::Poke { .. } => self.clocks.robot_sample_count(),
            Motion::Drop { .. } => 0,
        }
    }

    /// Robot sample `index` as logged on the robot PC (poke sessions).
    pub fn robot_sample(&self, index: u64) -> Result<RobotSample> {
        let count = self.robot_sample_count();
        let Motion::Poke {
            plan,
            force_bias,
            torque_bias,
            ..
        } = &self.motion
        else {
            return Err(SimError::SampleOutOfRange { index, count });
        };
        if index >= count {
            return Err(SimError::SampleOutOfRange { index, count });
        }
        let (robot_dev_ns, ltc_time_ns) = self.clocks.robot_sample_instant(index);
        let t = self.protocol_time_s(ltc_time_ns);
        let (s, ds, _phase, ee_true) = Self::poke_kinematics(plan, t);
        let d = s.max(0.0);
        let axial = plan.axial_force_n(d, if s > 0.0 { ds } else { 0.0 });
        let f_true = plan.force_on_stick_n(axial);
        let lever = ee_true.rotation * Vector3::new(0.0, 0.0, STICK_LENGTH_M);
        let tau_true = lever.cross(&f_true);
        let seed = self.noise_seed;
        let n3 = |stream: Stream, sd: f64| {
            Vector3::from_fn(|axis, _| sd * normal_at(seed, stream as u64, index * 3 + axis as u64))
        };
        let t_session = (ltc_time_ns - self.session_start_ltc_ns()) as f64 * 1e-9;
        let force_world_n =
            f_true + n3(Stream::Force, self.config.force_noise_n) + force_bias.value(t_session);
        let torque_world_nm = tau_true
            + n3(Stream::Torque, self.config.torque_noise_nm)
            + torque_bias.value(t_session);
        let dp = n3(Stream::EePosition, self.config.ee_position_noise_m);
        let ee_pose = Isometry3::from_parts(
            Translation3::from(ee_true.translation.vector + dp),
            ee_true.rotation,
        );
        let in_contact = s > 0.0;
        Ok(RobotSample {
            index,
            ltc_time_ns,
            robot_pc_time_ns: robot_dev_ns + self.clocks.robot_stamp_jitter_ns(index),
            ee_pose,
            force_world_n,
            torque_world_nm,
            contact_point_world: in_contact
                .then(|| ee_pose * Point3::new(0.0, 0.0, STICK_LENGTH_M)),
            in_contact,
        })
    }

    /// All robot samples of the session.
    pub fn robot_samples(&self) -> Vec<RobotSample> {
        (0..self.robot_sample_count())
            .filter_map(|i| self.robot_sample(i).ok())
            .collect()
    }
}
