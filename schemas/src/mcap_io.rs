//! The typed MCAP writer and reader of flexrec files (ROS 2 profile).
//!
//! The writer registers each topic once (schema `ros2msg`, message encoding `cdr`, channel metadata
//! `offered_qos_profiles`), then writes CDR payloads with the stream's own sequence number. The
//! reader maps a file and walks its records front to back (chunks decompressed with `mcap`'s
//! record parser), so it reads files without a summary section, and reports where a damaged
//! file breaks.

use crate::decompress::{Codec, decompress_into};
use crate::{Error, Result, RosMessage, cdr, registry};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read, Seek, Write};
use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The 8 bytes every MCAP file starts (and ends) with.
pub const MCAP_MAGIC: [u8; 8] = *b"\x89MCAP0\r\n";
/// MCAP profile of every flexrec file.
pub const PROFILE: &str = "ros2";
/// Schema encoding of every flexrec schema.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Message encoding of every flexrec channel.
pub const MESSAGE_ENCODING: &str = "cdr";
/// Name of the session metadata record.
pub const SESSION_METADATA: &str = "flexrec.session";
/// Name of the final drop-accounting metadata record.
pub const STREAM_STATUS_METADATA: &str = "flexrec.stream_status";
/// Name of the link metadata record of a session with remote hosts: how the link authenticated
/// its peers (mutual TLS and the invited certificate names, or plain TCP by `--insecure`) and
/// the peers it refused.
pub const LINK_METADATA: &str = "flexrec.link";
/// Name of the metadata record every recording of the bus carries: the device contract
/// (`docs/device-contract.md`) its devices published under (`version`), the bus sample header
/// (`sample_header`) and the session document format (`session_document`).
pub const DEVICE_CONTRACT_METADATA: &str = "flexrec.device_contract";
/// Name of the alignment metadata record written by `flexrec align`.
pub const ALIGNMENT_METADATA: &str = "flexrec.alignment";

/// Chunk compression of a writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// Chunks stored as they are.
    None,
    /// LZ4 frames: fast, for depth and raw images.
    Lz4,
    /// Zstandard: smaller, for everything else.
    #[default]
    Zstd,
}

impl std::str::FromStr for Compression {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "lz4" => Ok(Self::Lz4),
            "zstd" => Ok(Self::Zstd),
            other => Err(format!("unknown compression `{other}` (none, lz4, zstd)")),
        }
    }
}

/// Options of a [`McapWriter`].
#[derive(Debug, Clone)]
pub struct WriterOptions {
    chunk_size: u64,
    compression: Compression,
    compression_level: u32,
    library: String,
    summary: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_size: 4 * 1024 * 1024,
            compression: Compression::Zstd,
            compression_level: 1,
            library: format!("flexrec {}", env!("CARGO_PKG_VERSION")),
            summary: true,
        }
    }
}

impl WriterOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// The live-capture policy of `flexrec session`: LZ4 chunks (several times faster than zstd
    /// on raw images and depth, so the writer keeps up with every camera on one core), 4 MiB.
    /// Recompress afterwards (or pass `[writer] compression = "zstd"`) for smaller archives.
    pub fn live_capture() -> Self {
        Self::default().compression(Compression::Lz4)
    }
    /// Uncompressed bytes after which a chunk is closed. Default: 4 MiB.
    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes.max(1024);
        self
    }
    /// Chunk compression. Default: [`Compression::Zstd`].
    pub fn compression(mut self, compression: Compression) -> Self {
        self.compression = compression;
        self
    }
    /// Compression level (zstd level; lz4 ignores it). Default: 1, fast enough for live capture.
    pub fn compression_level(mut self, level: u32) -> Self {
        self.compression_level = level;
        self
    }
    /// Whether `finish` writes the summary section (indexes, statistics). Without it readers
    /// must scan the file. Default: true.
    pub fn summary(mut self, summary: bool) -> Self {
        self.summary = summary;
        self
    }
    /// The `library` string of the MCAP header. Default: `flexrec <version>`.
    pub fn library(mut self, library: impl Into<String>) -> Self {
        self.library = library.into();
        self
    }
}

/// Quality of service a topic was offered with, as rosbag2 records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Qos {
    /// Reliable, volatile: sensor and robot streams.
    #[default]
    Reliable,
    /// Best effort, volatile.
    BestEffort,
    /// Reliable, transient local: latched topics such as `/tf_static`.
    Latched,
}

impl Qos {
    /// The `offered_qos_profiles` YAML rosbag2 writes into channel metadata.
    pub fn offered_qos_profiles(self) -> String {
        let (reliability, durability) = match self {
            Qos::Reliable => (1, 2),
            Qos::BestEffort => (2, 2),
            Qos::Latched => (1, 1),
        };
        let never = "\n    sec: 2147483647\n    nsec: 4294967295";
        format!(
            "- history: 3\n  depth: 0\n  reliability: {reliability}\n  durability: {durability}\n  deadline:{never}\n  lifespan:{never}\n  liveliness: 1\n  liveliness_lease_duration:{never}\n  avoid_ros_namespace_conventions: false"
        )
    }
}

/// A registered topic of message type `M`, returned by [`McapWriter::add_topic`].
#[derive(Debug)]
pub struct Topic<M> {
    channel_id: u16,
    _type: PhantomData<fn(M)>,
}

impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M> Copy for Topic<M> {}

impl<M> Topic<M> {
    /// The MCAP channel id.
    pub fn channel_id(&self) -> u16 {
        self.channel_id
    }
}

