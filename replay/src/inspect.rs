//! Logging a recorded session to rerun: timelines, the calibrated 3D scene, images, depth, point
//! clouds, robot data, ground truth and a default blueprint.
//!
//! Entity layout (frames follow `/tf_static` and `/tf`, so the D405 frusta move with the end
//! effector):
//!
//! | entity | archetypes |
//! | --- | --- |
//! | `world` | `ViewCoordinates` (right-handed, z up) |
//! | `world/<frame chain>` e.g. `world/ee/d405_0_depth_optical` | `Transform3D` (static or per `/tf`) |
//! | `…/<camera frame>/image` | `Pinhole`, `EncodedImage` (JPEG) / `Image` (rgb8) / `EncodedDepthImage` (mm, RVL) |
//! | `…/<depth frame>/cloud` | `Points3D` deprojected from depth, coloured from the registered rgb8 image |
//! | `world/ee_trail`, `world/ee_path` | `LineStrips3D`: trailing window of the stick tip, whole path at the end |
//! | `world/wrench` | `Arrows3D` at the stick tip |
//! | `world/contact` | `Points3D` while in contact |
//! | `world/mesh` | `Mesh3D` ground-truth mesh per frame (triangles only when they change: [`MeshLog`]) |
//! | `world/sync_screen` | `LineStrips3D` outline of the sync screen (from `calibration.json`) |
//! | `…/<static camera frame>/image/sync_screen` | `LineStrips2D`: where the screen is in that camera's image |
//! | `plots/alignment/<camera>/{residual_ms,outlier_ms}` | `Scalars`: the alignment fit's residual per Kinect frame (aligned files) |
//! | `plugins/<name>/<value>` | `Scalars` recorded by a plugin (`/plugins/<name>/scalars` of an `--out` file) |
//! | `plots/force/{x,y,z}`, `plots/torque/{x,y,z}`, `plots/contact/normal_force_n` | `Scalars` |
//!
//! Timelines: `session_time` (log time, LTC timebase), `device_time` (publish time, the device
//! clock) and `frame` (the session frame index at the LTC frame rate since the first message).

use crate::clouds::{CloudJob, CloudPool, ColorFrame, ColorJob, DepthJob, Raster};
use crate::geometry::{self, Intrinsics, TransformTree, WORLD_FRAME};
use crate::{ReplayError, Result};
use flexrec_schemas::RosMessage;
use flexrec_schemas::flexrec_msgs::{Contact, TriangleMesh};
use flexrec_schemas::geometry_msgs::{PoseStamped, WrenchStamped};
use flexrec_schemas::mcap_io::{Attachment, RawMessage};
use flexrec_schemas::sensor_msgs::{CameraInfo, CompressedImage};
use flexrec_schemas::tf2_msgs::TFMessage;
use nalgebra::Isometry3;
use std::collections::{HashMap, VecDeque};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// Name of the session-timebase timeline (message log time).
pub const SESSION_TIMELINE: &str = "session_time";
/// Name of the device-clock timeline (message publish time).
pub const DEVICE_TIMELINE: &str = "device_time";
/// Name of the frame-index timeline.
pub const FRAME_TIMELINE: &str = "frame";

/// Colour of a plugin's mesh without vertex colours of its own.
pub const PLUGIN_MESH_RGB: [u8; 3] = [90, 200, 120];

/// Where the rerun stream goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RerunTarget {
    /// Write an `.rrd` file.
    Rrd {
        /// The file.
        path: PathBuf,
        /// How its messages are compressed.
        compression: crate::rrd_sink::RrdCompression,
        /// Encoding threads (`None`: the default of [`crate::rrd_sink::RrdSinkOptions`]).
        encode_threads: Option<usize>,
    },
    /// Spawn a rerun viewer (the executable [`find_rerun_with`] finds in the environment) and stream to it.
    Spawn,
    /// Stream to a running viewer or server at this gRPC URL
    /// (e.g. `rerun+http://127.0.0.1:9876/proxy`).
    Connect(String),
}

impl RerunTarget {
    /// Opens a recording stream named `application_id` on this target.
    pub fn open(&self, application_id: &'static str) -> Result<rerun::RecordingStream> {
        // Rows past 256 KiB (images, depth, clouds, meshes) become chunks of their own: the
        // batcher then shares their buffers instead of concatenating rows into a new one, and
        // the viewer can load a single frame.
        let batching = rerun::log::ChunkBatcherConfig {
            flush_num_bytes: 256 * 1024,
            ..rerun::log::ChunkBatcherConfig::DEFAULT
        };
        let builder = rerun::RecordingStreamBuilder::new(application_id).batcher_config(batching);
        let stream = match self {
            RerunTarget::Rrd {
                path,
                compression,
                encode_threads,
            } => {
                let mut options = crate::rrd_sink::RrdSinkOptions::new().compression(*compression);
                if let Some(n) = encode_threads {
                    options = options.encode_threads(*n);
                }
                let sink = crate::rrd_sink::RrdFileSink::create(path, options)
                    .map_err(|e| ReplayError::Rerun(format!("creating {}: {e}", path.display())))?;
                builder
                    .buffered()
                    .inspect(|rec| rec.set_sink(Box::new(sink)))
            }
            RerunTarget::Spawn => {
                let viewer =
                    find_rerun_with(&|name| std::env::var_os(name)).map_err(ReplayError::Rerun)?;
                let options = rerun::SpawnOptions {
                    executable_path: Some(viewer.to_string_lossy().into_owned()),
                    ..Default::default()
                };
                builder.spawn_opts(&options)
            }
            RerunTarget::Connect(url) => builder.connect_grpc_opts(url.clone()),
        };
        stream.map_err(|e| ReplayError::Rerun(format!("opening {self:?}: {e}")))
    }
}

/// The virtualenv `.ci/setup` creates (its `rerun-sdk` wheel puts the viewer in `bin/rerun`),
/// searched when `FLEXREC_VENV` is not set.
pub const DEFAULT_VENV: &str = "/var/tmp/flexrec-venv";

/// Whether `path` is a file someone may execute.
fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// The rerun viewer executable: `rerun` in a directory of `PATH`, else `bin/rerun` of the
/// virtualenv `.ci/setup` creates (`$FLEXREC_VENV`, default [`DEFAULT_VENV`]). The environment
/// is read through `var`. The error says where it looked and how to install the viewer.
pub fn find_rerun_with(
    var: &dyn Fn(&str) -> Option<OsString>,
) -> std::result::Result<PathBuf, String> {
    let on_path = var("PATH")
        .map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .unwrap_or_default()
        .into_iter()
        .filter(|dir| !dir.as_os_str().is_empty())
        .map(|dir| dir.join("rerun"))
        .find(|p| is_executable(p));
    if let Some(found) = on_path {
        return Ok(found);
    }
    let venv = var("FLEXREC_VENV")
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from(DEFAULT_VENV), PathBuf::from);
    let in_venv = venv.join("bin/rerun");
    if is_executable(&in_venv) {
        return Ok(in_venv);
    }
    let version = rerun::external::re_build_info::CrateVersion::LOCAL;
    Err(format!(
        "no rerun viewer to spawn: `rerun` is not on PATH and {} does not exist; install the \
         viewer this build logs for with `pip install rerun-sdk=={version}` (or `bash .ci/setup`, \
         which puts it in {}; FLEXREC_VENV names another virtualenv), or write the replay to a \
         file with --rrd OUT.rrd and open it later with `rerun OUT.rrd`",
        in_venv.display(),
        venv.join("bin").display()
    ))
}

