//! The streams of a capture session: which device publishes which topic, its type, rate,
//! delivery policy on the bus and its size.

use flexrec_bus::{QosClass, TopicSpec};
use flexrec_schemas::mcap_io::Qos;
use flexrec_sim::CameraId;

/// The machines of the lab, one OS process each.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceKind {
    /// Robot PC: end-effector pose, wrench, contact at 120 Hz; two eye-in-hand D405 RGB-D at 30 Hz.
    RobotPc,
    /// Kinect PC: two hardware-synced Azure Kinect RGB-D at 30 Hz, on its own free-running clock.
    KinectPc,
    /// LTC reader: decodes the sync box's linear timecode audio.
    LtcReader,
    /// Volumetric capture system: LTC-locked cameras and ground-truth meshes.
    Mvs,
}

impl DeviceKind {
    /// All devices of a session.
    pub const ALL: [DeviceKind; 4] = [
        DeviceKind::RobotPc,
        DeviceKind::KinectPc,
        DeviceKind::LtcReader,
        DeviceKind::Mvs,
    ];

    /// The command-line name, e.g. `robot-pc`.
    pub fn as_str(self) -> &'static str {
        match self {
            DeviceKind::RobotPc => "robot-pc",
            DeviceKind::KinectPc => "kinect-pc",
            DeviceKind::LtcReader => "ltc-reader",
            DeviceKind::Mvs => "mvs",
        }
    }
}

impl std::fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a stream carries, which decides its bus policy and its size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamClass {
    /// Robot state: never dropped.
    Robot,
    /// Timecode: never dropped.
    Timecode,
    /// Camera calibration per frame: never dropped (small).
    CameraInfo,
    /// Ground-truth meshes: never dropped.
    Mesh,
    /// Raw colour images: bounded buffer, counted drops.
    RawImage,
    /// Depth images: bounded buffer, counted drops.
    Depth,
    /// JPEG images: bounded buffer, counted drops.
    Jpeg,
}

/// One stream of the session.
#[derive(Debug, Clone, PartialEq)]
pub struct Stream {
    /// ROS topic.
    pub topic: String,
    /// ROS 2 type, `pkg/msg/Type`.
    pub type_name: &'static str,
    /// The publishing device.
    pub device: DeviceKind,
    /// Its class.
    pub class: StreamClass,
    /// Nominal rate, Hz.
    pub rate_hz: f64,
    /// Largest payload, bytes.
    pub max_bytes: usize,
}

impl Stream {
    /// Whether the stream may drop samples (counted) when the writer falls behind.
    pub fn droppable(&self) -> bool {
        matches!(
            self.class,
            StreamClass::RawImage | StreamClass::Depth | StreamClass::Jpeg
        )
    }

    /// The bus topic of this stream.
    pub fn bus_topic(&self) -> Result<TopicSpec, flexrec_bus::BusError> {
        // Each publisher reserves about 2 * (depth + 2) + 2 slices of `max_bytes`: deep queues
        // for the small never-drop streams, shallow ones for the large.
        let qos = match self.class {
            StreamClass::RawImage | StreamClass::Depth | StreamClass::Jpeg => {
                QosClass::BestEffort { depth: 8 }
            }
            StreamClass::Robot | StreamClass::Timecode => QosClass::Reliable { depth: 512 },
            StreamClass::CameraInfo => QosClass::Reliable { depth: 64 },
            StreamClass::Mesh => QosClass::Reliable { depth: 16 },
        };
        Ok(TopicSpec::new(&self.topic, qos)?.initial_max_len(self.max_bytes))
    }

    /// [`Stream::bus_topic`] with every class reliable (the publisher waits while the queue is
    /// full, nothing is overwritten), queues as deep: for measuring lossless ingest, where a
    /// best-effort queue would let a fast publisher skip what the writer could not take.
    pub fn bus_topic_lossless(&self) -> Result<TopicSpec, flexrec_bus::BusError> {
        let depth = match self.bus_topic()?.qos() {
            QosClass::BestEffort { depth } | QosClass::Reliable { depth } => depth,
        };
        Ok(TopicSpec::new(&self.topic, QosClass::Reliable { depth })?
            .initial_max_len(self.max_bytes))
    }

    /// The QoS recorded in the file.
    pub fn mcap_qos(&self) -> Qos {
        if self.droppable() {
            Qos::BestEffort
        } else {
            Qos::Reliable
        }
    }
}