/// An attachment (calibration file, template mesh, ...).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Attachment {
    /// File name, e.g. `calibration.json`.
    pub name: String,
    /// Media type, e.g. `application/json`, `model/obj`.
    pub media_type: String,
    /// Session-timebase time it refers to, ns.
    pub log_time_ns: u64,
    /// When it was created, ns since the Unix epoch.
    pub create_time_ns: u64,
    /// Contents.
    pub data: Vec<u8>,
}

struct ChannelState {
    topic: String,
    type_name: String,
    next_sequence: u32,
}

/// A typed message as it is written, handed to a writer's tap (see [`McapWriter::set_tap`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TapRecord {
    /// Topic name.
    pub topic: String,
    /// Full ROS 2 type name.
    pub type_name: String,
    /// Sequence number written.
    pub sequence: u32,
    /// Log time written, ns.
    pub log_time_ns: u64,
    /// Publish time written, ns.
    pub publish_time_ns: u64,
    /// The message value before encoding, as JSON (serde's data model of the Rust type).
    pub value: serde_json::Value,
}

/// A callback receiving every typed message a writer writes.
pub type Tap = Box<dyn FnMut(TapRecord)>;

/// Typed MCAP writer of the ROS 2 profile.
pub struct McapWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    path: PathBuf,
    schemas: HashMap<String, u16>,
    topics: HashMap<String, (u16, String)>,
    channels: HashMap<u16, ChannelState>,
    buffer: Vec<u8>,
    messages_written: u64,
    tap: Option<Tap>,
}

impl<W: Write + Seek> std::fmt::Debug for McapWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapWriter")
            .field("path", &self.path)
            .field("topics", &self.topics.len())
            .field("messages_written", &self.messages_written)
            .finish()
    }
}

