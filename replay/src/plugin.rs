//! The plugin API: time-synchronised bundles in, meshes, scalars and messages out.
//!
//! # Writing a plugin
//!
//! A plugin implements [`Plugin`]:
//!
//! 1. [`Plugin::inputs`] declares a **reference stream** (one bundle is built per message of it),
//!    the other streams it needs ([`Input`]: topic, how to match: nearest sample or linear
//!    interpolation for poses and wrenches, and for depth topics whether to deproject a point
//!    cloud) and the **history length** N (the bundle carries the last N earlier frames; the paper
//!    uses N = 5).
//! 2. [`Plugin::output_topics`] declares the MCAP topics (name and ROS 2 type) it writes with
//!    [`Outputs::message`]; meshes ([`Outputs::mesh`]) and scalars ([`Outputs::scalar`]) get
//!    topics automatically (`/plugins/<name>/<mesh name>`, `/plugins/<name>/scalars`).
//! 3. [`Plugin::process`] receives each [`Bundle`] in reference-stream order: the current
//!    [`Frame`] (the reference sample and, for every other input, the sample nearest in log time,
//!    or the interpolated one) plus the history. Decoded values are shared ([`SampleValue`] behind
//!    an `Arc`), so keeping frames around is cheap.
//! 4. [`Plugin::finish`] runs after the last message (emit final estimates there) and
//!    [`Plugin::summary`] returns key-value pairs written as metadata `flexrec.plugin.<name>`.
//!
//! Outputs go to rerun (entities under `plugins/<name>/`) and, with an output file, into a new
//! MCAP beside a copy of the input streams. A sample is matched once every input stream has
//! delivered a sample at or after the reference time (or the file ended), so bundles are
//! independent of file order.
//!
//! ```
//! use flexrec_replay::plugin::{Bundle, Input, Outputs, Plugin, PluginInputs};
//! use flexrec_replay::Result;
//!
//! /// Plots the stick-tip height.
//! struct TipHeight;
//!
//! impl Plugin for TipHeight {
//!     fn name(&self) -> &str { "tip_height" }
//!     fn inputs(&self) -> PluginInputs {
//!         PluginInputs::new("/robot/ee_pose").history(5)
//!             .input(Input::new("/robot/wrench").interpolate())
//!     }
//!     fn process(&mut self, bundle: &Bundle<'_>, out: &mut Outputs) -> Result<()> {
//!         if let Some(pose) = bundle.frame.reference.pose() {
//!             out.scalar("tip_z_m", flexrec_replay::geometry::stick_tip(pose).z);
//!         }
//!         Ok(())
//!     }
//! }
//! ```

use crate::geometry::{self, DepthCloud, Intrinsics, TransformTree};
use crate::{ReplayError, Result};
use flexrec_schemas::RosMessage;
use flexrec_schemas::flexrec_msgs::{Contact, TriangleMesh};
use flexrec_schemas::geometry_msgs::{PoseStamped, WrenchStamped};
use flexrec_schemas::mcap_io::RawMessage;
use flexrec_schemas::sensor_msgs::{CameraInfo, CompressedImage, Image};
use nalgebra::{Isometry3, Vector3};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::Arc;

/// History length of the paper's reconstruction model.
pub const DEFAULT_HISTORY: usize = 5;

/// How a non-reference input is matched to a reference sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Matching {
    /// The sample nearest in log time.
    #[default]
    Nearest,
    /// Linear interpolation between the neighbours (poses: lerp + slerp; wrenches: lerp);
    /// other types fall back to nearest.
    Interpolate,
}

/// One input stream of a plugin.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Input {
    topic: String,
    matching: Matching,
    cloud_stride: Option<usize>,
    max_buffered: Option<usize>,
}

