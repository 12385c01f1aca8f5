//! One pass over a recording: rerun inspection, plugins and the plugin output file together.

use crate::inspect::{InspectOptions, InspectStats, Inspector};
use crate::plugin::{Bundle, OutputItem, Outputs, Plugin, Synchronizer};
use crate::{ReplayError, Result};
use flexrec_schemas::RosMessage;
use flexrec_schemas::flexrec_msgs::Scalars;
use flexrec_schemas::mcap_io::{FileEvent, McapReader, McapWriter, Qos, WriterOptions, qos_of};
use flexrec_schemas::tools::Selection;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Progress of a pass, handed to the progress callback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Bytes of the input consumed.
    pub bytes_read: u64,
    /// Input size in bytes.
    pub bytes_total: u64,
    /// Messages read.
    pub messages: u64,
}

/// What a pass did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplaySummary {
    /// Messages read from the input.
    pub messages: u64,
    /// First and last log time of the input, ns.
    pub log_time_range_ns: Option<(u64, u64)>,
    /// First and last log time of LTC-timebase robot data (`/robot/ee_pose`), ns: the session
    /// duration real-time ratios refer to.
    pub robot_time_range_ns: Option<(u64, u64)>,
    /// What the inspector logged (when rerun was on).
    pub inspect: Option<InspectStats>,
    /// Per plugin: frames built and its summary.
    pub plugins: Vec<(String, u64, BTreeMap<String, String>)>,
    /// Messages written to the output file (copies and plugin outputs).
    pub messages_written: u64,
    /// Why reading stopped early (damaged input), if it did.
    pub stopped: Option<String>,
}

impl ReplaySummary {
    /// Duration of the robot stream (else of the whole file), s.
    pub fn session_duration_s(&self) -> f64 {
        self.robot_time_range_ns
            .or(self.log_time_range_ns)
            .map(|(a, b)| (b - a) as f64 * 1e-9)
            .unwrap_or(0.0)
    }
}

/// A replay pass: the input, an optional rerun stream, plugins and an optional output file.
pub struct Replay {
    input: PathBuf,
    rerun: Option<(rerun::RecordingStream, InspectOptions)>,
    plugins: Vec<Box<dyn Plugin>>,
    out: Option<PathBuf>,
    selection: Option<Selection>,
}

impl std::fmt::Debug for Replay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Replay")
            .field("input", &self.input)
            .field("rerun", &self.rerun.is_some())
            .field(
                "plugins",
                &self
                    .plugins
                    .iter()
                    .map(|p| p.name().to_string())
                    .collect::<Vec<_>>(),
            )
            .field("out", &self.out)
            .field("selection", &self.selection)
            .finish()
    }
}

struct PluginSlot {
    plugin: Box<dyn Plugin>,
    sync: Synchronizer,
    channels: HashMap<String, (u16, u32)>,
}

impl Replay {
    /// A pass over `input` that, as configured, does nothing but read it.
    pub fn new(input: impl Into<PathBuf>) -> Self {
        Self {
            input: input.into(),
            rerun: None,
            plugins: Vec::new(),
            out: None,
            selection: None,
        }
    }
    /// Log the session to `stream`. Default: no rerun output.
    pub fn rerun(mut self, stream: rerun::RecordingStream, options: InspectOptions) -> Self {
        self.rerun = Some((stream, options));
        self
    }
    /// Run `plugin`. Default: no plugins.
    pub fn plugin(mut self, plugin: Box<dyn Plugin>) -> Self {
        self.plugins.push(plugin);
        self
    }
    /// Write a copy of the input plus every plugin output to `path`. Default: no output file.
    pub fn out(mut self, path: impl Into<PathBuf>) -> Self {
        self.out = Some(path.into());
        self
    }
    /// Replay only the messages `selection` keeps (topics, log-time window); rerun, the
    /// plugins and the output file see nothing else. Default: every message.
    pub fn select(mut self, selection: Selection) -> Self {
        self.selection = Some(selection);
        self
    }