impl McapWriter<BufWriter<File>> {
    /// Creates (or truncates) `path` and starts an MCAP file in it.
    pub fn create(path: impl AsRef<Path>, options: WriterOptions) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| Error::Io {
            path: path.clone(),
            source,
        })?;
        Self::new(BufWriter::with_capacity(1 << 20, file), path, options)
    }
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts an MCAP file in `writer`; `path` names it in errors.
    pub fn new(writer: W, path: impl Into<PathBuf>, options: WriterOptions) -> Result<Self> {
        let path = path.into();
        let compression = match options.compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        };
        let inner = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(options.library.clone())
            .compression(compression)
            .compression_level(options.compression_level)
            // Compress in the writing thread: predictable CPU use, no worker threads competing
            // with the devices for cores.
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size))
            .emit_summary_records(options.summary)
            .emit_summary_offsets(options.summary)
            .emit_statistics(options.summary)
            .emit_chunk_indexes(options.summary)
            .emit_attachment_indexes(options.summary)
            .emit_metadata_indexes(options.summary)
            .create(writer)
            .map_err(|source| Error::McapWrite {
                path: path.clone(),
                source,
            })?;
        Ok(Self {
            inner,
            path,
            schemas: HashMap::new(),
            topics: HashMap::new(),
            channels: HashMap::new(),
            buffer: Vec::with_capacity(1 << 16),
            messages_written: 0,
            tap: None,
        })
    }

    fn mcap_err(&self, source: mcap::McapError) -> Error {
        Error::McapWrite {
            path: self.path.clone(),
            source,
        }
    }

    /// Registers `topic` carrying `M`. Registering the same topic again with the same type
    /// returns the same handle; with another type it is an error.
    pub fn add_topic<M: RosMessage>(&mut self, topic: &str, qos: Qos) -> Result<Topic<M>> {
        let channel_id = self.add_topic_by_name(topic, M::TYPE_NAME, qos)?;
        Ok(Topic {
            channel_id,
            _type: PhantomData,
        })
    }

    /// Registers `topic` carrying the message type named `type_name` (`pkg/msg/Type`), for
    /// writers that forward already-encoded payloads. Returns the channel id.
    pub fn add_topic_by_name(&mut self, topic: &str, type_name: &str, qos: Qos) -> Result<u16> {
        let type_name = registry::full_name(type_name);
        if let Some((id, existing)) = self.topics.get(topic) {
            if *existing == type_name {
                return Ok(*id);
            }
            return Err(Error::Topic {
                topic: topic.to_string(),
                reason: format!("already registered as {existing}, cannot also carry {type_name}"),
            });
        }
        let schema_id = match self.schemas.get(&type_name) {
            Some(id) => *id,
            None => {
                let text = registry::schema_text(&type_name)?;
                let id = self
                    .inner
                    .add_schema(&type_name, SCHEMA_ENCODING, text.as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(type_name.clone(), id);
                id
            }
        };
        let mut metadata = BTreeMap::new();
        metadata.insert(
            "offered_qos_profiles".to_string(),
            qos.offered_qos_profiles(),
        );
        let id = self
            .inner
            .add_channel(schema_id, topic, MESSAGE_ENCODING, &metadata)
            .map_err(|e| self.mcap_err(e))?;
        self.topics.insert(topic.to_string(), (id, type_name));
        self.channels.insert(
            id,
            ChannelState {
                topic: topic.to_string(),
                type_name: self.topics[topic].1.clone(),
                next_sequence: 0,
            },
        );
        Ok(id)
    }

    /// Registers `channel` with its schema and channel records as they are (any type and
    /// encoding, flexrec's or foreign), for copying a file record by record; returns the new
    /// channel id.
    pub fn add_channel_as_is(&mut self, channel: &ChannelInfo) -> Result<u16> {
        let schema_id = match &channel.schema {
            Some(s) => self
                .inner
                .add_schema(&s.name, &s.encoding, &s.data)
                .map_err(|e| self.mcap_err(e))?,
            None => 0,
        };
        let id = self
            .inner
            .add_channel(
                schema_id,
                &channel.topic,
                &channel.message_encoding,
                &channel.metadata,
            )
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(
            id,
            ChannelState {
                topic: channel.topic.clone(),
                type_name: channel.type_name().to_string(),
                next_sequence: 0,
            },
        );
        Ok(id)
    }

    /// Writes `msg` on `topic` with the next sequence number of that topic.
    pub fn write<M: RosMessage>(
        &mut self,
        topic: &Topic<M>,
        log_time_ns: u64,
        publish_time_ns: u64,
        msg: &M,
    ) -> Result<()> {
        let sequence = self
            .channels
            .get(&topic.channel_id)
            .map(|c| c.next_sequence)
            .unwrap_or(0);
        self.write_with_sequence(topic, sequence, log_time_ns, publish_time_ns, msg)
    }

    /// Writes `msg` on `topic` with the stream's own `sequence` number (gaps stay visible).
    pub fn write_with_sequence<M: RosMessage>(
        &mut self,
        topic: &Topic<M>,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        msg: &M,
    ) -> Result<()> {
        if let Some(tap) = self.tap.as_mut()
            && let Some(state) = self.channels.get(&topic.channel_id)
        {
            tap(TapRecord {
                topic: state.topic.clone(),
                type_name: state.type_name.clone(),
                sequence,
                log_time_ns,
                publish_time_ns,
                value: serde_json::to_value(msg).unwrap_or(serde_json::Value::Null),
            });
        }
        let mut buffer = std::mem::take(&mut self.buffer);
        buffer.clear();
        let encoded = cdr::encode_into(msg, &mut buffer);
        let result = encoded.and_then(|()| {
            self.write_raw(
                topic.channel_id,
                sequence,
                log_time_ns,
                publish_time_ns,
                &buffer,
            )
        });
        self.buffer = buffer;
        result
    }

    /// Writes an already-encoded CDR payload on channel `channel_id`.
    pub fn write_raw(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        cdr_payload: &[u8],
    ) -> Result<()> {
        let Some(state) = self.channels.get_mut(&channel_id) else {
            return Err(Error::Topic {
                topic: format!("<channel {channel_id}>"),
                reason: "written before it was registered".to_string(),
            });
        };
        state.next_sequence = sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.inner
            .write_to_known_channel(&header, cdr_payload)
            .map_err(|e| self.mcap_err(e))?;
        self.messages_written += 1;
        Ok(())
    }

    /// Hands every typed message written from now on to `tap`, before encoding: for exporting
    /// what was meant to be written (the outside-reader checks compare against it).
    pub fn set_tap(&mut self, tap: Tap) {
        self.tap = Some(tap);
    }

    /// The topic of channel `channel_id`, if registered.
    pub fn topic_name(&self, channel_id: u16) -> Option<&str> {
        self.channels.get(&channel_id).map(|c| c.topic.as_str())
    }

    /// Messages written so far.
    pub fn messages_written(&self) -> u64 {
        self.messages_written
    }

    /// Writes a metadata record (`flexrec.session`, `flexrec.stream_status`, ...).
    pub fn add_metadata(&mut self, name: &str, values: &BTreeMap<String, String>) -> Result<()> {
        let metadata = mcap::records::Metadata {
            name: name.to_string(),
            metadata: values.clone(),
        };
        self.inner
            .write_metadata(&metadata)
            .map_err(|e| self.mcap_err(e))
    }

    /// Writes an attachment.
    pub fn attach(&mut self, attachment: &Attachment) -> Result<()> {
        let record = mcap::Attachment {
            log_time: attachment.log_time_ns,
            create_time: attachment.create_time_ns,
            name: attachment.name.clone(),
            media_type: attachment.media_type.clone(),
            data: std::borrow::Cow::Borrowed(&attachment.data),
        };
        self.inner.attach(&record).map_err(|e| self.mcap_err(e))
    }

    /// Closes the current chunk and flushes it to the file, so a crash after this call loses
    /// nothing written before it.
    pub fn flush(&mut self) -> Result<()> {
        self.inner.flush().map_err(|e| self.mcap_err(e))
    }

    /// Writes the summary section and footer; the file is complete and indexed afterwards.
    pub fn finish(mut self) -> Result<W> {
        self.inner.finish().map_err(|e| self.mcap_err(e))?;
        Ok(self.inner.into_inner())
    }
}

/// A schema as stored in a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// Schema id.
    pub id: u16,
    /// Type name, e.g. `sensor_msgs/msg/Image`.
    pub name: String,
    /// Schema encoding, `ros2msg` for flexrec files.
    pub encoding: String,
    /// Schema text.
    pub data: Vec<u8>,
}

/// A channel as stored in a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Channel id.
    pub id: u16,
    /// Topic name.
    pub topic: String,
    /// Message encoding, `cdr` for flexrec files.
    pub message_encoding: String,
    /// Schema of the channel, when it has one.
    pub schema: Option<Arc<SchemaInfo>>,
    /// Channel metadata (`offered_qos_profiles`).
    pub metadata: BTreeMap<String, String>,
}

impl ChannelInfo {
    /// The channel's message type name, or `""` without a schema.
    pub fn type_name(&self) -> &str {
        self.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("")
    }
}

