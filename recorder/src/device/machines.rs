//! The four machines of the lab.

use super::camera::{Cameras, Stamping};
use super::{Device, DeviceContext};
use crate::Result;
use crate::convert;
use crate::document::SessionDocument;
use crate::streams::DeviceKind;
use flexrec_base::LinearClock;
use flexrec_bus::SampleTimes;
use flexrec_schemas::flexrec_msgs::{Contact, Timecode, TriangleMesh};
use flexrec_schemas::geometry_msgs::{PoseStamped, Wrench, WrenchStamped};
use flexrec_schemas::lab::{CameraId, EE_FRAME, WORLD_FRAME};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::topics;
use flexrec_sim::World;

/// LTC audio arrives in sound-card buffers; the LTC reader publishes what each one completed.
const AUDIO_STEP_NS: i64 = 10_000_000;

/// An event of a camera-running machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum CameraEvent {
    /// Robot sample `index` of world `world` (robot PC only).
    Robot {
        /// The sequence.
        world: usize,
        /// The sample.
        index: u64,
    },
    /// Frame `index` of the camera in slot `camera`, in world `world`.
    Frame {
        /// The sequence.
        world: usize,
        /// The camera's slot on this machine.
        camera: usize,
        /// The frame.
        index: u64,
    },
}

fn frame_events(
    cameras: &Cameras,
    doc: &SessionDocument,
    worlds: &[World],
) -> Result<Vec<(i64, CameraEvent)>> {
    Ok(cameras
        .schedule(doc, worlds)?
        .into_iter()
        .map(|(t, world, camera, index)| {
            (
                t,
                CameraEvent::Frame {
                    world,
                    camera,
                    index,
                },
            )
        })
        .collect())
}

/// The robot PC: end-effector pose, wrench, contact and `/tf` at 120 Hz, the two eye-in-hand
/// D405s at 30 Hz; its clock is mapped to LTC online from the sync box's audio.
#[derive(Debug)]
pub struct RobotPc {
    doc: SessionDocument,
    worlds: Vec<World>,
    cameras: Cameras,
}

impl RobotPc {
    /// The robot PC of the session.
    pub fn new(doc: &SessionDocument, worlds: Vec<World>) -> Result<Self> {
        let cameras = Cameras::new(doc, &worlds, DeviceKind::RobotPc, Stamping::LtcMapped)?;
        Ok(Self {
            doc: doc.clone(),
            worlds,
            cameras,
        })
    }

    fn publish_robot(&self, world: usize, index: u64, ctx: &mut DeviceContext<'_>) -> Result<()> {
        let sample = self.worlds[world].robot_sample(index)?;
        let host = sample.robot_pc_time_ns;
        let log = ctx.to_ltc_ns(host);
        let times = SampleTimes::device(host).with_log_time(log);
        ctx.publish(
            &topics::robot::EE_POSE,
            times,
            &PoseStamped {
                header: Header::new(log, WORLD_FRAME),
                pose: convert::pose(&sample.ee_pose),
            },
        )?;
        ctx.publish(
            &topics::robot::WRENCH,
            times,
            &WrenchStamped {
                header: Header::new(log, WORLD_FRAME),
                wrench: Wrench {
                    force: convert::vector(&sample.force_world_n),
                    torque: convert::vector(&sample.torque_world_nm),
                },
            },
        )?;
        let force = sample.force_world_n.norm();
        let normal = if force > 1e-9 {
            -sample.force_world_n / force
        } else {
            nalgebra::Vector3::zeros()
        };
        ctx.publish(
            &topics::robot::CONTACT,
            times,
            &Contact {
                header: Header::new(log, WORLD_FRAME),
                in_contact: sample.in_contact,
                point: sample
                    .contact_point_world
                    .map(|p| convert::point(&p))
                    .unwrap_or_default(),
                normal: convert::vector(&normal),
                normal_force_n: if sample.in_contact { force } else { 0.0 },
            },
        )?;
        ctx.publish(
            &topics::robot::TF,
            times,
            &TFMessage {
                transforms: vec![convert::transform(
                    log,
                    WORLD_FRAME,
                    EE_FRAME,
                    &sample.ee_pose,
                )],
            },
        )
    }
}

