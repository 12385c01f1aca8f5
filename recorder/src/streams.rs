//! The stream table of a session: every catalogue topic the planned devices publish, with its
//! rate, its bus policy and its largest payload.

use flexrec_bus::{QosClass, TopicSpec};
use flexrec_schemas::mcap_io::Qos;
use flexrec_schemas::topics::{self, TopicInfo};
use flexrec_sim::camera::Camera;
use serde::{Deserialize, Serialize};

pub use flexrec_schemas::lab::DeviceKind;
pub use flexrec_schemas::topics::StreamClass;

/// One stream of the session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stream {
    /// ROS topic.
    pub topic: String,
    /// ROS 2 type, `pkg/msg/Type`.
    pub type_name: String,
    /// The publishing device.
    pub device: DeviceKind,
    /// Its class.
    pub class: StreamClass,
    /// Nominal rate, Hz.
    pub rate_hz: f64,
    /// Largest payload, bytes.
    pub max_bytes: usize,
    /// Never lose a sample of this stream: the bus holds it back instead of overwriting it, and
    /// the writer waits for its file instead of refusing it, so a publisher that outpaces the
    /// writer waits ([`LOSSLESS_BLOCK_TIMEOUT`] at the most per sample). A simulated session
    /// sets it on every stream (its devices pace themselves on simulated time, so waiting only
    /// makes the session take longer); `flexrec session --realtime` clears it, and the camera
    /// classes then drop (counted) as a real device's would.
    #[serde(default)]
    pub lossless: bool,
}

/// How long a publisher of a lossless stream waits for a writer whose queue stays full before
/// it gives the sample up (counted as a delivery timeout): long enough for a busy machine's
/// writer to catch up, short enough that a writer that died does not hold a device for long.
pub const LOSSLESS_BLOCK_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// The bus policy of a stream class: best effort for the droppable camera classes, reliable for
/// the rest, with the class's queue depth.
pub fn class_qos(class: StreamClass) -> QosClass {
    QosClass::new(class.droppable(), class.bus_queue_depth())
}

/// Reserved bytes of a camera-info or other small message.
const SMALL_BYTES: usize = 4096;
/// Reserved bytes of a ground-truth mesh.
const MESH_BYTES: usize = 1 << 20;

impl Stream {
    /// Whether the stream may drop samples (counted) when the writer falls behind.
    pub fn droppable(&self) -> bool {
        self.class.droppable() && !self.lossless
    }

    /// The bus topic of this stream: policy and queue depth of its class
    /// ([`StreamClass::bus_queue_depth`], the one table every publisher and receiver uses),
    /// reserving its largest payload; reliable at the same depth when the stream is
    /// [lossless](Stream::lossless).
    pub fn bus_topic(&self) -> Result<TopicSpec, flexrec_bus::BusError> {
        if self.lossless {
            return self.bus_topic_lossless();
        }
        Ok(TopicSpec::new(&self.topic, class_qos(self.class))?.initial_max_len(self.max_bytes))
    }

    /// [`Stream::bus_topic`] with every class reliable (the publisher waits while the queue is
    /// full, nothing is overwritten), queues as deep: for measuring lossless ingest, where a
    /// best-effort queue would let a fast publisher skip what the writer could not take.
    pub fn bus_topic_lossless(&self) -> Result<TopicSpec, flexrec_bus::BusError> {
        let depth = class_qos(self.class).depth();
        Ok(TopicSpec::new(&self.topic, QosClass::Reliable { depth })?
            .initial_max_len(self.max_bytes)
            .block_timeout(LOSSLESS_BLOCK_TIMEOUT))
    }

    /// The QoS recorded in the file.
    pub fn mcap_qos(&self) -> Qos {
        self.class.qos()
    }
}

/// The streams of a session in a fixed order (device by device, as the catalogue lists them),
/// given the rig, the capture system's rate and whether the session has a robot.
pub fn session_streams(
    devices: &[DeviceKind],
    cameras: &[Camera],
    mesh_rate_hz: f64,
    robot: bool,
) -> Vec<Stream> {
    let ids: Vec<_> = cameras.iter().map(|c| c.id).collect();
    let mut out = Vec::new();
    for device in DeviceKind::ALL.into_iter().filter(|d| devices.contains(d)) {
        for info in topics::device_topics(device, &ids, robot) {
            let (rate_hz, max_bytes) = sizing(&info, cameras, mesh_rate_hz);
            out.push(Stream {
                topic: info.name,
                type_name: info.type_name,
                device,
                class: info.class,
                rate_hz,
                max_bytes,
                lossless: false,
            });
        }
    }
    out
}

/// Rate and largest payload of a catalogue topic in this rig.
fn sizing(info: &TopicInfo, cameras: &[Camera], mesh_rate_hz: f64) -> (f64, usize) {
    let camera =
        topics::camera_of_topic(&info.name).and_then(|(id, _)| cameras.iter().find(|c| c.id == id));
    match (info.class, camera) {
        (StreamClass::Robot, _) => (120.0, SMALL_BYTES),
        (StreamClass::Timecode, _) => (30.0, 1024),
        (StreamClass::Mesh, _) => (mesh_rate_hz, MESH_BYTES),
        (StreamClass::Meta, _) => (1.0, SMALL_BYTES),
        (StreamClass::CameraInfo, Some(c)) => (c.frame_rate_hz, SMALL_BYTES),
        (StreamClass::Jpeg, Some(c)) => {
            let px = c.color.width as usize * c.color.height as usize;
            (c.frame_rate_hz, px * 3 / 2 + SMALL_BYTES)
        }
        (StreamClass::RawImage, Some(c)) => {
            let px = c.color.width as usize * c.color.height as usize;
            (c.frame_rate_hz, px * 3 + SMALL_BYTES)
        }
        (StreamClass::Depth, Some(c)) => {
            let px = c
                .depth
                .as_ref()
                .map(|d| d.intrinsics.width as usize * d.intrinsics.height as usize)
                .unwrap_or(0);
            (c.frame_rate_hz, px * 2 + SMALL_BYTES)
        }
        (_, None) => (30.0, SMALL_BYTES),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_covers_every_device_topic_with_sizes_from_the_rig() {
        let layout = flexrec_sim::SceneLayout::default();
        let rig = flexrec_sim::camera::default_rig(&layout).expect("rig");
        let streams = session_streams(&DeviceKind::ALL, &rig, 30.0, true);
        assert_eq!(streams.len(), 4 + 1 + 2 * 4 + 2 * 4 + 2 * 2 + 1);
        let color = streams
            .iter()
            .find(|s| s.topic == "/d405_0/color/image_raw")
            .expect("d405 colour");
        assert_eq!(color.max_bytes, 848 * 480 * 3 + SMALL_BYTES);
        assert_eq!(color.device, DeviceKind::RobotPc);
        assert!(color.droppable() && color.mcap_qos() == Qos::BestEffort);
        let kinect_only = session_streams(&[DeviceKind::KinectPc], &rig, 30.0, true);
        assert!(kinect_only.iter().all(|s| s.device == DeviceKind::KinectPc));
        let no_robot = session_streams(&DeviceKind::ALL, &rig, 60.0, false);
        assert!(!no_robot.iter().any(|s| s.topic.starts_with("/robot")));
    }
}
