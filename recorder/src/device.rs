//! The device stand-ins: one loop per lab machine, publishing its streams onto the bus at the
//! simulated instants, paced to wall-clock time.

use crate::convert;
use crate::ltc_source::LtcSource;
use crate::plan::SessionPlan;
use crate::streams::{DeviceKind, Stream, session_streams};
use crate::{RecorderError, Result};
use flexrec_bus::{BusDomain, IoxPublisher, IoxTransport, Publisher, SampleTimes, Transport};
use flexrec_schemas::flexrec_msgs::{Contact, Timecode, TriangleMesh};
use flexrec_schemas::geometry_msgs::{PoseStamped, Wrench, WrenchStamped};
use flexrec_schemas::sensor_msgs::{CompressedImage, Image};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::{RosMessage, cdr};
use flexrec_sim::camera::{Camera, Intrinsics, default_rig};
use flexrec_sim::clock::StreamKind;
use flexrec_sim::render::{LabRenderer, RenderConfig};
use flexrec_sim::{CameraId, World};
use flexrec_sync::ClockMapping;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Pause after the writer subscribed and before exiting, so no sample is sent before the writer
/// attached or dropped before it drained.
const LINGER: Duration = Duration::from_millis(250);

/// Options of one device process.
#[derive(Debug, Clone)]
pub struct DeviceOptions {
    kind: DeviceKind,
    plan: SessionPlan,
    domain: String,
    wall_start_unix_ns: Option<i64>,
    realtime: bool,
    connect_timeout: Duration,
}

impl DeviceOptions {
    /// Device `kind` of the session `plan`, on bus domain `domain`.
    pub fn new(kind: DeviceKind, plan: SessionPlan, domain: impl Into<String>) -> Self {
        Self {
            kind,
            plan,
            domain: domain.into(),
            wall_start_unix_ns: None,
            realtime: true,
            connect_timeout: Duration::from_secs(60),
        }
    }
    /// Wall-clock instant (ns since the Unix epoch) that corresponds to the plan's LTC start, so
    /// all devices run in step. Default: when the device starts streaming.
    pub fn wall_start_unix_ns(mut self, ns: i64) -> Self {
        self.wall_start_unix_ns = Some(ns);
        self
    }
    /// Whether to pace the streams to wall-clock time (false: as fast as possible). Default: true.
    pub fn realtime(mut self, realtime: bool) -> Self {
        self.realtime = realtime;
        self
    }
    /// How long to wait for the writer to subscribe before streaming. Default: 60 s.
    pub fn connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = timeout;
        self
    }
}

/// What a device did.
#[derive(Debug, Clone, Default)]
pub struct DeviceReport {
    /// Samples published per topic.
    pub published: HashMap<String, u64>,
    /// Largest lag behind wall-clock pacing, seconds.
    pub max_lag_s: f64,
    /// Whether the run was stopped early.
    pub interrupted: bool,
}

/// The cameras, renderer and streams a device needs.
struct Rig {
    cameras: Vec<Camera>,
    renderer: LabRenderer,
}

/// Scales `intr` to `width` x `height` (principal point on pixel centres, distortion unchanged).
fn scaled(intr: &Intrinsics, width: Option<u32>, height: Option<u32>) -> Intrinsics {
    let (w, h) = (width.unwrap_or(intr.width), height.unwrap_or(intr.height));
    let (sx, sy) = (
        f64::from(w) / f64::from(intr.width),
        f64::from(h) / f64::from(intr.height),
    );
    Intrinsics {
        width: w,
        height: h,
        fx: intr.fx * sx,
        fy: intr.fy * sy,
        cx: (intr.cx + 0.5) * sx - 0.5,
        cy: (intr.cy + 0.5) * sy - 0.5,
        distortion: intr.distortion,
    }
}

/// Every k-th frame of the native schedule a camera publishes (1: every frame, unless the plan
/// sets the camera's rate).
fn frame_step(plan: &SessionPlan, world: &World, camera: &Camera) -> u64 {
    if plan
        .cameras
        .get(camera.id.as_str())
        .and_then(|s| s.rate_hz)
        .is_none()
    {
        return 1;
    }
    let native = f64::from(world.clocks().fps(camera.id));
    ((native / camera.frame_rate_hz).round() as u64).max(1)
}