impl Device for RobotPc {
    type Event = CameraEvent;

    fn kind(&self) -> DeviceKind {
        DeviceKind::RobotPc
    }

    fn schedule(&self) -> Result<Vec<(i64, CameraEvent)>> {
        let mut events = frame_events(&self.cameras, &self.doc, &self.worlds)?;
        for (w, world) in self.worlds.iter().enumerate() {
            for index in 0..world.robot_sample_count() {
                events.push((
                    world.robot_sample(index)?.ltc_time_ns,
                    CameraEvent::Robot { world: w, index },
                ));
            }
        }
        Ok(events)
    }

    fn ltc_host_clock(&self) -> Option<LinearClock> {
        self.doc.sequences.first().map(|s| s.robot_clock)
    }

    fn handle(&mut self, event: CameraEvent, ctx: &mut DeviceContext<'_>) -> Result<()> {
        match event {
            CameraEvent::Robot { world, index } => self.publish_robot(world, index, ctx),
            CameraEvent::Frame {
                world,
                camera,
                index,
            } => self
                .cameras
                .publish_frame(world, camera, index, ctx)
                .map(|_| ()),
        }
    }
    fn skip(&mut self, event: CameraEvent, ctx: &mut DeviceContext<'_>) -> Result<()> {
        match event {
            CameraEvent::Robot { world, index } => self.publish_robot(world, index, ctx),
            CameraEvent::Frame { camera, .. } => self.cameras.skip_frame(camera, ctx),
        }
    }
}

/// The Kinect PC: two hardware-synced Azure Kinects on its own free-running clock.
#[derive(Debug)]
pub struct KinectPc {
    doc: SessionDocument,
    worlds: Vec<World>,
    cameras: Cameras,
}

impl KinectPc {
    /// The Kinect PC of the session.
    pub fn new(doc: &SessionDocument, worlds: Vec<World>) -> Result<Self> {
        let cameras = Cameras::new(doc, &worlds, DeviceKind::KinectPc, Stamping::DeviceClock)?;
        Ok(Self {
            doc: doc.clone(),
            worlds,
            cameras,
        })
    }
}

impl Device for KinectPc {
    type Event = CameraEvent;

    fn kind(&self) -> DeviceKind {
        DeviceKind::KinectPc
    }

    fn schedule(&self) -> Result<Vec<(i64, CameraEvent)>> {
        frame_events(&self.cameras, &self.doc, &self.worlds)
    }

    fn handle(&mut self, event: CameraEvent, ctx: &mut DeviceContext<'_>) -> Result<()> {
        if let CameraEvent::Frame {
            world,
            camera,
            index,
        } = event
        {
            self.cameras.publish_frame(world, camera, index, ctx)?;
        }
        Ok(())
    }
    fn skip(&mut self, event: CameraEvent, ctx: &mut DeviceContext<'_>) -> Result<()> {
        match event {
            CameraEvent::Frame { camera, .. } => self.cameras.skip_frame(camera, ctx),
            CameraEvent::Robot { .. } => Ok(()),
        }
    }
}

/// The volumetric capture system: LTC-locked cameras, and the ground-truth mesh with every frame
/// of its first camera.
#[derive(Debug)]
pub struct Mvs {
    doc: SessionDocument,
    worlds: Vec<World>,
    cameras: Cameras,
}

impl Mvs {
    /// The capture system of the session.
    pub fn new(doc: &SessionDocument, worlds: Vec<World>) -> Result<Self> {
        let cameras = Cameras::new(doc, &worlds, DeviceKind::Mvs, Stamping::LtcLocked)?;
        Ok(Self {
            doc: doc.clone(),
            worlds,
            cameras,
        })
    }
}

