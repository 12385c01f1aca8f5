//! A rerun sink writing an `.rrd` file: messages encoded (Arrow IPC + LZ4) on a pool of threads,
//! LZ4 only where it pays, written in order with the SDK's footer (the chunk index the viewer
//! loads lazily from).
//!
//! The SDK's `FileSink` encodes and LZ4-compresses every chunk on its one writing thread; for raw
//! camera data that thread alone needs more CPU time than the session lasts, and noisy colour
//! images or JPEGs shrink by 2% or less for a full LZ4 pass. This sink is built from the SDK's own
//! encoding pieces (`ToTransport`, `Encodable`, `StreamHeader`, `RrdManifestBuilder`,
//! `StreamFooter`); what it adds is the thread pool, the reordering and the per-message
//! compression choice, which the rrd format carries in every Arrow message.

use re_log_encoding::{
    Compression, Encodable as _, EncodingOptions, MessageHeader, MessageKind, RRD_FOURCC,
    RrdFooter, RrdManifestBuilder, Serializer, StreamFooter, StreamHeader, ToTransport as _,
};
use re_protos::external::prost::Message as _;
use rerun::log::LogMsg;
use rerun::sink::{LogSink, SinkFlushError};
use std::collections::{BTreeMap, HashMap};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How the messages of an `.rrd` file are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RrdCompression {
    /// LZ4 where it saves at least 10% of an entity's bytes (probed on an entity's first large
    /// message and every 32nd after); messages up to 64 KiB always.
    #[default]
    Auto,
    /// LZ4 for every message (what the SDK's file sink does).
    Lz4,
    /// No compression.
    Off,
}

impl std::str::FromStr for RrdCompression {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "lz4" => Ok(Self::Lz4),
            "off" | "none" => Ok(Self::Off),
            other => Err(format!(
                "unknown .rrd compression {other:?}: auto, lz4 or off"
            )),
        }
    }
}

/// Options of an [`RrdFileSink`].
#[derive(Debug, Clone)]
pub struct RrdSinkOptions {
    compression: RrdCompression,
    encode_threads: usize,
}

impl Default for RrdSinkOptions {
    fn default() -> Self {
        Self {
            compression: RrdCompression::Auto,
            encode_threads: crate::workers::default_threads(),
        }
    }
}

impl RrdSinkOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Message compression. Default: [`RrdCompression::Auto`].
    pub fn compression(mut self, compression: RrdCompression) -> Self {
        self.compression = compression;
        self
    }
    /// Threads encoding (Arrow IPC + LZ4) in parallel. Default: the available parallelism, at
    /// most 8.
    pub fn encode_threads(mut self, n: usize) -> Self {
        self.encode_threads = n.max(1);
        self
    }
}

/// What a sink wrote, by compression.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RrdSinkStats {
    /// Messages written LZ4-compressed.
    pub lz4_messages: u64,
    /// Their Arrow IPC bytes before compression.
    pub lz4_bytes_in: u64,
    /// Their bytes after compression.
    pub lz4_bytes_out: u64,
    /// Messages written uncompressed.
    pub raw_messages: u64,
    /// Their bytes.
    pub raw_bytes: u64,
}

/// Messages up to this size (Arrow memory) are always compressed: cheap, and mostly transforms,
/// scalars and metadata that shrink well.
const ALWAYS_COMPRESS_BYTES: usize = 64 * 1024;
/// An entity whose probe saves less than this fraction of its bytes is stored uncompressed.
const WORTHWHILE_SAVING: f64 = 0.10;
/// An incompressible entity is probed again every this many messages.
const PROBE_EVERY: u64 = 32;

#[derive(Default)]
struct EntityRatio {
    messages: u64,
    incompressible: bool,
}

/// The compression choice, shared by the encoding threads.
struct Chooser {
    mode: RrdCompression,
    entities: Mutex<HashMap<String, EntityRatio>>,
}

impl Chooser {
    fn choose(&self, entity: Option<&str>, arrow_bytes: usize) -> Compression {
        match self.mode {
            RrdCompression::Off => Compression::Off,
            RrdCompression::Lz4 => Compression::LZ4,
            RrdCompression::Auto => {
                let Some(entity) = entity else {
                    return Compression::LZ4;
                };
                if arrow_bytes <= ALWAYS_COMPRESS_BYTES {
                    return Compression::LZ4;
                }
                let Ok(mut map) = self.entities.lock() else {
                    return Compression::LZ4;
                };
                let e = map.entry(entity.to_string()).or_default();
                let n = e.messages;
                e.messages += 1;
                if !e.incompressible || n.is_multiple_of(PROBE_EVERY) {
                    Compression::LZ4
                } else {
                    Compression::Off
                }
            }
        }
    }

    /// Learns from a compressed message of `entity`.
    fn observe(&self, entity: &str, ipc_bytes: u64, payload_bytes: u64) {
        if self.mode != RrdCompression::Auto || ipc_bytes as usize <= ALWAYS_COMPRESS_BYTES {
            return;
        }
        if let Ok(mut map) = self.entities.lock() {
            let e = map.entry(entity.to_string()).or_default();
            e.incompressible =
                (payload_bytes as f64) > (1.0 - WORTHWHILE_SAVING) * ipc_bytes as f64;
            tracing::debug!(
                entity,
                ipc_bytes,
                payload_bytes,
                incompressible = e.incompressible,
                "rrd compression probe"
            );
        }
    }
}

struct Job {
    seq: u64,
    msg: LogMsg,
}

