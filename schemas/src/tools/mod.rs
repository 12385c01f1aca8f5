//! The toolbelt over flexrec files, like the `mcap` CLI: [`filter`] (topics and a log-time
//! window into a new file), [`merge`] (several recordings of one session into one file, in
//! log-time order, duplicates dropped, conflicts reported) and [`cat`] (decoded messages, large
//! arrays elided).
//!
//! Every tool copies records as they are: schemas and channels byte for byte (including foreign
//! schemas flexrec does not know), message sequence, log and publish times unchanged, metadata
//! and attachments. The output is written with the `mcap` crate's writer (zstd chunks by
//! default, indexed, with a summary).

pub mod cat;
pub mod filter;
pub mod merge;

use crate::mcap_io::{ChannelInfo, Compression, FileEvent, McapReader, PROFILE, Qos, qos_of};
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Name of the metadata record `filter` adds to its output.
pub const FILTER_METADATA: &str = "flexrec.filter";
/// Name of the metadata record `merge` adds to its output.
pub const MERGE_METADATA: &str = "flexrec.merge";

/// Which topics a tool keeps: an include and an exclude regular expression, each matched
/// anywhere in the topic name (anchor with `^` and `$`).
#[derive(Debug, Clone, Default)]
pub struct TopicSelection {
    include: Option<regex::Regex>,
    exclude: Option<regex::Regex>,
}

fn compile(option: &'static str, pattern: &str) -> Result<regex::Regex> {
    regex::Regex::new(pattern).map_err(|e| Error::Regex {
        option,
        pattern: pattern.to_string(),
        reason: e.to_string(),
    })
}

impl TopicSelection {
    /// Every topic.
    pub fn all() -> Self {
        Self::default()
    }
    /// Only topics matching `pattern`. Default: every topic.
    pub fn include(mut self, pattern: &str) -> Result<Self> {
        self.include = Some(compile("topics", pattern)?);
        Ok(self)
    }
    /// No topic matching `pattern` (applied after the include pattern). Default: none excluded.
    pub fn exclude(mut self, pattern: &str) -> Result<Self> {
        self.exclude = Some(compile("exclude", pattern)?);
        Ok(self)
    }
    /// Whether `topic` is kept.
    pub fn accepts(&self, topic: &str) -> bool {
        self.include.as_ref().is_none_or(|r| r.is_match(topic))
            && !self.exclude.as_ref().is_some_and(|r| r.is_match(topic))
    }
    /// The include pattern, if any.
    pub fn include_pattern(&self) -> Option<&str> {
        self.include.as_ref().map(|r| r.as_str())
    }
    /// The exclude pattern, if any.
    pub fn exclude_pattern(&self) -> Option<&str> {
        self.exclude.as_ref().map(|r| r.as_str())
    }
}

/// Which messages a tool keeps: topics and a log-time window `[start, end)`.
///
/// Latched topics (transient-local QoS, `/tf_static`) describe state rather than events: their
/// messages before the window's start are kept too (as a late-joining ROS 2 subscriber gets
/// them), so a window of a recording still has its static transforms.
#[derive(Debug, Clone)]
pub struct Selection {
    topics: TopicSelection,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
    latched: bool,
}

impl Default for Selection {
    fn default() -> Self {
        Self {
            topics: TopicSelection::all(),
            start_ns: None,
            end_ns: None,
            latched: true,
        }
    }
}

