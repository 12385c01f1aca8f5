//! The capture writer: an MCAP writer (ROS 2 profile) whose chunks are compressed per channel
//! class and off the ingest thread.
//!
//! Every channel is registered with a [`Compression`]; the writer keeps one open chunk per
//! compression in use, so JPEG images can go into uncompressed chunks while depth goes into LZ4
//! and small messages into zstd chunks of the same file. Writing a message copies its record into
//! the open chunk's buffer and returns; when a chunk reaches the chunk size (or on
//! [`ChunkedWriter::flush`]) it is closed and handed to the file thread `mcap-chunks`, which
//! compresses it, computes its CRCs and writes the chunk, its message indexes and, at the end, the
//! summary section. A bounded number of closed chunks is in flight; when all are, closing the next
//! one waits (see [`ChunkedWriter::backlog_full`]).
//!
//! The `mcap` crate's `Writer` compresses with one algorithm for the whole file, inside the
//! writing call, so records are assembled here (the record layout of the MCAP specification,
//! a few dozen lines of little-endian fields); files are read back by the `mcap` crate
//! ([`crate::mcap_io::McapReader`], with chunk CRC checks) and the outside readers in the tests.

use crate::mcap_io::{Attachment, Compression, MESSAGE_ENCODING, PROFILE, Qos, SCHEMA_ENCODING};
use crate::{Error, Result, RosMessage, cdr, registry};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const ATTACHMENT: u8 = 0x09;
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Little-endian field writers over a `Vec<u8>` record body.
trait Fields {
    fn u8(&mut self, v: u8);
    fn u16(&mut self, v: u16);
    fn u32(&mut self, v: u32);
    fn u64(&mut self, v: u64);
    fn string(&mut self, s: &str);
    fn string_map(&mut self, m: &BTreeMap<String, String>);
}

impl Fields for Vec<u8> {
    fn u8(&mut self, v: u8) {
        self.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.extend_from_slice(s.as_bytes());
    }
    fn string_map(&mut self, m: &BTreeMap<String, String>) {
        let len: usize = m.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
        self.u32(len as u32);
        for (k, v) in m {
            self.string(k);
            self.string(v);
        }
    }
}

/// A whole record: opcode, length, body.
fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(9 + body.len());
    out.u8(opcode);
    out.u64(body.len() as u64);
    out.extend_from_slice(body);
    out
}

/// Options of a [`ChunkedWriter`].
#[derive(Debug, Clone)]
pub struct ChunkedOptions {
    chunk_size: u64,
    zstd_level: i32,
    library: String,
    chunks_in_flight: usize,
    max_write_rate: Option<u64>,
}

impl Default for ChunkedOptions {
    fn default() -> Self {
        Self {
            chunk_size: 4 * 1024 * 1024,
            zstd_level: 1,
            library: format!("flexrec {}", env!("CARGO_PKG_VERSION")),
            chunks_in_flight: 8,
            max_write_rate: None,
        }
    }
}

impl ChunkedOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Uncompressed bytes after which a chunk is closed. Default: 4 MiB.
    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes.max(1024);
        self
    }
    /// Level of zstd chunks (1 to 22). Default: 1.
    pub fn zstd_level(mut self, level: u32) -> Self {
        self.zstd_level = level.clamp(1, 22) as i32;
        self
    }
    /// Closed chunks queued for the file thread before closing another one waits. Default: 8
    /// (32 MiB of 4 MiB chunks: the once-a-second flush closes one chunk per compression in use
    /// at the same moment, on top of those closed by size).
    pub fn chunks_in_flight(mut self, chunks: usize) -> Self {
        self.chunks_in_flight = chunks.max(1);
        self
    }
    /// Holds the file thread so that it writes at most `bytes_per_s` on average, as a slow disk
    /// would (for testing what a session does when its disk cannot keep up). Default: none.
    pub fn max_write_rate(mut self, bytes_per_s: Option<u64>) -> Self {
        self.max_write_rate = bytes_per_s.filter(|r| *r > 0);
        self
    }
    /// The `library` string of the MCAP header. Default: `flexrec <version>`.
    pub fn library(mut self, library: impl Into<String>) -> Self {
        self.library = library.into();
        self
    }
}

/// A chunk being filled: uncompressed message records and their index.
struct OpenChunk {
    compression: Compression,
    records: Vec<u8>,
    index: BTreeMap<u16, Vec<(u64, u64)>>,
    bounds: Option<(u64, u64)>,
    counts: BTreeMap<u16, u64>,
}

impl OpenChunk {
    fn new(compression: Compression, records: Vec<u8>) -> Self {
        Self {
            compression,
            records,
            index: BTreeMap::new(),
            bounds: None,
            counts: BTreeMap::new(),
        }
    }
}

/// A closed chunk on its way to the file thread.
struct ClosedChunk {
    chunk: OpenChunk,
    closed_at: Instant,
}

/// A non-chunk record for the file thread, with what its index needs.
#[derive(Clone)]
enum Indexed {
    Schema,
    Channel,
    Metadata { name: String },
    Attachment { index_tail: Vec<u8> },
}

enum FileJob {
    Record(Vec<u8>, Indexed),
    Chunk(ClosedChunk),
    Flush,
    Finish,
}

/// When one closed chunk went through the file thread.
#[derive(Debug, Clone, Copy)]
pub struct ChunkTiming {
    /// When the writer closed it.
    pub closed_at: Instant,
    /// When the file thread started compressing it.
    pub started_at: Instant,
    /// When its records were handed to the OS (written to the file).
    pub written_at: Instant,
    /// Uncompressed bytes.
    pub uncompressed_bytes: u64,
}