struct Encoded {
    /// The message header and the protobuf message, as written, but for ...
    bytes: Vec<u8>,
    /// ... the Arrow payload, which follows them in these pieces (none for other messages).
    payload: Vec<Piece>,
    /// `byte_size_uncompressed` of the transport message (for the footer).
    uncompressed: u64,
    /// The chunk for the footer's manifest (data messages only).
    manifest: Option<(re_log_types::StoreId, re_sorbet::ChunkBatch)>,
    /// `(compressed, ipc bytes, payload bytes)` of an Arrow message.
    arrow: Option<(bool, u64, u64)>,
}

enum ToWriter {
    Encoded(u64, std::result::Result<Box<Encoded>, String>),
    Flush(u64, SyncSender<std::result::Result<(), String>>),
    Finish(u64),
}

thread_local! {
    /// An encoding thread's IPC stream of the message it compresses.
    static IPC_SCRATCH: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A scratch vector grown past this (by one huge message) is given back rather than kept.
const MAX_SCRATCH_BYTES: usize = 64 << 20;

/// An Arrow message as the SDK encodes it (`ToTransport` with the chosen compression, then the
/// message header and the protobuf `ArrowMsg`), without its two whole-payload copies: the IPC
/// stream is written into a vector sized for the batch (the SDK's grows from empty), and the
/// payload is not copied into the protobuf bytes but written after them, as the `ArrowMsg`'s
/// last field (protobuf fields may come in any order).
fn encode_arrow(
    chooser: &Chooser,
    store_id: &re_log_types::StoreId,
    msg: &re_log_types::ArrowMsg,
    batch: re_sorbet::ChunkBatch,
) -> std::result::Result<Encoded, String> {
    use re_protos::external::prost::encoding::{WireType, encode_key, encode_varint};
    let entity = batch.entity_path().to_string();
    let arrow_bytes = msg.batch.get_array_memory_size();
    let compression = chooser.choose(Some(&entity), arrow_bytes);
    let (uncompressed_size, payload) = match compression {
        // The IPC stream is only an input to LZ4 here: written into this thread's scratch
        // vector, which keeps its pages from one message to the next.
        Compression::LZ4 => IPC_SCRATCH.with_borrow_mut(|ipc| {
            let pieces = ipc_stream_pieces(&msg.batch)?;
            ipc.clear();
            ipc.reserve(pieces.iter().map(|p| p.len()).sum());
            for piece in &pieces {
                ipc.extend_from_slice(piece);
            }
            let payload = lz4_flex::block::compress(ipc);
            let size = ipc.len() as u64;
            if ipc.capacity() > MAX_SCRATCH_BYTES {
                *ipc = Vec::new();
            }
            Ok::<_, String>((size, vec![Piece::from_vec(payload)]))
        })?,
        Compression::Off => {
            let pieces = ipc_stream_pieces(&msg.batch)?;
            (pieces.iter().map(|p| p.len() as u64).sum(), pieces)
        }
    };
    let payload_len: usize = payload.iter().map(|p| p.len()).sum();
    if compression == Compression::LZ4 {
        chooser.observe(&entity, uncompressed_size, payload_len as u64);
    }
    let proto = re_protos::log_msg::v1alpha1::ArrowMsg {
        store_id: Some(store_id.clone().into()),
        chunk_id: Some(msg.chunk_id.into()),
        compression: re_protos::common::v1alpha1::Compression::from(compression) as i32,
        uncompressed_size,
        encoding: re_protos::log_msg::v1alpha1::Encoding::ArrowIpc as i32,
        payload: Default::default(),
        is_static: re_sorbet::is_static_chunk(&msg.batch),
    };
    // Field 5, `payload`, length-delimited.
    let mut payload_key = Vec::with_capacity(12);
    encode_key(5, WireType::LengthDelimited, &mut payload_key);
    encode_varint(payload_len as u64, &mut payload_key);
    let len = proto.encoded_len() + payload_key.len() + payload_len;
    let mut bytes = Vec::with_capacity(MessageHeader::ENCODED_SIZE_BYTES + len - payload_len);
    MessageHeader {
        kind: MessageKind::ArrowMsg,
        len: len as u64,
    }
    .to_rrd_bytes(&mut bytes)
    .map_err(|e| e.to_string())?;
    proto
        .encode(&mut bytes)
        .map_err(|e| format!("encoding a message: {e}"))?;
    bytes.extend_from_slice(&payload_key);
    let arrow = Some((
        compression == Compression::LZ4,
        uncompressed_size,
        payload_len as u64,
    ));
    Ok(Encoded {
        bytes,
        payload,
        uncompressed: uncompressed_size,
        manifest: Some((store_id.clone(), batch)),
        arrow,
    })
}

/// Alignment of the bodies `IpcWriteOptions::default()` writes.
const IPC_ALIGNMENT: usize = 64;

/// A piece of an encoded message's payload: a vector built for it, or a slice of an Arrow
/// array's own buffer (the pixels of an image stay where the reader put them).
type Piece = rerun::external::arrow::buffer::Buffer;

/// The Arrow IPC stream of `batch` (schema, dictionaries, the batch, end of stream) exactly as
/// arrow's `StreamWriter` writes it, in pieces: the messages before the batch's body, the
/// body's buffers as slices of the arrays' own buffers with the padding between them
/// ([`ipc_body`]; arrow's encoder where it does not lay the columns out), and the end marker.
/// An uncompressed message's pixels are then copied once, into the file's block: arrow builds
/// each body in a vector that starts empty and grows by doubling, and those copies and the
/// zeroed pages of each new vector were 5-9% of a replay's samples.
fn ipc_stream_pieces(
    batch: &rerun::external::arrow::array::RecordBatch,
) -> std::result::Result<Vec<Piece>, String> {
    use rerun::external::arrow::ipc::writer::{
        CompressionContext, DictionaryTracker, EncodedData, IpcDataGenerator, IpcWriteOptions,
        write_message,
    };
    let failed = |e: rerun::external::arrow::error::ArrowError| format!("encoding a chunk: {e}");
    // `StreamWriter::try_new`'s options: 64-byte alignment, metadata V5, no body compression.
    let options = IpcWriteOptions::default();
    let generator = IpcDataGenerator::default();
    let mut tracker = DictionaryTracker::new(false);
    let schema = generator.schema_to_bytes_with_dictionary_tracker(
        batch.schema_ref().as_ref(),
        &mut tracker,
        &options,
    );
    let mut head = Vec::with_capacity(4096);
    write_message(&mut head, schema, &options).map_err(failed)?;
    let mut pieces = Vec::new();
    match ipc_body(batch) {
        Some(body) => {
            let header = EncodedData {
                ipc_message: body.message,
                arrow_data: Vec::new(),
            };
            write_message(&mut head, header, &options).map_err(failed)?;
            pieces.push(Piece::from_vec(head));
            pieces.extend(body.pieces);
        }
        None => {
            let (dictionaries, mut encoded) = generator
                .encode(
                    batch,
                    &mut tracker,
                    &options,
                    &mut CompressionContext::default(),
                )
                .map_err(failed)?;
            for dictionary in dictionaries {
                write_message(&mut head, dictionary, &options).map_err(failed)?;
            }
            let body = std::mem::take(&mut encoded.arrow_data);
            if body.len() % IPC_ALIGNMENT != 0 {
                return Err("encoding a chunk: Arrow data not aligned".into());
            }
            // The batch's message header; its body follows as the next piece.
            write_message(&mut head, encoded, &options).map_err(failed)?;
            pieces.push(Piece::from_vec(head));
            pieces.push(Piece::from_vec(body));
        }
    }
    // End of stream: the continuation marker and a zero length.
    pieces.push(Piece::from_vec(vec![0xFFu8, 0xFF, 0xFF, 0xFF, 0, 0, 0, 0]));
    Ok(pieces)
}

/// A record batch's IPC message header (the flatbuffer) and its body in pieces.
struct IpcBody {
    message: Vec<u8>,
    pieces: Vec<Piece>,
}

/// The batch's body as arrow-ipc 58's `IpcDataGenerator` lays it out without compression, at
/// 64-byte alignment (its `record_batch_to_bytes` and `write_array_data`, rule for rule: the
/// same buffers, truncated and sliced the same way, the same field nodes, the same flatbuffer),
/// but as slices of the arrays' buffers. `None` where a column holds a type these rules are not
/// written for here (dictionaries, unions, views, run-end encoding): arrow encodes those. The
/// test `ipc_pieces_are_the_bytes_of_arrow_s_stream_writer` holds the bytes to arrow's.
fn ipc_body(batch: &rerun::external::arrow::array::RecordBatch) -> Option<IpcBody> {
    use rerun::external::arrow::array::Array as _;
    use rerun::external::arrow::ipc;
    let mut layout = BodyLayout::default();
    for column in batch.columns() {
        layout.array(&column.to_data(), column.len(), column.null_count())?;
    }
    // No padding after the last buffer: each is padded to the alignment already.
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let buffers = fbb.create_vector(&layout.buffers);
    let nodes = fbb.create_vector(&layout.nodes);
    let root = {
        let mut b = ipc::RecordBatchBuilder::new(&mut fbb);
        b.add_length(batch.num_rows() as i64);
        b.add_nodes(nodes);
        b.add_buffers(buffers);
        b.finish().as_union_value()
    };
    let mut message = ipc::MessageBuilder::new(&mut fbb);
    message.add_version(ipc::MetadataVersion::V5);
    message.add_header_type(ipc::MessageHeader::RecordBatch);
    message.add_bodyLength(layout.offset);
    message.add_header(root);
    let root = message.finish();
    fbb.finish(root, None);
    Some(IpcBody {
        message: fbb.finished_data().to_vec(),
        pieces: layout.pieces,
    })
}

/// What [`ipc_body`] has laid out so far.
#[derive(Default)]
struct BodyLayout {
    nodes: Vec<rerun::external::arrow::ipc::FieldNode>,
    buffers: Vec<rerun::external::arrow::ipc::Buffer>,
    pieces: Vec<Piece>,
    /// Body bytes so far.
    offset: i64,
}

/// Zeros for the padding after each buffer.
static IPC_PADDING: std::sync::LazyLock<Piece> =
    std::sync::LazyLock::new(|| Piece::from_vec(vec![0u8; IPC_ALIGNMENT]));

impl BodyLayout {
    /// arrow-ipc's `write_buffer` without compression.
    fn buffer(&mut self, buffer: Piece) {
        let len = buffer.len();
        self.buffers.push(rerun::external::arrow::ipc::Buffer::new(
            self.offset,
            len as i64,
        ));
        let pad = len.next_multiple_of(IPC_ALIGNMENT) - len;
        if len > 0 {
            self.pieces.push(buffer);
        }
        if pad > 0 {
            self.pieces.push(IPC_PADDING.slice_with_length(0, pad));
        }
        self.offset += (len + pad) as i64;
    }

    /// arrow-ipc's `write_array_data` (metadata V5, no compression).
    fn array(
        &mut self,
        data: &rerun::external::arrow::array::ArrayData,
        num_rows: usize,
        null_count: usize,
    ) -> Option<()> {
        use rerun::external::arrow::datatypes::DataType;
        let data_type = data.data_type();
        match data_type {
            DataType::Null => {
                self.nodes.push(rerun::external::arrow::ipc::FieldNode::new(
                    num_rows as i64,
                    num_rows as i64,
                ));
                return Some(());
            }
            DataType::Union(..)
            | DataType::RunEndEncoded(..)
            | DataType::Dictionary(..)
            | DataType::BinaryView
            | DataType::Utf8View
            | DataType::ListView(_)
            | DataType::LargeListView(_) => return None,
            _ => {}
        }
        self.nodes.push(rerun::external::arrow::ipc::FieldNode::new(
            num_rows as i64,
            null_count as i64,
        ));
        // The validity bitmap: materialised only with nulls.
        let nulls = match data.nulls() {
            Some(n) if null_count > 0 => n.inner().sliced(),
            _ => Piece::from_vec(Vec::<u8>::new()),
        };
        self.buffer(nulls);
        match data_type {
            DataType::Binary | DataType::Utf8 => {
                let (offsets, start, len) = rebased_offsets::<i32>(data);
                self.buffer(offsets);
                self.buffer(values_slice(data, start, len));
            }
            DataType::LargeBinary | DataType::LargeUtf8 => {
                let (offsets, start, len) = rebased_offsets::<i64>(data);
                self.buffer(offsets);
                self.buffer(values_slice(data, start, len));
            }
            t if t.is_numeric() || t.is_temporal() || matches!(t, DataType::FixedSizeBinary(_)) => {
                if data.buffers().len() != 1 {
                    return None;
                }
                self.buffer(truncated(data)?);
            }
            DataType::Boolean => {
                let values = data.buffers().first()?;
                self.buffer(values.bit_slice(data.offset(), data.len()));
            }
            DataType::List(_) | DataType::Map(..) | DataType::LargeList(_) => {
                if data.child_data().len() != 1 {
                    return None;
                }
                let (offsets, start, len) = if matches!(data_type, DataType::LargeList(_)) {
                    rebased_offsets::<i64>(data)
                } else {
                    rebased_offsets::<i32>(data)
                };
                self.buffer(offsets);
                let child = data.child_data()[0].slice(start, len);
                return self.array(&child, child.len(), child.null_count());
            }
            DataType::FixedSizeList(_, size) => {
                let size = *size as usize;
                let child = data.child_data().first()?;
                let child = child.slice(data.offset() * size, data.len() * size);
                return self.array(&child, child.len(), child.null_count());
            }
            _ => {
                for buffer in data.buffers() {
                    self.buffer(buffer.clone());
                }
            }
        }
        // Nested children as they are (struct children are not sliced by arrow either).
        for child in data.child_data() {
            self.array(child, child.len(), child.null_count())?;
        }
        Some(())
    }
}

/// arrow-ipc's `reencode_offsets` (through `get_byte_array_buffers` and
/// `get_list_array_buffers`): the offsets of `data`'s rows, rebased to start at 0, with the
/// start and length of what they span in the values or child.
fn rebased_offsets<O: rerun::external::arrow::array::OffsetSizeTrait>(
    data: &rerun::external::arrow::array::ArrayData,
) -> (Piece, usize, usize) {
    let size = std::mem::size_of::<O>();
    if data.is_empty() {
        // An empty array still has its one offset.
        return (Piece::from_vec(vec![0u8; size]), 0, 0);
    }
    let all: &[O] = data.buffers()[0].typed_data::<O>();
    let rows = &all[data.offset()..data.offset() + data.len() + 1];
    let (first, last) = (rows[0], rows[data.len()]);
    let offsets = if first.as_usize() == 0 {
        data.buffers()[0].slice_with_length(data.offset() * size, (data.len() + 1) * size)
    } else {
        rows.iter().map(|x| *x - first).collect()
    };
    (offsets, first.as_usize(), (last - first).as_usize())
}

/// The values a byte array's rows span (`get_byte_array_buffers`; an empty array has none).
fn values_slice(
    data: &rerun::external::arrow::array::ArrayData,
    start: usize,
    len: usize,
) -> Piece {
    if data.is_empty() {
        return Piece::from_vec(Vec::<u8>::new());
    }
    data.buffers()[1].slice_with_length(start, len)
}

/// arrow-ipc's `get_or_truncate_buffer`: a fixed-width buffer cut to the array's rows.
fn truncated(data: &rerun::external::arrow::array::ArrayData) -> Option<Piece> {
    use rerun::external::arrow::array::BufferSpec;
    use rerun::external::arrow::array::layout;
    let buffer = &data.buffers()[0];
    let layout = layout(data.data_type());
    let spec = layout.buffers.first()?;
    let width = match spec {
        BufferSpec::FixedWidth { byte_width, .. } => *byte_width,
        _ => 0,
    };
    let min_length = data.len() * width;
    let truncate =
        *spec != BufferSpec::AlwaysNull && (data.offset() != 0 || min_length < buffer.len());
    Some(if truncate {
        let start = data.offset() * width;
        buffer.slice_with_length(start, min_length.min(buffer.len() - start))
    } else {
        buffer.clone()
    })
}

fn encode(chooser: &Chooser, msg: &LogMsg) -> std::result::Result<Encoded, String> {
    if let LogMsg::ArrowMsg(store_id, arrow) = msg {
        let batch = re_sorbet::ChunkBatch::try_from(&arrow.batch)
            .map_err(|e| format!("not a rerun chunk: {e}"))?;
        return encode_arrow(chooser, store_id, arrow, batch);
    }
    // Store info and blueprint commands: small, encoded by the SDK.
    let transport = msg
        .to_transport(Compression::LZ4)
        .map_err(|e| e.to_string())?;
    let mut bytes = Vec::new();
    transport
        .to_rrd_bytes(&mut bytes)
        .map_err(|e| e.to_string())?;
    Ok(Encoded {
        bytes,
        payload: Vec::new(),
        uncompressed: transport.byte_size_uncompressed(),
        manifest: None,
        arrow: None,
    })
}

struct SinkState {
    next_seq: u64,
    jobs: Option<SyncSender<Job>>,
    writer: SyncSender<ToWriter>,
}

/// Writes the log stream to an `.rrd` file: `rrd-encode-N` threads encode, the `rrd-writer`
/// thread writes in the order the messages were sent.
pub struct RrdFileSink {
    state: Mutex<SinkState>,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
    stats: Arc<Mutex<RrdSinkStats>>,
    path: PathBuf,
}

impl std::fmt::Debug for RrdFileSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RrdFileSink")
            .field("path", &self.path)
            .finish()
    }
}