/// A message read from a file, payload still encoded.
#[derive(Debug, Clone)]
pub struct RawMessage {
    /// Its channel.
    pub channel: Arc<ChannelInfo>,
    /// The stream's sequence number.
    pub sequence: u32,
    /// Session timebase, ns since the Unix epoch.
    pub log_time_ns: u64,
    /// The device's own clock, ns.
    pub publish_time_ns: u64,
    /// The CDR payload. It shares the buffer of the chunk it was read from: cloning or slicing it
    /// copies nothing (`Bytes::slice_ref` turns a borrowed part back into a shared one).
    pub data: bytes::Bytes,
}

impl RawMessage {
    /// Decodes the payload as `M`, checking the channel's type.
    pub fn decode<M: RosMessage>(&self) -> Result<M> {
        self.check_type(M::TYPE_NAME)?;
        cdr::decode(&self.data)
    }

    /// Decodes a `sensor_msgs/msg/Image` payload with its pixels shared, not copied.
    pub fn decode_image(&self) -> Result<crate::sensor_msgs::SharedImage> {
        self.check_type(crate::sensor_msgs::Image::TYPE_NAME)?;
        crate::sensor_msgs::SharedImage::decode(&self.data)
    }

    /// Decodes a `sensor_msgs/msg/CompressedImage` payload with the encoded image shared, not
    /// copied.
    pub fn decode_compressed_image(&self) -> Result<crate::sensor_msgs::SharedCompressedImage> {
        self.check_type(crate::sensor_msgs::CompressedImage::TYPE_NAME)?;
        crate::sensor_msgs::SharedCompressedImage::decode(&self.data)
    }

    fn check_type(&self, expected: &str) -> Result<()> {
        let found = self.channel.type_name();
        if found != expected {
            return Err(Error::ChannelType {
                topic: self.channel.topic.clone(),
                expected: expected.to_string(),
                found: found.to_string(),
            });
        }
        Ok(())
    }
}

/// Everything a front-to-back read of a file meets, in file order.
#[derive(Debug, Clone)]
pub enum FileEvent {
    /// The header record.
    Header {
        /// Profile, `ros2` for flexrec files.
        profile: String,
        /// The writing library.
        library: String,
    },
    /// A channel seen for the first time.
    Channel(Arc<ChannelInfo>),
    /// A message.
    Message(RawMessage),
    /// A metadata record.
    Metadata {
        /// Record name.
        name: String,
        /// Key-value pairs.
        values: BTreeMap<String, String>,
    },
    /// An attachment.
    Attachment(Attachment),
    /// The data section ended and a summary followed (the file was finalized).
    DataEnd,
}

/// Which messages a read yields.
#[derive(Debug, Clone, Default)]
pub struct ReadFilter {
    topics: Option<Vec<String>>,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
}

impl ReadFilter {
    /// All messages of all topics.
    pub fn new() -> Self {
        Self::default()
    }
    /// Only these topics. Default: every topic.
    pub fn topics<S: Into<String>>(mut self, topics: impl IntoIterator<Item = S>) -> Self {
        self.topics = Some(topics.into_iter().map(Into::into).collect());
        self
    }
    /// Only messages with `log_time >= start_ns`. Default: from the first message.
    pub fn start_ns(mut self, start_ns: u64) -> Self {
        self.start_ns = Some(start_ns);
        self
    }
    /// Only messages with `log_time < end_ns`. Default: to the last message.
    pub fn end_ns(mut self, end_ns: u64) -> Self {
        self.end_ns = Some(end_ns);
        self
    }
    /// Whether a message passes.
    pub fn accepts(&self, topic: &str, log_time_ns: u64) -> bool {
        self.topics
            .as_ref()
            .is_none_or(|t| t.iter().any(|x| x == topic))
            && self.start_ns.is_none_or(|s| log_time_ns >= s)
            && self.end_ns.is_none_or(|e| log_time_ns < e)
    }
}

/// Streaming reader of an MCAP file: front to back, no summary needed.
#[derive(Debug)]
pub struct McapReader {
    path: PathBuf,
    len: u64,
}

