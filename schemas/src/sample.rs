//! The sample file of `sample-logs/`: two seconds of every flexrec message type, generated
//! deterministically (same bytes on every run) from an analytic scene: a textured ball in front of
//! a wall, seen by one colour camera (JPEG), one depth camera and one RGB-D camera with a point
//! cloud, a robot end effector circling it, an LTC reader and the writer's stream status.

use crate::mcap_io::{Attachment, Compression, McapWriter, Qos, WriterOptions};
use crate::msgs::builtin_interfaces::Time;
use crate::msgs::flexrec_msgs::{
    Contact, LinkCounters, Scalars, StreamCounters, StreamStatus, Timecode, TriangleMesh,
};
use crate::msgs::geometry_msgs::{
    Point, PointStamped, Pose, PoseStamped, Quaternion, Transform, TransformStamped, Vector3,
    Wrench, WrenchStamped,
};
use crate::msgs::sensor_msgs::{
    CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest,
};
use crate::msgs::std_msgs::Header;
use crate::msgs::tf2_msgs::TFMessage;
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::io::{Seek, Write};

/// Session start of the sample: 2026-01-01T10:00:00Z, ns since the Unix epoch.
pub const SAMPLE_START_NS: u64 = 1_767_261_600_000_000_000;
/// Duration of the sample, ns.
pub const SAMPLE_DURATION_NS: u64 = 2_000_000_000;
const WIDTH: u32 = 320;
const HEIGHT: u32 = 240;
const FX: f64 = 260.0;
const BALL_CENTRE_Z_M: f64 = 0.6;
const BALL_RADIUS_M: f64 = 0.1;
const WALL_Z_M: f64 = 1.2;

/// Topics of the sample file and their rates, Hz (0 = once).
pub const SAMPLE_TOPICS: &[(&str, &str, f64)] = &[
    ("/tf_static", "tf2_msgs/msg/TFMessage", 0.0),
    ("/tf", "tf2_msgs/msg/TFMessage", 120.0),
    ("/robot/ee_pose", "geometry_msgs/msg/PoseStamped", 120.0),
    ("/robot/wrench", "geometry_msgs/msg/WrenchStamped", 120.0),
    ("/robot/contact", "flexrec_msgs/msg/Contact", 120.0),
    ("/robot/stick_tip", "geometry_msgs/msg/PointStamped", 120.0),
    ("/ltc/timecode", "flexrec_msgs/msg/Timecode", 30.0),
    (
        "/cam_color/image_raw/compressed",
        "sensor_msgs/msg/CompressedImage",
        10.0,
    ),
    ("/cam_color/camera_info", "sensor_msgs/msg/CameraInfo", 10.0),
    ("/cam_depth/image_raw", "sensor_msgs/msg/Image", 10.0),
    ("/cam_depth/camera_info", "sensor_msgs/msg/CameraInfo", 10.0),
    ("/cam_rgbd/color/image_raw", "sensor_msgs/msg/Image", 10.0),
    (
        "/cam_rgbd/depth/points",
        "sensor_msgs/msg/PointCloud2",
        10.0,
    ),
    ("/object/mesh", "flexrec_msgs/msg/TriangleMesh", 10.0),
    (
        "/plugins/stiffness/scalars",
        "flexrec_msgs/msg/Scalars",
        10.0,
    ),
    (
        "/flexrec/stream_status",
        "flexrec_msgs/msg/StreamStatus",
        1.0,
    ),
];

/// The sample's sensor noise: SplitMix64 (uniform in [-1, 1) via `next_symmetric`).
type Noise = flexrec_base::SplitMix64;

fn header(t_ns: u64, frame: &str) -> Header {
    Header::new(t_ns as i64, frame)
}

fn quat_z(angle: f64) -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: (angle / 2.0).sin(),
        w: (angle / 2.0).cos(),
    }
}