impl RrdFileSink {
    /// Creates `path`, writes the stream header and starts the threads.
    pub fn create(path: &Path, options: RrdSinkOptions) -> std::io::Result<Self> {
        let mut file = crate::direct_file::OutFile::create(path)?;
        let mut header = Vec::new();
        StreamHeader {
            fourcc: RRD_FOURCC,
            version: rerun::external::re_build_info::CrateVersion::LOCAL.to_bytes(),
            options: EncodingOptions {
                compression: match options.compression {
                    RrdCompression::Auto | RrdCompression::Lz4 => Compression::LZ4,
                    RrdCompression::Off => Compression::Off,
                },
                serializer: Serializer::Protobuf,
            },
        }
        .to_rrd_bytes(&mut header)
        .map_err(std::io::Error::other)?;
        file.write_all(&header)?;

        let threads = options.encode_threads;
        let (writer_tx, writer_rx) = sync_channel::<ToWriter>(4 * threads + 8);
        let chooser = Arc::new(Chooser {
            mode: options.compression,
            entities: Mutex::new(HashMap::new()),
        });
        let stats = Arc::new(Mutex::new(RrdSinkStats::default()));
        let tx = writer_tx.clone();
        let (job_tx, mut handles) =
            crate::workers::spawn("rrd-encode", threads, 4 * threads, move |job: Job| {
                let encoded = encode(&chooser, &job.msg).map(Box::new);
                tx.send(ToWriter::Encoded(job.seq, encoded)).is_ok()
            })?;
        let target = path.display().to_string();
        let writer_stats = stats.clone();
        let num_written = header.len() as u64;
        handles.push(
            std::thread::Builder::new()
                .name("rrd-writer".into())
                .spawn(move || {
                    write_loop(file, num_written, writer_rx, &target, &writer_stats);
                    crate::thread_cpu::record_current();
                })?,
        );
        Ok(Self {
            state: Mutex::new(SinkState {
                next_seq: 0,
                jobs: Some(job_tx),
                writer: writer_tx,
            }),
            threads: Mutex::new(handles),
            stats,
            path: path.to_path_buf(),
        })
    }