impl McapReader {
    /// Opens `path` and checks the MCAP magic.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let io_err = |source| Error::Io {
            path: path.clone(),
            source,
        };
        let mut file = File::open(&path).map_err(io_err)?;
        let len = file.metadata().map_err(io_err)?.len();
        let mut magic = [0u8; 8];
        let got = read_full(&mut file, &mut magic).map_err(io_err)?;
        if got < 8 || magic != MCAP_MAGIC {
            return Err(Error::Corrupt {
                path_display: path.display().to_string(),
                path: path.clone(),
                reason: "not an MCAP file (the first 8 bytes are not the MCAP magic)".to_string(),
                offset: 0,
                messages: 0,
                last: String::new(),
            });
        }
        Ok(Self { path, len })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file's size in bytes.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether the file is empty (never true for an opened MCAP file).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Every record of the file, front to back (up to the length the file has now).
    pub fn events(&self) -> Result<FileEvents> {
        let io_err = |source| Error::Io {
            path: self.path.clone(),
            source,
        };
        let file = File::open(&self.path).map_err(io_err)?;
        let len = file.metadata().map_err(io_err)?.len();
        let map = if len == 0 {
            None
        } else {
            // SAFETY: a mapped file is sound to read only while no other process writes or
            // truncates it, which this reader cannot enforce: it relies on flexrec never
            // rewriting a recording in place (the writer only appends; the one cut, back to the
            // last whole chunk when the disk fills, makes the kernel raise SIGBUS in a reader
            // past it, see `FileEvents`). Within that, the mapping is read-only and read only
            // through slices checked against the length the file had when it was mapped.
            #[allow(unsafe_code)]
            let map = unsafe { memmap2::MmapOptions::new().map(&file) }.map_err(io_err)?;
            // Read ahead aggressively; a failed hint changes nothing but speed.
            let _ = map.advise(memmap2::Advice::Sequential);
            Some(Arc::new(map))
        };
        let file = map
            .clone()
            .map(|map| bytes::Bytes::from_owner(SharedMap(map)))
            .unwrap_or_default();
        Ok(FileEvents {
            path: self.path.clone(),
            map,
            file,
            len,
            offset: 0,
            released: 0,
            phase: Phase::StartMagic,
            state: ReadState::default(),
            done: false,
            chunk: None,
            pool: BufferPool::default(),
        })
    }

    /// The first attachment named `name`, reading the file from the start until it is found
    /// (flexrec writes its attachments before the data).
    pub fn attachment(&self, name: &str) -> Result<Option<Attachment>> {
        for event in self.events()? {
            if let FileEvent::Attachment(a) = event?
                && a.name == name
            {
                return Ok(Some(a));
            }
        }
        Ok(None)
    }

    /// The messages passing `filter`, front to back.
    pub fn messages(&self, filter: ReadFilter) -> Result<impl Iterator<Item = Result<RawMessage>>> {
        Ok(self.events()?.filter_map(move |event| match event {
            Ok(FileEvent::Message(m)) if filter.accepts(&m.channel.topic, m.log_time_ns) => {
                Some(Ok(m))
            }
            Ok(_) => None,
            Err(e) => Some(Err(e)),
        }))
    }

    /// The messages of `topic` decoded as `M`.
    pub fn typed<M: RosMessage>(
        &self,
        topic: &str,
    ) -> Result<impl Iterator<Item = Result<(RawMessage, M)>>> {
        let path = self.path.clone();
        Ok(self
            .messages(ReadFilter::new().topics([topic]))?
            .map(move |m| {
                let m = m?;
                let decoded = m.decode::<M>().map_err(|e| Error::Message {
                    path: path.clone(),
                    topic: m.channel.topic.clone(),
                    log_time_ns: m.log_time_ns,
                    source: Box::new(e),
                })?;
                Ok((m, decoded))
            }))
    }
}

fn read_full(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match file.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

/// Parses one MCAP record (`opcode`, `body`) with the `mcap` crate, after checking that every
/// length-prefixed string of it fits in the body: the crate reserves a string's declared length
/// before reading it, so a corrupt length field would make it allocate up to 4 GiB.
pub fn parse_record(
    opcode: u8,
    body: &[u8],
) -> std::result::Result<mcap::records::Record<'_>, String> {
    check_record_strings(opcode, body)?;
    mcap::parse_record(opcode, body).map_err(|e| e.to_string())
}

/// Walks the string fields (and string maps) of record `opcode` and checks each declared length
/// against the bytes left. A body too short for its fixed fields is left to the parser's own
/// error.
pub fn check_record_strings(opcode: u8, body: &[u8]) -> std::result::Result<(), String> {
    struct Cur<'a> {
        b: &'a [u8],
        p: usize,
    }
    impl Cur<'_> {
        fn skip(&mut self, n: usize) -> Option<()> {
            (self.b.len() - self.p >= n).then(|| self.p += n)
        }
        fn u32(&mut self) -> Option<usize> {
            let v = self.b.get(self.p..self.p + 4)?;
            self.p += 4;
            Some(u32::from_le_bytes([v[0], v[1], v[2], v[3]]) as usize)
        }
        /// `Err` when the declared length runs past the body; `Ok(None)` when the length
        /// prefix itself is cut (the parser says so).
        fn string(&mut self) -> std::result::Result<Option<()>, String> {
            let at = self.p;
            let Some(n) = self.u32() else {
                return Ok(None);
            };
            let left = self.b.len() - self.p;
            if n > left {
                return Err(format!(
                    "a string at byte {at} of the record claims {n} bytes, {left} are left"
                ));
            }
            self.p += n;
            Ok(Some(()))
        }
        fn string_map(&mut self) -> std::result::Result<Option<()>, String> {
            let Some(len) = self.u32() else {
                return Ok(None);
            };
            let end = self.p.saturating_add(len).min(self.b.len());
            while self.p < end {
                if self.string()?.is_none() || self.string()?.is_none() {
                    return Ok(None);
                }
            }
            Ok(Some(()))
        }
    }
    let mut c = Cur { b: body, p: 0 };
    // `None`: the body ended early, which the parser reports.
    let walk = |c: &mut Cur<'_>| -> std::result::Result<Option<()>, String> {
        Ok(match opcode {
            0x01 => c.string()?.and(c.string()?),
            0x03 => c.skip(2).and(c.string()?).and(c.string()?),
            0x04 => c
                .skip(4)
                .and(c.string()?)
                .and(c.string()?)
                .and(c.string_map()?),
            0x06 => c.skip(28).and(c.string()?),
            0x08 => {
                if c.skip(32).is_none() {
                    return Ok(None);
                }
                let Some(map) = c.u32() else {
                    return Ok(None);
                };
                c.skip(map).and(c.skip(8)).and(c.string()?)
            }
            0x09 => c.skip(16).and(c.string()?).and(c.string()?),
            0x0A => c.skip(40).and(c.string()?).and(c.string()?),
            0x0C => c.string()?.and(c.string_map()?),
            0x0D => c.skip(16).and(c.string()?),
            _ => Some(()),
        })
    };
    walk(&mut c).map(|_| ())
}