fn camera_info(t_ns: u64, frame: &str) -> CameraInfo {
    let (cx, cy) = (WIDTH as f64 / 2.0 - 0.5, HEIGHT as f64 / 2.0 - 0.5);
    CameraInfo {
        header: header(t_ns, frame),
        height: HEIGHT,
        width: WIDTH,
        distortion_model: "plumb_bob".to_string(),
        d: vec![0.0; 5],
        k: [FX, 0.0, cx, 0.0, FX, cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [FX, 0.0, cx, 0.0, 0.0, FX, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}

/// Ray-casts the analytic scene for pixel (u, v): depth (m) and rgb colour.
fn shade(u: u32, v: u32, phase: f64, noise: &mut Noise) -> (f64, [u8; 3]) {
    let (cx, cy) = (WIDTH as f64 / 2.0 - 0.5, HEIGHT as f64 / 2.0 - 0.5);
    let dir = [(u as f64 - cx) / FX, (v as f64 - cy) / FX, 1.0];
    let norm = (dir[0] * dir[0] + dir[1] * dir[1] + 1.0).sqrt();
    let d = [dir[0] / norm, dir[1] / norm, dir[2] / norm];
    // Ray-sphere intersection, centre (0, 0, BALL_CENTRE_Z_M).
    let b = d[2] * BALL_CENTRE_Z_M;
    let disc = b * b - (BALL_CENTRE_Z_M * BALL_CENTRE_Z_M - BALL_RADIUS_M * BALL_RADIUS_M);
    let grain = noise.next_symmetric() * 6.0;
    if disc >= 0.0 {
        let t = b - disc.sqrt();
        let p = [d[0] * t, d[1] * t, d[2] * t];
        let n = [
            p[0] / BALL_RADIUS_M,
            p[1] / BALL_RADIUS_M,
            (p[2] - BALL_CENTRE_Z_M) / BALL_RADIUS_M,
        ];
        let light = (0.3 + 0.7 * (-n[0] * 0.4 - n[1] * 0.5 - n[2] * 0.77).max(0.0)).min(1.0);
        let stripes = ((n[0].atan2(n[2]) * 4.0 + phase).sin() > 0.0) as u8 as f64;
        let base = [200.0 - 80.0 * stripes, 60.0 + 120.0 * stripes, 40.0];
        let rgb = base.map(|c| (c * light + grain).clamp(0.0, 255.0) as u8);
        (p[2], rgb)
    } else {
        let t = WALL_Z_M / d[2];
        let (x, y) = (d[0] * t, d[1] * t);
        let checker = (((x * 10.0).floor() + (y * 10.0).floor()) as i64).rem_euclid(2) as f64;
        let c = 90.0 + 50.0 * checker + grain;
        (WALL_Z_M, [c as u8, (c * 0.95) as u8, (c * 0.85) as u8])
    }
}

struct Frame {
    rgb: Vec<u8>,
    depth_mm: Vec<u16>,
}

fn render(frame_index: u64, noise: &mut Noise) -> Frame {
    let phase = frame_index as f64 * 0.2;
    let mut rgb = Vec::with_capacity((WIDTH * HEIGHT * 3) as usize);
    let mut depth_mm = Vec::with_capacity((WIDTH * HEIGHT) as usize);
    for v in 0..HEIGHT {
        for u in 0..WIDTH {
            let (z, c) = shade(u, v, phase, noise);
            rgb.extend_from_slice(&c);
            let z_noisy = z + noise.next_symmetric() * 0.0005 * z * z;
            depth_mm.push((z_noisy * 1000.0).round() as u16);
        }
    }
    Frame { rgb, depth_mm }
}

fn ball_mesh(t_ns: u64) -> TriangleMesh {
    // A UV sphere, 12 rings x 24 segments, squashed a little over time.
    let (rings, segments) = (12u32, 24u32);
    let squash = 1.0 - 0.05 * ((t_ns as f64 * 1e-9) * std::f64::consts::PI).sin().abs();
    let mut vertices = vec![Point {
        x: 0.0,
        y: 0.0,
        z: BALL_RADIUS_M * squash,
    }];
    for r in 1..rings {
        let theta = std::f64::consts::PI * r as f64 / rings as f64;
        for s in 0..segments {
            let phi = 2.0 * std::f64::consts::PI * s as f64 / segments as f64;
            vertices.push(Point {
                x: BALL_RADIUS_M * theta.sin() * phi.cos(),
                y: BALL_RADIUS_M * theta.sin() * phi.sin(),
                z: BALL_RADIUS_M * squash * theta.cos(),
            });
        }
    }
    vertices.push(Point {
        x: 0.0,
        y: 0.0,
        z: -BALL_RADIUS_M * squash,
    });
    let south = vertices.len() as u32 - 1;
    let ring = |r: u32, s: u32| 1 + (r - 1) * segments + (s % segments);
    let mut triangles = Vec::new();
    for s in 0..segments {
        triangles.extend_from_slice(&[0, ring(1, s), ring(1, s + 1)]);
        triangles.extend_from_slice(&[south, ring(rings - 1, s + 1), ring(rings - 1, s)]);
    }
    for r in 1..rings - 1 {
        for s in 0..segments {
            let (a, b, c, d) = (
                ring(r, s),
                ring(r, s + 1),
                ring(r + 1, s),
                ring(r + 1, s + 1),
            );
            triangles.extend_from_slice(&[a, c, b, b, c, d]);
        }
    }
    let vertex_colors = vertices
        .iter()
        .flat_map(|p| [200u8, (128.0 + p.z * 500.0) as u8, 40])
        .collect();
    TriangleMesh {
        header: header(t_ns, "world"),
        vertices,
        triangles,
        vertex_colors,
    }
}

fn point_cloud(t_ns: u64, frame: &Frame) -> PointCloud2 {
    let (cx, cy) = (WIDTH as f64 / 2.0 - 0.5, HEIGHT as f64 / 2.0 - 0.5);
    let mut data = Vec::new();
    let mut count = 0u32;
    for v in (0..HEIGHT).step_by(2) {
        for u in (0..WIDTH).step_by(2) {
            let i = (v * WIDTH + u) as usize;
            let z = frame.depth_mm[i] as f64 / 1000.0;
            if z >= WALL_Z_M - 0.01 {
                continue;
            }
            let (x, y) = ((u as f64 - cx) / FX * z, (v as f64 - cy) / FX * z);
            for c in [x as f32, y as f32, z as f32] {
                data.extend_from_slice(&c.to_le_bytes());
            }
            let rgb = &frame.rgb[i * 3..i * 3 + 3];
            let packed = u32::from(rgb[0]) << 16 | u32::from(rgb[1]) << 8 | u32::from(rgb[2]);
            data.extend_from_slice(&packed.to_le_bytes());
            count += 1;
        }
    }
    let field = |name: &str, offset, datatype| PointField {
        name: name.to_string(),
        offset,
        datatype,
        count: 1,
    };
    PointCloud2 {
        header: header(t_ns, "cam_rgbd_optical"),
        height: 1,
        width: count,
        fields: vec![
            field("x", 0, PointField::FLOAT32),
            field("y", 4, PointField::FLOAT32),
            field("z", 8, PointField::FLOAT32),
            field("rgb", 12, PointField::UINT32),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: 16 * count,
        data,
        is_dense: true,
    }
}

fn transform(
    parent: &str,
    child: &str,
    t_ns: u64,
    xyz: [f64; 3],
    rotation: Quaternion,
) -> TransformStamped {
    TransformStamped {
        header: header(t_ns, parent),
        child_frame_id: child.to_string(),
        transform: Transform {
            translation: Vector3 {
                x: xyz[0],
                y: xyz[1],
                z: xyz[2],
            },
            rotation,
        },
    }
}

/// Optical frame looking along world +x from the origin's -x side: z forward = world +x.
fn optical_rotation() -> Quaternion {
    // Rotation taking optical axes (x right, y down, z forward) to world (x forward, y left, z up).
    Quaternion {
        x: -0.5,
        y: 0.5,
        z: -0.5,
        w: 0.5,
    }
}

/// Writes the sample session into `writer`.
pub fn write_sample<W: Write + Seek>(writer: W) -> Result<W> {
    write_sample_tapped(writer, None)
}

/// Writes the sample session into `writer`, handing every message to `tap` when given.
pub fn write_sample_tapped<W: Write + Seek>(
    writer: W,
    tap: Option<crate::mcap_io::Tap>,
) -> Result<W> {
    let mut mcap = McapWriter::new(
        writer,
        "<sample>",
        WriterOptions::new()
            .compression(Compression::Zstd)
            .compression_level(3)
            .chunk_size(1 << 20)
            .library("flexrec sample-log"),
    )?;
    if let Some(tap) = tap {
        mcap.set_tap(tap);
    }
    let tf_static = mcap.add_topic::<TFMessage>("/tf_static", Qos::Latched)?;
    let tf = mcap.add_topic::<TFMessage>("/tf", Qos::Reliable)?;
    let ee_pose = mcap.add_topic::<PoseStamped>("/robot/ee_pose", Qos::Reliable)?;
    let wrench = mcap.add_topic::<WrenchStamped>("/robot/wrench", Qos::Reliable)?;
    let contact = mcap.add_topic::<Contact>("/robot/contact", Qos::Reliable)?;
    let stick_tip = mcap.add_topic::<PointStamped>("/robot/stick_tip", Qos::Reliable)?;
    let timecode = mcap.add_topic::<Timecode>("/ltc/timecode", Qos::Reliable)?;
    let color_jpeg =
        mcap.add_topic::<CompressedImage>("/cam_color/image_raw/compressed", Qos::BestEffort)?;
    let color_info = mcap.add_topic::<CameraInfo>("/cam_color/camera_info", Qos::Reliable)?;
    let depth = mcap.add_topic::<Image>("/cam_depth/image_raw", Qos::BestEffort)?;
    let depth_info = mcap.add_topic::<CameraInfo>("/cam_depth/camera_info", Qos::Reliable)?;
    let rgbd_color = mcap.add_topic::<Image>("/cam_rgbd/color/image_raw", Qos::BestEffort)?;
    let rgbd_points = mcap.add_topic::<PointCloud2>("/cam_rgbd/depth/points", Qos::BestEffort)?;
    let mesh = mcap.add_topic::<TriangleMesh>("/object/mesh", Qos::Reliable)?;
    let scalars = mcap.add_topic::<Scalars>("/plugins/stiffness/scalars", Qos::Reliable)?;
    let status = mcap.add_topic::<StreamStatus>("/flexrec/stream_status", Qos::Reliable)?;

    let mut session = BTreeMap::new();
    for (k, v) in [
        ("object", "sample_ball"),
        ("protocol", "poke"),
        ("sequence", "0"),
        ("config_hash", "sample"),
        (
            "software_version",
            concat!("flexrec ", env!("CARGO_PKG_VERSION")),
        ),
        ("ltc_fps", "30"),
    ] {
        session.insert(k.to_string(), v.to_string());
    }
    mcap.add_metadata(crate::mcap_io::SESSION_METADATA, &session)?;
    let calibration = serde_json::json!({
        "cameras": {
            "cam_color": {"width": WIDTH, "height": HEIGHT, "fx": FX, "fy": FX},
            "cam_depth": {"width": WIDTH, "height": HEIGHT, "fx": FX, "fy": FX},
            "cam_rgbd": {"width": WIDTH, "height": HEIGHT, "fx": FX, "fy": FX},
        }
    });
    mcap.attach(&Attachment {
        name: "calibration.json".to_string(),
        media_type: "application/json".to_string(),
        log_time_ns: SAMPLE_START_NS,
        create_time_ns: SAMPLE_START_NS,
        data: serde_json::to_vec_pretty(&calibration).expect("a JSON value serializes"),
    })?;

    let t0 = SAMPLE_START_NS;
    let optical = optical_rotation();
    mcap.write(
        &tf_static,
        t0,
        t0,
        &TFMessage {
            transforms: vec![
                transform("world", "cam_color_optical", t0, [-0.6, 0.0, 0.0], optical),
                transform("world", "cam_depth_optical", t0, [-0.6, 0.0, 0.0], optical),
                transform("world", "cam_rgbd_optical", t0, [-0.6, 0.0, 0.0], optical),
            ],
        },
    )?;

    let mut noise = Noise::new(0x5EED_F1E7);
    let robot_period = 1_000_000_000 / 120;
    let n_robot = SAMPLE_DURATION_NS / robot_period;
    let camera_period = 100_000_000;
    let ltc_period = 1_000_000_000 / 30;
    let mut events: Vec<(u64, u8, u64)> = Vec::new();
    events.extend((0..n_robot).map(|i| (t0 + i * robot_period, 0, i)));
    events.extend((0..SAMPLE_DURATION_NS / ltc_period).map(|i| (t0 + i * ltc_period, 1, i)));
    events.extend((0..SAMPLE_DURATION_NS / camera_period).map(|i| (t0 + i * camera_period, 2, i)));
    events.extend((0..2).map(|i| (t0 + (i + 1) * 999_000_000, 3, i)));
    events.sort();
    for (t, kind, i) in events {
        // Device clock of the sample: 3.2 s ahead of the session timebase.
        let device = t + 3_200_000_000;
        match kind {
            0 => {
                let angle = i as f64 * 0.01;
                let pos = [0.15 * angle.cos(), 0.15 * angle.sin(), 0.0];
                let pose = Pose {
                    position: Point {
                        x: pos[0],
                        y: pos[1],
                        z: pos[2],
                    },
                    orientation: quat_z(angle + std::f64::consts::PI),
                };
                mcap.write(
                    &ee_pose,
                    t,
                    device,
                    &PoseStamped {
                        header: header(t, "world"),
                        pose,
                    },
                )?;
                mcap.write(
                    &tf,
                    t,
                    device,
                    &TFMessage {
                        transforms: vec![transform("world", "ee", t, pos, pose.orientation)],
                    },
                )?;
                let push = (0.1 + 0.05 * noise.next_symmetric()).max(0.0);
                let force_n = 523.0 * push * 0.01;
                mcap.write(
                    &wrench,
                    t,
                    device,
                    &WrenchStamped {
                        header: header(t, "ee"),
                        wrench: Wrench {
                            force: Vector3 {
                                x: 0.0,
                                y: 0.0,
                                z: force_n,
                            },
                            torque: Vector3 {
                                x: crate::lab::STICK_LENGTH_M * force_n * 0.01,
                                y: 0.0,
                                z: 0.0,
                            },
                        },
                    },
                )?;
                let surface = Point {
                    x: pos[0] * 0.66,
                    y: pos[1] * 0.66,
                    z: 0.0,
                };
                let len = (pos[0] * pos[0] + pos[1] * pos[1]).sqrt();
                mcap.write(
                    &contact,
                    t,
                    device,
                    &Contact {
                        header: header(t, "world"),
                        in_contact: i % 120 < 60,
                        point: surface,
                        normal: Vector3 {
                            x: pos[0] / len,
                            y: pos[1] / len,
                            z: 0.0,
                        },
                        normal_force_n: force_n,
                    },
                )?;
                mcap.write(
                    &stick_tip,
                    t,
                    device,
                    &PointStamped {
                        header: header(t, "world"),
                        point: surface,
                    },
                )?;
            }
            1 => {
                let frame_of_day = (t / ltc_period) % (24 * 3600 * 30);
                let secs = frame_of_day / 30;
                let host = device - 1_500_000;
                mcap.write(
                    &timecode,
                    t,
                    host,
                    &Timecode {
                        header: Header {
                            stamp: Time::from_ns(host as i64),
                            frame_id: "ltc".to_string(),
                        },
                        hours: (secs / 3600) as u8,
                        minutes: (secs / 60 % 60) as u8,
                        seconds: (secs % 60) as u8,
                        frames: (frame_of_day % 30) as u8,
                        rate: 30.0,
                        drop_frame: false,
                        color_frame: false,
                        user_bits: 0x1234_5678,
                        host_time_ns: host as i64,
                        sample_position: i as f64 * 1600.0 + 0.25,
                        sample_rate: 48_000,
                    },
                )?;
            }
            2 => {
                let frame = render(i, &mut noise);
                let mut jpeg = Vec::new();
                jpeg_encoder::Encoder::new(&mut jpeg, 85)
                    .encode(
                        &frame.rgb,
                        WIDTH as u16,
                        HEIGHT as u16,
                        jpeg_encoder::ColorType::Rgb,
                    )
                    .map_err(|e| Error::Jpeg(e.to_string()))?;
                mcap.write(
                    &color_jpeg,
                    t,
                    device,
                    &CompressedImage {
                        header: header(t, "cam_color_optical"),
                        format: "jpeg".to_string(),
                        data: jpeg,
                    },
                )?;
                mcap.write(&color_info, t, device, &camera_info(t, "cam_color_optical"))?;
                let depth_bytes = frame
                    .depth_mm
                    .iter()
                    .flat_map(|d| d.to_le_bytes())
                    .collect();
                mcap.write(
                    &depth,
                    t,
                    device,
                    &Image {
                        header: header(t, "cam_depth_optical"),
                        height: HEIGHT,
                        width: WIDTH,
                        encoding: "16UC1".to_string(),
                        is_bigendian: 0,
                        step: WIDTH * 2,
                        data: depth_bytes,
                    },
                )?;
                mcap.write(&depth_info, t, device, &camera_info(t, "cam_depth_optical"))?;
                mcap.write(
                    &rgbd_color,
                    t,
                    device,
                    &Image {
                        header: header(t, "cam_rgbd_optical"),
                        height: HEIGHT,
                        width: WIDTH,
                        encoding: "rgb8".to_string(),
                        is_bigendian: 0,
                        step: WIDTH * 3,
                        data: frame.rgb.clone(),
                    },
                )?;
                mcap.write(&rgbd_points, t, device, &point_cloud(t, &frame))?;
                mcap.write(&mesh, t, device, &ball_mesh(t - t0))?;
                // What the stiffness plugin writes: the ball pressed 1 mm further each frame.
                let indentation_m = 0.001 * i as f64;
                mcap.write(
                    &scalars,
                    t,
                    t,
                    &Scalars {
                        header: header(t, "stiffness"),
                        names: ["indentation_m", "force_n", "stiffness_n_per_m"]
                            .map(String::from)
                            .to_vec(),
                        values: vec![indentation_m, 523.0 * indentation_m, 523.0],
                    },
                )?;
            }
            _ => {
                let streams = SAMPLE_TOPICS
                    .iter()
                    .filter(|(_, _, hz)| *hz > 0.0)
                    .map(|(topic, _, hz)| {
                        let n = ((i + 1) as f64 * hz) as u64;
                        StreamCounters {
                            topic: topic.to_string(),
                            published: n,
                            received: n,
                            sequence_gaps: 0,
                            transport_dropped: 0,
                            writer_dropped: 0,
                            queue_depth: 0,
                            alive: true,
                        }
                    })
                    .collect();
                mcap.write(
                    &status,
                    t,
                    t,
                    &StreamStatus {
                        header: header(t, "flexrec"),
                        streams,
                        // What a session across hosts adds: the Kinect PC's link.
                        links: vec![LinkCounters {
                            host: "kinect-pc".into(),
                            samples: (i + 1) * 120,
                            bytes: (i + 1) * 48_000_000,
                            latency_p50_ms: 1.5,
                            latency_p99_ms: 9.2,
                            malformed: 0,
                            unknown_topic: 0,
                            duplicates: 0,
                            outage_start: Vec::new(),
                            outage_duration_s: Vec::new(),
                            silent_s: 0.0,
                        }],
                    },
                )?;
            }
        }
    }
    mcap.finish()
}