impl Input {
    /// The stream `topic`, matched by nearest sample.
    pub fn new(topic: impl Into<String>) -> Self {
        Self {
            topic: topic.into(),
            matching: Matching::Nearest,
            cloud_stride: None,
            max_buffered: None,
        }
    }
    /// Samples this stream buffers at most while waiting for a match (large images want fewer
    /// than small robot samples). Default: the plugin's [`PluginInputs::max_buffered`].
    pub fn max_buffered(mut self, samples: usize) -> Self {
        self.max_buffered = Some(samples.max(2));
        self
    }
    /// Interpolate between neighbours instead of taking the nearest sample. Default: nearest.
    pub fn interpolate(mut self) -> Self {
        self.matching = Matching::Interpolate;
        self
    }
    /// For a `16UC1` depth topic: deproject every `stride`-th pixel to a world-frame cloud
    /// ([`SampleValue::Cloud`]). Default: off (the image is delivered as is).
    pub fn point_cloud(mut self, stride: usize) -> Self {
        self.cloud_stride = Some(stride.max(1));
        self
    }
    /// The topic.
    pub fn topic(&self) -> &str {
        &self.topic
    }
}

/// What a plugin reads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PluginInputs {
    reference: Input,
    others: Vec<Input>,
    history: usize,
    max_buffered: usize,
}

impl PluginInputs {
    /// Bundles built on each message of `reference_topic`.
    pub fn new(reference_topic: impl Into<String>) -> Self {
        Self {
            reference: Input::new(reference_topic),
            others: Vec::new(),
            history: DEFAULT_HISTORY,
            max_buffered: 1024,
        }
    }
    /// Replaces the reference input (e.g. to deproject a depth reference). Default: the topic
    /// given to [`PluginInputs::new`] as is.
    pub fn reference(mut self, input: Input) -> Self {
        self.reference = input;
        self
    }
    /// Adds another input stream.
    pub fn input(mut self, input: Input) -> Self {
        self.others.push(input);
        self
    }
    /// Earlier frames each bundle carries. Default: [`DEFAULT_HISTORY`] (5).
    pub fn history(mut self, frames: usize) -> Self {
        self.history = frames;
        self
    }
    /// Samples buffered per stream while waiting for a match; the oldest are dropped beyond it.
    /// Default: 1024.
    pub fn max_buffered(mut self, samples: usize) -> Self {
        self.max_buffered = samples.max(2);
        self
    }
    /// Drops the inputs (not the reference) whose topic is not in `topics` (a file's topics), so
    /// frames are not held back waiting for a stream the file does not have.
    pub fn restrict_to<S: std::borrow::Borrow<str> + Ord>(
        mut self,
        topics: &std::collections::BTreeSet<S>,
    ) -> Self {
        self.others.retain(|i| topics.contains(i.topic.as_str()));
        self
    }
    /// Every topic read (reference first).
    pub fn topics(&self) -> Vec<&str> {
        std::iter::once(&self.reference)
            .chain(&self.others)
            .map(|i| i.topic.as_str())
            .collect()
    }
}

/// A decoded sample value.
#[derive(Debug, Clone)]
pub enum SampleValue {
    /// A `PoseStamped`, as the pose of `header.frame_id` (world) to the body.
    Pose(Isometry3<f64>),
    /// A `WrenchStamped` (frame as recorded: world).
    Wrench {
        /// Force, N.
        force_n: Vector3<f64>,
        /// Torque, N m.
        torque_nm: Vector3<f64>,
    },
    /// A contact state.
    Contact(Contact),
    /// A raw image (colour or depth).
    Image(Image),
    /// A compressed image (JPEG bytes as recorded).
    CompressedImage(CompressedImage),
    /// A depth image deprojected to a point cloud (see [`Input::point_cloud`]).
    Cloud {
        /// The depth image.
        image: Image,
        /// Points in the depth camera frame.
        cloud: DepthCloud,
        /// The depth camera's pose in the world at the capture time, when the transform tree
        /// knows it.
        camera_in_world: Option<Isometry3<f64>>,
    },
    /// A triangle mesh.
    Mesh(TriangleMesh),
    /// Any other type, still encoded.
    Raw(RawMessage),
}