    /// A handle on the statistics that outlives the sink (the recording stream owns the sink).
    pub fn stats_handle(&self) -> Arc<Mutex<RrdSinkStats>> {
        self.stats.clone()
    }
}

/// The state of the file being written.
struct FileState {
    file: crate::direct_file::OutFile,
    num_written: u64,
    manifests: HashMap<re_log_types::StoreId, RrdManifestBuilder>,
    failed: Option<String>,
}

impl FileState {
    fn write(&mut self, encoded: std::result::Result<Box<Encoded>, String>, target: &str) {
        if self.failed.is_some() {
            return;
        }
        let result = encoded.and_then(|e| {
            let header_len = MessageHeader::ENCODED_SIZE_BYTES as u64;
            let total = (e.bytes.len() + e.payload.iter().map(|p| p.len()).sum::<usize>()) as u64;
            let span =
                re_span::Span::from_start_len(self.num_written + header_len, total - header_len);
            self.file
                .write_all(&e.bytes)
                .and_then(|()| {
                    e.payload
                        .iter()
                        .try_for_each(|piece| self.file.write_all(piece))
                })
                .map_err(|err| format!("writing: {err}"))?;
            self.num_written += total;
            if let Some((store, batch)) = &e.manifest {
                self.manifests
                    .entry(store.clone())
                    .or_default()
                    .append(batch, span, e.uncompressed)
                    .map_err(|err| format!("indexing a chunk for the footer: {err}"))?;
            }
            Ok(())
        });
        if let Err(reason) = result {
            let reason = format!("{target}: {reason}");
            tracing::error!("{reason}");
            self.failed = Some(reason);
        }
    }