/// Iterator over the records of a file; see [`McapReader::events`].
///
/// The file is mapped read-only and its records are parsed in place: a chunk is decompressed
/// straight from the page cache, with no `read(2)` copy into a buffer first. The pages behind the
/// cursor leave the mapping as it moves on (they stay in the page cache), so the resident set does
/// not grow with the file. An uncompressed chunk's messages share the mapping itself. The file is
/// read up to the length it had when the iterator was made.
///
/// As with any mapped file, another process truncating it during the read makes the kernel raise
/// SIGBUS. A recording flexrec writes is only ever cut when its disk fills (back to its last
/// whole chunk, `mcap_chunked`), so reading a live recording at that moment is the one case.
pub struct FileEvents {
    path: PathBuf,
    /// The file, mapped (`None` when it is empty).
    map: Option<Arc<memmap2::Mmap>>,
    /// The same bytes, for records shared with the mapping (an uncompressed chunk's messages).
    file: bytes::Bytes,
    /// Length of the mapping.
    len: u64,
    /// Where the next top-level record (or magic) starts.
    offset: u64,
    /// Bytes before this offset have been released from the mapping.
    released: u64,
    phase: Phase,
    state: ReadState,
    done: bool,
    /// The chunk whose records are being handed out.
    chunk: Option<ChunkCursor>,
    /// Records buffers of chunks whose messages are all gone, for the next chunks.
    pool: BufferPool,
}

/// A mapped file as the owner of a `Bytes`.
struct SharedMap(Arc<memmap2::Mmap>);

impl AsRef<[u8]> for SharedMap {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

/// What the reader expects next at the top level of the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    StartMagic,
    Records,
    /// The footer was read; the closing magic follows.
    EndMagic,
}

/// The mapping is trimmed behind the cursor in steps of this many bytes.
const RELEASE_STEP: u64 = 32 << 20;

/// The reason given for a file that ends before its closing magic.
const TRUNCATED: &str =
    "the file ends in the middle of a record (truncated: the recording did not finish)";

/// The records of one chunk, decompressed and checked, and how far they have been read. The
/// messages handed out share `records`.
struct ChunkCursor {
    records: bytes::Bytes,
    pos: usize,
}

/// Decompressed chunk buffers given back when the last message sharing one is dropped, so a
/// long read reuses a few buffers (already faulted in, no zero-fill) instead of allocating a
/// fresh one per chunk.
#[derive(Clone, Default)]
struct BufferPool(Arc<std::sync::Mutex<Vec<Vec<u8>>>>);

/// Buffers a [`BufferPool`] keeps: about as many chunks as a replay has in flight (read ahead,
/// queued for the cloud threads, batched by the rerun SDK).
const POOLED_BUFFERS: usize = 16;

impl BufferPool {
    fn take(&self) -> Vec<u8> {
        self.0
            .lock()
            .ok()
            .and_then(|mut buffers| buffers.pop())
            .unwrap_or_default()
    }
}

/// A chunk's records buffer, back to its pool when dropped.
struct PooledBuffer {
    data: Vec<u8>,
    pool: BufferPool,
}

impl AsRef<[u8]> for PooledBuffer {
    fn as_ref(&self) -> &[u8] {
        &self.data
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        let data = std::mem::take(&mut self.data);
        if let Ok(mut buffers) = self.pool.0.lock()
            && buffers.len() < POOLED_BUFFERS
        {
            buffers.push(data);
        }
    }
}

/// Largest uncompressed chunk the reader opens.
const MAX_CHUNK_RECORDS: u64 = 1 << 30;

impl ChunkCursor {
    /// Decompresses and checks (size, CRC) the chunk record `body` into a buffer of `pool`.
    fn open(
        body: &[u8],
        file: &bytes::Bytes,
        pool: &BufferPool,
    ) -> std::result::Result<Self, String> {
        let mcap::records::Record::Chunk { header, data } = parse_record(0x06, body)? else {
            return Err("a chunk record that is not a chunk".into());
        };
        let records = match data {
            // An uncompressed chunk's records are the file's own bytes: shared, not copied.
            std::borrow::Cow::Borrowed(stored) if header.compression.is_empty() => {
                if stored.len() as u64 != header.uncompressed_size {
                    return Err(format!(
                        "chunk holds {} bytes, its header says {}",
                        stored.len(),
                        header.uncompressed_size
                    ));
                }
                file.slice_ref(stored)
            }
            data => {
                // Exactly the size the header claims, or an error (a claim past
                // `MAX_CHUNK_RECORDS` before anything is allocated).
                let mut records = pool.take();
                Codec::of_mcap(&header.compression)
                    .and_then(|codec| {
                        decompress_into(
                            codec,
                            &data,
                            header.uncompressed_size,
                            MAX_CHUNK_RECORDS,
                            &mut records,
                        )
                    })
                    .map_err(|e| format!("chunk: {e}"))?;
                bytes::Bytes::from_owner(PooledBuffer {
                    data: records,
                    pool: pool.clone(),
                })
            }
        };
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(&records);
            if crc != header.uncompressed_crc {
                return Err(format!(
                    "chunk CRC is {:#010x}, its records give {crc:#010x}",
                    header.uncompressed_crc
                ));
            }
        }
        Ok(Self { records, pos: 0 })
    }

    /// The next record (opcode, where its body lies in `records`), `Ok(None)` at the chunk's
    /// end.
    fn next_record(&mut self) -> std::result::Result<Option<(u8, std::ops::Range<usize>)>, String> {
        let left = self.records.len() - self.pos;
        if left == 0 {
            return Ok(None);
        }
        if left < 9 {
            return Err("the chunk ends inside a record header".into());
        }
        let at = self.pos;
        let opcode = self.records[at];
        let n = u64::from_le_bytes(self.records[at + 1..at + 9].try_into().unwrap_or([0; 8]));
        if n > (left - 9) as u64 {
            return Err(format!(
                "a record (opcode {opcode:#04x}) of {n} bytes runs past the end of its chunk"
            ));
        }
        self.pos = at + 9 + n as usize;
        Ok(Some((opcode, at + 9..self.pos)))
    }
}