/// Options of an [`Inspector`].
#[derive(Debug, Clone)]
pub struct InspectOptions {
    point_stride: usize,
    force_scale_m_per_n: f32,
    trail_samples: usize,
    trail_every: usize,
    blueprint: bool,
    point_clouds: bool,
    cloud_threads: usize,
}

impl Default for InspectOptions {
    fn default() -> Self {
        Self {
            point_stride: 4,
            force_scale_m_per_n: 0.01,
            trail_samples: 240,
            trail_every: 4,
            blueprint: true,
            point_clouds: true,
            cloud_threads: crate::workers::default_threads(),
        }
    }
}

impl InspectOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Deproject every `n`-th depth pixel in each direction. Default: 4 (1/16 of the pixels).
    pub fn point_stride(mut self, n: usize) -> Self {
        self.point_stride = n.max(1);
        self
    }
    /// Length of the wrench arrow per newton, m. Default: 0.01.
    pub fn force_scale_m_per_n(mut self, scale: f32) -> Self {
        self.force_scale_m_per_n = scale;
        self
    }
    /// Tip samples in the trailing path window. Default: 240 (2 s at 120 Hz).
    pub fn trail_samples(mut self, n: usize) -> Self {
        self.trail_samples = n.max(2);
        self
    }
    /// Log the trailing path on every `n`-th pose. Default: 4 (30 Hz at 120 Hz poses).
    pub fn trail_every(mut self, n: usize) -> Self {
        self.trail_every = n.max(1);
        self
    }
    /// Send the default blueprint (3D scene, camera views, plots). Default: true.
    pub fn blueprint(mut self, on: bool) -> Self {
        self.blueprint = on;
        self
    }
    /// Deproject depth images to point clouds. Default: true.
    pub fn point_clouds(mut self, on: bool) -> Self {
        self.point_clouds = on;
        self
    }
    /// Threads building point clouds (colour JPEG decoding, deprojection, logging). Default: the
    /// available parallelism, at most 8.
    pub fn cloud_threads(mut self, n: usize) -> Self {
        self.cloud_threads = n.max(1);
        self
    }
}

/// What an [`Inspector`] logged.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InspectStats {
    /// Messages logged (or used) per topic.
    pub messages_logged: u64,
    /// Colour images logged.
    pub images: u64,
    /// Depth images logged.
    pub depth_images: u64,
    /// Point clouds logged.
    pub point_clouds: u64,
    /// Of those, clouds coloured from a registered colour image.
    pub colored_point_clouds: u64,
    /// Points logged over all clouds.
    pub points: u64,
    /// Ground-truth meshes logged.
    pub meshes: u64,
    /// Messages skipped because they did not decode (each is warned about).
    pub undecodable: u64,
}

/// Where a message came from and when.
struct Stamp {
    topic: String,
    log_time_ns: u64,
    publish_time_ns: u64,
}

struct PendingDepth {
    stamp: Stamp,
    frame_id: String,
    raster: Raster,
}

/// Logs the records of one session, in file order, to a rerun recording stream.
pub struct Inspector {
    rec: rerun::RecordingStream,
    options: InspectOptions,
    tree: TransformTree,
    logged_frames: HashMap<String, bool>,
    pinholes: HashMap<String, Intrinsics>,
    intrinsics_by_frame: HashMap<String, Intrinsics>,
    /// Per depth frame: colour frames and depth images waiting to be paired.
    registration: HashMap<String, Registration>,
    clouds: Option<CloudPool>,
    waiting_for_frames: VecDeque<RawMessage>,
    trail: VecDeque<[f32; 3]>,
    path: Vec<[f32; 3]>,
    poses_seen: u64,
    first_log_time_ns: Option<u64>,
    frame_rate_hz: f64,
    blueprint_sent: bool,
    cameras: Vec<String>,
    /// Sync-screen corners in the world (from `calibration.json`).
    screen_corners: Vec<nalgebra::Point3<f64>>,
    /// Whether the file carried alignment residuals.
    alignment_plotted: bool,
    /// Whether robot data (wrench, contact) was plotted: drop sessions have none.
    robot_plotted: bool,
    /// Whether a plugin's scalars were plotted.
    plugins_plotted: bool,
    /// A plugin's mesh was logged (its 3D view is in the layout since).
    plugin_meshes: bool,
    /// Topics of the file's channels, in file order.
    topics: Vec<String>,
    /// `calibration.json`, once read.
    calibration: Option<serde_json::Value>,
    /// The layout sent before the first message, if the calibration came first.
    early_layout: Option<crate::layout::Layout>,
    /// What each mesh entity last logged of what changes rarely (its triangles).
    meshes: MeshLog,
    stats: InspectStats,
}

impl std::fmt::Debug for Inspector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Inspector")
            .field("options", &self.options)
            .field("stats", &self.stats)
            .finish()
    }
}

/// Messages of unknown frames held back until `/tf_static` names their parents; after this many
/// they are logged under `world` directly.
const MAX_WAITING_FOR_FRAMES: usize = 256;

/// Colour and depth samples closer than this are treated as one registered pair.
const REGISTRATION_WINDOW_NS: u64 = 10_000_000;

/// At most this many colour frames and this many depth images are held per camera while their
/// partners are awaited (streams of different chunk classes arrive up to a chunk apart)...
const MAX_HELD_PER_CAMERA: usize = 128;
/// ... and none older than this behind the newest of its stream (a chunk holds at most 1 s).
const MAX_HELD_SPAN_NS: u64 = 2_000_000_000;

/// Pairs the colour frames and depth images of one camera. Each stream arrives in log-time
/// order, but the two can be a chunk apart (they are stored in chunks of different compression
/// classes), so both sides wait here for their partner.
#[derive(Default)]
struct Registration {
    colors: VecDeque<(u64, ColorFrame)>,
    depths: VecDeque<PendingDepth>,
    /// Log time of the latest colour frame seen.
    last_color_ns: Option<u64>,
    /// Log time of the latest depth image seen.
    last_depth_ns: Option<u64>,
}

impl Registration {
    /// The colour frame nearest to `t` within the registration window.
    fn color_near(&self, t: u64) -> Option<ColorFrame> {
        self.colors
            .iter()
            .filter(|(tc, _)| tc.abs_diff(t) <= REGISTRATION_WINDOW_NS)
            .min_by_key(|(tc, _)| tc.abs_diff(t))
            .map(|(_, f)| f.clone())
    }