/// What the file thread did, returned by [`ChunkedWriter::finish`].
#[derive(Debug, Clone, Default)]
pub struct ChunkedReport {
    /// Every chunk, in file order.
    pub chunks: Vec<ChunkTiming>,
    /// Bytes of the finished file.
    pub file_bytes: u64,
    /// Chunks per compression.
    pub chunks_by_compression: BTreeMap<&'static str, u64>,
    /// Set when the file system filled up: the file was cut back to its last complete record
    /// and finalized there.
    pub disk_full: Option<DiskFull>,
}

/// What a full file system cost a [`ChunkedWriter`]: the file ends at the last record that was
/// completely on disk, finalized (summary, footer), and every message after it is counted here.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DiskFull {
    /// File size when the write failed, bytes.
    pub failed_at_bytes: u64,
    /// Bytes of the data section kept (the file is cut back to here before its summary).
    pub kept_bytes: u64,
    /// Messages kept in the file.
    pub kept_messages: u64,
    /// Log-time range of the kept messages, ns.
    pub kept_log_times: Option<(u64, u64)>,
    /// Messages not written, per channel id (closed chunks that no longer fit, and chunks cut
    /// back to make room for the summary).
    pub lost_messages: BTreeMap<u16, u64>,
    /// The operating system's error.
    pub reason: String,
}

impl DiskFull {
    /// Messages not written, over every channel.
    pub fn lost_total(&self) -> u64 {
        self.lost_messages.values().sum()
    }
}

/// Whether `e` says the file system (or the user's quota) is full.
pub fn is_disk_full(e: &Error) -> bool {
    match e {
        Error::Io { source, .. } => io_is_full(source),
        _ => false,
    }
}

fn io_is_full(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    )
}

/// The file thread's state at the end of a complete record: where to cut the file back to when
/// the disk fills.
#[derive(Clone)]
struct Checkpoint {
    position: u64,
    crc: crc32fast::Hasher,
    schemas: usize,
    channels: usize,
    chunk_indexes: usize,
    attachment_indexes: usize,
    metadata_indexes: usize,
    message_count: u64,
    attachment_count: u32,
    metadata_count: u32,
    bounds: Option<(u64, u64)>,
    channel_counts: BTreeMap<u16, u64>,
}

/// Checkpoints kept (each about a chunk back): enough to make room for a summary.
const CHECKPOINTS: usize = 64;

/// Room a full disk's first cut back leaves, on top of the summary, for the metadata written
/// after it (the recorder's final stream status: a few KiB) and the file system's block
/// rounding, bytes.
const FINISH_RESERVE: u64 = 64 * 1024;

fn compression_name(c: Compression) -> &'static str {
    match c {
        Compression::None => "",
        Compression::Lz4 => "lz4",
        Compression::Zstd => "zstd",
    }
}

/// The file thread's state: offsets, indexes, statistics, the data-section CRC.
struct FileLayer {
    path: PathBuf,
    out: BufWriter<File>,
    position: u64,
    crc: crc32fast::Hasher,
    zstd_level: i32,
    schemas: Vec<Vec<u8>>,
    channels: Vec<Vec<u8>>,
    chunk_indexes: Vec<Vec<u8>>,
    attachment_indexes: Vec<Vec<u8>>,
    metadata_indexes: Vec<Vec<u8>>,
    message_count: u64,
    attachment_count: u32,
    metadata_count: u32,
    bounds: Option<(u64, u64)>,
    channel_counts: BTreeMap<u16, u64>,
    compressed: Vec<u8>,
    report: ChunkedReport,
    recycle: SyncSender<Vec<u8>>,
    checkpoints: std::collections::VecDeque<Checkpoint>,
    full: std::sync::Arc<std::sync::Mutex<Option<DiskFull>>>,
    /// [`ChunkedOptions::max_write_rate`] and when the file thread started.
    throttle: Option<(u64, std::time::Instant)>,
    /// Records (metadata, attachments, schemas, channels) that came when the disk was full, or
    /// did not fit: written after the data kept, before the summary (see [`Self::finish_or_cut`]).
    tail: Vec<(Vec<u8>, Indexed)>,
}

impl FileLayer {
    fn checkpoint(&mut self) {
        if self.checkpoints.len() == CHECKPOINTS {
            self.checkpoints.pop_front();
        }
        self.checkpoints.push_back(Checkpoint {
            position: self.position,
            crc: self.crc.clone(),
            schemas: self.schemas.len(),
            channels: self.channels.len(),
            chunk_indexes: self.chunk_indexes.len(),
            attachment_indexes: self.attachment_indexes.len(),
            metadata_indexes: self.metadata_indexes.len(),
            message_count: self.message_count,
            attachment_count: self.attachment_count,
            metadata_count: self.metadata_count,
            bounds: self.bounds,
            channel_counts: self.channel_counts.clone(),
        });
    }

    fn is_full(&self) -> bool {
        self.full.lock().map(|f| f.is_some()).unwrap_or(true)
    }

    fn note_lost(&self, counts: &BTreeMap<u16, u64>) {
        if let Ok(mut f) = self.full.lock()
            && let Some(f) = f.as_mut()
        {
            for (c, n) in counts {
                *f.lost_messages.entry(*c).or_default() += n;
            }
            f.kept_messages = self.message_count;
            f.kept_bytes = self.position;
        }
    }

    /// Bytes the summary section (with DataEnd, the footer and the magic) takes at most, given
    /// the records indexed so far.
    fn summary_bytes_bound(&self) -> u64 {
        let records: usize = [
            &self.schemas,
            &self.channels,
            &self.chunk_indexes,
            &self.attachment_indexes,
            &self.metadata_indexes,
        ]
        .iter()
        .flat_map(|list| list.iter().map(Vec::len))
        .sum();
        // Statistics (10 bytes per channel), summary offsets, DataEnd, footer, magic.
        (records + 100 + 10 * self.channel_counts.len() + 7 * 26 + 13 + 29 + 8) as u64
    }