impl Device for Mvs {
    type Event = CameraEvent;

    fn kind(&self) -> DeviceKind {
        DeviceKind::Mvs
    }

    fn schedule(&self) -> Result<Vec<(i64, CameraEvent)>> {
        frame_events(&self.cameras, &self.doc, &self.worlds)
    }

    fn handle(&mut self, event: CameraEvent, ctx: &mut DeviceContext<'_>) -> Result<()> {
        let CameraEvent::Frame {
            world,
            camera,
            index,
        } = event
        else {
            return Ok(());
        };
        let (timing, state) = self.cameras.publish_frame(world, camera, index, ctx)?;
        if self.cameras.id(camera) == CameraId::Mvs0 {
            let t = timing.mid_exposure_ltc_ns;
            let mesh = &state.object_mesh_world;
            ctx.publish(
                &topics::MVS_MESH,
                SampleTimes::device(timing.device_timestamp_ns).with_log_time(t),
                &TriangleMesh {
                    header: Header::new(t, WORLD_FRAME),
                    vertices: mesh.vertices.iter().map(convert::point).collect(),
                    triangles: mesh.triangles.iter().flatten().copied().collect(),
                    vertex_colors: Vec::new(),
                },
            )?;
        }
        Ok(())
    }
    fn skip(&mut self, event: CameraEvent, ctx: &mut DeviceContext<'_>) -> Result<()> {
        let CameraEvent::Frame { camera, .. } = event else {
            return Ok(());
        };
        self.cameras.skip_frame(camera, ctx)?;
        if self.cameras.id(camera) == CameraId::Mvs0 {
            ctx.skip(&topics::MVS_MESH)?;
        }
        Ok(())
    }
}

/// The LTC reader: decodes the sync box's timecode audio and publishes every frame.
#[derive(Debug)]
pub struct LtcReader {
    start_ltc_ns: i64,
    end_ltc_ns: i64,
    host_clock: Option<LinearClock>,
}

impl LtcReader {
    /// The LTC reader of the session (it runs on a host with the robot PC's clock).
    pub fn new(doc: &SessionDocument, _worlds: &[World]) -> Self {
        Self {
            start_ltc_ns: doc.plan.ltc_start_ns(),
            end_ltc_ns: doc.end_ltc_ns,
            host_clock: doc.sequences.first().map(|s| s.robot_clock),
        }
    }
}

impl Device for LtcReader {
    type Event = ();

    fn kind(&self) -> DeviceKind {
        DeviceKind::LtcReader
    }

    fn schedule(&self) -> Result<Vec<(i64, ())>> {
        let mut events = Vec::new();
        let mut t = self.start_ltc_ns;
        while t < self.end_ltc_ns {
            events.push((t, ()));
            t += AUDIO_STEP_NS;
        }
        Ok(events)
    }

    fn ltc_host_clock(&self) -> Option<LinearClock> {
        self.host_clock
    }

    fn handle(&mut self, _event: (), ctx: &mut DeviceContext<'_>) -> Result<()> {
        for f in ctx.take_decoded() {
            let msg = Timecode {
                header: Header::new(f.host_time_ns, f.frame_id.clone()),
                hours: f.hours,
                minutes: f.minutes,
                seconds: f.seconds,
                frames: f.frames,
                rate: f.rate,
                drop_frame: f.drop_frame,
                color_frame: f.color_frame,
                user_bits: f.user_bits,
                host_time_ns: f.host_time_ns,
                sample_position: f.sample_position,
                sample_rate: f.sample_rate,
            };
            ctx.publish(
                &topics::LTC_TIMECODE,
                SampleTimes::device(f.host_time_ns).with_log_time(f.ltc_time_ns),
                &msg,
            )?;
        }
        Ok(())
    }
}