    /// Whether a colour frame for `t` may still arrive.
    fn may_still_get_color(&self, t: u64) -> bool {
        self.last_color_ns
            .is_none_or(|last| last <= t + REGISTRATION_WINDOW_NS)
    }

    /// Drops colour frames no depth image (held or still to come) can pair with.
    fn trim_colors(&mut self) {
        let oldest_needed = self
            .depths
            .front()
            .map(|d| d.stamp.log_time_ns)
            .into_iter()
            .chain(self.last_depth_ns)
            .min();
        if let Some(oldest) = oldest_needed {
            while self
                .colors
                .front()
                .is_some_and(|(t, _)| t + REGISTRATION_WINDOW_NS < oldest)
            {
                self.colors.pop_front();
            }
        }
        if let Some(newest) = self.last_color_ns {
            while self
                .colors
                .front()
                .is_some_and(|(t, _)| t + MAX_HELD_SPAN_NS < newest)
            {
                self.colors.pop_front();
            }
        }
        while self.colors.len() > MAX_HELD_PER_CAMERA {
            self.colors.pop_front();
        }
    }
}

impl Inspector {
    /// An inspector logging to `rec`.
    pub fn new(rec: rerun::RecordingStream, options: InspectOptions) -> Self {
        Self {
            rec,
            options,
            tree: TransformTree::new(4),
            logged_frames: HashMap::new(),
            pinholes: HashMap::new(),
            intrinsics_by_frame: HashMap::new(),
            registration: HashMap::new(),
            clouds: None,
            waiting_for_frames: VecDeque::new(),
            trail: VecDeque::new(),
            path: Vec::new(),
            poses_seen: 0,
            first_log_time_ns: None,
            frame_rate_hz: 30.0,
            blueprint_sent: false,
            cameras: Vec::new(),
            screen_corners: Vec::new(),
            alignment_plotted: false,
            robot_plotted: false,
            plugins_plotted: false,
            plugin_meshes: false,
            topics: Vec::new(),
            calibration: None,
            early_layout: None,
            meshes: MeshLog::default(),
            stats: InspectStats::default(),
        }
    }

    /// Handles a channel record (the layout sent with the first message is built from the
    /// channels and the calibration).
    pub fn channel(&mut self, topic: &str) {
        if !self.topics.iter().any(|t| t == topic) {
            self.topics.push(topic.to_string());
        }
    }

    /// Plugins log scalars beside this inspector: the blueprint gets their plot view.
    pub fn expect_plugin_scalars(&mut self) {
        self.plugins_plotted = true;
    }

    /// The recording stream everything is logged to.
    pub fn stream(&self) -> &rerun::RecordingStream {
        &self.rec
    }

    /// Logs a triangle mesh (world frame) at `entity` as [`MeshLog::log`] does.
    /// A plugin's mesh (`world/plugins/...`) puts the plugins' 3D view into the layout, at once.
    pub fn log_mesh(&mut self, entity: &str, mesh: &TriangleMesh, rgb: [u8; 3]) -> Result<()> {
        self.meshes.log(&self.rec, entity, mesh, rgb)?;
        self.plugin_mesh_seen(entity)
    }

    fn plugin_mesh_seen(&mut self, entity: &str) -> Result<()> {
        if self.plugin_meshes || !entity.starts_with("world/plugins/") {
            return Ok(());
        }
        self.plugin_meshes = true;
        if self.options.blueprint && self.blueprint_sent {
            self.send_blueprint()?;
        }
        Ok(())
    }

    /// What was logged so far.
    pub fn stats(&self) -> &InspectStats {
        &self.stats
    }

    fn err(e: impl std::fmt::Display) -> ReplayError {
        ReplayError::Rerun(e.to_string())
    }

    /// Handles a metadata record (`flexrec.session` sets the frame rate of the frame timeline).
    pub fn metadata(&mut self, name: &str, values: &std::collections::BTreeMap<String, String>) {
        if name == flexrec_schemas::mcap_io::SESSION_METADATA
            && let Some(fps) = values.get("ltc_fps").and_then(|v| v.parse::<f64>().ok())
            && fps > 0.0
        {
            self.frame_rate_hz = fps;
        }
        let text: String = values
            .iter()
            .map(|(k, v)| format!("- **{k}**: {v}\n"))
            .collect();
        let _ = self.rec.log_static(
            format!("session/{name}"),
            &rerun::TextDocument::from_markdown(text),
        );
    }

