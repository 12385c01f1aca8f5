//! The topic catalogue: every topic a flexrec session records, typed by its message, with the
//! class that decides its delivery policy and chunk compression.
//!
//! Devices publish on these definitions, the writer's stream table is built from them, and
//! replay, the aligner and the dataset export find their inputs by them, so a topic name or a
//! message type is written in one place.
//!
//! ```
//! use flexrec_schemas::lab::CameraId;
//! use flexrec_schemas::topics::{self, ColorTopic};
//!
//! assert_eq!(topics::robot::WRENCH.name(), "/robot/wrench");
//! assert_eq!(topics::robot::WRENCH.type_name(), "geometry_msgs/msg/WrenchStamped");
//! let kinect = topics::camera(CameraId::Kinect0);
//! assert!(matches!(kinect.color, ColorTopic::Jpeg(_)));
//! assert_eq!(kinect.color.name(), "/kinect_0/rgb/image_raw/compressed");
//! assert_eq!(kinect.depth.as_ref().map(|t| t.name()), Some("/kinect_0/depth/image_raw"));
//! ```

use crate::RosMessage;
use crate::flexrec_msgs::{Contact, Scalars, StreamStatus, Timecode, TriangleMesh};
use crate::geometry_msgs::{PoseStamped, WrenchStamped};
use crate::lab::{CameraId, CameraKind, DeviceKind};
use crate::mcap_io::Qos;
use crate::sensor_msgs::{CameraInfo, CompressedImage, Image};
use crate::tf2_msgs::TFMessage;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::marker::PhantomData;

/// What a stream carries, which decides its delivery policy on the bus, its QoS in the file and
/// its chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StreamClass {
    /// Robot state and its transforms: never dropped.
    Robot,
    /// Timecode: never dropped.
    Timecode,
    /// Camera calibration per frame: never dropped (small).
    CameraInfo,
    /// Ground-truth and predicted meshes: never dropped.
    Mesh,
    /// Raw colour images: bounded buffer, counted drops.
    RawImage,
    /// Depth images: bounded buffer, counted drops.
    Depth,
    /// JPEG images: bounded buffer, counted drops.
    Jpeg,
    /// What flexrec writes about the recording itself (stream status, static transforms,
    /// alignment residuals, plugin scalars): never dropped.
    Meta,
}

impl StreamClass {
    /// Whether the stream may drop samples (counted) when the writer falls behind: the camera
    /// images, whose sensor loops must never stall.
    pub fn droppable(self) -> bool {
        matches!(
            self,
            StreamClass::RawImage | StreamClass::Depth | StreamClass::Jpeg
        )
    }

    /// The receiver queue depth of the stream's bus topic, in samples: deep for the small
    /// never-drop streams, shallow for the large. Devices, `flexrec record` and `flexrec play`
    /// all size their bus topics from this (with [`StreamClass::droppable`] as the overflow
    /// policy), so their services agree whichever process creates them. Each publisher reserves
    /// about `2 * (depth + 2) + 2` samples of the stream's largest payload.
    pub fn bus_queue_depth(self) -> usize {
        match self {
            StreamClass::RawImage | StreamClass::Depth | StreamClass::Jpeg => 8,
            StreamClass::Robot | StreamClass::Timecode | StreamClass::Meta => 512,
            StreamClass::CameraInfo => 64,
            StreamClass::Mesh => 16,
        }
    }

    /// The QoS the stream is recorded with.
    pub fn qos(self) -> Qos {
        if self.droppable() {
            Qos::BestEffort
        } else {
            Qos::Reliable
        }
    }
}

/// Samples a latched topic's publisher keeps for receivers that subscribe later (ROS 2
/// transient local with history depth 1, as `tf2_ros`'s static broadcaster offers
/// `/tf_static`): the newest message holds the whole state.
pub const LATCHED_HISTORY: usize = 1;

/// A topic carrying messages of type `M`.
#[derive(Debug)]
pub struct TopicDef<M> {
    name: Cow<'static, str>,
    class: StreamClass,
    latched_history: usize,
    _type: PhantomData<fn(M)>,
}