/// What the records read so far declared (kept apart from the reader, whose buffer the record
/// being handled borrows).
#[derive(Default)]
struct ReadState {
    schemas: HashMap<u16, Arc<SchemaInfo>>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    messages: u64,
    last_log_time_ns: Option<u64>,
}

impl std::fmt::Debug for FileEvents {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FileEvents")
            .field("path", &self.path)
            .field("offset", &self.offset)
            .field("messages", &self.state.messages)
            .finish()
    }
}

impl FileEvents {
    fn corrupt(&mut self, reason: String) -> Error {
        self.done = true;
        Error::Corrupt {
            path: self.path.clone(),
            path_display: self.path.display().to_string(),
            reason,
            offset: self.offset,
            messages: self.state.messages,
            last: self
                .state
                .last_log_time_ns
                .map(|t| format!(", last log time {t} ns"))
                .unwrap_or_default(),
        }
    }

    /// Messages yielded so far.
    pub fn messages_read(&self) -> u64 {
        self.state.messages
    }

    /// Bytes of the file consumed so far.
    pub fn bytes_read(&self) -> u64 {
        self.offset
    }
}

impl ReadState {
    /// `data` is a record of the file or, with `chunk`, a part of that chunk's records (which
    /// its message then shares).
    fn handle(
        &mut self,
        opcode: u8,
        data: &[u8],
        chunk: Option<&bytes::Bytes>,
    ) -> std::result::Result<Option<FileEvent>, String> {
        use mcap::records::Record;
        let record = parse_record(opcode, data).map_err(|e| format!("bad record: {e}"))?;
        Ok(match record {
            Record::Header(h) => Some(FileEvent::Header {
                profile: h.profile,
                library: h.library,
            }),
            Record::Schema { header, data } => {
                self.schemas.entry(header.id).or_insert_with(|| {
                    Arc::new(SchemaInfo {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: data.into_owned(),
                    })
                });
                None
            }
            Record::Channel(c) => {
                if self.channels.contains_key(&c.id) {
                    return Ok(None);
                }
                let schema = if c.schema_id == 0 {
                    None
                } else {
                    Some(self.schemas.get(&c.schema_id).cloned().ok_or_else(|| {
                        format!(
                            "channel {} ({}) names unknown schema {}",
                            c.id, c.topic, c.schema_id
                        )
                    })?)
                };
                let info = Arc::new(ChannelInfo {
                    id: c.id,
                    topic: c.topic,
                    message_encoding: c.message_encoding,
                    schema,
                    metadata: c.metadata,
                });
                self.channels.insert(info.id, info.clone());
                Some(FileEvent::Channel(info))
            }
            Record::Message { header, data } => {
                let channel = self
                    .channels
                    .get(&header.channel_id)
                    .cloned()
                    .ok_or_else(|| {
                        format!(
                            "message {} names unknown channel {}",
                            header.sequence, header.channel_id
                        )
                    })?;
                self.messages += 1;
                self.last_log_time_ns = Some(header.log_time);
                Some(FileEvent::Message(RawMessage {
                    channel,
                    sequence: header.sequence,
                    log_time_ns: header.log_time,
                    publish_time_ns: header.publish_time,
                    data: match (data, chunk) {
                        (std::borrow::Cow::Borrowed(payload), Some(records)) => {
                            records.slice_ref(payload)
                        }
                        (data, _) => bytes::Bytes::from(data.into_owned()),
                    },
                }))
            }
            Record::Metadata(m) => Some(FileEvent::Metadata {
                name: m.name,
                values: m.metadata,
            }),
            Record::Attachment { header, data, .. } => Some(FileEvent::Attachment(Attachment {
                name: header.name,
                media_type: header.media_type,
                log_time_ns: header.log_time,
                create_time_ns: header.create_time,
                data: data.into_owned(),
            })),
            Record::DataEnd(_) => Some(FileEvent::DataEnd),
            _ => None,
        })
    }
}

impl FileEvents {
    /// Drops the pages behind the cursor from the mapping once a step's worth has been read.
    fn release_behind(&mut self) {
        // One step stays mapped behind the cursor: messages of an uncompressed chunk read there
        // are still being used, and would otherwise be faulted in again.
        let end = self.offset.saturating_sub(RELEASE_STEP);
        let end = end - end % RELEASE_STEP;
        if end <= self.released {
            return;
        }
        if let Some(map) = &self.map {
            // SAFETY: the mapping is read-only and shared (`MmapOptions::map`, MAP_SHARED), so
            // it holds no dirty page and `DontNeed` discards nothing: it only drops this
            // process's page-table entries. A page read again (a message still shared from the
            // range) is faulted back in from the page cache, the file's bytes, which are the
            // bytes read before under the condition every read of this mapping relies on (no
            // other process rewrites the file, see where it is mapped).
            #[allow(unsafe_code)]
            let _ = unsafe {
                map.unchecked_advise_range(
                    memmap2::UncheckedAdvice::DontNeed,
                    self.released as usize,
                    (end - self.released) as usize,
                )
            };
            self.released = end;
        }
    }
}