    /// Runs the pass. A damaged input ends the pass at the last good message: everything before
    /// is logged, plugins finish and the output file is finalized; the summary says why it
    /// stopped ([`ReplaySummary::stopped`]).
    pub fn run(self, progress: &mut dyn FnMut(Progress)) -> Result<ReplaySummary> {
        let Replay {
            input,
            rerun,
            plugins,
            out,
            selection,
        } = self;
        if out.as_deref().is_some_and(|o| same_file(o, &input)) {
            return Err(ReplayError::Option {
                option: "--out",
                value: input.display().to_string(),
                reason: "the output must not be the input file".into(),
            });
        }
        let reader = McapReader::open(&input)?;
        let total = reader.len();
        let has_plugins = !plugins.is_empty();
        let mut inspector = rerun.map(|(rec, opts)| {
            let mut i = Inspector::new(rec, opts);
            if has_plugins {
                i.expect_plugin_scalars();
            }
            i
        });
        let mut writer: Option<McapWriter<BufWriter<File>>> = match &out {
            Some(path) => Some(McapWriter::create(path, WriterOptions::new())?),
            None => None,
        };
        let mut slots: Vec<PluginSlot> = plugins
            .into_iter()
            .map(|p| {
                let sync = Synchronizer::new(p.name(), p.inputs());
                PluginSlot {
                    plugin: p,
                    sync,
                    channels: HashMap::new(),
                }
            })
            .collect();
        let mut ids: HashMap<u16, u16> = HashMap::new();
        let mut summary = ReplaySummary::default();
        let events = reader.events()?;
        // A named reader thread decompresses ahead while this one decodes and logs.
        let (tx, rx) = std::sync::mpsc::sync_channel::<(flexrec_schemas::Result<FileEvent>, u64)>(
            READ_AHEAD_EVENTS,
        );
        let reader_thread = std::thread::Builder::new()
            .name("replay-reader".into())
            .spawn(move || {
                let mut events = events;
                while let Some(event) = events.next() {
                    let stop = event.is_err();
                    if tx.send((event, events.bytes_read())).is_err() || stop {
                        break;
                    }
                }
                crate::thread_cpu::record_current();
            })
            .map_err(|e| ReplayError::Option {
                option: "replay",
                value: input.display().to_string(),
                reason: format!("cannot start the reader thread: {e}"),
            })?;
        let mut bytes_read = 0u64;
        let mut last_progress = 0u64;
        let mut out_written = 0u64;

        loop {
            let event = match rx.recv() {
                Err(_) => break,
                Ok((Ok(e), read)) => {
                    bytes_read = read;
                    e
                }
                Ok((Err(e), _)) => {
                    summary.stopped = Some(e.to_string());
                    break;
                }
            };
            match event {
                FileEvent::Channel(c) => {
                    if let Some(i) = inspector.as_mut()
                        && selection.as_ref().is_none_or(|s| s.accepts_topic(&c.topic))
                    {
                        i.channel(&c.topic);
                    }
                    if let Some(w) = writer.as_mut()
                        && selection.as_ref().is_none_or(|s| s.accepts_topic(&c.topic))
                    {
                        let id = w.add_topic_by_name(&c.topic, c.type_name(), qos_of(&c))?;
                        ids.insert(c.id, id);
                    }
                }
                FileEvent::Metadata { name, values } => {
                    if let Some(i) = inspector.as_mut() {
                        i.metadata(&name, &values);
                    }
                    if let Some(w) = writer.as_mut() {
                        w.add_metadata(&name, &values)?;
                    }
                }
                FileEvent::Attachment(a) => {
                    if let Some(i) = inspector.as_mut()
                        && let Err(e) = i.attachment(&a)
                    {
                        tracing::warn!("{}: {e}", input.display());
                    }
                    if let Some(w) = writer.as_mut() {
                        w.attach(&a)?;
                    }
                }
                FileEvent::Message(m) => {
                    if let Some(s) = &selection
                        && !s.accepts(&m.channel, m.log_time_ns)
                    {
                        continue;
                    }
                    summary.messages += 1;
                    let t = m.log_time_ns;
                    summary.log_time_range_ns = Some(match summary.log_time_range_ns {
                        None => (t, t),
                        Some((a, b)) => (a.min(t), b.max(t)),
                    });
                    if m.channel.topic == flexrec_schemas::topics::robot::EE_POSE.name() {
                        summary.robot_time_range_ns = Some(match summary.robot_time_range_ns {
                            None => (t, t),
                            Some((a, b)) => (a.min(t), b.max(t)),
                        });
                    }
                    if let Some(w) = writer.as_mut()
                        && let Some(&id) = ids.get(&m.channel.id)
                    {
                        w.write_raw(id, m.sequence, m.log_time_ns, m.publish_time_ns, &m.data)?;
                        out_written += 1;
                    }
                    if let Some(i) = inspector.as_mut() {
                        i.message(&m)?;
                    }
                    for slot in &mut slots {
                        let PluginSlot {
                            plugin,
                            sync,
                            channels,
                        } = slot;
                        sync.push(&m, &mut |bundle| {
                            process_bundle(
                                plugin.as_mut(),
                                bundle,
                                inspector.as_mut(),
                                writer.as_mut(),
                                channels,
                                &mut out_written,
                            )
                        })?;
                    }
                    if summary.messages % 64 == 0 || bytes_read - last_progress > (8 << 20) {
                        last_progress = bytes_read;
                        progress(Progress {
                            bytes_read: last_progress,
                            bytes_total: total,
                            messages: summary.messages,
                        });
                    }
                }
                FileEvent::Header { .. } | FileEvent::DataEnd => {}
            }
        }
        drop(rx);
        if reader_thread.join().is_err() {
            summary
                .stopped
                .get_or_insert_with(|| "the reader thread panicked".into());
        }
        progress(Progress {
            bytes_read,
            bytes_total: total,
            messages: summary.messages,
        });

        let (last_log, last_pub) = summary
            .log_time_range_ns
            .map(|(_, b)| (b, b))
            .unwrap_or((0, 0));
        for slot in &mut slots {
            let PluginSlot {
                plugin,
                sync,
                channels,
            } = slot;
            sync.flush(&mut |bundle| {
                process_bundle(
                    plugin.as_mut(),
                    bundle,
                    inspector.as_mut(),
                    writer.as_mut(),
                    channels,
                    &mut out_written,
                )
            })?;
            let mut outputs = Outputs::default();
            plugin.finish(&mut outputs)?;
            emit(
                plugin.name(),
                outputs,
                last_log,
                last_pub,
                inspector.as_mut(),
                writer.as_mut(),
                channels,
                &mut out_written,
            )?;
            let plugin_summary = plugin.summary();
            if let Some(w) = writer.as_mut() {
                w.add_metadata(
                    &format!("flexrec.plugin.{}", plugin.name()),
                    &plugin_summary,
                )?;
            }
            if sync.dropped() > 0 {
                tracing::warn!(
                    plugin = plugin.name(),
                    "{} samples dropped while waiting for matches",
                    sync.dropped()
                );
            }
            summary
                .plugins
                .push((plugin.name().to_string(), sync.frames(), plugin_summary));
        }
        if let Some(i) = inspector.as_mut() {
            summary.inspect = Some(i.finish()?);
        }
        if let Some(w) = writer {
            w.finish()?;
        }
        summary.messages_written = out_written;
        Ok(summary)
    }
}