const CAMERA_INFO_BYTES: usize = 4096;

/// The topic prefix of a camera, e.g. `/kinect_0`.
pub fn camera_prefix(camera: CameraId) -> String {
    format!("/{}", camera.as_str())
}

/// The streams of a session, in a fixed order, given each camera's colour/depth sizes and rate.
pub fn session_streams(
    cameras: &[flexrec_sim::camera::Camera],
    mesh_rate_hz: f64,
    robot: bool,
) -> Vec<Stream> {
    let mut s = Vec::new();
    let mut push = |topic: String, type_name, device, class, rate_hz, max_bytes| {
        s.push(Stream {
            topic,
            type_name,
            device,
            class,
            rate_hz,
            max_bytes,
        });
    };
    if robot {
        for (topic, ty) in [
            ("/robot/ee_pose", "geometry_msgs/msg/PoseStamped"),
            ("/robot/wrench", "geometry_msgs/msg/WrenchStamped"),
            ("/robot/contact", "flexrec_msgs/msg/Contact"),
            ("/tf", "tf2_msgs/msg/TFMessage"),
        ] {
            push(
                topic.to_string(),
                ty,
                DeviceKind::RobotPc,
                StreamClass::Robot,
                120.0,
                4096,
            );
        }
    }
    push(
        "/ltc/timecode".to_string(),
        "flexrec_msgs/msg/Timecode",
        DeviceKind::LtcReader,
        StreamClass::Timecode,
        30.0,
        1024,
    );
    for cam in cameras {
        let p = camera_prefix(cam.id);
        let (w, h) = (cam.color.width as usize, cam.color.height as usize);
        let rate = cam.frame_rate_hz;
        if cam.id.is_kinect() {
            let dev = DeviceKind::KinectPc;
            push(
                format!("{p}/rgb/image_raw/compressed"),
                "sensor_msgs/msg/CompressedImage",
                dev,
                StreamClass::Jpeg,
                rate,
                w * h * 3 / 2 + 4096,
            );
            push(
                format!("{p}/rgb/camera_info"),
                "sensor_msgs/msg/CameraInfo",
                dev,
                StreamClass::CameraInfo,
                rate,
                CAMERA_INFO_BYTES,
            );
        } else if cam.id.is_d405() {
            let dev = DeviceKind::RobotPc;
            push(
                format!("{p}/color/image_raw"),
                "sensor_msgs/msg/Image",
                dev,
                StreamClass::RawImage,
                rate,
                w * h * 3 + 4096,
            );
            push(
                format!("{p}/color/camera_info"),
                "sensor_msgs/msg/CameraInfo",
                dev,
                StreamClass::CameraInfo,
                rate,
                CAMERA_INFO_BYTES,
            );
        } else {
            let dev = DeviceKind::Mvs;
            push(
                format!("{p}/image_raw/compressed"),
                "sensor_msgs/msg/CompressedImage",
                dev,
                StreamClass::Jpeg,
                rate,
                w * h * 3 / 2 + 4096,
            );
            push(
                format!("{p}/camera_info"),
                "sensor_msgs/msg/CameraInfo",
                dev,
                StreamClass::CameraInfo,
                rate,
                CAMERA_INFO_BYTES,
            );
        }
        if let Some(depth) = &cam.depth {
            let (dw, dh) = (
                depth.intrinsics.width as usize,
                depth.intrinsics.height as usize,
            );
            let dev = if cam.id.is_kinect() {
                DeviceKind::KinectPc
            } else {
                DeviceKind::RobotPc
            };
            let raw = if cam.id.is_kinect() {
                "image_raw"
            } else {
                "image_rect_raw"
            };
            push(
                format!("{p}/depth/{raw}"),
                "sensor_msgs/msg/Image",
                dev,
                StreamClass::Depth,
                rate,
                dw * dh * 2 + 4096,
            );
            push(
                format!("{p}/depth/camera_info"),
                "sensor_msgs/msg/CameraInfo",
                dev,
                StreamClass::CameraInfo,
                rate,
                CAMERA_INFO_BYTES,
            );
        }
    }
    push(
        "/mvs/mesh".to_string(),
        "flexrec_msgs/msg/TriangleMesh",
        DeviceKind::Mvs,
        StreamClass::Mesh,
        mesh_rate_hz,
        1 << 20,
    );
    s
}