impl<M> Clone for TopicDef<M> {
    fn clone(&self) -> Self {
        Self {
            name: self.name.clone(),
            class: self.class,
            latched_history: self.latched_history,
            _type: PhantomData,
        }
    }
}

impl<M> PartialEq for TopicDef<M> {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
            && self.class == other.class
            && self.latched_history == other.latched_history
    }
}

impl<M: RosMessage> TopicDef<M> {
    /// A topic with a fixed name.
    pub const fn fixed(name: &'static str, class: StreamClass) -> Self {
        Self {
            name: Cow::Borrowed(name),
            class,
            latched_history: 0,
            _type: PhantomData,
        }
    }

    /// A latched topic with a fixed name: state published once or rarely, which a receiver
    /// that subscribes later still gets ([`LATCHED_HISTORY`] samples; ROS 2 durability
    /// transient local). Recorded with [`Qos::Latched`].
    pub const fn latched(name: &'static str, class: StreamClass) -> Self {
        Self {
            name: Cow::Borrowed(name),
            class,
            latched_history: LATCHED_HISTORY,
            _type: PhantomData,
        }
    }

    /// A topic whose name is built at run time (per camera, per plugin).
    pub fn named(name: String, class: StreamClass) -> Self {
        Self {
            name: Cow::Owned(name),
            class,
            latched_history: 0,
            _type: PhantomData,
        }
    }

    /// The ROS topic name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The ROS 2 type, `pkg/msg/Type`.
    pub fn type_name(&self) -> &'static str {
        M::TYPE_NAME
    }

    /// The stream class.
    pub fn class(&self) -> StreamClass {
        self.class
    }

    /// Samples its publishers keep for receivers that subscribe later: 0 for a volatile
    /// topic, [`LATCHED_HISTORY`] for a [latched](TopicDef::latched) one.
    pub fn latched_history(&self) -> usize {
        self.latched_history
    }

    /// The QoS the topic is recorded with: [`Qos::Latched`] for a latched topic, else its
    /// class's.
    pub fn qos(&self) -> Qos {
        self.info().qos()
    }

    /// The untyped description (for tables of mixed types).
    pub fn info(&self) -> TopicInfo {
        TopicInfo {
            name: self.name.to_string(),
            type_name: M::TYPE_NAME.to_string(),
            class: self.class,
            latched_history: self.latched_history,
        }
    }
}

/// A catalogue topic without its type parameter: name, ROS 2 type and class.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TopicInfo {
    /// ROS topic.
    pub name: String,
    /// ROS 2 type, `pkg/msg/Type`.
    pub type_name: String,
    /// Its class.
    pub class: StreamClass,
    /// Samples its publishers keep for receivers that subscribe later (0: volatile).
    #[serde(default)]
    pub latched_history: usize,
}

impl TopicInfo {
    /// The QoS the topic is recorded with: [`Qos::Latched`] for a latched topic, else its
    /// class's.
    pub fn qos(&self) -> Qos {
        if self.latched_history > 0 {
            Qos::Latched
        } else {
            self.class.qos()
        }
    }
}

/// The robot PC's own streams (120 Hz).
pub mod robot {
    use super::*;
    /// End-effector pose in the world.
    pub const EE_POSE: TopicDef<PoseStamped> =
        TopicDef::fixed("/robot/ee_pose", StreamClass::Robot);
    /// Measured force and torque at the flange, in the world frame.
    pub const WRENCH: TopicDef<WrenchStamped> =
        TopicDef::fixed("/robot/wrench", StreamClass::Robot);
    /// Contact state, point, normal and normal force.
    pub const CONTACT: TopicDef<Contact> = TopicDef::fixed("/robot/contact", StreamClass::Robot);
    /// The `world -> ee` transform.
    pub const TF: TopicDef<TFMessage> = TopicDef::fixed("/tf", StreamClass::Robot);
}

/// The LTC reader's decoded timecode (30 Hz).
pub const LTC_TIMECODE: TopicDef<Timecode> =
    TopicDef::fixed("/ltc/timecode", StreamClass::Timecode);