impl Selection {
    /// Every message.
    pub fn new() -> Self {
        Self::default()
    }
    /// Only these topics. Default: every topic.
    pub fn topics(mut self, topics: TopicSelection) -> Self {
        self.topics = topics;
        self
    }
    /// Only messages with log time >= `ns`. Default: from the first message.
    pub fn start_ns(mut self, ns: u64) -> Self {
        self.start_ns = Some(ns);
        self
    }
    /// Only messages with log time < `ns`. Default: to the last message.
    pub fn end_ns(mut self, ns: u64) -> Self {
        self.end_ns = Some(ns);
        self
    }
    /// Keep the latched topics' messages from before the window's start. Default: true.
    pub fn keep_latched(mut self, on: bool) -> Self {
        self.latched = on;
        self
    }
    /// The topic selection.
    pub fn topic_selection(&self) -> &TopicSelection {
        &self.topics
    }
    /// The window, ns (`None`: open on that side).
    pub fn window_ns(&self) -> (Option<u64>, Option<u64>) {
        (self.start_ns, self.end_ns)
    }
    /// Whether the latched topics' earlier messages are kept.
    pub fn keeps_latched(&self) -> bool {
        self.latched
    }
    /// Whether messages of `topic` can be kept at all.
    pub fn accepts_topic(&self, topic: &str) -> bool {
        self.topics.accepts(topic)
    }
    /// Whether a message of `channel` at `log_time_ns` is kept.
    pub fn accepts(&self, channel: &ChannelInfo, log_time_ns: u64) -> bool {
        if !self.topics.accepts(&channel.topic) || self.end_ns.is_some_and(|e| log_time_ns >= e) {
            return false;
        }
        match self.start_ns {
            Some(s) if log_time_ns < s => self.latched && qos_of(channel) == Qos::Latched,
            _ => true,
        }
    }

    /// Checks the window against the log times of the file at `path` (`overview`): an empty
    /// window, or one entirely before or after the file's messages, is an error naming the file.
    pub fn check_window(&self, path: &Path, overview: &FileOverview) -> Result<()> {
        if self.start_ns.is_none() && self.end_ns.is_none() {
            return Ok(());
        }
        let err = |reason: String| Error::Window {
            path: path.to_path_buf(),
            reason,
        };
        if let (Some(s), Some(e)) = (self.start_ns, self.end_ns)
            && s >= e
        {
            return Err(err(format!(
                "the window is empty: its start ({s} ns) is not before its end ({e} ns)"
            )));
        }
        let (Some(first), Some(last)) = (overview.start_ns, overview.end_ns) else {
            return Err(err("the file has no messages to select a window of".into()));
        };
        let span = |ns: u64| format!("{:+.3} s", (ns as i128 - first as i128) as f64 * 1e-9);
        let file = format!(
            "the file's messages span {:.3} s (log times {first} to {last} ns)",
            (last - first) as f64 * 1e-9
        );
        if let Some(s) = self.start_ns
            && s > last
        {
            return Err(err(format!(
                "the window starts after the last message ({} from the file's start); {file}",
                span(s)
            )));
        }
        if let Some(e) = self.end_ns
            && e <= first
        {
            return Err(err(format!(
                "the window ends at or before the first message ({} from the file's start); {file}",
                span(e)
            )));
        }
        Ok(())
    }
}

/// What a file holds at a glance: its log-time span and LTC rate, from the summary section
/// when there is one (no data read), else from one pass.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FileOverview {
    /// Earliest log time, ns.
    pub start_ns: Option<u64>,
    /// Latest log time, ns.
    pub end_ns: Option<u64>,
    /// Messages in the file.
    pub messages: u64,
    /// `ltc_fps` of the `flexrec.session` record, when the file has one.
    pub ltc_fps: Option<String>,
    /// Whether the file has a summary section.
    pub finalized: bool,
}

/// The [`FileOverview`] of `path`.
pub fn overview(path: &Path) -> Result<FileOverview> {
    let reader = McapReader::open(path)?;
    let mut file = open(path)?;
    if let Some(summary) = read_summary(path, &mut file)?
        && let Some(stats) = &summary.stats
    {
        let mut ltc_fps = None;
        for index in &summary.metadata_indexes {
            if index.name == crate::mcap_io::SESSION_METADATA
                && let mcap::records::Record::Metadata(m) =
                    read_record(path, &mut file, index.offset)?
            {
                ltc_fps = m.metadata.get("ltc_fps").cloned();
            }
        }
        let some = stats.message_count > 0;
        return Ok(FileOverview {
            start_ns: some.then_some(stats.message_start_time),
            end_ns: some.then_some(stats.message_end_time),
            messages: stats.message_count,
            ltc_fps,
            finalized: true,
        });
    }
    let mut o = FileOverview::default();
    for event in reader.events()? {
        match event? {
            FileEvent::Message(m) => {
                o.messages += 1;
                let t = m.log_time_ns;
                o.start_ns = Some(o.start_ns.map_or(t, |s| s.min(t)));
                o.end_ns = Some(o.end_ns.map_or(t, |e| e.max(t)));
            }
            FileEvent::Metadata { name, values } if name == crate::mcap_io::SESSION_METADATA => {
                o.ltc_fps = values.get("ltc_fps").cloned();
            }
            FileEvent::DataEnd => o.finalized = true,
            _ => {}
        }
    }
    Ok(o)
}