/// One sample of a stream.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Topic.
    pub topic: Arc<str>,
    /// The stream's sequence number.
    pub sequence: u32,
    /// Session timebase, ns.
    pub log_time_ns: u64,
    /// Device clock, ns.
    pub publish_time_ns: u64,
    /// Whether the value was interpolated (its times are then the reference's).
    pub interpolated: bool,
    /// The decoded value.
    pub value: Arc<SampleValue>,
}

impl Sample {
    /// The pose, for `PoseStamped` streams.
    pub fn pose(&self) -> Option<&Isometry3<f64>> {
        match &*self.value {
            SampleValue::Pose(p) => Some(p),
            _ => None,
        }
    }
    /// The force in N, for `WrenchStamped` streams.
    pub fn force_n(&self) -> Option<Vector3<f64>> {
        match &*self.value {
            SampleValue::Wrench { force_n, .. } => Some(*force_n),
            _ => None,
        }
    }
    /// The contact state, for `Contact` streams.
    pub fn contact(&self) -> Option<&Contact> {
        match &*self.value {
            SampleValue::Contact(c) => Some(c),
            _ => None,
        }
    }
    /// The image, for raw image streams.
    pub fn image(&self) -> Option<&Image> {
        match &*self.value {
            SampleValue::Image(i) | SampleValue::Cloud { image: i, .. } => Some(i),
            _ => None,
        }
    }
    /// The cloud, for inputs with [`Input::point_cloud`].
    pub fn cloud(&self) -> Option<(&DepthCloud, Option<&Isometry3<f64>>)> {
        match &*self.value {
            SampleValue::Cloud {
                cloud,
                camera_in_world,
                ..
            } => Some((cloud, camera_in_world.as_ref())),
            _ => None,
        }
    }
}

/// The synchronised samples at one reference message.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Position of the reference message in its stream (0, 1, ...).
    pub index: u64,
    /// The reference sample.
    pub reference: Sample,
    /// The matched sample of every other input that had one, by topic.
    pub inputs: BTreeMap<String, Sample>,
}

impl Frame {
    /// The matched sample of `topic` (or the reference, if it is that topic).
    pub fn get(&self, topic: &str) -> Option<&Sample> {
        if &*self.reference.topic == topic {
            return Some(&self.reference);
        }
        self.inputs.get(topic)
    }
    /// The reference log time, ns.
    pub fn log_time_ns(&self) -> u64 {
        self.reference.log_time_ns
    }
}

/// What [`Plugin::process`] receives.
#[derive(Debug)]
pub struct Bundle<'a> {
    /// The current frame.
    pub frame: &'a Arc<Frame>,
    /// Up to N earlier frames, oldest first.
    pub history: &'a VecDeque<Arc<Frame>>,
}

/// An MCAP topic a plugin writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputTopic {
    /// Topic name, e.g. `/plugins/stiffness/estimate`.
    pub topic: String,
    /// ROS 2 type, e.g. `flexrec_msgs/msg/Scalars`.
    pub type_name: String,
}

/// One output item.
#[derive(Debug, Clone)]
pub enum OutputItem {
    /// A named scalar.
    Scalar {
        /// Name (`plugins/<plugin>/<name>` in rerun).
        name: String,
        /// Value.
        value: f64,
    },
    /// A named mesh (world frame).
    Mesh {
        /// Name.
        name: String,
        /// The mesh.
        mesh: TriangleMesh,
    },
    /// A CDR-encoded message on a declared output topic.
    Message {
        /// The topic.
        topic: String,
        /// Its ROS 2 type.
        type_name: String,
        /// CDR payload.
        cdr: Vec<u8>,
    },
}

/// The outputs a plugin emits for one bundle (or at the end).
#[derive(Debug, Default)]
pub struct Outputs {
    items: Vec<OutputItem>,
}