    /// The disk is full: drop what is buffered, cut the file back to the newest checkpoint (or,
    /// with `older`, the one before it: to make room), and from now on discard chunks.
    ///
    /// The first time, the cut leaves room (in what the file had reached when the write
    /// failed) for the summary, the records kept for the end and [`FINISH_RESERVE`] for the
    /// metadata still to come, so that what [`ChunkedWriter::disk_full`] counts then is what
    /// the finished file holds.
    fn cut_back(&mut self, source: &std::io::Error, older: bool) -> Result<()> {
        let failed_at = self.out.get_ref().metadata().map(|m| m.len()).unwrap_or(0);
        let file = self.out.get_ref().try_clone().map_err(|e| self.io(e))?;
        let old = std::mem::replace(&mut self.out, BufWriter::with_capacity(1 << 20, file));
        // Unflushed bytes are dropped: the file is cut back below them anyway.
        let _ = old.into_parts();
        if older && self.checkpoints.len() > 1 {
            self.checkpoints.pop_back();
        }
        if !self.is_full() {
            let tail: usize = self.tail.iter().map(|(bytes, _)| bytes.len()).sum();
            let needed = self.summary_bytes_bound() + tail as u64 + FINISH_RESERVE;
            while self.checkpoints.len() > 1
                && self
                    .checkpoints
                    .back()
                    .is_some_and(|cp| failed_at.saturating_sub(cp.position) < needed)
            {
                self.checkpoints.pop_back();
            }
        }
        let Some(cp) = self.checkpoints.back().cloned() else {
            return Err(Error::Io {
                path: self.path.clone(),
                source: std::io::Error::new(source.kind(), source.to_string()),
            });
        };
        let mut lost = self.channel_counts.clone();
        for (c, n) in &cp.channel_counts {
            if let Some(l) = lost.get_mut(c) {
                *l -= (*n).min(*l);
            }
        }
        lost.retain(|_, n| *n > 0);
        {
            use std::io::Seek;
            let f = self.out.get_mut();
            let cut = f
                .set_len(cp.position)
                .and_then(|()| f.seek(std::io::SeekFrom::Start(cp.position)).map(|_| ()));
            cut.map_err(|e| self.io(e))?;
        }
        self.position = cp.position;
        self.crc = cp.crc;
        self.schemas.truncate(cp.schemas);
        self.channels.truncate(cp.channels);
        self.chunk_indexes.truncate(cp.chunk_indexes);
        self.attachment_indexes.truncate(cp.attachment_indexes);
        self.metadata_indexes.truncate(cp.metadata_indexes);
        self.message_count = cp.message_count;
        self.attachment_count = cp.attachment_count;
        self.metadata_count = cp.metadata_count;
        self.bounds = cp.bounds;
        self.channel_counts = cp.channel_counts;
        if let Ok(mut f) = self.full.lock() {
            let f = f.get_or_insert_with(|| DiskFull {
                failed_at_bytes: failed_at,
                reason: source.to_string(),
                ..DiskFull::default()
            });
            f.failed_at_bytes = f.failed_at_bytes.max(failed_at);
        }
        self.note_lost(&lost);
        tracing::debug!(path = %self.path.display(), kept = self.position, "disk full: file cut back");
        Ok(())
    }