/// The capture system's ground-truth mesh of the object (per capture-system frame).
pub const MVS_MESH: TopicDef<TriangleMesh> = TopicDef::fixed("/mvs/mesh", StreamClass::Mesh);
/// Static transforms of the rig, latched: published once, and a receiver that subscribes later
/// still gets them.
pub const TF_STATIC: TopicDef<TFMessage> = TopicDef::latched("/tf_static", StreamClass::Meta);
/// The writer's per-stream counters, once a second.
pub const STREAM_STATUS: TopicDef<StreamStatus> =
    TopicDef::fixed("/flexrec/stream_status", StreamClass::Meta);
/// `flexrec align`'s per-frame residuals: one `Scalars` per fitted Kinect colour frame
/// (`header.frame_id` the camera; `residual_ms`, `allowed_lo_ms`, `allowed_hi_ms`, `inlier`,
/// `blended`), at the frame's LTC instant.
pub const ALIGNMENT_RESIDUALS: TopicDef<Scalars> =
    TopicDef::fixed("/flexrec/alignment/residuals", StreamClass::Meta);

/// The colour stream of a camera: raw on the D405, JPEG from the Kinect and capture-system
/// on-board encoders.
#[derive(Debug, Clone, PartialEq)]
pub enum ColorTopic {
    /// `sensor_msgs/Image`, rgb8.
    Raw(TopicDef<Image>),
    /// `sensor_msgs/CompressedImage`, JPEG.
    Jpeg(TopicDef<CompressedImage>),
}

impl ColorTopic {
    /// The topic name.
    pub fn name(&self) -> &str {
        match self {
            ColorTopic::Raw(t) => t.name(),
            ColorTopic::Jpeg(t) => t.name(),
        }
    }
    /// The untyped description.
    pub fn info(&self) -> TopicInfo {
        match self {
            ColorTopic::Raw(t) => t.info(),
            ColorTopic::Jpeg(t) => t.info(),
        }
    }
}

/// The topics of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraTopics {
    /// The camera.
    pub camera: CameraId,
    /// Colour images.
    pub color: ColorTopic,
    /// Colour calibration, one per colour image.
    pub color_info: TopicDef<CameraInfo>,
    /// Depth images (`16UC1`, mm), for cameras with depth.
    pub depth: Option<TopicDef<Image>>,
    /// Depth calibration, one per depth image.
    pub depth_info: Option<TopicDef<CameraInfo>>,
}

impl CameraTopics {
    /// Every topic of the camera, colour first.
    pub fn all(&self) -> Vec<TopicInfo> {
        let mut v = vec![self.color.info(), self.color_info.info()];
        if let Some(d) = &self.depth {
            v.push(d.info());
        }
        if let Some(d) = &self.depth_info {
            v.push(d.info());
        }
        v
    }
}

/// The topics of `camera`, named as the real drivers name them (Azure Kinect ROS driver,
/// RealSense ROS wrapper, the capture system's exporter).
pub fn camera(camera: CameraId) -> CameraTopics {
    let p = camera.as_str();
    let info = |suffix: &str| TopicDef::named(format!("/{p}/{suffix}"), StreamClass::CameraInfo);
    match camera.kind() {
        CameraKind::AzureKinect => CameraTopics {
            camera,
            color: ColorTopic::Jpeg(TopicDef::named(
                format!("/{p}/rgb/image_raw/compressed"),
                StreamClass::Jpeg,
            )),
            color_info: info("rgb/camera_info"),
            depth: Some(TopicDef::named(
                format!("/{p}/depth/image_raw"),
                StreamClass::Depth,
            )),
            depth_info: Some(info("depth/camera_info")),
        },
        CameraKind::RealSenseD405 => CameraTopics {
            camera,
            color: ColorTopic::Raw(TopicDef::named(
                format!("/{p}/color/image_raw"),
                StreamClass::RawImage,
            )),
            color_info: info("color/camera_info"),
            depth: Some(TopicDef::named(
                format!("/{p}/depth/image_rect_raw"),
                StreamClass::Depth,
            )),
            depth_info: Some(info("depth/camera_info")),
        },
        CameraKind::CaptureSystem => CameraTopics {
            camera,
            color: ColorTopic::Jpeg(TopicDef::named(
                format!("/{p}/image_raw/compressed"),
                StreamClass::Jpeg,
            )),
            color_info: info("camera_info"),
            depth: None,
            depth_info: None,
        },
    }
}