    /// Writes the footer (chunk index) and the end-of-stream marker, as the SDK's encoder does.
    fn finish(&mut self) -> std::result::Result<(), String> {
        if let Some(reason) = &self.failed {
            return Err(reason.clone());
        }
        let manifests = std::mem::take(&mut self.manifests)
            .into_iter()
            .map(|(store, builder)| builder.build(store.clone()).map(|m| (store, m)))
            .collect::<std::result::Result<HashMap<_, _>, _>>()
            .map_err(|e| format!("building the footer: {e}"))?;
        let footer = RrdFooter { manifests }
            .to_transport(())
            .map_err(|e| format!("encoding the footer: {e}"))?;
        let mut out = Vec::new();
        MessageHeader {
            kind: MessageKind::End,
            len: footer.encoded_len() as u64,
        }
        .to_rrd_bytes(&mut out)
        .map_err(|e| e.to_string())?;
        let footer_offset = self.num_written + out.len() as u64;
        let mut footer_bytes = Vec::new();
        footer
            .to_rrd_bytes(&mut footer_bytes)
            .map_err(|e| e.to_string())?;
        out.extend_from_slice(&footer_bytes);
        StreamFooter::from_rrd_footer_bytes(footer_offset, &footer_bytes)
            .to_rrd_bytes(&mut out)
            .map_err(|e| e.to_string())?;
        self.file
            .write_all(&out)
            .and_then(|()| self.file.finish())
            .map_err(|e| format!("writing the footer: {e}"))?;
        self.num_written += out.len() as u64;
        Ok(())
    }
}