/// Checks the `[cameras.<name>]` settings of `plan` against the rig; errors name the key.
pub fn check_camera_settings(plan: &SessionPlan) -> Result<()> {
    let worlds = plan.worlds()?;
    plan_rig(plan, &worlds).map(|_| ())
}

/// The rig of the session: the simulated lab's cameras with the plan's resolution and rate
/// settings applied.
pub fn plan_rig(plan: &SessionPlan, worlds: &[World]) -> Result<Vec<Camera>> {
    let mut cameras = default_rig(worlds[0].layout())?;
    for name in plan.cameras.keys() {
        if !cameras.iter().any(|c| c.id.as_str() == name) {
            let known: Vec<&str> = cameras.iter().map(|c| c.id.as_str()).collect();
            return Err(RecorderError::Config {
                field: format!("[cameras.{name}]"),
                reason: format!("no such camera (the rig has {})", known.join(", ")),
            });
        }
    }
    for cam in &mut cameras {
        let Some(set) = plan.cameras.get(cam.id.as_str()) else {
            continue;
        };
        let key = |k: &str| format!("[cameras.{}] {k}", cam.id.as_str());
        for (k, v) in [
            ("width", set.width),
            ("height", set.height),
            ("depth_width", set.depth_width),
            ("depth_height", set.depth_height),
        ] {
            if let Some(v) = v
                && !(16..=4096).contains(&v)
            {
                return Err(RecorderError::Config {
                    field: key(k),
                    reason: format!("{v} pixels: must be 16 to 4096"),
                });
            }
        }
        cam.color = scaled(&cam.color, set.width, set.height);
        if set.depth_width.is_some() || set.depth_height.is_some() {
            let Some(depth) = cam.depth.as_mut() else {
                return Err(RecorderError::Config {
                    field: key(if set.depth_width.is_some() {
                        "depth_width"
                    } else {
                        "depth_height"
                    }),
                    reason: "this camera has no depth stream".into(),
                });
            };
            depth.intrinsics = scaled(&depth.intrinsics, set.depth_width, set.depth_height);
        }
        let native = f64::from(worlds[0].clocks().fps(cam.id));
        if let Some(rate) = set.rate_hz {
            let k = (native / rate).round();
            if !(rate.is_finite() && rate > 0.0 && k >= 1.0 && (native / k - rate).abs() < 1e-6) {
                return Err(RecorderError::Config {
                    field: key("rate_hz"),
                    reason: format!(
                        "{rate} Hz: must be the camera's native {native} Hz divided by a whole number (e.g. {native}, {}, {})",
                        native / 2.0,
                        native / 3.0
                    ),
                });
            }
            cam.frame_rate_hz = native / k;
        }
        cam.validate()?;
    }
    Ok(cameras)
}

fn rig(plan: &SessionPlan, worlds: &[World]) -> Result<Rig> {
    let first = &worlds[0];
    let seed = plan.seed;
    let cameras = plan_rig(plan, worlds)?;
    let renderer = LabRenderer::new(
        cameras.clone(),
        first.layout(),
        first.template(),
        RenderConfig::builder().seed(seed).build()?,
    )?;
    Ok(Rig { cameras, renderer })
}

/// The streams of the session plan (all devices).
pub fn plan_streams(plan: &SessionPlan) -> Result<Vec<Stream>> {
    let worlds = plan.worlds()?;
    let cameras = plan_rig(plan, &worlds)?;
    Ok(streams_for(&worlds, &cameras))
}

fn streams_for(worlds: &[World], cameras: &[Camera]) -> Vec<Stream> {
    let mvs_rate = cameras
        .iter()
        .find(|c| c.id.is_mvs())
        .map(|c| c.frame_rate_hz)
        .unwrap_or(30.0);
    let robot = worlds.iter().any(|w| w.robot_sample_count() > 0);
    session_streams(cameras, mvs_rate, robot)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    /// An LTC audio buffer boundary (the LTC reader publishes decoded frames).
    Audio,
    /// Robot sample `index` of world `world`.
    Robot { world: usize, index: u64 },
    /// Camera frame `index` of world `world`.
    Frame {
        world: usize,
        camera: u8,
        index: u64,
    },
}

struct Publishers {
    by_topic: HashMap<String, IoxPublisher>,
    published: HashMap<String, u64>,
}