    /// With [`ChunkedOptions::max_write_rate`]: sleeps until the bytes written so far are no
    /// more than the rate allows.
    fn hold(&self) {
        if let Some((rate, start)) = self.throttle {
            let due = Duration::from_secs_f64(self.position as f64 / rate as f64);
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
    }

    /// Handles a job; a full disk cuts the file back (see [`Self::cut_back`]) instead of failing.
    ///
    /// Every job's bytes are flushed to the file before its checkpoint is taken, so a checkpoint
    /// never counts bytes that were still in the buffer when the disk filled (a cut back to it
    /// would leave a hole in the last chunk kept).
    fn handle_or_cut(&mut self, job: FileJob) -> Result<bool> {
        if self.is_full() {
            return self.handle_full(job);
        }
        self.hold();
        let counts = match &job {
            FileJob::Chunk(c) => Some(c.chunk.counts.clone()),
            _ => None,
        };
        let record = match &job {
            FileJob::Record(bytes, kind) => Some((bytes.clone(), kind.clone())),
            _ => None,
        };
        let messages_before = self.message_count;
        let done = self.handle(job).and_then(|go_on| {
            self.out.flush().map_err(|e| self.io(e))?;
            Ok(go_on)
        });
        match done {
            Ok(go_on) => {
                self.checkpoint();
                Ok(go_on)
            }
            Err(Error::Io { source, .. }) if io_is_full(&source) => {
                // A chunk that failed at the flush is in the counts already: the cut back
                // counts it as lost.
                let counted = self.message_count != messages_before;
                self.cut_back(&source, false)?;
                if let Some(counts) = counts.filter(|_| !counted) {
                    self.note_lost(&counts);
                }
                // A record that did not fit is written at the end, where chunks make room.
                self.tail.extend(record);
                Ok(true)
            }
            Err(e) => Err(e),
        }
    }

    /// After the disk filled: chunks are counted as lost; metadata, attachments, schemas and
    /// channels are kept for the end of the file, where older chunks are cut to make room.
    fn handle_full(&mut self, job: FileJob) -> Result<bool> {
        match job {
            FileJob::Chunk(closed) => {
                self.note_lost(&closed.chunk.counts);
                let mut records = closed.chunk.records;
                records.clear();
                let _ = self.recycle.try_send(records);
                Ok(true)
            }
            FileJob::Flush => Ok(true),
            FileJob::Finish => Ok(false),
            FileJob::Record(bytes, kind) => {
                self.tail.push((bytes, kind));
                Ok(true)
            }
        }
    }

    /// Writes the records kept for the end and the summary; on a full disk cuts back one
    /// checkpoint (about a chunk) at a time until both fit, so the metadata written last (the
    /// recorder's final stream status) is never what gives way.
    fn finish_or_cut(mut self) -> Result<ChunkedReport> {
        loop {
            match self.write_tail().and_then(|()| self.write_summary()) {
                Ok(summary_len) => {
                    self.report.file_bytes = self.position + summary_len;
                    if let Ok(mut f) = self.full.lock()
                        && let Some(f) = f.as_mut()
                    {
                        f.kept_bytes = self.position;
                        f.kept_messages = self.message_count;
                        f.kept_log_times = self.bounds;
                    }
                    self.report.disk_full = self.full.lock().ok().and_then(|f| f.clone());
                    return Ok(self.report);
                }
                Err(Error::Io { source, .. }) if io_is_full(&source) => {
                    let older = self.is_full();
                    if older && self.checkpoints.len() <= 1 {
                        return Err(Error::Io {
                            path: self.path.clone(),
                            source,
                        });
                    }
                    self.cut_back(&source, older)?;
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Writes [`Self::tail`] after the data kept (again after each cut back).
    fn write_tail(&mut self) -> Result<()> {
        for (bytes, kind) in self.tail.clone() {
            self.handle(FileJob::Record(bytes, kind))?;
        }
        Ok(())
    }

    fn io(&self, source: std::io::Error) -> Error {
        Error::Io {
            path: self.path.clone(),
            source,
        }
    }

    /// Writes bytes of the data section.
    fn put(&mut self, bytes: &[u8]) -> Result<()> {
        self.out.write_all(bytes).map_err(|e| self.io(e))?;
        self.crc.update(bytes);
        self.position += bytes.len() as u64;
        Ok(())
    }

    fn handle(&mut self, job: FileJob) -> Result<bool> {
        match job {
            FileJob::Record(bytes, kind) => {
                let offset = self.position;
                self.put(&bytes)?;
                match kind {
                    Indexed::Schema => self.schemas.push(bytes),
                    Indexed::Channel => self.channels.push(bytes),
                    Indexed::Metadata { name } => {
                        self.metadata_count += 1;
                        let mut body = Vec::new();
                        body.u64(offset);
                        body.u64(bytes.len() as u64);
                        body.string(&name);
                        self.metadata_indexes
                            .push(record(op::METADATA_INDEX, &body));
                    }
                    Indexed::Attachment { index_tail } => {
                        self.attachment_count += 1;
                        let mut body = Vec::new();
                        body.u64(offset);
                        body.u64(bytes.len() as u64);
                        body.extend_from_slice(&index_tail);
                        self.attachment_indexes
                            .push(record(op::ATTACHMENT_INDEX, &body));
                    }
                }
            }
            FileJob::Chunk(closed) => self.chunk(closed)?,
            FileJob::Flush => self.out.flush().map_err(|e| self.io(e))?,
            FileJob::Finish => return Ok(false),
        }
        Ok(true)
    }

    fn chunk(&mut self, closed: ClosedChunk) -> Result<()> {
        let started_at = Instant::now();
        let ClosedChunk { chunk, closed_at } = closed;
        let uncompressed_crc = crc32fast::hash(&chunk.records);
        let mut compressed = std::mem::take(&mut self.compressed);
        compressed.clear();
        let data: &[u8] = match chunk.compression {
            Compression::None => &chunk.records,
            Compression::Lz4 => {
                // liblz4's frame format at its fast level, without block or content checksums
                // (the chunk carries a CRC of the uncompressed records).
                let mut enc = lz4::EncoderBuilder::new()
                    .level(1)
                    .checksum(lz4::ContentChecksum::NoChecksum)
                    .block_size(lz4::BlockSize::Max4MB)
                    .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
                    .build(&mut compressed)
                    .map_err(|e| self.io(e))?;
                enc.write_all(&chunk.records).map_err(|e| self.io(e))?;
                let (_, finished) = enc.finish();
                finished.map_err(|e| self.io(e))?;
                &compressed
            }
            Compression::Zstd => {
                zstd::stream::copy_encode(&chunk.records[..], &mut compressed, self.zstd_level)
                    .map_err(|e| self.io(e))?;
                &compressed
            }
        };
        let name = compression_name(chunk.compression);
        let (start, end) = chunk.bounds.unwrap_or((0, 0));
        let mut head = Vec::with_capacity(64);
        head.u64(start);
        head.u64(end);
        head.u64(chunk.records.len() as u64);
        head.u32(uncompressed_crc);
        head.string(name);
        head.u64(data.len() as u64);
        let body_len = head.len() + data.len();
        let chunk_start = self.position;
        let mut prefix = Vec::with_capacity(9 + head.len());
        prefix.u8(op::CHUNK);
        prefix.u64(body_len as u64);
        prefix.extend_from_slice(&head);
        let data_len = data.len() as u64;
        let uncompressed_len = chunk.records.len() as u64;
        self.put(&prefix)?;
        // `data` borrows `compressed` or the chunk's records; write it before they move.
        let write = self.out.write_all(data);
        self.crc.update(data);
        self.position += data_len;
        write.map_err(|e| self.io(e))?;
        let chunk_length = self.position - chunk_start;
        let index_start = self.position;
        let mut offsets = BTreeMap::new();
        for (channel, entries) in &chunk.index {
            let mut body = Vec::with_capacity(6 + entries.len() * 16);
            body.u16(*channel);
            body.u32((entries.len() * 16) as u32);
            for (t, o) in entries {
                body.u64(*t);
                body.u64(*o);
            }
            offsets.insert(*channel, self.position);
            self.put(&record(op::MESSAGE_INDEX, &body))?;
        }
        let mut ci = Vec::with_capacity(96 + offsets.len() * 10);
        ci.u64(start);
        ci.u64(end);
        ci.u64(chunk_start);
        ci.u64(chunk_length);
        ci.u32((offsets.len() * 10) as u32);
        for (c, o) in &offsets {
            ci.u16(*c);
            ci.u64(*o);
        }
        ci.u64(self.position - index_start);
        ci.string(name);
        ci.u64(data_len);
        ci.u64(uncompressed_len);
        self.chunk_indexes.push(record(op::CHUNK_INDEX, &ci));
        if let Some((s, e)) = chunk.bounds {
            self.bounds = Some(match self.bounds {
                None => (s, e),
                Some((a, b)) => (a.min(s), b.max(e)),
            });
        }
        for (c, n) in &chunk.counts {
            *self.channel_counts.entry(*c).or_default() += n;
            self.message_count += n;
        }
        self.compressed = compressed;
        *self
            .report
            .chunks_by_compression
            .entry(if name.is_empty() { "none" } else { name })
            .or_default() += 1;
        self.report.chunks.push(ChunkTiming {
            closed_at,
            started_at,
            written_at: Instant::now(),
            uncompressed_bytes: uncompressed_len,
        });
        // Hand the buffer back for the next chunk (dropped when the writer has enough).
        let mut records = chunk.records;
        records.clear();
        let _ = self.recycle.try_send(records);
        Ok(())
    }

    /// DataEnd, the summary section, the footer and the closing magic; returns the bytes
    /// written after the data section.
    fn write_summary(&mut self) -> Result<u64> {
        let data_crc = self.crc.clone().finalize();
        let mut body = Vec::new();
        body.u32(data_crc);
        self.put(&record(op::DATA_END, &body))?;
        let summary_start = self.position;
        let mut summary = Vec::new();
        let mut groups: Vec<(u8, u64, u64)> = Vec::new();
        let mut group = |summary: &mut Vec<u8>, opcode: u8, records: &[Vec<u8>]| {
            if records.is_empty() {
                return;
            }
            let start = summary_start + summary.len() as u64;
            for r in records {
                summary.extend_from_slice(r);
            }
            groups.push((opcode, start, summary_start + summary.len() as u64 - start));
        };
        group(&mut summary, op::SCHEMA, &self.schemas);
        group(&mut summary, op::CHANNEL, &self.channels);
        let (start, end) = self.bounds.unwrap_or((0, 0));
        let mut stats = Vec::new();
        stats.u64(self.message_count);
        stats.u16(self.schemas.len() as u16);
        stats.u32(self.channels.len() as u32);
        stats.u32(self.attachment_count);
        stats.u32(self.metadata_count);
        stats.u32(self.chunk_indexes.len() as u32);
        stats.u64(start);
        stats.u64(end);
        stats.u32((self.channel_counts.len() * 10) as u32);
        for (c, n) in &self.channel_counts {
            stats.u16(*c);
            stats.u64(*n);
        }
        group(
            &mut summary,
            op::STATISTICS,
            &[record(op::STATISTICS, &stats)],
        );
        group(&mut summary, op::CHUNK_INDEX, &self.chunk_indexes);
        group(&mut summary, op::ATTACHMENT_INDEX, &self.attachment_indexes);
        group(&mut summary, op::METADATA_INDEX, &self.metadata_indexes);
        let summary_offset_start = summary_start + summary.len() as u64;
        for (opcode, start, len) in &groups {
            let mut b = Vec::new();
            b.u8(*opcode);
            b.u64(*start);
            b.u64(*len);
            summary.extend_from_slice(&record(op::SUMMARY_OFFSET, &b));
        }
        // Footer: the summary CRC covers the summary up to and including summary_offset_start.
        summary.u8(op::FOOTER);
        summary.u64(20);
        summary.u64(summary_start);
        summary.u64(summary_offset_start);
        let summary_crc = crc32fast::hash(&summary);
        summary.u32(summary_crc);
        summary.extend_from_slice(MAGIC);
        self.out.write_all(&summary).map_err(|e| self.io(e))?;
        self.out.flush().map_err(|e| self.io(e))?;
        Ok(summary.len() as u64)
    }
}

struct ChannelState {
    topic: String,
    type_name: String,
    chunk: usize,
    next_sequence: u32,
}

/// The capture writer; see the [module documentation](self).
pub struct ChunkedWriter {
    path: PathBuf,
    options: ChunkedOptions,
    schemas: HashMap<String, u16>,
    topics: HashMap<String, (u16, String)>,
    channels: HashMap<u16, ChannelState>,
    open: Vec<OpenChunk>,
    jobs: Option<SyncSender<FileJob>>,
    free: Receiver<Vec<u8>>,
    in_flight: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    thread: Option<JoinHandle<Result<ChunkedReport>>>,
    buffer: Vec<u8>,
    messages_written: u64,
    full: std::sync::Arc<std::sync::Mutex<Option<DiskFull>>>,
}

impl std::fmt::Debug for ChunkedWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkedWriter")
            .field("path", &self.path)
            .field("topics", &self.topics.len())
            .field("messages_written", &self.messages_written)
            .finish()
    }
}

impl ChunkedWriter {
    /// Creates (or truncates) `path`, writes the header and starts the file thread.
    pub fn create(path: impl AsRef<Path>, options: ChunkedOptions) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| Error::Io {
            path: path.clone(),
            source,
        })?;
        let (recycle_tx, free) = sync_channel(options.chunks_in_flight + 2);
        let full = std::sync::Arc::new(std::sync::Mutex::new(None));
        let mut layer = FileLayer {
            path: path.clone(),
            out: BufWriter::with_capacity(1 << 20, file),
            position: 0,
            crc: crc32fast::Hasher::new(),
            zstd_level: options.zstd_level,
            schemas: Vec::new(),
            channels: Vec::new(),
            chunk_indexes: Vec::new(),
            attachment_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            message_count: 0,
            attachment_count: 0,
            metadata_count: 0,
            bounds: None,
            channel_counts: BTreeMap::new(),
            compressed: Vec::new(),
            report: ChunkedReport::default(),
            recycle: recycle_tx,
            checkpoints: std::collections::VecDeque::with_capacity(CHECKPOINTS),
            full: full.clone(),
            throttle: options
                .max_write_rate
                .map(|r| (r, std::time::Instant::now())),
            tail: Vec::new(),
        };
        layer.put(MAGIC)?;
        let mut header = Vec::new();
        header.string(PROFILE);
        header.string(&options.library);
        layer.put(&record(op::HEADER, &header))?;
        layer.out.flush().map_err(|e| layer.io(e))?;
        layer.checkpoint();
        // Schemas, channels, metadata and attachments share the queue with closed chunks, so
        // the file keeps the order they were written in; only chunks count against the bound.
        let (jobs, rx) = sync_channel::<FileJob>(options.chunks_in_flight + 64);
        let in_flight = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let counter = in_flight.clone();
        let thread = std::thread::Builder::new()
            .name("mcap-chunks".into())
            .spawn(move || -> Result<ChunkedReport> {
                while let Ok(job) = rx.recv() {
                    let is_chunk = matches!(job, FileJob::Chunk(_));
                    let go_on = layer.handle_or_cut(job)?;
                    if is_chunk {
                        counter.fetch_sub(1, std::sync::atomic::Ordering::Release);
                    }
                    if !go_on {
                        return layer.finish_or_cut();
                    }
                }
                // Dropped without finish: leave the file unfinalized (no summary), as a crash
                // would, with every chunk written so far on disk.
                layer.out.flush().map_err(|e| layer.io(e))?;
                Ok(layer.report)
            })
            .map_err(|source| Error::Io {
                path: path.clone(),
                source,
            })?;
        Ok(Self {
            path,
            options,
            schemas: HashMap::new(),
            topics: HashMap::new(),
            channels: HashMap::new(),
            open: Vec::new(),
            jobs: Some(jobs),
            free,
            in_flight,
            thread: Some(thread),
            buffer: Vec::with_capacity(1 << 16),
            messages_written: 0,
            full,
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn send(&mut self, job: FileJob) -> Result<()> {
        let sent = self.jobs.as_ref().map(|j| j.send(job).is_ok());
        if sent == Some(true) {
            return Ok(());
        }
        // The file thread stopped: report its error.
        Err(self.join_error())
    }

    fn join_error(&mut self) -> Error {
        self.jobs = None;
        let io = |reason: &str| Error::Io {
            path: self.path.clone(),
            source: std::io::Error::other(reason.to_string()),
        };
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(Err(e))) => e,
            Some(Err(_)) => io("the mcap-chunks thread panicked"),
            _ => io("the mcap-chunks thread has stopped"),
        }
    }

    /// Registers `topic` carrying `M` with chunk compression `compression`.
    pub fn add_topic<M: RosMessage>(
        &mut self,
        topic: &str,
        qos: Qos,
        compression: Compression,
    ) -> Result<u16> {
        self.add_topic_by_name(topic, M::TYPE_NAME, qos, compression)
    }

    /// Registers `topic` carrying the type named `type_name` (`pkg/msg/Type`); its messages go
    /// into chunks compressed with `compression`. Returns the channel id; registering the same
    /// topic again with the same type returns it again.
    pub fn add_topic_by_name(
        &mut self,
        topic: &str,
        type_name: &str,
        qos: Qos,
        compression: Compression,
    ) -> Result<u16> {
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
                let id = self.schemas.len() as u16 + 1;
                let mut body = Vec::new();
                body.u16(id);
                body.string(&type_name);
                body.string(SCHEMA_ENCODING);
                body.u32(text.len() as u32);
                body.extend_from_slice(text.as_bytes());
                self.send(FileJob::Record(record(op::SCHEMA, &body), Indexed::Schema))?;
                self.schemas.insert(type_name.clone(), id);
                id
            }
        };
        let id = self.topics.len() as u16 + 1;
        let mut metadata = BTreeMap::new();
        metadata.insert(
            "offered_qos_profiles".to_string(),
            qos.offered_qos_profiles(),
        );
        let mut body = Vec::new();
        body.u16(id);
        body.u16(schema_id);
        body.string(topic);
        body.string(MESSAGE_ENCODING);
        body.string_map(&metadata);
        self.send(FileJob::Record(
            record(op::CHANNEL, &body),
            Indexed::Channel,
        ))?;
        let chunk = match self.open.iter().position(|c| c.compression == compression) {
            Some(i) => i,
            None => {
                self.open.push(OpenChunk::new(compression, Vec::new()));
                self.open.len() - 1
            }
        };
        self.topics
            .insert(topic.to_string(), (id, type_name.clone()));
        self.channels.insert(
            id,
            ChannelState {
                topic: topic.to_string(),
                type_name,
                chunk,
                next_sequence: 0,
            },
        );
        Ok(id)
    }

