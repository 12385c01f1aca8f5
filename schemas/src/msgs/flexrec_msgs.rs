//! `flexrec_msgs`: the project's own messages.

use super::builtin_interfaces::Time;
use super::geometry_msgs::{Point, Vector3};
use super::std_msgs::Header;
use serde::{Deserialize, Serialize};

/// `flexrec_msgs/msg/Timecode`: one decoded SMPTE 12M linear timecode frame.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Timecode {
    /// `stamp`: host clock of the reader at the frame's first edge; `frame_id`: the LTC source.
    pub header: Header,
    /// Hours, 0-23.
    pub hours: u8,
    /// Minutes, 0-59.
    pub minutes: u8,
    /// Seconds, 0-59.
    pub seconds: u8,
    /// Frame within the second.
    pub frames: u8,
    /// Nominal frame rate, frames per second: 24, 25, 29.97 or 30.
    pub rate: f64,
    /// Drop-frame counting (29.97 fps).
    pub drop_frame: bool,
    /// Colour-frame flag.
    pub color_frame: bool,
    /// The eight 4-bit user-bit groups, group 1 in the least significant nibble.
    pub user_bits: u32,
    /// Host clock at the frame's first edge, ns.
    pub host_time_ns: i64,
    /// Audio sample index of the frame's first edge (sub-sample).
    pub sample_position: f64,
    /// Audio sample rate, Hz.
    pub sample_rate: u32,
}

/// `flexrec_msgs/msg/Contact`: stick-object contact as the robot PC estimates it.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    /// Stamp and frame of `point` and `normal`.
    pub header: Header,
    /// Whether the stick touches the object.
    pub in_contact: bool,
    /// Contact point, m.
    pub point: Point,
    /// Unit surface normal at the contact, out of the object.
    pub normal: Vector3,
    /// Contact force along the normal, N.
    pub normal_force_n: f64,
}

/// `flexrec_msgs/msg/TriangleMesh`: a triangle mesh, metres.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TriangleMesh {
    /// Stamp and frame.
    pub header: Header,
    /// Vertex positions, m.
    pub vertices: Vec<Point>,
    /// Three vertex indices per triangle, counter-clockwise seen from outside.
    pub triangles: Vec<u32>,
    /// Optional per-vertex colours (r, g, b bytes per vertex); empty when absent.
    #[serde(with = "serde_bytes")]
    pub vertex_colors: Vec<u8>,
}

/// `flexrec_msgs/msg/StreamCounters`: delivery counters of one stream.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamCounters {
    /// Topic name.
    pub topic: String,
    /// Samples the device published.
    pub published: u64,
    /// Samples the writer received.
    pub received: u64,
    /// Sequence numbers missing at the writer.
    pub sequence_gaps: u64,
    /// Samples lost in transport.
    pub transport_dropped: u64,
    /// Samples the writer discarded because it fell behind.
    pub writer_dropped: u64,
    /// Samples waiting in the writer's queue.
    pub queue_depth: u32,
    /// False once the publishing device is gone.
    pub alive: bool,
}

/// `flexrec_msgs/msg/LinkCounters`: figures of one remote host's link since it started.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkCounters {
    /// The remote host (device kind), e.g. `kinect-pc`.
    pub host: String,
    /// Samples the link delivered onto the recorder's bus.
    pub samples: u64,
    /// Bytes received over the link (wire form, after source compression).
    pub bytes: u64,
    /// Median publish-to-forward latency, ms (NaN before the first sample).
    pub latency_p50_ms: f64,
    /// 99th percentile of the publish-to-forward latency, ms (NaN before the first sample).
    pub latency_p99_ms: f64,
    /// Samples that were not a sample (bad header, wrong size, undecodable CDR).
    pub malformed: u64,
    /// Samples on a key that names no topic of the link.
    pub unknown_topic: u64,
    /// Samples whose sequence number was not newer than the last of their topic.
    pub duplicates: u64,
    /// The recorder host's wall clock at the last sample before each silence over 1 s.
    pub outage_start: Vec<Time>,
    /// How long each silence lasted, s (same order as `outage_start`).
    pub outage_duration_s: Vec<f64>,
    /// Seconds since the link last delivered a sample (0 while it flows).
    pub silent_s: f64,
}

/// `flexrec_msgs/msg/StreamStatus`: per-stream delivery accounting.
///
/// Files written before `links` was added end the message after `streams`; they decode with
/// `links` empty.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StreamStatus {
    /// Stamp (session timebase) and frame.
    pub header: Header,
    /// One entry per recorded stream.
    pub streams: Vec<StreamCounters>,
    /// One entry per remote host of a session across hosts (empty on one host).
    pub links: Vec<LinkCounters>,
}

/// `StreamStatus` as files written before `links` was added hold it.
#[derive(Deserialize)]
struct StreamStatusBeforeLinks {
    header: Header,
    streams: Vec<StreamCounters>,
}

impl crate::RosMessage for StreamStatus {
    const TYPE_NAME: &'static str = "flexrec_msgs/msg/StreamStatus";

    fn from_earlier_layout(cdr: &[u8]) -> Option<Self> {
        let old: StreamStatusBeforeLinks = crate::cdr::decode_whole(cdr)?;
        Some(Self {
            header: old.header,
            streams: old.streams,
            links: Vec::new(),
        })
    }
}

/// `flexrec_msgs/msg/Scalars`: named scalar values of one instant (e.g. plugin outputs).
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Scalars {
    /// Stamp (session timebase) and the producer in `frame_id`.
    pub header: Header,
    /// One name per value; names carry the unit (`stiffness_n_per_m`).
    pub names: Vec<String>,
    /// The values, in the order of `names`.
    pub values: Vec<f64>,
}

impl Scalars {
    /// The value named `name`, if present.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.names
            .iter()
            .position(|n| n == name)
            .and_then(|i| self.values.get(i).copied())
    }
}

super::ros_message!(Timecode, "flexrec_msgs/msg/Timecode");
super::ros_message!(Contact, "flexrec_msgs/msg/Contact");
super::ros_message!(TriangleMesh, "flexrec_msgs/msg/TriangleMesh");
super::ros_message!(StreamCounters, "flexrec_msgs/msg/StreamCounters");
super::ros_message!(LinkCounters, "flexrec_msgs/msg/LinkCounters");
super::ros_message!(Scalars, "flexrec_msgs/msg/Scalars");