impl Publishers {
    fn publish<M: RosMessage>(&mut self, topic: &str, times: SampleTimes, msg: &M) -> Result<()> {
        let Some(publisher) = self.by_topic.get_mut(topic) else {
            return Err(RecorderError::Device {
                device: "bus".into(),
                reason: format!("no publisher for {topic}"),
            });
        };
        // Serialise straight into the loaned shared-memory sample.
        let len = cdr::encoded_len(msg)?;
        publisher.publish_with(len, times, |buf| {
            let mut cursor = std::io::Cursor::new(buf);
            // The length was measured just above, so the encoding fits.
            let _ = cdr::encode_into(msg, &mut cursor);
        })?;
        *self.published.entry(topic.to_string()).or_default() += 1;
        Ok(())
    }
}

fn unix_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Runs device `opts.kind` until its streams end or `stop` is set.
pub fn run_device(opts: &DeviceOptions, stop: &AtomicBool) -> Result<DeviceReport> {
    let worlds = opts.plan.worlds()?;
    let mut rig = rig(&opts.plan, &worlds)?;
    let streams: Vec<Stream> = streams_for(&worlds, &rig.cameras)
        .into_iter()
        .filter(|s| s.device == opts.kind)
        .collect();
    let domain = BusDomain::new(&opts.domain)?;
    let transport = IoxTransport::new(&domain, opts.kind.as_str())?;
    let mut publishers = Publishers {
        by_topic: HashMap::new(),
        published: HashMap::new(),
    };
    for s in &streams {
        publishers
            .by_topic
            .insert(s.topic.clone(), transport.publisher(&s.bus_topic()?)?);
    }
    // Wait for the writer before streaming, so nothing is sent into the void.
    let deadline = Instant::now() + opts.connect_timeout;
    while publishers.by_topic.values().any(|p| p.receivers() == 0) {
        if stop.load(Ordering::Relaxed) {
            return Ok(DeviceReport {
                interrupted: true,
                ..Default::default()
            });
        }
        if Instant::now() > deadline {
            return Err(RecorderError::Device {
                device: opts.kind.to_string(),
                reason: format!("no writer subscribed within {:?}", opts.connect_timeout),
            });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // The writer attaches to a new publisher on its next drain: give it that moment.
    std::thread::sleep(LINGER);

    let cameras: Vec<CameraId> = rig
        .cameras
        .iter()
        .map(|c| c.id)
        .filter(|id| match opts.kind {
            DeviceKind::RobotPc => id.is_d405(),
            DeviceKind::KinectPc => id.is_kinect(),
            DeviceKind::Mvs => id.is_mvs(),
            DeviceKind::LtcReader => false,
        })
        .collect();
    let mut events: Vec<(i64, Event)> = Vec::new();
    for (w, world) in worlds.iter().enumerate() {
        if opts.kind == DeviceKind::RobotPc {
            for index in 0..world.robot_sample_count() {
                events.push((
                    world.robot_sample(index)?.ltc_time_ns,
                    Event::Robot { world: w, index },
                ));
            }
        }
        for (c, cam) in cameras.iter().enumerate() {
            let step = rig
                .cameras
                .iter()
                .find(|r| r.id == *cam)
                .map(|r| frame_step(&opts.plan, world, r))
                .unwrap_or(1);
            for index in (0..world.frame_count(*cam)).step_by(step as usize) {
                let t = world.frame_timing(*cam, StreamKind::Color, index)?;
                events.push((
                    t.exposure_end_ltc_ns,
                    Event::Frame {
                        world: w,
                        camera: c as u8,
                        index,
                    },
                ));
            }
        }
    }
    let session_start = opts.plan.ltc_start_ns;
    let session_end = opts.plan.end_ltc_ns(&worlds);
    events.retain(|(t, _)| *t < session_end);
    if opts.kind == DeviceKind::LtcReader {
        let step = 10_000_000;
        let mut t = session_start;
        while t < session_end {
            events.push((t, Event::Audio));
            t += step;
        }
    }
    events.sort();

    // LTC-reading hosts (robot PC and LTC reader) decode the sync box's audio, with a second of
    // pre-roll so the clock mapping holds from the first sample on.
    let robot_clock = worlds[0].clocks().robot_clock;
    let mut ltc = match opts.kind {
        DeviceKind::RobotPc | DeviceKind::LtcReader => {
            let mut source =
                LtcSource::new(session_start - 2_000_000_000, robot_clock, opts.plan.seed)?;
            source.advance_to(session_start);
            Some(source)
        }
        _ => None,
    };

    let wall_start = opts.wall_start_unix_ns.unwrap_or_else(unix_now_ns);
    let mut report = DeviceReport::default();
    for (t, event) in events {
        if stop.load(Ordering::Relaxed) {
            report.interrupted = true;
            break;
        }
        if opts.realtime {
            let due = wall_start + (t - session_start);
            let now = unix_now_ns();
            if due > now {
                std::thread::sleep(Duration::from_nanos((due - now) as u64));
            } else {
                report.max_lag_s = report.max_lag_s.max((now - due) as f64 * 1e-9);
            }
        }
        let decoded = match ltc.as_mut() {
            Some(source) => source.advance_to(t),
            None => Vec::new(),
        };
        match event {
            Event::Audio => {
                for f in decoded {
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
                    publishers.publish(
                        "/ltc/timecode",
                        SampleTimes::device(f.host_time_ns).with_log_time(f.ltc_time_ns),
                        &msg,
                    )?;
                }
            }
            Event::Robot { world, index } => {
                let sample = worlds[world].robot_sample(index)?;
                let host = sample.robot_pc_time_ns;
                let mapping = ltc.as_ref().map(|s| s.mapping());
                let log = mapping.and_then(|m| m.to_ltc_ns(host)).unwrap_or(host);
                let times = SampleTimes::device(host).with_log_time(log);
                let pose = convert::pose(&sample.ee_pose);
                publishers.publish(
                    "/robot/ee_pose",
                    times,
                    &PoseStamped {
                        header: Header::new(log, "world"),
                        pose,
                    },
                )?;
                publishers.publish(
                    "/robot/wrench",
                    times,
                    &WrenchStamped {
                        header: Header::new(log, "world"),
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
                publishers.publish(
                    "/robot/contact",
                    times,
                    &Contact {
                        header: Header::new(log, "world"),
                        in_contact: sample.in_contact,
                        point: sample
                            .contact_point_world
                            .map(|p| convert::point(&p))
                            .unwrap_or_default(),
                        normal: convert::vector(&normal),
                        normal_force_n: if sample.in_contact { force } else { 0.0 },
                    },
                )?;
                publishers.publish(
                    "/tf",
                    times,
                    &TFMessage {
                        transforms: vec![convert::transform(log, "world", "ee", &sample.ee_pose)],
                    },
                )?;
            }
            Event::Frame {
                world,
                camera,
                index,
            } => {
                let cam = cameras[camera as usize];
                let timing = worlds[world].frame_timing(cam, StreamKind::Color, index)?;
                let state = worlds[world].state_at(timing.mid_exposure_ltc_ns);
                let prefix = crate::streams::camera_prefix(cam);
                let frame_name = format!("{}_color_optical", cam.as_str());
                let device_ns = timing.device_timestamp_ns;
                let (stamp, times) = match opts.kind {
                    DeviceKind::KinectPc => (device_ns, SampleTimes::device(device_ns)),
                    DeviceKind::Mvs => (
                        timing.mid_exposure_ltc_ns,
                        SampleTimes::device(device_ns).with_log_time(timing.mid_exposure_ltc_ns),
                    ),
                    _ => {
                        let log = ltc
                            .as_ref()
                            .and_then(|s| s.mapping().to_ltc_ns(device_ns))
                            .unwrap_or(device_ns);
                        (log, SampleTimes::device(device_ns).with_log_time(log))
                    }
                };
                let info = rig
                    .cameras
                    .iter()
                    .find(|c| c.id == cam)
                    .expect("camera of the rig")
                    .clone();
                let frame = rig.renderer.render_stream(
                    cam,
                    StreamKind::Color,
                    &state,
                    timing.exposure_start_ltc_ns,
                    timing.exposure_end_ltc_ns,
                )?;
                let color = frame.color.ok_or_else(|| RecorderError::Device {
                    device: opts.kind.to_string(),
                    reason: format!("{} rendered no colour", cam.as_str()),
                })?;
                let (w, h) = (color.intrinsics.width, color.intrinsics.height);
                match opts.kind {
                    DeviceKind::RobotPc => {
                        publishers.publish(
                            &format!("{prefix}/color/image_raw"),
                            times,
                            &Image {
                                header: Header::new(stamp, frame_name.clone()),
                                height: h,
                                width: w,
                                encoding: "rgb8".into(),
                                is_bigendian: 0,
                                step: w * 3,
                                data: color.rgb8.to_vec(),
                            },
                        )?;
                    }
                    _ => {
                        let mut jpeg = Vec::with_capacity(color.rgb8.len() / 8);
                        flexrec_sim::camera::encode_onboard_jpeg(color.rgb8, w, h, &mut jpeg)
                            .map_err(|e| RecorderError::Jpeg {
                                topic: prefix.clone(),
                                reason: e.to_string(),
                            })?;
                        let topic = if opts.kind == DeviceKind::KinectPc {
                            format!("{prefix}/rgb/image_raw/compressed")
                        } else {
                            format!("{prefix}/image_raw/compressed")
                        };
                        publishers.publish(
                            &topic,
                            times,
                            &CompressedImage {
                                header: Header::new(stamp, frame_name.clone()),
                                format: "jpeg".into(),
                                data: jpeg,
                            },
                        )?;
                    }
                }
                let info_topic = match opts.kind {
                    DeviceKind::KinectPc => format!("{prefix}/rgb/camera_info"),
                    DeviceKind::RobotPc => format!("{prefix}/color/camera_info"),
                    _ => format!("{prefix}/camera_info"),
                };
                publishers.publish(
                    &info_topic,
                    times,
                    &convert::camera_info(&info.color_camera_info(), stamp, &frame_name),
                )?;
                if let Some(depth_info) = info.depth_camera_info() {
                    // Depth has its own exposure (the Kinect's is delayed after colour) and stamp.
                    let dt = worlds[world].frame_timing(cam, StreamKind::Depth, index)?;
                    let depth_state = worlds[world].state_at(dt.mid_exposure_ltc_ns);
                    let (dstamp, dtimes) = match opts.kind {
                        DeviceKind::KinectPc => (
                            dt.device_timestamp_ns,
                            SampleTimes::device(dt.device_timestamp_ns),
                        ),
                        _ => {
                            let log = ltc
                                .as_ref()
                                .and_then(|s| s.mapping().to_ltc_ns(dt.device_timestamp_ns))
                                .unwrap_or(dt.device_timestamp_ns);
                            (
                                log,
                                SampleTimes::device(dt.device_timestamp_ns).with_log_time(log),
                            )
                        }
                    };
                    let frame = rig.renderer.render_stream(
                        cam,
                        StreamKind::Depth,
                        &depth_state,
                        dt.exposure_start_ltc_ns,
                        dt.exposure_end_ltc_ns,
                    )?;
                    let depth = frame.depth.ok_or_else(|| RecorderError::Device {
                        device: opts.kind.to_string(),
                        reason: format!("{} rendered no depth", cam.as_str()),
                    })?;
                    let depth_frame = format!("{}_depth_optical", cam.as_str());
                    let raw = if cam.is_kinect() {
                        "image_raw"
                    } else {
                        "image_rect_raw"
                    };
                    let (dw, dh) = (depth_info.width, depth_info.height);
                    let mut data = Vec::with_capacity(depth.depth_mm.len() * 2);
                    for d in depth.depth_mm {
                        data.extend_from_slice(&d.to_le_bytes());
                    }
                    publishers.publish(
                        &format!("{prefix}/depth/{raw}"),
                        dtimes,
                        &Image {
                            header: Header::new(dstamp, depth_frame.clone()),
                            height: dh,
                            width: dw,
                            encoding: "16UC1".into(),
                            is_bigendian: 0,
                            step: dw * 2,
                            data,
                        },
                    )?;
                    publishers.publish(
                        &format!("{prefix}/depth/camera_info"),
                        dtimes,
                        &convert::camera_info(&depth_info, dstamp, &depth_frame),
                    )?;
                }
                if cam == CameraId::Mvs0 {
                    let mesh = &state.object_mesh_world;
                    publishers.publish(
                        "/mvs/mesh",
                        times,
                        &TriangleMesh {
                            header: Header::new(timing.mid_exposure_ltc_ns, "world"),
                            vertices: mesh.vertices.iter().map(convert::point).collect(),
                            triangles: mesh.triangles.iter().flatten().copied().collect(),
                            vertex_colors: Vec::new(),
                        },
                    )?;
                }
            }
        }
    }
    // Samples live in this process's shared memory until the writer has taken them: stay until
    // it has drained (it wakes on every sample and drains at least every 50 ms).
    std::thread::sleep(LINGER * 4);
    report.published = publishers.published;
    Ok(report)
}