    /// The topic of channel `channel_id`, if registered.
    pub fn topic_name(&self, channel_id: u16) -> Option<&str> {
        self.channels.get(&channel_id).map(|c| c.topic.as_str())
    }

    /// The type of channel `channel_id`, if registered.
    pub fn type_name(&self, channel_id: u16) -> Option<&str> {
        self.channels.get(&channel_id).map(|c| c.type_name.as_str())
    }

    /// Whether every chunk the file thread may queue is queued: closing one more would wait
    /// until it has written one. A writer that may drop a sample drops it now rather than wait.
    pub fn backlog_full(&self) -> bool {
        self.in_flight.load(std::sync::atomic::Ordering::Acquire) >= self.options.chunks_in_flight
    }

    /// Copies an encoded CDR payload as a message record into its channel's open chunk; closes
    /// the chunk when it has reached the chunk size. When the message returns it is *written*
    /// in the sense of this writer: in its chunk's buffer in its final byte layout, to reach the
    /// file when the chunk is closed (chunk size, [`Self::flush`] or [`Self::finish`]).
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
        let index = state.chunk;
        let chunk = &mut self.open[index];
        if chunk.records.capacity() == 0 {
            chunk.records = self.free.try_recv().unwrap_or_else(|_| {
                Vec::with_capacity(self.options.chunk_size as usize + (1 << 20))
            });
        }
        let offset = chunk.records.len() as u64;
        let records = &mut chunk.records;
        records.u8(op::MESSAGE);
        records.u64(22 + cdr_payload.len() as u64);
        records.u16(channel_id);
        records.u32(sequence);
        records.u64(log_time_ns);
        records.u64(publish_time_ns);
        records.extend_from_slice(cdr_payload);
        chunk
            .index
            .entry(channel_id)
            .or_default()
            .push((log_time_ns, offset));
        *chunk.counts.entry(channel_id).or_default() += 1;
        chunk.bounds = Some(match chunk.bounds {
            None => (log_time_ns, log_time_ns),
            Some((s, e)) => (s.min(log_time_ns), e.max(log_time_ns)),
        });
        self.messages_written += 1;
        if chunk.records.len() as u64 >= self.options.chunk_size {
            self.close(index)?;
        }
        Ok(())
    }

    /// Writes `msg` on channel `channel_id` with the next sequence number of that channel.
    pub fn write<M: RosMessage>(
        &mut self,
        channel_id: u16,
        log_time_ns: u64,
        publish_time_ns: u64,
        msg: &M,
    ) -> Result<()> {
        let sequence = self
            .channels
            .get(&channel_id)
            .map(|c| c.next_sequence)
            .unwrap_or(0);
        let mut buffer = std::mem::take(&mut self.buffer);
        buffer.clear();
        let result = cdr::encode_into(msg, &mut buffer).and_then(|()| {
            self.write_raw(channel_id, sequence, log_time_ns, publish_time_ns, &buffer)
        });
        self.buffer = buffer;
        result
    }

    /// Closes open chunk `index` (if it holds messages) and queues it for the file thread,
    /// waiting while the backlog is full.
    fn close(&mut self, index: usize) -> Result<()> {
        if self.open[index].counts.is_empty() {
            return Ok(());
        }
        while self.backlog_full() {
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return Err(self.join_error());
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        let compression = self.open[index].compression;
        let chunk = std::mem::replace(
            &mut self.open[index],
            OpenChunk::new(compression, Vec::new()),
        );
        self.in_flight
            .fetch_add(1, std::sync::atomic::Ordering::AcqRel);
        self.send(FileJob::Chunk(ClosedChunk {
            chunk,
            closed_at: Instant::now(),
        }))
    }

    /// Closes every open chunk (one per compression; messages are not in log-time order across
    /// them) so that everything written so far reaches the file within the file thread's
    /// backlog; a crash afterwards loses nothing written before this call.
    pub fn flush(&mut self) -> Result<()> {
        for i in 0..self.open.len() {
            self.close(i)?;
        }
        self.send(FileJob::Flush)
    }

    /// Writes a metadata record (after every chunk closed so far).
    pub fn add_metadata(&mut self, name: &str, values: &BTreeMap<String, String>) -> Result<()> {
        let mut body = Vec::new();
        body.string(name);
        body.string_map(values);
        self.send(FileJob::Record(
            record(op::METADATA, &body),
            Indexed::Metadata {
                name: name.to_string(),
            },
        ))
    }

    /// Writes an attachment (after every chunk closed so far).
    pub fn attach(&mut self, a: &Attachment) -> Result<()> {
        let mut body = Vec::with_capacity(64 + a.data.len());
        body.u64(a.log_time_ns);
        body.u64(a.create_time_ns);
        body.string(&a.name);
        body.string(&a.media_type);
        body.u64(a.data.len() as u64);
        body.extend_from_slice(&a.data);
        let crc = crc32fast::hash(&body);
        body.u32(crc);
        let mut tail = Vec::new();
        tail.u64(a.log_time_ns);
        tail.u64(a.create_time_ns);
        tail.u64(a.data.len() as u64);
        tail.string(&a.name);
        tail.string(&a.media_type);
        self.send(FileJob::Record(
            record(op::ATTACHMENT, &body),
            Indexed::Attachment { index_tail: tail },
        ))
    }

    /// Set once the file system is full: the file thread has cut the file back to its last
    /// complete record and discards every chunk from then on (counting its messages); stop
    /// writing and [`Self::finish`], which still writes the metadata and the summary.
    pub fn disk_full(&self) -> Option<DiskFull> {
        self.full.lock().ok().and_then(|f| f.clone())
    }

    /// Closes the open chunks and waits (up to `timeout`) until the file thread has handled
    /// every closed chunk, so that [`Self::disk_full`] counts every message written so far.
    pub fn settle(&mut self, timeout: Duration) -> Result<()> {
        self.flush()?;
        let until = Instant::now() + timeout;
        while self.in_flight.load(std::sync::atomic::Ordering::Acquire) > 0
            && Instant::now() < until
        {
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return Err(self.join_error());
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(())
    }

    /// Messages written so far.
    pub fn messages_written(&self) -> u64 {
        self.messages_written
    }

    /// Closes the open chunks, waits for the file thread to write them and the summary
    /// section; the file is complete and indexed afterwards.
    pub fn finish(mut self) -> Result<ChunkedReport> {
        for i in 0..self.open.len() {
            self.close(i)?;
        }
        self.send(FileJob::Finish)?;
        self.jobs = None;
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(result)) => result,
            _ => Err(Error::Io {
                path: self.path.clone(),
                source: std::io::Error::other("the mcap-chunks thread panicked"),
            }),
        }
    }
}