    /// Handles an attachment (`calibration.json` gives the sync-screen outline).
    pub fn attachment(&mut self, attachment: &Attachment) -> Result<()> {
        if attachment.name != "calibration.json" {
            return Ok(());
        }
        let value: serde_json::Value = serde_json::from_slice(&attachment.data)
            .map_err(|e| ReplayError::Calibration(format!("not JSON: {e}")))?;
        self.calibration = Some(value.clone());
        if let Some(corners) = value
            .pointer("/sync_screen/corners_world")
            .and_then(|c| c.as_array())
        {
            let mut outline: Vec<[f32; 3]> = Vec::with_capacity(corners.len() + 1);
            for (i, corner) in corners.iter().enumerate() {
                let xyz: Option<Vec<f64>> = corner
                    .as_array()
                    .map(|a| a.iter().filter_map(|v| v.as_f64()).collect());
                match xyz {
                    Some(p) if p.len() == 3 => {
                        outline.push([p[0] as f32, p[1] as f32, p[2] as f32])
                    }
                    _ => {
                        return Err(ReplayError::Calibration(format!(
                            "sync_screen.corners_world[{i}] is {corner}, expected [x, y, z]"
                        )));
                    }
                }
            }
            self.screen_corners = outline
                .iter()
                .map(|p| nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect();
            if let Some(first) = outline.first().copied() {
                outline.push(first);
            }
            self.rec
                .log_static(
                    "world/sync_screen",
                    &rerun::LineStrips3D::new([outline])
                        .with_colors([rerun::Color::from_rgb(255, 255, 255)]),
                )
                .map_err(Self::err)?;
        }
        Ok(())
    }

    fn set_time(&mut self, log_time_ns: u64, publish_time_ns: u64) {
        let frame = self.frame_index(log_time_ns);
        self.rec
            .set_timestamp_nanos_since_epoch(SESSION_TIMELINE, log_time_ns as i64);
        self.rec
            .set_timestamp_nanos_since_epoch(DEVICE_TIMELINE, publish_time_ns as i64);
        self.rec.set_time_sequence(FRAME_TIMELINE, frame);
    }

    /// The `frame` timeline index of `log_time_ns` (the first message is frame 0).
    fn frame_index(&mut self, log_time_ns: u64) -> i64 {
        let first = *self.first_log_time_ns.get_or_insert(log_time_ns);
        (log_time_ns.saturating_sub(first) as f64 * self.frame_rate_hz * 1e-9).floor() as i64
    }

    /// The entity of `frame` (its chain of parents below `world`), if the chain is known.
    fn entity_of(&self, frame: &str) -> Option<String> {
        if frame == WORLD_FRAME {
            return Some(WORLD_FRAME.to_string());
        }
        let chain = self.tree.chain(frame)?;
        Some(format!("{WORLD_FRAME}/{}", chain.join("/")))
    }

    /// Handles one message.
    pub fn message(&mut self, msg: &RawMessage) -> Result<()> {
        if !self.blueprint_sent {
            self.blueprint_sent = true;
            self.rec
                .log_static(WORLD_FRAME, &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
                .map_err(Self::err)?;
            // The layout before any data, so a viewer shows it while the file streams in.
            if self.options.blueprint
                && let Some(calibration) = &self.calibration
            {
                let mut layout = crate::layout::Layout::predict(
                    self.topics.iter().map(String::as_str),
                    calibration,
                );
                layout.plugins |= self.plugins_plotted;
                layout.send(&self.rec)?;
                self.early_layout = Some(layout);
            }
        }
        let result = self.dispatch(msg);
        match result {
            Err(ReplayError::Message { reason, .. }) => {
                self.stats.undecodable += 1;
                tracing::warn!(
                    topic = %msg.channel.topic,
                    log_time_ns = msg.log_time_ns,
                    "skipped: {reason}"
                );
                Ok(())
            }
            other => other,
        }
    }

    fn decode<M: RosMessage>(msg: &RawMessage) -> Result<M> {
        msg.decode::<M>().map_err(|e| ReplayError::Message {
            path: PathBuf::new(),
            topic: msg.channel.topic.clone(),
            log_time_ns: msg.log_time_ns,
            reason: e.to_string(),
        })
    }

    fn dispatch(&mut self, msg: &RawMessage) -> Result<()> {
        use flexrec_schemas::{flexrec_msgs, geometry_msgs, sensor_msgs, tf2_msgs};
        let type_name = msg.channel.type_name();
        let topic = msg.channel.topic.as_str();
        match type_name {
            t if t == tf2_msgs::TFMessage::TYPE_NAME => {
                let tf: TFMessage = Self::decode(msg)?;
                self.transforms(msg, &tf, topic == flexrec_schemas::topics::TF_STATIC.name())?;
            }
            t if t == geometry_msgs::PoseStamped::TYPE_NAME => {
                let pose: PoseStamped = Self::decode(msg)?;
                self.pose(msg, &pose)?;
            }
            t if t == geometry_msgs::WrenchStamped::TYPE_NAME => {
                let wrench: WrenchStamped = Self::decode(msg)?;
                self.wrench(msg, &wrench)?;
            }
            t if t == flexrec_msgs::Contact::TYPE_NAME => {
                let contact: Contact = Self::decode(msg)?;
                self.contact(msg, &contact)?;
            }
            t if t == flexrec_msgs::TriangleMesh::TYPE_NAME => {
                let mesh: TriangleMesh = Self::decode(msg)?;
                self.set_time(msg.log_time_ns, msg.publish_time_ns);
                // The capture system's mesh is the scene's; a plugin's output read back from a
                // file (`/plugins/<plugin>/<name>`) goes where the live plugin logs it.
                match topic.strip_prefix("/plugins/") {
                    Some(rest) => {
                        let entity = format!("world/plugins/{rest}");
                        self.meshes
                            .log(&self.rec, &entity, &mesh, PLUGIN_MESH_RGB)?;
                        self.plugin_mesh_seen(&entity)?;
                    }
                    None => {
                        self.meshes
                            .log(&self.rec, "world/mesh", &mesh, [200, 120, 60])?;
                    }
                }
                self.stats.meshes += 1;
            }
            t if t == flexrec_msgs::Scalars::TYPE_NAME => {
                let scalars: flexrec_msgs::Scalars = Self::decode(msg)?;
                self.scalars(msg, &scalars)?;
            }
            t if t == sensor_msgs::CameraInfo::TYPE_NAME => {
                let info: CameraInfo = Self::decode(msg)?;
                if let Some(intr) = Intrinsics::from_camera_info(&info) {
                    self.intrinsics_by_frame
                        .insert(info.header.frame_id.clone(), intr);
                }
                return Ok(());
            }
            t if t == sensor_msgs::CompressedImage::TYPE_NAME
                || t == sensor_msgs::Image::TYPE_NAME =>
            {
                self.image_message(msg)?;
                return Ok(());
            }
            _ => return Ok(()),
        }
        self.stats.messages_logged += 1;
        Ok(())
    }

    fn transforms(&mut self, msg: &RawMessage, tf: &TFMessage, is_static: bool) -> Result<()> {
        self.set_time(msg.log_time_ns, msg.publish_time_ns);
        for t in &tf.transforms {
            let iso = geometry::transform_to_isometry(&t.transform);
            let parent = t.header.frame_id.as_str();
            let child = t.child_frame_id.as_str();
            if is_static {
                self.tree.set_static(parent, child, iso);
            } else {
                self.tree.push_dynamic(parent, child, msg.log_time_ns, iso);
            }
            let Some(entity) = self.entity_of(child) else {
                continue;
            };
            let transform = to_rerun_transform(&iso);
            if is_static {
                self.rec
                    .log_static(entity.clone(), &transform)
                    .map_err(Self::err)?;
            } else {
                self.rec
                    .log(entity.clone(), &transform)
                    .map_err(Self::err)?;
            }
            self.logged_frames.insert(child.to_string(), true);
        }
        // Images that waited for their frame's parent.
        let waiting: Vec<RawMessage> = self.waiting_for_frames.drain(..).collect();
        for m in waiting {
            self.image_message(&m)?;
        }
        Ok(())
    }

    /// Recorded scalars: alignment residuals per camera, plugin outputs, anything else under
    /// `plots/<topic>`.
    fn scalars(
        &mut self,
        msg: &RawMessage,
        s: &flexrec_schemas::flexrec_msgs::Scalars,
    ) -> Result<()> {
        self.set_time(msg.log_time_ns, msg.publish_time_ns);
        let topic = msg.channel.topic.as_str();
        if topic == flexrec_schemas::topics::ALIGNMENT_RESIDUALS.name() {
            let camera = s.header.frame_id.as_str();
            if let Some(r) = s.get("residual_ms") {
                // Outliers apart, so the plot shows what the fit used.
                let name = if s.get("inlier") == Some(0.0) {
                    "outlier_ms"
                } else {
                    "residual_ms"
                };
                self.rec
                    .log(
                        format!("plots/alignment/{camera}/{name}"),
                        &rerun::Scalars::new([r]),
                    )
                    .map_err(Self::err)?;
                self.alignment_plotted = true;
            }
            return Ok(());
        }
        let base = match topic
            .strip_prefix("/plugins/")
            .and_then(|t| t.strip_suffix("/scalars"))
        {
            Some(plugin) => {
                self.plugins_plotted = true;
                format!("plugins/{plugin}")
            }
            None => format!("plots/{}", topic.trim_start_matches('/')),
        };
        for (name, value) in s.names.iter().zip(&s.values) {
            self.rec
                .log(format!("{base}/{name}"), &rerun::Scalars::new([*value]))
                .map_err(Self::err)?;
        }
        Ok(())
    }

    /// Outlines the sync screen in the image of every camera that does not move.
    fn log_screen_in_cameras(&self) -> Result<()> {
        if self.screen_corners.len() < 3 {
            return Ok(());
        }
        let mut frames: Vec<(&String, &Intrinsics)> = self.pinholes.iter().collect();
        frames.sort_by(|a, b| a.0.cmp(b.0));
        for (frame, intr) in frames {
            // Colour cameras that do not move (the screen is read in colour images).
            if !self.tree.is_static_chain(frame) || frame.contains("_depth_") {
                continue;
            }
            let (Some(pose), Some(entity)) = (self.tree.in_world(frame, 0), self.entity_of(frame))
            else {
                continue;
            };
            let to_camera = pose.inverse();
            let mut outline: Vec<[f32; 2]> = Vec::with_capacity(self.screen_corners.len() + 1);
            for corner in &self.screen_corners {
                match intr.project(&(to_camera * corner)) {
                    Some((u, v)) => outline.push([u as f32, v as f32]),
                    None => break,
                }
            }
            let inside = |p: &[f32; 2]| {
                p[0] >= 0.0 && p[1] >= 0.0 && p[0] < intr.width as f32 && p[1] < intr.height as f32
            };
            if outline.len() != self.screen_corners.len() || !outline.iter().any(inside) {
                continue;
            }
            outline.push(outline[0]);
            self.rec
                .log_static(
                    format!("{entity}/image/sync_screen"),
                    &rerun::LineStrips2D::new([outline])
                        .with_colors([rerun::Color::from_rgb(255, 255, 0)]),
                )
                .map_err(Self::err)?;
        }
        Ok(())
    }

    fn pose(&mut self, msg: &RawMessage, pose: &PoseStamped) -> Result<()> {
        self.set_time(msg.log_time_ns, msg.publish_time_ns);
        let iso = geometry::pose_to_isometry(&pose.pose);
        let tip = geometry::stick_tip(&iso);
        let p = [tip.x as f32, tip.y as f32, tip.z as f32];
        self.path.push(p);
        self.trail.push_back(p);
        while self.trail.len() > self.options.trail_samples {
            self.trail.pop_front();
        }
        self.poses_seen += 1;
        if self
            .poses_seen
            .is_multiple_of(self.options.trail_every as u64)
        {
            let strip: Vec<[f32; 3]> = self.trail.iter().copied().collect();
            self.rec
                .log(
                    "world/ee_trail",
                    &rerun::LineStrips3D::new([strip])
                        .with_colors([rerun::Color::from_rgb(80, 200, 255)]),
                )
                .map_err(Self::err)?;
        }
        Ok(())
    }

    fn wrench(&mut self, msg: &RawMessage, w: &WrenchStamped) -> Result<()> {
        self.set_time(msg.log_time_ns, msg.publish_time_ns);
        self.robot_plotted = true;
        let f = w.wrench.force;
        let t = w.wrench.torque;
        for (name, v) in [
            ("plots/force/x", f.x),
            ("plots/force/y", f.y),
            ("plots/force/z", f.z),
            ("plots/torque/x", t.x),
            ("plots/torque/y", t.y),
            ("plots/torque/z", t.z),
        ] {
            self.rec
                .log(name, &rerun::Scalars::new([v]))
                .map_err(Self::err)?;
        }
        if let Some(origin) = self.path.last().copied() {
            let s = self.options.force_scale_m_per_n;
            self.rec
                .log(
                    "world/wrench",
                    &rerun::Arrows3D::from_vectors([[
                        f.x as f32 * s,
                        f.y as f32 * s,
                        f.z as f32 * s,
                    ]])
                    .with_origins([origin])
                    .with_colors([rerun::Color::from_rgb(255, 60, 60)]),
                )
                .map_err(Self::err)?;
        }
        Ok(())
    }

    fn contact(&mut self, msg: &RawMessage, c: &Contact) -> Result<()> {
        self.set_time(msg.log_time_ns, msg.publish_time_ns);
        self.robot_plotted = true;
        self.rec
            .log(
                "plots/contact/normal_force_n",
                &rerun::Scalars::new([c.normal_force_n]),
            )
            .map_err(Self::err)?;
        if c.in_contact {
            self.rec
                .log(
                    "world/contact",
                    &rerun::Points3D::new([[c.point.x as f32, c.point.y as f32, c.point.z as f32]])
                        .with_radii([0.004])
                        .with_colors([rerun::Color::from_rgb(255, 220, 0)]),
                )
                .map_err(Self::err)?;
        } else {
            self.rec
                .log("world/contact", &rerun::Clear::flat())
                .map_err(Self::err)?;
        }
        Ok(())
    }

    fn image_message(&mut self, msg: &RawMessage) -> Result<()> {
        self.image(msg, true)
    }

    fn message_error(msg: &RawMessage, reason: String) -> ReplayError {
        ReplayError::Message {
            path: PathBuf::new(),
            topic: msg.channel.topic.clone(),
            log_time_ns: msg.log_time_ns,
            reason,
        }
    }

    fn image(&mut self, msg: &RawMessage, may_wait: bool) -> Result<()> {
        let compressed = msg.channel.type_name() == CompressedImage::TYPE_NAME;
        // The pixels stay in the buffer the file's chunk was read into, shared by every part
        // of the replay that keeps them.
        let (frame_id, raw, jpeg) = if compressed {
            let img = msg
                .decode_compressed_image()
                .map_err(|e| Self::message_error(msg, e.to_string()))?;
            (img.header.frame_id.clone(), None, Some(img))
        } else {
            let img = msg
                .decode_image()
                .map_err(|e| Self::message_error(msg, e.to_string()))?;
            (img.header.frame_id.clone(), Some(img), None)
        };
        let entity = match self.entity_of(&frame_id) {
            Some(e) => e,
            None if may_wait && self.waiting_for_frames.len() < MAX_WAITING_FOR_FRAMES => {
                self.waiting_for_frames.push_back(msg.clone());
                return Ok(());
            }
            None => format!("{WORLD_FRAME}/{frame_id}"),
        };
        self.set_time(msg.log_time_ns, msg.publish_time_ns);
        let image_entity = format!("{entity}/image");
        if let Some(intr) = self.intrinsics_by_frame.get(&frame_id).copied()
            && self.pinholes.get(&frame_id) != Some(&intr)
        {
            self.pinholes.insert(frame_id.clone(), intr);
            let pinhole = rerun::Pinhole::new([
                [intr.fx as f32, 0.0, 0.0],
                [0.0, intr.fy as f32, 0.0],
                [intr.cx as f32, intr.cy as f32, 1.0],
            ])
            .with_resolution([intr.width as f32, intr.height as f32])
            .with_image_plane_distance(0.1);
            self.rec
                .log_static(image_entity.clone(), &pinhole)
                .map_err(Self::err)?;
            if !self.cameras.contains(&image_entity) {
                self.cameras.push(image_entity.clone());
            }
        }
        let times = Stamp {
            topic: msg.channel.topic.clone(),
            log_time_ns: msg.log_time_ns,
            publish_time_ns: msg.publish_time_ns,
        };
        if let Some(jpeg) = jpeg {
            // Colour for the clouds of a registered depth camera (Kinect): decoded only when a
            // depth stream of the same camera is known.
            let depth_frame = frame_id.replace("_color_", "_depth_");
            let wanted = self.options.point_clouds
                && depth_frame != frame_id
                && self.intrinsics_by_frame.contains_key(&depth_frame);
            // Decoded by the cloud thread that needs it.
            let blob = rerun::external::arrow::buffer::Buffer::from(jpeg.data);
            let kept = wanted.then(|| ColorFrame::Jpeg(blob.clone()));
            self.rec
                .log(
                    image_entity,
                    &rerun::EncodedImage::new(blob).with_media_type(rerun::MediaType::JPEG),
                )
                .map_err(Self::err)?;
            self.stats.images += 1;
            self.stats.messages_logged += 1;
            if let Some(frame) = kept {
                self.color_arrived(frame_id, msg.log_time_ns, frame)?;
            }
            return Ok(());
        }
        let Some(img) = raw else { return Ok(()) };
        let encoding = img.encoding.clone();
        match encoding.as_str() {
            "rgb8" | "bgr8" | "mono8" => {
                let bytes_per_px = if encoding == "mono8" { 1 } else { 3 };
                let raster = Raster::new(img, bytes_per_px)
                    .map_err(|reason| Self::message_error(msg, reason))?;
                let (w, h) = (raster.width, raster.height);
                let tight = raster.dense();
                let archetype = match encoding.as_str() {
                    "rgb8" => rerun::Image::from_rgb24(tight, [w, h]),
                    "mono8" => rerun::Image::from_l8(tight, [w, h]),
                    _ => rerun::Image::from_color_model_and_bytes(
                        tight,
                        [w, h],
                        rerun::ColorModel::BGR,
                        rerun::ChannelDatatype::U8,
                    ),
                };
                self.rec.log(image_entity, &archetype).map_err(Self::err)?;
                self.stats.images += 1;
                self.stats.messages_logged += 1;
                if encoding == "rgb8" {
                    let frame = ColorFrame::Raster(std::sync::Arc::new(raster));
                    self.color_arrived(frame_id, msg.log_time_ns, frame)?;
                }
            }
            "16UC1" | "mono16" => {
                let raster =
                    Raster::new(img, 2).map_err(|reason| Self::message_error(msg, reason))?;
                // Encoded (RVL) and logged by a cloud thread.
                let frame_index = self.frame_index(msg.log_time_ns);
                self.cloud_pool()?.submit_depth(DepthJob {
                    entity: image_entity,
                    log_time_ns: msg.log_time_ns,
                    publish_time_ns: msg.publish_time_ns,
                    frame_index,
                    depth: raster.clone(),
                });
                self.stats.depth_images += 1;
                self.stats.messages_logged += 1;
                if self.options.point_clouds {
                    self.depth_arrived(PendingDepth {
                        stamp: times,
                        frame_id,
                        raster,
                    })?;
                }
            }
            other => {
                tracing::debug!(topic = %msg.channel.topic, "image encoding {other} not shown");
            }
        }
        Ok(())
    }

    fn color_arrived(
        &mut self,
        color_frame: String,
        log_time_ns: u64,
        frame: ColorFrame,
    ) -> Result<()> {
        let depth_frame = color_frame.replace("_color_", "_depth_");
        let reg = self.registration.entry(depth_frame).or_default();
        reg.colors.push_back((log_time_ns, frame));
        reg.last_color_ns = Some(log_time_ns);
        // Held depth images this frame pairs with, or that no later colour frame can.
        let mut ready: Vec<(PendingDepth, Option<ColorFrame>)> = Vec::new();
        let mut keep = VecDeque::new();
        while let Some(d) = reg.depths.pop_front() {
            let t = d.stamp.log_time_ns;
            if let Some(c) = reg.color_near(t) {
                ready.push((d, Some(c)));
            } else if !reg.may_still_get_color(t) {
                ready.push((d, None));
            } else {
                keep.push_back(d);
            }
        }
        reg.depths = keep;
        reg.trim_colors();
        for (d, c) in ready {
            self.log_cloud(d, c)?;
        }
        Ok(())
    }

    fn depth_arrived(&mut self, pending: PendingDepth) -> Result<()> {
        let color_frame = pending.frame_id.replace("_depth_", "_color_");
        // Colour is awaited only from a camera that has one (its camera_info or a frame seen).
        let has_color = self.intrinsics_by_frame.contains_key(&color_frame)
            || self.registration.contains_key(&pending.frame_id);
        let reg = self
            .registration
            .entry(pending.frame_id.clone())
            .or_default();
        let t = pending.stamp.log_time_ns;
        reg.last_depth_ns = Some(t);
        let mut ready: Vec<(PendingDepth, Option<ColorFrame>)> = Vec::new();
        if let Some(c) = reg.color_near(t) {
            ready.push((pending, Some(c)));
        } else if !has_color || !reg.may_still_get_color(t) {
            ready.push((pending, None));
        } else {
            reg.depths.push_back(pending);
            while reg.depths.len() > MAX_HELD_PER_CAMERA
                || reg
                    .depths
                    .front()
                    .is_some_and(|d| d.stamp.log_time_ns + MAX_HELD_SPAN_NS < t)
            {
                if let Some(oldest) = reg.depths.pop_front() {
                    ready.push((oldest, None));
                }
            }
        }
        reg.trim_colors();
        for (d, c) in ready {
            self.log_cloud(d, c)?;
        }
        Ok(())
    }

    fn log_cloud(&mut self, pending: PendingDepth, color: Option<ColorFrame>) -> Result<()> {
        let PendingDepth {
            stamp,
            frame_id: depth_frame,
            raster,
        } = pending;
        let Some(intr) = self.intrinsics_by_frame.get(&depth_frame).copied() else {
            return Ok(());
        };
        let Some(entity) = self.entity_of(&depth_frame) else {
            return Ok(());
        };
        let color_frame = depth_frame.replace("_depth_", "_color_");
        let color = color.and_then(|frame| {
            let intrinsics = *self.intrinsics_by_frame.get(&color_frame)?;
            let color_in_depth = relative_static(&self.tree, &color_frame, &depth_frame)?;
            Some(ColorJob {
                frame,
                color_in_depth,
                intrinsics,
            })
        });
        let frame_index = self.frame_index(stamp.log_time_ns);
        let job = CloudJob {
            topic: stamp.topic,
            entity,
            log_time_ns: stamp.log_time_ns,
            publish_time_ns: stamp.publish_time_ns,
            frame_index,
            depth: raster,
            intrinsics: intr,
            stride: self.options.point_stride,
            color,
        };
        self.cloud_pool()?.submit(job);
        Ok(())
    }

    /// The cloud threads, started on first use.
    fn cloud_pool(&mut self) -> Result<&CloudPool> {
        if self.clouds.is_none() {
            let pool = CloudPool::new(&self.rec, self.options.cloud_threads)
                .map_err(|e| ReplayError::Rerun(format!("starting the cloud threads: {e}")))?;
            self.clouds = Some(pool);
        }
        self.clouds
            .as_ref()
            .ok_or_else(|| ReplayError::Rerun("no cloud threads".into()))
    }

    /// Flushes pending work (held depth images, the whole tip path) and sends the blueprint.
    pub fn finish(&mut self) -> Result<InspectStats> {
        let waiting: Vec<RawMessage> = self.waiting_for_frames.drain(..).collect();
        for m in waiting {
            // Their parents never arrived: log them under `world`.
            self.image(&m, false)?;
        }
        // Depth images whose colour never came.
        let held: Vec<PendingDepth> = self
            .registration
            .drain()
            .flat_map(|(_, reg)| reg.depths)
            .collect();
        for p in held {
            self.log_cloud(p, None)?;
        }
        if !self.path.is_empty() {
            self.rec
                .log_static(
                    "world/ee_path",
                    &rerun::LineStrips3D::new([self.path.clone()])
                        .with_colors([rerun::Color::from_rgb(40, 120, 200)]),
                )
                .map_err(Self::err)?;
        }
        if let Some(mut pool) = self.clouds.take() {
            pool.finish();
            let c = &pool.counts;
            use std::sync::atomic::Ordering::Relaxed;
            self.stats.point_clouds += c.clouds.load(Relaxed);
            self.stats.colored_point_clouds += c.colored.load(Relaxed);
            self.stats.points += c.points.load(Relaxed);
            self.stats.undecodable += c.undecodable.load(Relaxed);
        }
        self.log_screen_in_cameras()?;
        if self.options.blueprint {
            self.send_blueprint()?;
        }
        self.rec.flush_blocking().map_err(Self::err)?;
        Ok(self.stats.clone())
    }

    /// Sends the layout of what was logged, unless the layout sent before the data already
    /// shows all of it.
    fn send_blueprint(&self) -> Result<()> {
        // What the early layout showed stays where it was; views it lacked come after it.
        let early = self.early_layout.as_ref();
        let mut images: Vec<String> = early.map(|l| l.images.clone()).unwrap_or_default();
        let later: Vec<String> = (self.cameras.iter())
            .filter(|c| !images.contains(c))
            .cloned()
            .collect();
        images.extend(later);
        let seen = crate::layout::Layout {
            images,
            robot: self.robot_plotted || early.is_some_and(|l| l.robot),
            plugins: self.plugins_plotted || early.is_some_and(|l| l.plugins),
            alignment: self.alignment_plotted || early.is_some_and(|l| l.alignment),
            plugin_meshes: self.plugin_meshes || early.is_some_and(|l| l.plugin_meshes),
            eye: self
                .calibration
                .as_ref()
                .and_then(crate::layout::Layout::eye),
        };
        if self.early_layout.as_ref().is_some_and(|l| l.covers(&seen)) {
            return Ok(());
        }
        seen.send(&self.rec)
    }
}

/// The pose of frame `a` in frame `b`: directly when both hang off the same parent, else through
/// the world (any moving part of a shared chain cancels).
fn relative_static(tree: &TransformTree, a: &str, b: &str) -> Option<Isometry3<f64>> {
    if tree.parent(a).is_some() && tree.parent(a) == tree.parent(b) {
        return Some(tree.local(b, 0)?.inverse() * tree.local(a, 0)?);
    }
    let a_world = tree.in_world(a, 0)?;
    let b_world = tree.in_world(b, 0)?;
    Some(b_world.inverse() * a_world)
}

fn to_rerun_transform(iso: &Isometry3<f64>) -> rerun::Transform3D {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    rerun::Transform3D::from_translation_rotation(
        [t.x as f32, t.y as f32, t.z as f32],
        rerun::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32]),
    )
}