fn write_loop(
    file: crate::direct_file::OutFile,
    num_written: u64,
    rx: Receiver<ToWriter>,
    target: &str,
    stats: &Mutex<RrdSinkStats>,
) {
    let mut state = FileState {
        file,
        num_written,
        manifests: HashMap::new(),
        failed: None,
    };
    let mut pending: BTreeMap<u64, std::result::Result<Box<Encoded>, String>> = BTreeMap::new();
    let mut next = 0u64;
    let mut flushes: Vec<(u64, SyncSender<std::result::Result<(), String>>)> = Vec::new();
    let mut finish_at: Option<u64> = None;
    loop {
        match rx.recv() {
            Ok(ToWriter::Encoded(seq, encoded)) => {
                pending.insert(seq, encoded);
            }
            Ok(ToWriter::Flush(upto, reply)) => flushes.push((upto, reply)),
            Ok(ToWriter::Finish(upto)) => finish_at = Some(upto),
            Err(_) => break,
        }
        while let Some(encoded) = pending.remove(&next) {
            if let (Ok(e), Ok(mut s)) = (&encoded, stats.lock())
                && let Some((compressed, ipc, payload)) = e.arrow
            {
                if compressed {
                    s.lz4_messages += 1;
                    s.lz4_bytes_in += ipc;
                    s.lz4_bytes_out += payload;
                } else {
                    s.raw_messages += 1;
                    s.raw_bytes += payload;
                }
            }
            state.write(encoded, target);
            next += 1;
        }
        flushes.retain(|(upto, reply)| {
            if next < *upto {
                return true;
            }
            let result = match &state.failed {
                Some(reason) => Err(reason.clone()),
                None => state
                    .file
                    .flush()
                    .map_err(|e| format!("flushing {target}: {e}")),
            };
            let _ = reply.send(result);
            false
        });
        if finish_at.is_some_and(|at| next >= at) {
            break;
        }
    }
    if let Err(reason) = state.finish() {
        tracing::error!("finishing {target}: {reason}");
    }
    if let Ok(s) = stats.lock() {
        const MIB: f64 = 1048576.0;
        tracing::debug!(
            "{target}: {} messages LZ4 ({:.1} MiB to {:.1} MiB), {} stored as they are ({:.1} MiB)",
            s.lz4_messages,
            s.lz4_bytes_in as f64 / MIB,
            s.lz4_bytes_out as f64 / MIB,
            s.raw_messages,
            s.raw_bytes as f64 / MIB
        );
    }
}

impl LogSink for RrdFileSink {
    fn send(&self, msg: LogMsg) {
        let Ok(mut state) = self.state.lock() else {
            return;
        };
        let seq = state.next_seq;
        if let Some(jobs) = &state.jobs
            && jobs.send(Job { seq, msg }).is_ok()
        {
            state.next_seq += 1;
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        let (done_tx, done_rx) = sync_channel(1);
        let sent = match self.state.lock() {
            Ok(state) => state
                .writer
                .send(ToWriter::Flush(state.next_seq, done_tx))
                .is_ok(),
            Err(_) => false,
        };
        if !sent {
            return Err(SinkFlushError::failed("the .rrd writing thread stopped"));
        }
        let result = if timeout == Duration::MAX {
            done_rx.recv().map_err(|_| ())
        } else {
            done_rx.recv_timeout(timeout).map_err(|_| ())
        };
        match result {
            Ok(Ok(())) => Ok(()),
            Ok(Err(reason)) => Err(SinkFlushError::failed(reason)),
            Err(()) => Err(SinkFlushError::Timeout),
        }
    }

    fn defers_finalization_to_shutdown(&self) -> bool {
        true
    }
}

impl Drop for RrdFileSink {
    fn drop(&mut self) {
        if let Ok(mut state) = self.state.lock() {
            // Closing the job queue ends the encoding threads once it is drained.
            state.jobs = None;
            let _ = state.writer.send(ToWriter::Finish(state.next_seq));
        }
        if let Ok(mut threads) = self.threads.lock() {
            for handle in threads.drain(..) {
                let _ = handle.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream_to(
        path: &Path,
        options: RrdSinkOptions,
    ) -> (rerun::RecordingStream, Arc<Mutex<RrdSinkStats>>) {
        let sink = RrdFileSink::create(path, options).unwrap();
        let stats = sink.stats_handle();
        let batching = rerun::log::ChunkBatcherConfig {
            flush_num_bytes: 256 * 1024,
            ..rerun::log::ChunkBatcherConfig::DEFAULT
        };
        let rec = rerun::RecordingStreamBuilder::new("rrd_sink_test")
            .batcher_config(batching)
            .buffered()
            .unwrap();
        rec.set_sink(Box::new(sink));
        (rec, stats)
    }

    fn log_frames(rec: &rerun::RecordingStream, frames: u64) {
        let mut x = 0x2545_f491_4f6c_dd1du64;
        for i in 0..frames {
            rec.set_time_sequence("frame", i as i64);
            // Noise, as a camera's colour image is at the bit level: LZ4 cannot shrink it.
            let noise: Vec<u8> = (0..512 * 512 * 3)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 24) as u8
                })
                .collect();
            rec.log("camera/color", &rerun::Image::from_rgb24(noise, [512, 512]))
                .unwrap();
            // A depth image that is mostly empty: LZ4 shrinks it many times.
            let mut depth = vec![0u8; 512 * 512 * 2];
            depth[..1024].fill(7);
            rec.log(
                "camera/depth",
                &rerun::DepthImage::from_gray16(depth, [512, 512]),
            )
            .unwrap();
        }
        rec.flush_blocking().unwrap();
    }