impl Drop for ChunkedWriter {
    fn drop(&mut self) {
        // Unfinished: stop the file thread; what it wrote stays readable up to its last chunk.
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mcap_io::{FileEvent, McapReader, ReadFilter};
    use crate::sensor_msgs::CompressedImage;
    use crate::std_msgs::Header;

    fn image(t: i64, n: usize) -> CompressedImage {
        CompressedImage {
            header: Header::new(t, "cam"),
            format: "jpeg".into(),
            data: (0..n).map(|i| (i % 251) as u8).collect(),
        }
    }

    #[test]
    fn chunks_per_compression_read_back_through_the_mcap_crate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let mut w =
            ChunkedWriter::create(&path, ChunkedOptions::new().chunk_size(64 * 1024)).unwrap();
        let raw = w
            .add_topic::<CompressedImage>("/a", Qos::BestEffort, Compression::None)
            .unwrap();
        let lz = w
            .add_topic::<CompressedImage>("/b", Qos::Reliable, Compression::Lz4)
            .unwrap();
        let zs = w
            .add_topic::<CompressedImage>("/c", Qos::Reliable, Compression::Zstd)
            .unwrap();
        let mut meta = BTreeMap::new();
        meta.insert("k".to_string(), "v".to_string());
        w.add_metadata("flexrec.session", &meta).unwrap();
        w.attach(&Attachment {
            name: "calibration.json".into(),
            media_type: "application/json".into(),
            log_time_ns: 1,
            create_time_ns: 2,
            data: b"{}".to_vec(),
        })
        .unwrap();
        for i in 0..200i64 {
            for (c, n) in [(raw, 3000), (lz, 5000), (zs, 700)] {
                w.write(c, 1000 + i as u64, i as u64, &image(i, n)).unwrap();
            }
            if i == 100 {
                w.flush().unwrap();
            }
        }
        let report = w.finish().unwrap();
        assert_eq!(report.file_bytes, std::fs::metadata(&path).unwrap().len());
        for name in ["none", "lz4", "zstd"] {
            assert!(report.chunks_by_compression[name] >= 2, "{report:?}");
        }

        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, 600);
        assert_eq!(stats.channel_count, 3);
        assert_eq!(stats.attachment_count, 1);
        assert_eq!(stats.metadata_count, 1);
        assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
        let kinds: std::collections::BTreeSet<&str> = summary
            .chunk_indexes
            .iter()
            .map(|c| c.compression.as_str())
            .collect();
        assert_eq!(kinds, ["", "lz4", "zstd"].into_iter().collect());
        // Message indexes point at the messages of each chunk.
        let mut indexed = 0;
        for ci in &summary.chunk_indexes {
            let indexes = summary.read_message_indexes(&bytes, ci).unwrap();
            for (channel, entries) in indexes {
                for e in entries {
                    let m = summary.seek_message(&bytes, ci, &e).unwrap();
                    assert_eq!(m.channel.id, channel.id);
                    assert_eq!(m.log_time, e.log_time);
                    indexed += 1;
                }
            }
        }
        assert_eq!(indexed, 600);
        assert_eq!(summary.attachment_indexes[0].name, "calibration.json");
        assert_eq!(summary.metadata_indexes[0].name, "flexrec.session");
        // The mcap crate's own stream reader (chunk CRCs checked) and ours see every message.
        let streamed: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .take(601)
            .collect::<std::result::Result<_, _>>()
            .unwrap();
        assert_eq!(streamed.len(), 600);
        let reader = McapReader::open(&path).unwrap();
        let mut per_topic = BTreeMap::<String, Vec<u32>>::new();
        for m in reader.messages(ReadFilter::new()).unwrap() {
            let m = m.unwrap();
            let img: CompressedImage = m.decode().unwrap();
            assert_eq!(img.header.stamp.to_ns(), m.publish_time_ns as i64);
            per_topic
                .entry(m.channel.topic.clone())
                .or_default()
                .push(m.sequence);
        }
        for seqs in per_topic.values() {
            assert_eq!(*seqs, (0..200).collect::<Vec<u32>>());
        }
        let events: Vec<_> = reader.events().unwrap().collect::<Result<_>>().unwrap();
        assert!(matches!(events.last(), Some(FileEvent::DataEnd)));
    }

    #[test]
    fn a_writer_dropped_unfinished_leaves_its_closed_chunks_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("crash.mcap");
        let mut w = ChunkedWriter::create(&path, ChunkedOptions::new()).unwrap();
        let c = w
            .add_topic::<CompressedImage>("/a", Qos::Reliable, Compression::Lz4)
            .unwrap();
        for i in 0..10 {
            w.write(c, i, i, &image(i as i64, 100)).unwrap();
        }
        w.flush().unwrap();
        w.write(c, 11, 11, &image(11, 100)).unwrap();
        drop(w);
        let reader = McapReader::open(&path).unwrap();
        let n = reader
            .messages(ReadFilter::new())
            .unwrap()
            .take_while(|m| m.is_ok())
            .count();
        assert_eq!(n, 10);
        assert!(!matches!(
            mcap::Summary::read(&std::fs::read(&path).unwrap()),
            Ok(Some(_))
        ));
    }
}