/// Options of the files the tools write.
#[derive(Debug, Clone)]
pub struct OutputOptions {
    compression: Compression,
    compression_level: u32,
    chunk_size: u64,
}

impl Default for OutputOptions {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            compression_level: 1,
            chunk_size: 4 * 1024 * 1024,
        }
    }
}

impl OutputOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Chunk compression. Default: [`Compression::Zstd`].
    pub fn compression(mut self, compression: Compression) -> Self {
        self.compression = compression;
        self
    }
    /// zstd level (lz4 and none ignore it). Default: 1.
    pub fn compression_level(mut self, level: u32) -> Self {
        self.compression_level = level;
        self
    }
    /// Uncompressed bytes after which a chunk is closed. Default: 4 MiB.
    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes.max(1024);
        self
    }
}

/// An output file being written; removed again when dropped unfinished (a failed tool leaves
/// no half-written file behind).
pub(crate) struct Output {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    path: PathBuf,
}

impl Output {
    pub(crate) fn create(path: &Path, profile: &str, options: &OutputOptions) -> Result<Self> {
        let file = File::create(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let compression = match options.compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        };
        let mut out = Self {
            writer: None,
            path: path.to_path_buf(),
        };
        let writer = mcap::WriteOptions::new()
            .profile(if profile.is_empty() { PROFILE } else { profile })
            .library(format!("flexrec {}", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .compression_level(options.compression_level)
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| out.err(e))?;
        out.writer = Some(writer);
        Ok(out)
    }

    fn err(&self, source: mcap::McapError) -> Error {
        Error::McapWrite {
            path: self.path.clone(),
            source,
        }
    }

    pub(crate) fn writer(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.writer.as_mut().expect("the writer lives until finish")
    }

    /// Registers `channel` (its schema and channel records as they are); returns the new id.
    pub(crate) fn add_channel(&mut self, channel: &ChannelInfo) -> Result<u16> {
        let schema_id = match &channel.schema {
            Some(s) => self
                .writer()
                .add_schema(&s.name, &s.encoding, &s.data)
                .map_err(|e| self.err(e))?,
            None => 0,
        };
        self.writer()
            .add_channel(
                schema_id,
                &channel.topic,
                &channel.message_encoding,
                &channel.metadata,
            )
            .map_err(|e| self.err(e))
    }

    pub(crate) fn message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.writer()
            .write_to_known_channel(&header, data)
            .map_err(|e| self.err(e))
    }

    pub(crate) fn metadata(&mut self, name: &str, values: &BTreeMap<String, String>) -> Result<()> {
        let record = mcap::records::Metadata {
            name: name.to_string(),
            metadata: values.clone(),
        };
        self.writer()
            .write_metadata(&record)
            .map_err(|e| self.err(e))
    }

    pub(crate) fn attach(&mut self, a: &crate::mcap_io::Attachment) -> Result<()> {
        let record = mcap::Attachment {
            log_time: a.log_time_ns,
            create_time: a.create_time_ns,
            name: a.name.clone(),
            media_type: a.media_type.clone(),
            data: std::borrow::Cow::Borrowed(&a.data),
        };
        self.writer().attach(&record).map_err(|e| self.err(e))
    }

    /// Writes the summary and footer; the file is kept.
    pub(crate) fn finish(mut self) -> Result<()> {
        let mut writer = self.writer.take().expect("the writer lives until finish");
        writer.finish().map_err(|e| self.err(e))?;
        drop(writer);
        // Finished: nothing to remove any more.
        self.path = PathBuf::new();
        Ok(())
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        if let Some(writer) = self.writer.take() {
            drop(writer);
            if !self.path.as_os_str().is_empty() {
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }
}

pub(crate) fn open(path: &Path) -> Result<File> {
    File::open(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The summary section of the MCAP file `file` (at `path`), `None` when it has none.
pub(crate) fn read_summary(path: &Path, file: &mut File) -> Result<Option<mcap::Summary>> {
    use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};
    let bad = |reason: String| Error::Summary {
        path: path.to_path_buf(),
        reason: format!("cannot read the summary section: {reason}"),
    };
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    check_summary_strings(file).map_err(bad)?;
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    let mut reader = SummaryReader::new();
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(event) => event,
            // No footer and end magic: an unfinished or truncated file, which has no summary.
            Err(mcap::McapError::BadMagic) => return Ok(None),
            Err(e) => return Err(bad(e.to_string())),
        };
        match event {
            SummaryReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need)).map_err(io)?;
                reader.notify_read(n);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to).map_err(io)?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}