    #[test]
    fn both_modes_write_the_same_chunks_and_lz4_shrinks_them() {
        let dir = tempfile::tempdir().unwrap();
        let mut sizes = Vec::new();
        for (name, mode) in [
            ("off", RrdCompression::Off),
            ("lz4", RrdCompression::Lz4),
            ("auto", RrdCompression::Auto),
        ] {
            let path = dir.path().join(format!("{name}.rrd"));
            let (rec, stats) = stream_to(&path, RrdSinkOptions::new().compression(mode));
            log_frames(&rec, 5);
            drop(rec);
            let s = *stats.lock().unwrap();
            let messages = s.lz4_messages + s.raw_messages;
            sizes.push((name, messages, std::fs::metadata(&path).unwrap().len()));
            match mode {
                RrdCompression::Off => assert_eq!(s.lz4_messages, 0, "{s:?}"),
                RrdCompression::Lz4 => assert_eq!(s.raw_messages, 0, "{s:?}"),
                RrdCompression::Auto => {}
            }
        }
        // The same chunks whatever the compression; LZ4 only makes the file smaller.
        assert_eq!(sizes[0].1, sizes[1].1, "{sizes:?}");
        assert_eq!(sizes[0].1, sizes[2].1, "{sizes:?}");
        assert!(sizes[0].1 >= 10, "{sizes:?}");
        assert!(
            sizes[1].2 < sizes[0].2 && sizes[2].2 < sizes[0].2,
            "{sizes:?}"
        );
    }