/// Events the reader thread may decode ahead of the logging thread.
const READ_AHEAD_EVENTS: usize = 96;

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

/// Runs `plugin` on one synchronised bundle and emits its outputs at the bundle's reference time.
fn process_bundle(
    plugin: &mut dyn Plugin,
    bundle: &Bundle<'_>,
    inspector: Option<&mut crate::inspect::Inspector>,
    writer: Option<&mut McapWriter<BufWriter<File>>>,
    channels: &mut HashMap<String, (u16, u32)>,
    written: &mut u64,
) -> Result<()> {
    let mut outputs = Outputs::default();
    plugin.process(bundle, &mut outputs)?;
    let f = bundle.frame;
    emit(
        plugin.name(),
        outputs,
        f.log_time_ns(),
        f.reference.publish_time_ns,
        inspector,
        writer,
        channels,
        written,
    )
}

#[allow(clippy::too_many_arguments)]
fn emit(
    plugin: &str,
    mut outputs: Outputs,
    log_time_ns: u64,
    publish_time_ns: u64,
    inspector: Option<&mut crate::inspect::Inspector>,
    writer: Option<&mut McapWriter<BufWriter<File>>>,
    channels: &mut HashMap<String, (u16, u32)>,
    written: &mut u64,
) -> Result<()> {
    let items = outputs.take();
    if items.is_empty() {
        return Ok(());
    }
    let rerun_err = |e: rerun::RecordingStreamError| ReplayError::Rerun(e.to_string());
    if let Some(inspector) = inspector {
        let rec = inspector.stream().clone();
        rec.set_timestamp_nanos_since_epoch(crate::inspect::SESSION_TIMELINE, log_time_ns as i64);
        rec.set_timestamp_nanos_since_epoch(
            crate::inspect::DEVICE_TIMELINE,
            publish_time_ns as i64,
        );
        for item in &items {
            match item {
                OutputItem::Scalar { name, value } => rec
                    .log(
                        format!("plugins/{plugin}/{name}"),
                        &rerun::Scalars::new([*value]),
                    )
                    .map_err(rerun_err)?,
                OutputItem::Mesh { name, mesh } => inspector.log_mesh(
                    &format!("world/plugins/{plugin}/{name}"),
                    mesh,
                    crate::inspect::PLUGIN_MESH_RGB,
                )?,
                OutputItem::Message { .. } => {}
            }
        }
    }
    let Some(w) = writer else { return Ok(()) };
    let mut scalars: Vec<(&str, f64)> = Vec::new();
    for item in &items {
        match item {
            OutputItem::Scalar { name, value } => scalars.push((name.as_str(), *value)),
            OutputItem::Mesh { name, mesh } => {
                let topic = flexrec_schemas::topics::plugin_mesh(plugin, name)
                    .name()
                    .to_string();
                let (id, seq) = channel(
                    w,
                    channels,
                    &topic,
                    flexrec_schemas::flexrec_msgs::TriangleMesh::TYPE_NAME,
                )?;
                let cdr = flexrec_schemas::cdr::encode(mesh)?;
                w.write_raw(id, seq, log_time_ns, publish_time_ns, &cdr)?;
                *written += 1;
            }
            OutputItem::Message {
                topic,
                type_name,
                cdr,
            } => {
                let (id, seq) = channel(w, channels, topic, type_name)?;
                w.write_raw(id, seq, log_time_ns, publish_time_ns, cdr)?;
                *written += 1;
            }
        }
    }
    if !scalars.is_empty() {
        let topic = flexrec_schemas::topics::plugin_scalars(plugin)
            .name()
            .to_string();
        let (id, seq) = channel(w, channels, &topic, Scalars::TYPE_NAME)?;
        let msg = crate::stiffness::record(log_time_ns, plugin, &scalars);
        let cdr = flexrec_schemas::cdr::encode(&msg)?;
        w.write_raw(id, seq, log_time_ns, publish_time_ns, &cdr)?;
        *written += 1;
    }
    Ok(())
}

/// The output channel of `topic` (registered on first use) and its next sequence number.
fn channel(
    w: &mut McapWriter<BufWriter<File>>,
    channels: &mut HashMap<String, (u16, u32)>,
    topic: &str,
    type_name: &str,
) -> Result<(u16, u32)> {
    if let Some((id, seq)) = channels.get_mut(topic) {
        let current = *seq;
        *seq = seq.wrapping_add(1);
        return Ok((*id, current));
    }
    let id = w.add_topic_by_name(topic, type_name, Qos::Reliable)?;
    channels.insert(topic.to_string(), (id, 1));
    Ok((id, 0))
}