impl Outputs {
    /// Emits a scalar.
    pub fn scalar(&mut self, name: impl Into<String>, value: f64) {
        self.items.push(OutputItem::Scalar {
            name: name.into(),
            value,
        });
    }
    /// Emits a mesh.
    pub fn mesh(&mut self, name: impl Into<String>, mesh: TriangleMesh) {
        self.items.push(OutputItem::Mesh {
            name: name.into(),
            mesh,
        });
    }
    /// Emits `msg` on the declared output topic `topic`.
    pub fn message<M: RosMessage>(&mut self, topic: impl Into<String>, msg: &M) -> Result<()> {
        let topic = topic.into();
        let cdr = flexrec_schemas::cdr::encode(msg).map_err(|e| ReplayError::Plugin {
            plugin: String::new(),
            reason: format!("encoding {} for {topic}: {e}", M::TYPE_NAME),
        })?;
        self.items.push(OutputItem::Message {
            topic,
            type_name: M::TYPE_NAME.to_string(),
            cdr,
        });
        Ok(())
    }
    /// The items emitted so far.
    pub fn items(&self) -> &[OutputItem] {
        &self.items
    }
    /// Takes the items out.
    pub fn take(&mut self) -> Vec<OutputItem> {
        std::mem::take(&mut self.items)
    }
}

/// A replay plugin. See the [module documentation](self) for how to write one.
pub trait Plugin {
    /// Short name (`[a-z0-9_]`): entity `plugins/<name>`, topics `/plugins/<name>/...`.
    fn name(&self) -> &str;
    /// The streams the plugin reads.
    fn inputs(&self) -> PluginInputs;
    /// MCAP topics written with [`Outputs::message`]. Default: none.
    fn output_topics(&self) -> Vec<OutputTopic> {
        Vec::new()
    }
    /// Handles one synchronised bundle.
    fn process(&mut self, bundle: &Bundle<'_>, out: &mut Outputs) -> Result<()>;
    /// Called once after the last bundle. Default: nothing.
    fn finish(&mut self, _out: &mut Outputs) -> Result<()> {
        Ok(())
    }
    /// Key-value results, written as metadata `flexrec.plugin.<name>`. Default: none.
    fn summary(&self) -> BTreeMap<String, String> {
        BTreeMap::new()
    }
}

/// Matches the streams of one plugin and hands it bundles, in reference order.
pub struct Synchronizer {
    plugin_name: String,
    inputs: PluginInputs,
    buffers: HashMap<String, VecDeque<Sample>>,
    pending: VecDeque<Sample>,
    history: VecDeque<Arc<Frame>>,
    next_index: u64,
    dropped: u64,
    tree: TransformTree,
    intrinsics: HashMap<String, Intrinsics>,
}

impl std::fmt::Debug for Synchronizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Synchronizer")
            .field("plugin", &self.plugin_name)
            .field("pending", &self.pending.len())
            .field("frames", &self.next_index)
            .finish()
    }
}

impl Synchronizer {
    /// A synchroniser for `inputs`.
    pub fn new(plugin_name: impl Into<String>, inputs: PluginInputs) -> Self {
        let buffers = inputs
            .others
            .iter()
            .map(|i| (i.topic.clone(), VecDeque::new()))
            .collect();
        Self {
            plugin_name: plugin_name.into(),
            inputs,
            buffers,
            pending: VecDeque::new(),
            history: VecDeque::new(),
            next_index: 0,
            dropped: 0,
            tree: TransformTree::new(4096),
            intrinsics: HashMap::new(),
        }
    }

    /// Samples dropped because a buffer overflowed.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Frames built so far.
    pub fn frames(&self) -> u64 {
        self.next_index
    }

    fn input_of(&self, topic: &str) -> Option<&Input> {
        std::iter::once(&self.inputs.reference)
            .chain(&self.inputs.others)
            .find(|i| i.topic == topic)
    }