    #[test]
    fn ipc_pieces_are_the_bytes_of_arrow_s_stream_writer() {
        use rerun::external::arrow::array::{
            ArrayRef, BinaryArray, BooleanArray, DictionaryArray, FixedSizeBinaryArray,
            FixedSizeListArray, Float32Array, Int64Array, LargeBinaryArray, ListArray, NullArray,
            RecordBatch, StringArray, StructArray, UInt8Array,
        };
        use rerun::external::arrow::buffer::{NullBuffer, OffsetBuffer};
        use rerun::external::arrow::datatypes::{DataType, Field, Int8Type};
        // Where two encodings part (`None`: equal), without printing megabytes.
        let parts = |a: &[u8], b: &[u8]| {
            (a != b).then(|| {
                let at = a.iter().zip(b).take_while(|(x, y)| x == y).count();
                format!(
                    "lengths {} and {}, first difference at byte {at}: {:?} / {:?}",
                    a.len(),
                    b.len(),
                    &a[at.saturating_sub(16)..(at + 40).min(a.len())],
                    &b[at.saturating_sub(16)..(at + 40).min(b.len())]
                )
            })
        };
        let arrow_bytes = |batch: &RecordBatch| {
            let mut expected = Vec::new();
            let mut writer = rerun::external::arrow::ipc::writer::StreamWriter::try_new(
                &mut expected,
                batch.schema_ref().as_ref(),
            )
            .unwrap();
            writer.write(batch).unwrap();
            writer.finish().unwrap();
            drop(writer);
            expected
        };
        let pixels: Vec<u8> = (0..300_001u32).map(|i| (i * 31 % 251) as u8).collect();
        let pixels = UInt8Array::from(pixels);
        let pixel_data = pixels.values().inner().as_ptr() as usize;
        let blob = ListArray::new(
            Arc::new(Field::new_list_field(DataType::UInt8, false)),
            OffsetBuffer::from_lengths([100_000, 0, 200_001]),
            Arc::new(pixels),
            Some(NullBuffer::from(vec![true, false, true])),
        );
        let names = BinaryArray::from_iter_values([b"a".as_slice(), b"", b"camera/color"]);
        let xyz = Float32Array::from((0..9).map(|i| i as f32 * 0.5).collect::<Vec<_>>());
        let positions = FixedSizeListArray::new(
            Arc::new(Field::new_list_field(DataType::Float32, false)),
            3,
            Arc::new(xyz),
            Some(NullBuffer::from(vec![true, true, false])),
        );
        let pair = StructArray::from(vec![
            (
                Arc::new(Field::new("flag", DataType::Boolean, true)),
                Arc::new(BooleanArray::from(vec![Some(true), None, Some(false)])) as ArrayRef,
            ),
            (
                Arc::new(Field::new("label", DataType::Utf8, false)),
                Arc::new(StringArray::from(vec!["x", "yy", ""])) as ArrayRef,
            ),
        ]);
        let columns: Vec<(&str, ArrayRef)> = vec![
            ("blob", Arc::new(blob)),
            (
                "time",
                Arc::new(Int64Array::from(vec![Some(7), None, Some(-3)])),
            ),
            ("name", Arc::new(names)),
            ("positions", Arc::new(positions)),
            ("pair", Arc::new(pair)),
            (
                "id",
                Arc::new(
                    FixedSizeBinaryArray::try_from_iter([[1u8; 16], [2; 16], [3; 16]].into_iter())
                        .unwrap(),
                ),
            ),
            (
                "large",
                Arc::new(LargeBinaryArray::from_iter_values([
                    b"l".as_slice(),
                    b"",
                    b"mm",
                ])),
            ),
            ("nothing", Arc::new(NullArray::new(3))),
        ];
        let batch = RecordBatch::try_from_iter(columns).unwrap();
        // Slices too: arrow truncates buffers, rebases offsets and shifts validity when it
        // writes them.
        for batch in [
            batch.clone(),
            batch.slice(1, 2),
            batch.slice(2, 1),
            batch.slice(0, 0),
        ] {
            let pieces = ipc_stream_pieces(&batch).unwrap();
            let bytes: Vec<u8> = pieces.iter().flat_map(|p| p.iter().copied()).collect();
            let differ = parts(&bytes, &arrow_bytes(&batch));
            assert_eq!(differ, None, "{} rows", batch.num_rows());
        }
        // The pixels are not copied: a piece lies in the image's own buffer.
        let pieces = ipc_stream_pieces(&batch).unwrap();
        let in_pixels = |p: &Piece| {
            let at = p.as_ptr() as usize;
            at >= pixel_data && at + p.len() <= pixel_data + 300_001
        };
        assert!(
            pieces.iter().any(|p| p.len() >= 200_001 && in_pixels(p)),
            "the pixels were copied"
        );
        // A dictionary column: arrow's encoder writes it (and its dictionary message).
        let dict: DictionaryArray<Int8Type> = vec!["a", "b", "a"].into_iter().collect();
        let batch = RecordBatch::try_from_iter([("dict", Arc::new(dict) as ArrayRef)]).unwrap();
        assert!(ipc_body(&batch).is_none());
        let pieces = ipc_stream_pieces(&batch).unwrap();
        let bytes: Vec<u8> = pieces.iter().flat_map(|p| p.iter().copied()).collect();
        assert_eq!(parts(&bytes, &arrow_bytes(&batch)), None);
        // Every chunk rerun itself makes of what a replay logs.
        let (rec, storage) = rerun::RecordingStreamBuilder::new("ipc-test")
            .memory()
            .unwrap();
        log_frames(&rec, 2);
        rec.log(
            "cloud",
            &rerun::Points3D::new([(0.0, 1.0, 2.0), (3.0, 4.0, 5.0)])
                .with_colors([[255, 0, 0], [0, 255, 0]])
                .with_radii([0.01]),
        )
        .unwrap();
        rec.log(
            "mesh",
            &rerun::Mesh3D::new([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
                .with_triangle_indices([[0, 1, 2]]),
        )
        .unwrap();
        rec.log(
            "robot",
            &rerun::Transform3D::from_translation_rotation(
                [1.0, 2.0, 3.0],
                rerun::Quaternion::from_xyzw([0.0, 0.0, 0.0, 1.0]),
            ),
        )
        .unwrap();
        rec.log("force", &rerun::Scalars::single(1.5)).unwrap();
        rec.log(
            "jpeg",
            &rerun::EncodedImage::from_file_contents(vec![0xFF, 0xD8, 0xFF, 0xD9]),
        )
        .unwrap();
        rec.flush_blocking().unwrap();
        let mut batches = 0;
        for msg in storage.take() {
            if let LogMsg::ArrowMsg(_, arrow) = msg {
                let pieces = ipc_stream_pieces(&arrow.batch).unwrap();
                let bytes: Vec<u8> = pieces.iter().flat_map(|p| p.iter().copied()).collect();
                let differ = parts(&bytes, &arrow_bytes(&arrow.batch));
                assert_eq!(differ, None, "{:?}", arrow.batch.schema());
                assert!(
                    ipc_body(&arrow.batch).is_some(),
                    "{:?}",
                    arrow.batch.schema()
                );
                batches += 1;
            }
        }
        assert!(batches >= 7, "{batches} chunks");
    }

    #[test]
    fn auto_compresses_what_shrinks_and_stores_noise_as_it_is() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("auto.rrd");
        let (rec, stats) = stream_to(&path, RrdSinkOptions::new().encode_threads(3));
        log_frames(&rec, 40);
        drop(rec);
        let s = *stats.lock().unwrap();
        // Each image is its own message: of the 40 noise images only the probes (the first, and
        // every 32nd after; a few more while the first probes are still running on the other
        // threads) are compressed; every depth image is.
        assert!(s.raw_messages >= 34, "{s:?}");
        assert!(s.raw_bytes >= 34 * 512 * 512 * 3, "{s:?}");
        assert!(s.lz4_messages >= 40, "{s:?}");
        let written = std::fs::metadata(&path).unwrap().len();
        assert!(
            written < 40 * 512 * 512 * 3 + 40 * 512 * 512 * 2 / 4,
            "the depth images were not compressed: {written} bytes"
        );
    }
}