/// Checks the string fields of every record from `file`'s summary start (found through its
/// footer) to its end before the `mcap` crate's summary reader parses them: it reserves each
/// string's declared length first ([`crate::mcap_io::check_record_strings`]). A file without a
/// footer, or whose footer points nowhere, is left to the reader.
fn check_summary_strings(file: &mut File) -> std::result::Result<(), String> {
    let io = |e: std::io::Error| e.to_string();
    let len = file.metadata().map_err(io)?.len();
    if len < 8 + 37 {
        return Ok(());
    }
    let footer_at = len - 37;
    let mut footer = [0u8; 37];
    file.seek(SeekFrom::Start(footer_at)).map_err(io)?;
    file.read_exact(&mut footer).map_err(io)?;
    let summary_start = u64::from_le_bytes(footer[9..17].try_into().unwrap_or([0; 8]));
    if footer[0] != 0x02 || summary_start == 0 || summary_start >= footer_at {
        return Ok(());
    }
    // To the end of the file, not the footer: the reader parses a record that runs into the
    // footer (or the magic after it) as it finds it, so its strings are checked too. Only a
    // record running past the end of the file is left unchecked: it cannot be read at all.
    let mut section = vec![0u8; (len - summary_start) as usize];
    file.seek(SeekFrom::Start(summary_start)).map_err(io)?;
    file.read_exact(&mut section).map_err(io)?;
    let mut p = 0usize;
    while section.len() - p >= 9 {
        let n = u64::from_le_bytes(section[p + 1..p + 9].try_into().unwrap_or([0; 8]));
        let Some(body) = usize::try_from(n)
            .ok()
            .and_then(|n| section.get(p + 9..(p + 9).checked_add(n)?))
        else {
            return Ok(());
        };
        crate::mcap_io::check_record_strings(section[p], body)
            .map_err(|e| format!("record at byte {}: {e}", summary_start + p as u64))?;
        p += 9 + body.len();
    }
    Ok(())
}

/// The record starting at byte `offset` of `file` (a metadata or attachment index target).
pub(crate) fn read_record(
    path: &Path,
    file: &mut File,
    offset: u64,
) -> Result<mcap::records::Record<'static>> {
    let bad = |reason: String| Error::Summary {
        path: path.to_path_buf(),
        reason: format!("the record at byte {offset} the index points to: {reason}"),
    };
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    file.seek(SeekFrom::Start(offset)).map_err(io)?;
    let mut head = [0u8; 9];
    file.read_exact(&mut head)
        .map_err(|e| bad(format!("cannot read its header: {e}")))?;
    let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or([0; 8]));
    let file_len = file.metadata().map_err(io)?.len();
    if offset.saturating_add(9).saturating_add(len) > file_len {
        return Err(bad(format!(
            "its length {len} runs past the end of the file"
        )));
    }
    let mut body = vec![0u8; len as usize];
    file.read_exact(&mut body)
        .map_err(|e| bad(format!("cannot read it: {e}")))?;
    let record = crate::mcap_io::parse_record(head[0], &body).map_err(bad)?;
    Ok(record.into_owned())
}

/// Whether `a` and `b` name the same file (`b` need not exist).
pub(crate) fn same_file(a: &Path, b: &Path) -> bool {
    let canon = |p: &Path| -> Option<PathBuf> {
        if let Ok(c) = p.canonicalize() {
            return Some(c);
        }
        let parent = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.canonicalize().ok()?,
            _ => std::env::current_dir().ok()?,
        };
        Some(parent.join(p.file_name()?))
    };
    matches!((canon(a), canon(b)), (Some(x), Some(y)) if x == y)
}