    /// Feeds one message of the file; returns the frames that became complete, each with its
    /// history, in reference order.
    pub fn push(
        &mut self,
        msg: &RawMessage,
        ready: &mut dyn FnMut(&Bundle<'_>) -> Result<()>,
    ) -> Result<()> {
        self.observe_context(msg);
        let Some(input) = self.input_of(&msg.channel.topic).cloned() else {
            return Ok(());
        };
        let sample = self.decode(msg, &input)?;
        if input.topic == self.inputs.reference.topic {
            self.pending.push_back(sample);
        } else if let Some(buffer) = self.buffers.get_mut(&input.topic) {
            let at = buffer.partition_point(|s| s.log_time_ns <= sample.log_time_ns);
            buffer.insert(at, sample);
            if buffer.len() > input.max_buffered.unwrap_or(self.inputs.max_buffered) {
                buffer.pop_front();
                self.dropped += 1;
            }
        }
        self.emit(false, ready)
    }

    /// Emits every remaining frame with what is available (call at the end of the file).
    pub fn flush(&mut self, ready: &mut dyn FnMut(&Bundle<'_>) -> Result<()>) -> Result<()> {
        self.emit(true, ready)
    }

    fn observe_context(&mut self, msg: &RawMessage) {
        // Transforms and intrinsics are needed to deproject clouds into the world.
        let t = msg.channel.type_name();
        if t == flexrec_schemas::tf2_msgs::TFMessage::TYPE_NAME {
            if let Ok(tf) = msg.decode::<flexrec_schemas::tf2_msgs::TFMessage>() {
                let is_static = msg.channel.topic == flexrec_schemas::topics::TF_STATIC.name();
                for tr in &tf.transforms {
                    let iso = geometry::transform_to_isometry(&tr.transform);
                    if is_static {
                        self.tree
                            .set_static(&tr.header.frame_id, &tr.child_frame_id, iso);
                    } else {
                        self.tree.push_dynamic(
                            &tr.header.frame_id,
                            &tr.child_frame_id,
                            msg.log_time_ns,
                            iso,
                        );
                    }
                }
            }
        } else if t == CameraInfo::TYPE_NAME
            && !self.intrinsics.is_empty() | self.wants_clouds()
            && let Ok(info) = msg.decode::<CameraInfo>()
            && let Some(intr) = Intrinsics::from_camera_info(&info)
        {
            self.intrinsics.insert(info.header.frame_id.clone(), intr);
        }
    }

    fn wants_clouds(&self) -> bool {
        std::iter::once(&self.inputs.reference)
            .chain(&self.inputs.others)
            .any(|i| i.cloud_stride.is_some())
    }

    fn decode(&self, msg: &RawMessage, input: &Input) -> Result<Sample> {
        let err = |e: flexrec_schemas::Error| ReplayError::Plugin {
            plugin: self.plugin_name.clone(),
            reason: format!(
                "{} at log time {} ns: {e}",
                msg.channel.topic, msg.log_time_ns
            ),
        };
        let t = msg.channel.type_name();
        let value =
            if t == PoseStamped::TYPE_NAME {
                SampleValue::Pose(geometry::pose_to_isometry(
                    &msg.decode::<PoseStamped>().map_err(err)?.pose,
                ))
            } else if t == WrenchStamped::TYPE_NAME {
                let w = msg.decode::<WrenchStamped>().map_err(err)?.wrench;
                SampleValue::Wrench {
                    force_n: Vector3::new(w.force.x, w.force.y, w.force.z),
                    torque_nm: Vector3::new(w.torque.x, w.torque.y, w.torque.z),
                }
            } else if t == Contact::TYPE_NAME {
                SampleValue::Contact(msg.decode::<Contact>().map_err(err)?)
            } else if t == TriangleMesh::TYPE_NAME {
                SampleValue::Mesh(msg.decode::<TriangleMesh>().map_err(err)?)
            } else if t == CompressedImage::TYPE_NAME {
                SampleValue::CompressedImage(msg.decode::<CompressedImage>().map_err(err)?)
            } else if t == Image::TYPE_NAME {
                let image = msg.decode::<Image>().map_err(err)?;
                match input.cloud_stride {
                    Some(stride) => {
                        let frame = image.header.frame_id.clone();
                        let intr = self.intrinsics.get(&frame).ok_or_else(|| ReplayError::Plugin {
                        plugin: self.plugin_name.clone(),
                        reason: format!(
                            "{}: no camera_info for frame {frame} before the first depth image",
                            msg.channel.topic
                        ),
                    })?;
                        let cloud = geometry::deproject_depth(&(&image).into(), intr, stride, None)
                            .map_err(|e| ReplayError::Plugin {
                                plugin: self.plugin_name.clone(),
                                reason: format!("{}: {}", msg.channel.topic, e.0),
                            })?;
                        let camera_in_world = self.tree.in_world(&frame, msg.log_time_ns);
                        SampleValue::Cloud {
                            image,
                            cloud,
                            camera_in_world,
                        }
                    }
                    None => SampleValue::Image(image),
                }
            } else {
                SampleValue::Raw(msg.clone())
            };
        Ok(Sample {
            topic: Arc::from(msg.channel.topic.as_str()),
            sequence: msg.sequence,
            log_time_ns: msg.log_time_ns,
            publish_time_ns: msg.publish_time_ns,
            interpolated: false,
            value: Arc::new(value),
        })
    }

    fn emit(
        &mut self,
        at_end: bool,
        ready: &mut dyn FnMut(&Bundle<'_>) -> Result<()>,
    ) -> Result<()> {
        while let Some(reference) = self.pending.front() {
            let t = reference.log_time_ns;
            let complete = self
                .buffers
                .values()
                .all(|b| b.back().is_some_and(|s| s.log_time_ns >= t));
            if !complete && !at_end {
                return Ok(());
            }
            let reference = self.pending.pop_front().expect("front exists");
            let mut inputs = BTreeMap::new();
            for input in &self.inputs.others {
                let Some(buffer) = self.buffers.get_mut(&input.topic) else {
                    continue;
                };
                let after = buffer.partition_point(|s| s.log_time_ns < t);
                let before = after.checked_sub(1).map(|i| &buffer[i]);
                let next = buffer.get(after);
                let matched = match (before, next) {
                    (Some(a), Some(b)) => Some(match_pair(a, b, t, &reference, input.matching)),
                    (Some(a), None) => Some(a.clone()),
                    (None, Some(b)) => Some(b.clone()),
                    (None, None) => None,
                };
                // Keep the sample just before `t` for the next reference.
                let keep_from = after.saturating_sub(1);
                buffer.drain(..keep_from);
                if let Some(m) = matched {
                    inputs.insert(input.topic.clone(), m);
                }
            }
            let frame = Arc::new(Frame {
                index: self.next_index,
                reference,
                inputs,
            });
            self.next_index += 1;
            ready(&Bundle {
                frame: &frame,
                history: &self.history,
            })?;
            self.history.push_back(frame);
            while self.history.len() > self.inputs.history {
                self.history.pop_front();
            }
        }
        Ok(())
    }
}

fn match_pair(a: &Sample, b: &Sample, t: u64, reference: &Sample, matching: Matching) -> Sample {
    let nearest = if t.abs_diff(a.log_time_ns) <= b.log_time_ns.abs_diff(t) {
        a
    } else {
        b
    };
    if matching == Matching::Nearest || b.log_time_ns <= a.log_time_ns {
        return nearest.clone();
    }
    let s = (t.saturating_sub(a.log_time_ns)) as f64 / (b.log_time_ns - a.log_time_ns) as f64;
    let value = match (&*a.value, &*b.value) {
        (SampleValue::Pose(pa), SampleValue::Pose(pb)) => {
            SampleValue::Pose(geometry::interpolate(pa, pb, s))
        }
        (
            SampleValue::Wrench {
                force_n: fa,
                torque_nm: ta,
            },
            SampleValue::Wrench {
                force_n: fb,
                torque_nm: tb,
            },
        ) => SampleValue::Wrench {
            force_n: fa.lerp(fb, s),
            torque_nm: ta.lerp(tb, s),
        },
        _ => return nearest.clone(),
    };
    Sample {
        topic: a.topic.clone(),
        sequence: nearest.sequence,
        log_time_ns: t,
        publish_time_ns: reference.publish_time_ns,
        interpolated: true,
        value: Arc::new(value),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flexrec_schemas::geometry_msgs::{Pose, Wrench};
    use flexrec_schemas::mcap_io::{ChannelInfo, SchemaInfo};
    use flexrec_schemas::std_msgs::Header;

    fn channel(id: u16, topic: &str, type_name: &str) -> Arc<ChannelInfo> {
        Arc::new(ChannelInfo {
            id,
            topic: topic.into(),
            message_encoding: "cdr".into(),
            schema: Some(Arc::new(SchemaInfo {
                id,
                name: type_name.into(),
                encoding: "ros2msg".into(),
                data: Vec::new(),
            })),
            metadata: Default::default(),
        })
    }

    fn raw<M: RosMessage>(channel: &Arc<ChannelInfo>, t: u64, msg: &M) -> RawMessage {
        RawMessage {
            channel: channel.clone(),
            sequence: 0,
            log_time_ns: t,
            publish_time_ns: t,
            data: flexrec_schemas::cdr::encode(msg).expect("encode").into(),
        }
    }

    fn pose(x: f64) -> PoseStamped {
        let mut p = PoseStamped {
            header: Header::new(0, "world"),
            pose: Pose::default(),
        };
        p.pose.position.x = x;
        p
    }

    fn wrench(fz: f64) -> WrenchStamped {
        let mut w = WrenchStamped {
            header: Header::new(0, "world"),
            wrench: Wrench::default(),
        };
        w.wrench.force.z = fz;
        w
    }

    #[test]
    fn bundles_interpolate_wait_for_late_streams_and_carry_history() {
        let poses = channel(1, "/robot/ee_pose", PoseStamped::TYPE_NAME);
        let wrenches = channel(2, "/robot/wrench", WrenchStamped::TYPE_NAME);
        let inputs = PluginInputs::new("/robot/ee_pose")
            .history(2)
            .input(Input::new("/robot/wrench").interpolate());
        let mut sync = Synchronizer::new("test", inputs);
        let mut frames: Vec<(u64, f64, usize)> = Vec::new();
        let mut collect = |b: &Bundle<'_>| -> Result<()> {
            let f = b
                .frame
                .get("/robot/wrench")
                .and_then(|s| s.force_n())
                .map(|f| f.z);
            frames.push((
                b.frame.log_time_ns(),
                f.unwrap_or(f64::NAN),
                b.history.len(),
            ));
            Ok(())
        };
        // Poses at 0, 10, 20, 30; wrenches at 0 (1 N), 20 (3 N) arrive late; 40 (5 N) last.
        sync.push(&raw(&poses, 0, &pose(0.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&poses, 10, &pose(1.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&wrenches, 0, &wrench(1.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&poses, 20, &pose(2.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&poses, 30, &pose(3.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&wrenches, 20, &wrench(3.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&wrenches, 40, &wrench(5.0)), &mut collect)
            .expect("push");
        sync.flush(&mut collect).expect("flush");
        assert_eq!(
            frames,
            vec![(0, 1.0, 0), (10, 2.0, 1), (20, 3.0, 2), (30, 4.0, 2)]
        );
    }

    #[test]
    fn without_later_samples_flush_uses_the_last_one() {
        let poses = channel(1, "/robot/ee_pose", PoseStamped::TYPE_NAME);
        let wrenches = channel(2, "/robot/wrench", WrenchStamped::TYPE_NAME);
        let mut sync = Synchronizer::new(
            "test",
            PluginInputs::new("/robot/ee_pose").input(Input::new("/robot/wrench")),
        );
        let seen = std::cell::RefCell::new(Vec::new());
        let mut collect = |b: &Bundle<'_>| -> Result<()> {
            seen.borrow_mut()
                .push(b.frame.get("/robot/wrench").map(|s| s.log_time_ns));
            Ok(())
        };
        sync.push(&raw(&wrenches, 5, &wrench(1.0)), &mut collect)
            .expect("push");
        sync.push(&raw(&poses, 50, &pose(0.0)), &mut collect)
            .expect("push");
        assert!(
            seen.borrow().is_empty(),
            "a frame was built before the wrench stream caught up"
        );
        sync.flush(&mut collect).expect("flush");
        assert_eq!(*seen.borrow(), vec![Some(5)]);
    }
}