/// The camera whose topic `topic` is, and which of its topics it is, if it is one.
pub fn camera_of_topic(topic: &str) -> Option<(CameraId, CameraTopics)> {
    CameraId::ALL.into_iter().find_map(|id| {
        let t = camera(id);
        t.all().iter().any(|i| i.name == topic).then_some((id, t))
    })
}

/// Every topic device `device` publishes, given its cameras and whether the session has a
/// robot (a drop session has none): its own streams first, then each camera's.
pub fn device_topics(device: DeviceKind, cameras: &[CameraId], robot: bool) -> Vec<TopicInfo> {
    let mut v = Vec::new();
    match device {
        DeviceKind::RobotPc if robot => {
            v.extend([
                robot::EE_POSE.info(),
                robot::WRENCH.info(),
                robot::CONTACT.info(),
                robot::TF.info(),
            ]);
        }
        DeviceKind::LtcReader => v.push(LTC_TIMECODE.info()),
        _ => {}
    }
    for c in cameras.iter().filter(|c| c.device() == device) {
        v.extend(camera(*c).all());
    }
    if device == DeviceKind::Mvs {
        v.push(MVS_MESH.info());
    }
    v
}

/// The catalogue's topics of fixed name.
fn fixed_topics() -> [TopicInfo; 9] {
    [
        robot::EE_POSE.info(),
        robot::WRENCH.info(),
        robot::CONTACT.info(),
        robot::TF.info(),
        LTC_TIMECODE.info(),
        MVS_MESH.info(),
        TF_STATIC.info(),
        STREAM_STATUS.info(),
        ALIGNMENT_RESIDUALS.info(),
    ]
}

/// The catalogue's latched topics (`/tf_static`): a recorder subscribes to them whatever else
/// it records, since a lab's devices and `flexrec play` publish them once, before anything else.
pub fn latched_topics() -> Vec<TopicInfo> {
    fixed_topics()
        .into_iter()
        .filter(|t| t.latched_history > 0)
        .collect()
}

/// The history a recorded channel's bus topic keeps for receivers that subscribe later: the
/// catalogue's for a catalogue topic, [`LATCHED_HISTORY`] for any other channel recorded
/// latched (durability transient local), else 0. Players and recorders both size the topic
/// from this, so their services agree.
pub fn latched_history_of_channel(topic: &str, qos: Qos) -> usize {
    match fixed_topics().iter().find(|i| i.name == topic) {
        Some(info) => info.latched_history,
        None if qos == Qos::Latched => LATCHED_HISTORY,
        None => 0,
    }
}

/// The class of a recorded channel: the catalogue's for a catalogue topic, otherwise from its
/// message type and recorded QoS (best-effort images are camera classes, meshes are `Mesh`,
/// anything else reliable is `Meta`, anything else best effort `RawImage`).
pub fn class_of_channel(topic: &str, type_name: &str, qos: Qos) -> StreamClass {
    let fixed = fixed_topics();
    if let Some(info) = fixed.iter().find(|i| i.name == topic) {
        return info.class;
    }
    if let Some((_, camera)) = camera_of_topic(topic)
        && let Some(info) = camera.all().into_iter().find(|i| i.name == topic)
    {
        return info.class;
    }
    let short = type_name.rsplit('/').next().unwrap_or(type_name);
    match (short, qos) {
        ("CameraInfo", _) => StreamClass::CameraInfo,
        ("TriangleMesh", _) => StreamClass::Mesh,
        ("Timecode", _) => StreamClass::Timecode,
        ("CompressedImage", Qos::BestEffort) => StreamClass::Jpeg,
        ("Image", Qos::BestEffort) if topic.contains("depth") => StreamClass::Depth,
        (_, Qos::BestEffort) => StreamClass::RawImage,
        _ => StreamClass::Meta,
    }
}

/// A plugin's mesh output `/plugins/<plugin>/<name>`.
pub fn plugin_mesh(plugin: &str, name: &str) -> TopicDef<TriangleMesh> {
    TopicDef::named(format!("/plugins/{plugin}/{name}"), StreamClass::Mesh)
}