impl Iterator for FileEvents {
    type Item = Result<FileEvent>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            if let Some(chunk) = self.chunk.as_mut() {
                match chunk.next_record() {
                    Ok(Some((opcode, body))) => {
                        match self
                            .state
                            .handle(opcode, &chunk.records[body], Some(&chunk.records))
                        {
                            Ok(Some(event)) => return Some(Ok(event)),
                            Ok(None) => continue,
                            Err(reason) => return Some(Err(self.corrupt(reason))),
                        }
                    }
                    Ok(None) => {
                        self.chunk = None;
                        self.release_behind();
                    }
                    Err(reason) => return Some(Err(self.corrupt(reason))),
                }
            }
            let file: &[u8] = &self.file;
            let at = self.offset as usize;
            let left = &file[at..];
            match self.phase {
                Phase::StartMagic | Phase::EndMagic => {
                    if left.len() < MCAP_MAGIC.len() {
                        return Some(Err(self.corrupt(TRUNCATED.to_string())));
                    }
                    if left[..MCAP_MAGIC.len()] != MCAP_MAGIC {
                        return Some(Err(self.corrupt(mcap::McapError::BadMagic.to_string())));
                    }
                    self.offset += MCAP_MAGIC.len() as u64;
                    if self.phase == Phase::EndMagic {
                        self.done = true;
                        return None;
                    }
                    self.phase = Phase::Records;
                    continue;
                }
                Phase::Records => {}
            }
            if left.len() < 9 {
                return Some(Err(self.corrupt(TRUNCATED.to_string())));
            }
            let opcode = left[0];
            let len = u64::from_le_bytes(left[1..9].try_into().unwrap_or([0; 8]));
            // A broken length field must not be trusted: no record is longer than the file (or,
            // inside a chunk, than 1 GiB).
            if len > self.len.max(1 << 30) {
                let reason = mcap::McapError::RecordTooLarge { opcode, len }.to_string();
                return Some(Err(self.corrupt(reason)));
            }
            if len > (left.len() - 9) as u64 {
                return Some(Err(self.corrupt(TRUNCATED.to_string())));
            }
            let body = &left[9..9 + len as usize];
            // Straight from the mapping: a chunk is decompressed into its records buffer, any
            // other record is copied once, into its event.
            let handled = if opcode == 0x06 {
                ChunkCursor::open(body, &self.file, &self.pool).map(|chunk| {
                    self.chunk = Some(chunk);
                    None
                })
            } else {
                self.state.handle(opcode, body, None)
            };
            match handled {
                Ok(event) => {
                    self.offset += 9 + len;
                    if opcode == 0x02 {
                        self.phase = Phase::EndMagic;
                    }
                    // A file written without chunks is trimmed as it goes too.
                    if self.chunk.is_none() {
                        self.release_behind();
                    }
                    if let Some(event) = event {
                        return Some(Ok(event));
                    }
                }
                Err(reason) => return Some(Err(self.corrupt(reason))),
            }
        }
    }
}

/// What [`recover`] salvaged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecoverReport {
    /// Messages copied.
    pub messages: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// Attachments copied.
    pub attachments: u64,
    /// Why reading stopped early, when it did.
    pub stopped: Option<String>,
}

/// Copies every readable record of a damaged (truncated, unfinished) file into a new, finalized
/// file at `output`. The input is not modified.
pub fn recover(input: &Path, output: &Path, options: WriterOptions) -> Result<RecoverReport> {
    let reader = McapReader::open(input)?;
    let mut writer = McapWriter::create(output, options)?;
    let mut ids: HashMap<u16, u16> = HashMap::new();
    let mut report = RecoverReport {
        messages: 0,
        metadata: 0,
        attachments: 0,
        stopped: None,
    };
    for event in reader.events()? {
        match event {
            // A flexrec type gets its schema from the registry (which repairs a damaged schema
            // text); a foreign type or encoding is copied as it is.
            Ok(FileEvent::Channel(c)) => {
                let known = c.message_encoding == MESSAGE_ENCODING
                    && c.schema.as_ref().is_some_and(|s| {
                        s.encoding == SCHEMA_ENCODING && registry::schema_text(&s.name).is_ok()
                    });
                let id = if known {
                    writer.add_topic_by_name(&c.topic, c.type_name(), qos_of(&c))?
                } else {
                    writer.add_channel_as_is(&c)?
                };
                ids.insert(c.id, id);
            }
            Ok(FileEvent::Message(m)) => {
                let id = match ids.get(&m.channel.id) {
                    Some(id) => *id,
                    None => writer.add_channel_as_is(&m.channel).inspect(|id| {
                        ids.insert(m.channel.id, *id);
                    })?,
                };
                writer.write_raw(id, m.sequence, m.log_time_ns, m.publish_time_ns, &m.data)?;
                report.messages += 1;
            }
            Ok(FileEvent::Metadata { name, values }) => {
                writer.add_metadata(&name, &values)?;
                report.metadata += 1;
            }
            Ok(FileEvent::Attachment(a)) => {
                writer.attach(&a)?;
                report.attachments += 1;
            }
            Ok(_) => {}
            Err(e) => {
                report.stopped = Some(e.to_string());
                break;
            }
        }
    }
    writer.finish()?;
    Ok(report)
}

/// The [`Qos`] a channel's `offered_qos_profiles` metadata describes (reliable when absent).
pub fn qos_of(channel: &ChannelInfo) -> Qos {
    let profile = channel
        .metadata
        .get("offered_qos_profiles")
        .map(String::as_str)
        .unwrap_or("");
    if profile.contains("durability: 1") {
        Qos::Latched
    } else if profile.contains("reliability: 2") {
        Qos::BestEffort
    } else {
        Qos::Reliable
    }
}