/// The triangles (and colouring) each mesh entity last logged.
///
/// A deforming mesh keeps its triangles from frame to frame (the capture system's ground truth,
/// a reconstruction plugin's template): they are logged with the first frame and again only when
/// they change, and every other frame logs its vertex positions alone. The viewer joins each
/// component at its latest time (latest-at), so every frame still shows the whole mesh; the
/// indices (two thirds of a mesh's bytes) stop being repeated in the `.rrd`.
#[derive(Debug, Default)]
pub struct MeshLog {
    logged: std::sync::Mutex<HashMap<String, MeshTopology>>,
}

/// What [`MeshLog`] last logged of one entity.
#[derive(Debug, PartialEq)]
struct MeshTopology {
    vertices: usize,
    triangles: Vec<u32>,
    vertex_colors: bool,
    rgb: [u8; 3],
}

impl MeshLog {
    /// Logs a triangle mesh (world frame) at `entity`, with a uniform colour `rgb` unless it has
    /// vertex colours: the whole mesh (every other `Mesh3D` field cleared) the first time and
    /// whenever its vertex count, triangles or colouring change, else its vertex positions (and
    /// vertex colours) alone.
    pub fn log(
        &self,
        rec: &rerun::RecordingStream,
        entity: &str,
        mesh: &TriangleMesh,
        rgb: [u8; 3],
    ) -> Result<()> {
        let positions = mesh
            .vertices
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32]);
        let n = mesh.vertices.len();
        let vertex_colors = mesh.vertex_colors.len() == 3 * n && n > 0;
        let mut logged = self
            .logged
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let same = logged.get(entity).is_some_and(|t| {
            t.vertices == n
                && t.vertex_colors == vertex_colors
                && t.rgb == rgb
                && t.triangles == mesh.triangles
        });
        let mut archetype = if same {
            rerun::Mesh3D::update_fields().with_vertex_positions(positions)
        } else {
            let triangles: Vec<[u32; 3]> = mesh
                .triangles
                .chunks_exact(3)
                .filter(|t| t.iter().all(|&i| (i as usize) < n))
                .map(|t| [t[0], t[1], t[2]])
                .collect();
            let full = rerun::Mesh3D::clear_fields()
                .with_vertex_positions(positions)
                .with_triangle_indices(triangles);
            logged.insert(
                entity.to_string(),
                MeshTopology {
                    vertices: n,
                    triangles: mesh.triangles.clone(),
                    vertex_colors,
                    rgb,
                },
            );
            if vertex_colors {
                full
            } else {
                full.with_albedo_factor([rgb[0], rgb[1], rgb[2], 255])
            }
        };
        if vertex_colors {
            archetype = archetype.with_vertex_colors(
                mesh.vertex_colors
                    .chunks_exact(3)
                    .map(|c| rerun::Color::from_rgb(c[0], c[1], c[2])),
            );
        }
        rec.log(entity, &archetype)
            .map_err(|e| ReplayError::Rerun(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn color(tag: u8) -> ColorFrame {
        ColorFrame::Jpeg(rerun::external::arrow::buffer::Buffer::from_vec(vec![tag]))
    }

    fn tag(frame: &ColorFrame) -> u8 {
        match frame {
            ColorFrame::Jpeg(jpeg) => jpeg[0],
            ColorFrame::Raster(_) => u8::MAX,
        }
    }

    fn depth(t_ns: u64) -> PendingDepth {
        let img = flexrec_schemas::sensor_msgs::SharedImage {
            header: Default::default(),
            width: 2,
            height: 1,
            step: 4,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            data: vec![0; 4].into(),
        };
        PendingDepth {
            stamp: Stamp {
                topic: "/d".into(),
                log_time_ns: t_ns,
                publish_time_ns: t_ns,
            },
            frame_id: "cam_depth_optical".into(),
            raster: Raster::new(img, 2).expect("raster"),
        }
    }

    fn with_colors(times_ns: &[u64]) -> Registration {
        let mut reg = Registration::default();
        for (i, &t) in times_ns.iter().enumerate() {
            reg.colors.push_back((t, color(i as u8)));
            reg.last_color_ns = Some(t);
        }
        reg
    }

    #[test]
    fn a_depth_image_pairs_with_the_nearest_colour_frame_within_the_window() {
        let reg = with_colors(&[0, 33 * MS, 66 * MS]);
        assert_eq!(reg.color_near(35 * MS).as_ref().map(tag), Some(1));
        assert_eq!(reg.color_near(62 * MS).as_ref().map(tag), Some(2));
        // 16 ms from both neighbours: outside the 10 ms window.
        assert!(reg.color_near(50 * MS).is_none());
    }

    #[test]
    fn a_colour_frame_may_still_come_until_the_colour_stream_has_passed() {
        let reg = with_colors(&[0, 33 * MS, 66 * MS]);
        // The colour stream is at 66 ms: a depth image at 70 ms may still get its frame...
        assert!(reg.may_still_get_color(70 * MS));
        // ... one at 50 ms cannot any more (colour frames arrive in time order).
        assert!(!reg.may_still_get_color(50 * MS));
        // Nothing seen yet: wait.
        assert!(Registration::default().may_still_get_color(0));
    }

    #[test]
    fn colour_frames_no_depth_image_can_use_are_dropped() {
        let mut reg = with_colors(&[0, 33 * MS, 66 * MS, 100 * MS]);
        reg.last_depth_ns = Some(70 * MS);
        reg.trim_colors();
        let kept: Vec<u64> = reg.colors.iter().map(|(t, _)| *t).collect();
        assert_eq!(kept, [66 * MS, 100 * MS]);
        // A held depth image keeps the frames around its own time.
        let mut reg = with_colors(&[0, 33 * MS, 66 * MS, 100 * MS]);
        reg.last_depth_ns = Some(70 * MS);
        reg.depths.push_back(depth(30 * MS));
        reg.trim_colors();
        assert_eq!(reg.colors.len(), 3, "the frame at 33 ms is still needed");
    }

    #[test]
    fn without_depth_images_colour_frames_are_held_for_two_seconds_at_most() {
        let times: Vec<u64> = (0..150).map(|i| i * 33 * MS).collect();
        let mut reg = with_colors(&times);
        reg.trim_colors();
        let span = reg.colors.back().unwrap().0 - reg.colors.front().unwrap().0;
        assert!(span <= MAX_HELD_SPAN_NS, "{span} ns held");
        assert!(reg.colors.len() <= MAX_HELD_PER_CAMERA);
    }

    /// Writes an executable (mode 0755, or `mode`) script at `dir/name`.
    fn script(dir: &Path, name: &str, mode: u32) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        std::fs::create_dir_all(dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, "#!/bin/sh\n").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    fn env(vars: Vec<(&'static str, OsString)>) -> impl Fn(&str) -> Option<OsString> {
        move |name| {
            vars.iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| v.clone())
        }
    }

    #[test]
    fn the_viewer_is_found_on_path_first_then_in_the_virtualenv() {
        let tmp = tempfile::tempdir().unwrap();
        let bin_a = tmp.path().join("a");
        let bin_b = tmp.path().join("b");
        let venv = tmp.path().join("venv");
        std::fs::create_dir_all(&bin_a).unwrap();
        let in_venv = script(&venv.join("bin"), "rerun", 0o755);
        let on_path = script(&bin_b, "rerun", 0o755);
        let path = std::env::join_paths([&bin_a, &bin_b]).unwrap();

        // PATH wins: the first directory holding an executable `rerun`.
        let both = env(vec![
            ("PATH", path.clone()),
            ("FLEXREC_VENV", venv.clone().into()),
        ]);
        assert_eq!(find_rerun_with(&both).unwrap(), on_path);

        // Not on PATH: the virtualenv's.
        let venv_only = env(vec![
            ("PATH", bin_a.clone().into()),
            ("FLEXREC_VENV", venv.clone().into()),
        ]);
        assert_eq!(find_rerun_with(&venv_only).unwrap(), in_venv);

        // A `rerun` that is not executable does not count.
        let not_exec = script(&bin_a, "rerun", 0o644);
        assert!(not_exec.is_file());
        assert_eq!(find_rerun_with(&venv_only).unwrap(), in_venv);
    }

    #[test]
    fn a_missing_viewer_is_an_error_that_says_where_it_looked_and_what_to_install() {
        let tmp = tempfile::tempdir().unwrap();
        let venv = tmp.path().join("no-venv");
        let none = env(vec![
            ("PATH", tmp.path().as_os_str().to_owned()),
            ("FLEXREC_VENV", venv.clone().into()),
        ]);
        let err = find_rerun_with(&none).unwrap_err();
        let version = rerun::external::re_build_info::CrateVersion::LOCAL.to_string();
        for part in [
            "not on PATH".to_owned(),
            venv.join("bin/rerun").display().to_string(),
            format!("pip install rerun-sdk=={version}"),
            "bash .ci/setup".to_owned(),
            "--rrd OUT.rrd".to_owned(),
        ] {
            assert!(err.contains(&part), "{part:?} missing from: {err}");
        }
        // Without FLEXREC_VENV the default virtualenv is the one named.
        let unset = env(vec![("PATH", tmp.path().as_os_str().to_owned())]);
        match find_rerun_with(&unset) {
            Ok(found) => assert_eq!(found, Path::new(DEFAULT_VENV).join("bin/rerun")),
            Err(err) => assert!(err.contains(&format!("{DEFAULT_VENV}/bin/rerun")), "{err}"),
        }
    }
}