/// A plugin's scalars `/plugins/<plugin>/scalars`.
pub fn plugin_scalars(plugin: &str) -> TopicDef<Scalars> {
    TopicDef::named(format!("/plugins/{plugin}/scalars"), StreamClass::Meta)
}

#[cfg(test)]
mod tests {
    #[test]
    fn channels_are_classed_by_the_catalogue_then_by_type_and_qos() {
        use super::*;
        let kinect = camera(CameraId::Kinect0);
        assert_eq!(
            class_of_channel(
                kinect.color.name(),
                "sensor_msgs/msg/CompressedImage",
                Qos::BestEffort
            ),
            StreamClass::Jpeg
        );
        assert_eq!(
            class_of_channel("/tf_static", "tf2_msgs/msg/TFMessage", Qos::Latched),
            StreamClass::Meta
        );
        assert_eq!(
            class_of_channel("/mvs/mesh", "flexrec_msgs/msg/TriangleMesh", Qos::Reliable),
            StreamClass::Mesh
        );
        assert_eq!(
            class_of_channel(
                "/plugins/recon/mesh",
                "flexrec_msgs/msg/TriangleMesh",
                Qos::Reliable
            ),
            StreamClass::Mesh
        );
        assert_eq!(
            class_of_channel("/lab/depth", "sensor_msgs/msg/Image", Qos::BestEffort),
            StreamClass::Depth
        );
        assert_eq!(
            class_of_channel(
                "/plugins/x/scalars",
                "flexrec_msgs/msg/Scalars",
                Qos::Reliable
            ),
            StreamClass::Meta
        );
    }

    use super::*;

    #[test]
    fn static_transforms_are_the_latched_topics_of_the_catalogue() {
        assert_eq!(latched_topics(), vec![TF_STATIC.info()]);
        assert_eq!(TF_STATIC.qos(), Qos::Latched);
        assert_eq!(TF_STATIC.latched_history(), LATCHED_HISTORY);
        assert_eq!(robot::TF.qos(), Qos::Reliable);
        assert_eq!(latched_history_of_channel("/tf_static", Qos::Reliable), 1);
        assert_eq!(latched_history_of_channel("/tf", Qos::Reliable), 0);
        assert_eq!(latched_history_of_channel("/lab/map", Qos::Latched), 1);
        assert_eq!(latched_history_of_channel("/lab/map", Qos::Reliable), 0);
        // Tables written before the field existed read as volatile.
        let old: TopicInfo = serde_json::from_str(
            r#"{"name":"/tf","type_name":"tf2_msgs/msg/TFMessage","class":"robot"}"#,
        )
        .expect("an older topic table");
        assert_eq!(old.latched_history, 0);
    }

    #[test]
    fn every_camera_topic_maps_back_to_its_camera() {
        for id in CameraId::ALL {
            let t = camera(id);
            assert_eq!(t.depth.is_some(), id.has_depth());
            for info in t.all() {
                let (back, _) = camera_of_topic(&info.name).expect("a camera topic");
                assert_eq!(back, id, "{}", info.name);
            }
        }
        assert!(camera_of_topic("/robot/wrench").is_none());
    }

    #[test]
    fn device_topics_follow_the_machines() {
        let all = CameraId::ALL;
        let robot = device_topics(DeviceKind::RobotPc, &all, true);
        assert_eq!(robot[0].name, "/robot/ee_pose");
        assert!(
            robot
                .iter()
                .any(|t| t.name == "/d405_1/depth/image_rect_raw")
        );
        assert!(!robot.iter().any(|t| t.name.starts_with("/kinect")));
        let parked = device_topics(DeviceKind::RobotPc, &all, false);
        assert!(!parked.iter().any(|t| t.name.starts_with("/robot")));
        let mvs = device_topics(DeviceKind::Mvs, &all, true);
        assert_eq!(mvs.last().map(|t| t.name.as_str()), Some("/mvs/mesh"));
        assert_eq!(
            device_topics(DeviceKind::LtcReader, &all, true),
            vec![LTC_TIMECODE.info()]
        );
    }
}
