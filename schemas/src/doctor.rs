//! `flexrec doctor`: a full structural check of an MCAP file, like `mcap doctor`.
//!
//! One front-to-back walk over the records, with the byte offset of each: the magic at both ends,
//! every record's framing (opcode and length within the file), every record's fields (parsed by
//! the `mcap` crate), each chunk decompressed and its CRC checked, its records walked and its
//! message indexes checked against them, the data-section CRC, and then the summary section
//! against what the data holds (statistics counts and time range, chunk, attachment and metadata
//! indexes by offset, summary offsets, schemas and channels repeated alike, the summary CRC).
//! Per topic: sequence numbers (a repeat or a step back is a problem; a jump is a gap, noted) and
//! log time (a step back is a problem). Every `ros2msg` schema is parsed, and every `cdr` message
//! of a type in flexrec's message set is decoded.
//!
//! Hand-written because no crate reports where a file is broken: the `mcap` crate's readers stop
//! at the first error, which is what `recover` uses; this walk goes on past any problem it can.

use crate::decompress::{Codec, decompress};
use crate::{Error, Result, registry};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Largest record body read into memory (a corrupt length field is caught before).
const MAX_RECORD: u64 = 1 << 32;
/// Problems listed per file before the rest are only counted.
const MAX_LISTED: usize = 200;

/// One thing found, at a byte offset of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finding {
    /// Byte offset in the file (of the record, or of the chunk holding it).
    pub offset: u64,
    /// For a record inside a chunk: its offset in the chunk's uncompressed records.
    pub in_chunk: Option<u64>,
    /// What is wrong (or, for a note, what is worth knowing).
    pub what: String,
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.in_chunk {
            Some(u) => write!(
                f,
                "byte {} (chunk; record at uncompressed offset {u}): {}",
                self.offset, self.what
            ),
            None => write!(f, "byte {}: {}", self.offset, self.what),
        }
    }
}

/// Per-topic figures of the walk.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TopicCheck {
    /// Messages read.
    pub messages: u64,
    /// Sequence jumps (`seq > previous + 1`).
    pub gaps: u64,
    /// Sequence numbers skipped by those jumps.
    pub missing: u64,
    /// Messages that failed to decode.
    pub undecodable: u64,
}

/// What [`doctor`] found.
#[derive(Debug, Clone, Default)]
pub struct DoctorReport {
    /// The file.
    pub path: PathBuf,
    /// Its size, bytes.
    pub file_bytes: u64,
    /// Whether it ends with a summary, footer and magic.
    pub finalized: bool,
    /// Records read.
    pub records: u64,
    /// Chunks read.
    pub chunks: u64,
    /// Messages read.
    pub messages: u64,
    /// Per topic.
    pub topics: BTreeMap<String, TopicCheck>,
    /// Problems: the file does not follow the format or does not agree with itself.
    pub problems: Vec<Finding>,
    /// Problems found beyond the listed ones.
    pub problems_unlisted: u64,
    /// Facts that are not errors: sequence gaps (drops that the stream status counts), types
    /// outside flexrec's message set that were not decoded.
    pub notes: Vec<Finding>,
}

impl DoctorReport {
    /// Whether no problem was found.
    pub fn is_clean(&self) -> bool {
        self.problems.is_empty() && self.problems_unlisted == 0
    }

    fn problem(&mut self, offset: u64, in_chunk: Option<u64>, what: impl Into<String>) {
        if self.problems.len() < MAX_LISTED {
            self.problems.push(Finding {
                offset,
                in_chunk,
                what: what.into(),
            });
        } else {
            self.problems_unlisted += 1;
        }
    }

    fn note(&mut self, offset: u64, what: impl Into<String>) {
        if self.notes.len() < MAX_LISTED {
            self.notes.push(Finding {
                offset,
                in_chunk: None,
                what: what.into(),
            });
        }
    }
}

#[derive(Debug, Clone)]
struct ChannelSeen {
    topic: String,
    schema_id: u16,
    encoding: String,
    body: Vec<u8>,
}

#[derive(Debug, Clone)]
struct ChunkSeen {
    length: u64,
    start: u64,
    end: u64,
    compression: String,
    compressed: u64,
    uncompressed: u64,
    /// Message index record offsets per channel, and the end of the last one.
    indexes: BTreeMap<u16, u64>,
    indexes_end: u64,
}

#[derive(Debug, Default)]
struct TopicState {
    last_seq: Option<u32>,
    last_log: Option<u64>,
}

/// Where a record came from: the file at `offset`, or a chunk at `offset`, uncompressed `inner`.
#[derive(Debug, Clone, Copy)]
struct At {
    offset: u64,
    inner: Option<u64>,
}

/// A chunk's messages by uncompressed offset: (channel, log time).
type ChunkMessages = HashMap<u64, (u16, u64)>;

#[derive(Default)]
struct Walk {
    report: DoctorReport,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    schema_bodies: HashMap<u16, Vec<u8>>,
    channels: HashMap<u16, ChannelSeen>,
    state: HashMap<u16, TopicState>,
    counts: BTreeMap<u16, u64>,
    bounds: Option<(u64, u64)>,
    chunks: BTreeMap<u64, ChunkSeen>,
    attachments: BTreeMap<u64, (u64, String)>,
    metadata: BTreeMap<u64, (u64, String)>,
    /// Messages of the last chunk by uncompressed offset: (channel, log time).
    last_chunk: Option<(u64, ChunkMessages)>,
    unknown_types: BTreeMap<String, u64>,
    unknown_channels: BTreeMap<u16, u64>,
    /// The last chunk, when its records could not be read (its indexes are not checked).
    unreadable_chunk: Option<u64>,
}

/// Checks `path`; `Err` only when the file cannot be read at all (missing, unreadable, not an
/// MCAP file). Every problem of a readable file is in the report.
pub fn doctor(path: &Path) -> Result<DoctorReport> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let mut magic = [0u8; 8];
    let got = read_up_to(&mut file, &mut magic).map_err(io)?;
    if got < 8 || &magic != MAGIC {
        return Err(Error::Corrupt {
            path: path.to_path_buf(),
            path_display: path.display().to_string(),
            reason: "not an MCAP file (the first 8 bytes are not the MCAP magic)".into(),
            offset: 0,
            messages: 0,
            last: String::new(),
        });
    }
    let mut walk = Walk::default();
    walk.report.path = path.to_path_buf();
    walk.report.file_bytes = len;
    let mut crc = crc32fast::Hasher::new();
    crc.update(MAGIC);
    let mut pos = 8u64;
    let mut data_end: Option<u64> = None;
    let mut body = Vec::new();
    let mut first = true;
    while pos < len {
        if len - pos < 9 {
            walk.report.problem(
                pos,
                None,
                format!("{} bytes left, too few for a record (truncated)", len - pos),
            );
            break;
        }
        let mut head = [0u8; 9];
        file.read_exact(&mut head).map_err(io)?;
        let opcode = head[0];
        let body_len = u64::from_le_bytes(head[1..9].try_into().unwrap_or([0; 8]));
        if body_len > len - pos - 9 || body_len > MAX_RECORD {
            walk.report.problem(
                pos,
                None,
                format!(
                    "record (opcode {opcode:#04x}) claims {body_len} bytes, the file has {} after its header (truncated or a broken length)",
                    len - pos - 9
                ),
            );
            break;
        }
        body.resize(body_len as usize, 0);
        file.read_exact(&mut body).map_err(io)?;
        if first && opcode != 0x01 {
            walk.report
                .problem(pos, None, "the first record is not a header");
        }
        first = false;
        if opcode == 0x0F {
            // DataEnd: its CRC covers everything before it.
            let computed = crc.clone().finalize();
            match crate::mcap_io::parse_record(opcode, &body) {
                Ok(mcap::records::Record::DataEnd(d)) => {
                    if d.data_section_crc != 0 && d.data_section_crc != computed {
                        walk.report.problem(
                            pos,
                            None,
                            format!(
                                "data section CRC is {:#010x}, the bytes before give {computed:#010x}",
                                d.data_section_crc
                            ),
                        );
                    }
                }
                _ => walk.report.problem(pos, None, "bad data-end record"),
            }
            walk.report.records += 1;
            data_end = Some(pos + 9 + body_len);
            break;
        }
        crc.update(&head);
        crc.update(&body);
        walk.record(
            opcode,
            &body,
            At {
                offset: pos,
                inner: None,
            },
            9 + body_len,
        );
        pos += 9 + body_len;
    }
    walk.finish_topics();
    match data_end {
        None => {
            walk.report.problem(
                pos.min(len),
                None,
                "the data section does not end (no data-end record, summary or footer): the file was not finalized; `flexrec recover` copies what it holds into a valid file",
            );
        }
        Some(summary_start) => walk.summary(&mut file, summary_start, len).map_err(io)?,
    }
    Ok(walk.report)
}

fn read_up_to(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match file.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

impl Walk {
    fn at(&mut self, at: At, what: impl Into<String>) {
        self.report.problem(at.offset, at.inner, what);
    }

    /// One record of the data section (or of a chunk); `total` is its length with the header.
    fn record(&mut self, opcode: u8, body: &[u8], at: At, total: u64) {
        use mcap::records::Record;
        self.report.records += 1;
        if at.inner.is_some() && !matches!(opcode, 0x03..=0x05) {
            self.at(
                at,
                format!(
                    "a chunk may hold schemas, channels and messages only, not opcode {opcode:#04x}"
                ),
            );
            return;
        }
        if !(0x01..=0x0F).contains(&opcode) && opcode < 0x80 {
            self.at(at, format!("unknown opcode {opcode:#04x}"));
            return;
        }
        if opcode >= 0x80 {
            return;
        }
        let record = match crate::mcap_io::parse_record(opcode, body) {
            Ok(r) => r,
            Err(e) => {
                self.at(at, format!("bad record (opcode {opcode:#04x}): {e}"));
                return;
            }
        };
        match record {
            Record::Header(h) => {
                if at.offset != 8 {
                    self.at(at, "a second header record");
                }
                if h.profile != "ros2" {
                    self.report
                        .note(at.offset, format!("profile {:?}, not ros2", h.profile));
                }
            }
            Record::Footer(_) => self.at(at, "a footer inside the data section"),
            Record::Schema { header, data } => {
                if header.id == 0 {
                    self.at(at, "schema id 0 is reserved");
                }
                if let Some(old) = self.schema_bodies.get(&header.id) {
                    if old != body {
                        self.at(at, format!("schema {} redefined differently", header.id));
                    }
                    return;
                }
                if header.encoding == "ros2msg" {
                    match std::str::from_utf8(&data) {
                        Ok(text) => {
                            if let Err(e) = check_ros2msg(&header.name, text) {
                                self.at(at, format!("schema {} ({}): {e}", header.id, header.name));
                            }
                        }
                        Err(_) => self.at(
                            at,
                            format!("schema {} ({}) is not UTF-8 text", header.id, header.name),
                        ),
                    }
                }
                self.schema_bodies.insert(header.id, body.to_vec());
                self.schemas
                    .insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(c) => {
                if c.schema_id != 0 && !self.schemas.contains_key(&c.schema_id) {
                    self.at(
                        at,
                        format!(
                            "channel {} ({}) names unknown schema {}",
                            c.id, c.topic, c.schema_id
                        ),
                    );
                }
                if let Some(old) = self.channels.get(&c.id) {
                    if old.body != body {
                        self.at(at, format!("channel {} redefined differently", c.id));
                    }
                    return;
                }
                self.report.topics.entry(c.topic.clone()).or_default();
                self.channels.insert(
                    c.id,
                    ChannelSeen {
                        topic: c.topic,
                        schema_id: c.schema_id,
                        encoding: c.message_encoding,
                        body: body.to_vec(),
                    },
                );
            }
            Record::Message { header, data } => self.message(at, &header, &data),
            Record::Chunk { header, data } => self.chunk(at, total, &header, &data),
            Record::MessageIndex(mi) => self.message_index(at, &mi),
            Record::ChunkIndex(_)
            | Record::AttachmentIndex(_)
            | Record::MetadataIndex(_)
            | Record::Statistics(_)
            | Record::SummaryOffset(_) => self.at(
                at,
                format!("summary record (opcode {opcode:#04x}) in the data section"),
            ),
            Record::Attachment { header, .. } => {
                // The crate checks the attachment's CRC while parsing.
                self.attachments.insert(at.offset, (total, header.name));
            }
            Record::Metadata(m) => {
                self.metadata.insert(at.offset, (total, m.name));
            }
            Record::DataEnd(_) => self.at(at, "a data-end record inside a chunk"),
            Record::Unknown { .. } => {}
        }
    }

    fn message(&mut self, at: At, header: &mcap::records::MessageHeader, data: &[u8]) {
        if let (Some(inner), Some((_, msgs))) = (at.inner, self.last_chunk.as_mut()) {
            msgs.insert(inner, (header.channel_id, header.log_time));
        }
        let Some(channel) = self.channels.get(&header.channel_id).cloned() else {
            // Listed once per channel (a lost chunk of channel records would repeat it for
            // every message after), counted in `unknown_channels`.
            let seen = self.unknown_channels.entry(header.channel_id).or_default();
            *seen += 1;
            if *seen == 1 {
                self.at(
                    at,
                    format!(
                        "message (sequence {}) names unknown channel {} (later messages of it are counted, not listed)",
                        header.sequence, header.channel_id
                    ),
                );
            }
            return;
        };
        self.report.messages += 1;
        *self.counts.entry(header.channel_id).or_default() += 1;
        let t = header.log_time;
        self.bounds = Some(match self.bounds {
            None => (t, t),
            Some((a, b)) => (a.min(t), b.max(t)),
        });
        let state = self.state.entry(header.channel_id).or_default();
        let mut problems = Vec::new();
        let mut gap = None;
        if let Some(prev) = state.last_seq {
            let seq = header.sequence;
            if seq == prev {
                problems.push(format!(
                    "{}: sequence {seq} repeated (a duplicate message)",
                    channel.topic
                ));
            } else if seq < prev {
                problems.push(format!(
                    "{}: sequence goes back from {prev} to {seq}",
                    channel.topic
                ));
            } else if seq > prev + 1 {
                gap = Some(u64::from(seq - prev - 1));
            }
        }
        if let Some(prev) = state.last_log
            && t < prev
        {
            problems.push(format!(
                "{}: log time goes back by {:.3} ms (from {prev} to {t} ns)",
                channel.topic,
                (prev - t) as f64 * 1e-6
            ));
        }
        state.last_seq = Some(header.sequence);
        state.last_log = Some(t.max(state.last_log.unwrap_or(0)));
        for p in problems {
            self.at(at, p);
        }
        let topic = self.report.topics.entry(channel.topic.clone()).or_default();
        topic.messages += 1;
        if let Some(missing) = gap {
            topic.gaps += 1;
            topic.missing += missing;
        }
        // Decode as the schema's type when flexrec knows it.
        let Some((name, encoding, _)) = self.schemas.get(&channel.schema_id) else {
            return;
        };
        if channel.encoding != "cdr" || encoding != "ros2msg" {
            return;
        }
        let type_name = registry::full_name(name);
        match crate::msgs::check_cdr(&type_name, data) {
            None => *self.unknown_types.entry(type_name).or_default() += 1,
            Some(Ok(())) => {}
            Some(Err(e)) => {
                if let Some(topic) = self.report.topics.get_mut(&channel.topic) {
                    topic.undecodable += 1;
                }
                self.at(
                    at,
                    format!(
                        "{}: message (sequence {}, log time {t} ns) does not decode: {e}",
                        channel.topic, header.sequence
                    ),
                );
            }
        }
    }

    fn chunk(&mut self, at: At, total: u64, header: &mcap::records::ChunkHeader, data: &[u8]) {
        self.report.chunks += 1;
        // Until its records are read, its message indexes cannot be checked.
        self.last_chunk = None;
        self.unreadable_chunk = Some(at.offset);
        self.chunks.insert(
            at.offset,
            ChunkSeen {
                length: total,
                start: header.message_start_time,
                end: header.message_end_time,
                compression: header.compression.clone(),
                compressed: data.len() as u64,
                uncompressed: header.uncompressed_size,
                indexes: BTreeMap::new(),
                indexes_end: at.offset + total,
            },
        );
        // Exactly the size the header claims, or a problem (a claim past `MAX_RECORD` is one
        // before anything is allocated).
        let records = match Codec::of_mcap(&header.compression)
            .and_then(|c| decompress(c, data, header.uncompressed_size, MAX_RECORD))
        {
            Ok(r) => r,
            Err(e) => {
                self.at(at, format!("chunk: {e}"));
                return;
            }
        };
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(&records);
            if crc != header.uncompressed_crc {
                self.at(
                    at,
                    format!(
                        "chunk CRC is {:#010x}, its records give {crc:#010x}",
                        header.uncompressed_crc
                    ),
                );
                return;
            }
        }
        self.last_chunk = Some((at.offset, HashMap::new()));
        self.unreadable_chunk = None;
        let before = self.bounds;
        self.bounds = None;
        let mut p = 0usize;
        while p < records.len() {
            let inner = At {
                offset: at.offset,
                inner: Some(p as u64),
            };
            if records.len() - p < 9 {
                self.at(inner, "chunk ends inside a record header");
                break;
            }
            let opcode = records[p];
            let n = u64::from_le_bytes(records[p + 1..p + 9].try_into().unwrap_or([0; 8]));
            if n > (records.len() - p - 9) as u64 {
                self.at(
                    inner,
                    format!(
                        "record (opcode {opcode:#04x}) of {n} bytes runs past the end of its chunk"
                    ),
                );
                break;
            }
            let end = p + 9 + n as usize;
            self.record(opcode, &records[p + 9..end], inner, 9 + n);
            p = end;
        }
        let inside = self.bounds;
        self.bounds = match (before, inside) {
            (Some((a, b)), Some((c, d))) => Some((a.min(c), b.max(d))),
            (x, None) | (None, x) => x,
        };
        if let Some((s, e)) = inside
            && (s != header.message_start_time || e != header.message_end_time)
        {
            self.at(
                at,
                format!(
                    "chunk header says messages {}..{} ns, it holds {s}..{e}",
                    header.message_start_time, header.message_end_time
                ),
            );
        }
    }

    fn message_index(&mut self, at: At, mi: &mcap::records::MessageIndex) {
        let Some((chunk_at, msgs)) = &self.last_chunk else {
            if let Some(chunk_at) = self.unreadable_chunk
                && let Some(chunk) = self.chunks.get_mut(&chunk_at)
            {
                chunk.indexes.insert(mi.channel_id, at.offset);
                chunk.indexes_end = at.offset + 15 + mi.records.len() as u64 * 16;
                return;
            }
            self.at(at, "message index without a chunk before it");
            return;
        };
        let chunk_at = *chunk_at;
        let mut bad = Vec::new();
        for e in &mi.records {
            match msgs.get(&e.offset) {
                Some((c, t)) if *c == mi.channel_id && *t == e.log_time => {}
                Some((c, t)) => bad.push(format!(
                    "message index of channel {} points at offset {} holding channel {c}, log time {t} (index says {})",
                    mi.channel_id, e.offset, e.log_time
                )),
                None => bad.push(format!(
                    "message index of channel {} points at offset {}, where the chunk has no message",
                    mi.channel_id, e.offset
                )),
            }
        }
        let indexed = mi.records.len() as u64;
        let held = msgs.values().filter(|(c, _)| *c == mi.channel_id).count() as u64;
        if indexed != held {
            bad.push(format!(
                "message index of channel {} lists {indexed} messages, the chunk holds {held}",
                mi.channel_id
            ));
        }
        for b in bad.into_iter().take(5) {
            self.at(at, b);
        }
        if let Some(chunk) = self.chunks.get_mut(&chunk_at) {
            chunk.indexes.insert(mi.channel_id, at.offset);
            chunk.indexes_end = at.offset + 15 + mi.records.len() as u64 * 16;
        }
    }

    fn finish_topics(&mut self) {
        let gaps: Vec<(String, TopicCheck)> = self
            .report
            .topics
            .iter()
            .filter(|(_, t)| t.gaps > 0)
            .map(|(n, t)| (n.clone(), t.clone()))
            .collect();
        for (topic, t) in gaps {
            self.report.note(
                0,
                format!(
                    "{topic}: {} sequence gaps, {} messages missing (drops the stream status counts)",
                    t.gaps, t.missing
                ),
            );
        }
        let channels = std::mem::take(&mut self.unknown_channels);
        for (c, n) in channels.into_iter().filter(|(_, n)| *n > 1) {
            self.report.problem(
                0,
                None,
                format!("{n} messages name unknown channel {c} (the first is listed above)"),
            );
        }
        let unknown = std::mem::take(&mut self.unknown_types);
        for (type_name, n) in unknown {
            self.report.note(
                0,
                format!(
                    "{n} messages of {type_name}, a type outside flexrec's message set, not decoded"
                ),
            );
        }
    }

    /// The summary section from `summary_start` to the footer, against the data.
    fn summary(&mut self, file: &mut File, summary_start: u64, len: u64) -> std::io::Result<()> {
        use mcap::records::Record;
        let footer_at = len.checked_sub(8 + 29);
        let Some(footer_at) = footer_at.filter(|f| *f >= summary_start) else {
            self.report.problem(
                summary_start,
                None,
                "the file ends after the data section without a footer",
            );
            return Ok(());
        };
        let mut tail = vec![0u8; (len - summary_start) as usize];
        file.seek(SeekFrom::Start(summary_start))?;
        file.read_exact(&mut tail)?;
        let footer = &tail[(footer_at - summary_start) as usize..];
        if &footer[29..] != MAGIC {
            self.report
                .problem(len - 8, None, "the file does not end with the MCAP magic");
            return Ok(());
        }
        let (f_summary_start, f_offsets, f_crc) =
            match crate::mcap_io::parse_record(footer[0], &footer[9..29]) {
                Ok(Record::Footer(f)) if footer[0] == 0x02 => {
                    (f.summary_start, f.summary_offset_start, f.summary_crc)
                }
                _ => {
                    self.report.problem(
                        footer_at,
                        None,
                        "no footer record before the closing magic",
                    );
                    return Ok(());
                }
            };
        self.report.finalized = true;
        if f_summary_start == 0 {
            if footer_at != summary_start {
                self.report.problem(
                    summary_start,
                    None,
                    "records after the data section, but the footer says there is no summary",
                );
            }
            self.report
                .note(footer_at, "no summary section (readers must scan the file)");
            return Ok(());
        }
        if f_summary_start != summary_start {
            self.report.problem(
                footer_at,
                None,
                format!("footer says the summary starts at byte {f_summary_start}, it starts at {summary_start}"),
            );
            return Ok(());
        }
        if f_crc != 0 {
            let crc = crc32fast::hash(&tail[..(footer_at - summary_start) as usize + 25]);
            if crc != f_crc {
                self.report.problem(
                    footer_at,
                    None,
                    format!("summary CRC is {f_crc:#010x}, the summary gives {crc:#010x}"),
                );
            }
        }
        // Walk the summary records.
        let mut p = 0usize;
        let end = (footer_at - summary_start) as usize;
        let mut by_opcode: BTreeMap<u8, (u64, u64)> = BTreeMap::new();
        let mut offsets: Vec<(u64, mcap::records::SummaryOffset)> = Vec::new();
        let mut chunk_indexes = 0u64;
        let mut stats_seen = false;
        let mut indexed_attachments = 0u64;
        let mut indexed_metadata = 0u64;
        while p < end {
            let at = summary_start + p as u64;
            if end - p < 9 {
                self.report
                    .problem(at, None, "summary ends inside a record header");
                break;
            }
            let opcode = tail[p];
            let n = u64::from_le_bytes(tail[p + 1..p + 9].try_into().unwrap_or([0; 8]));
            if n > (end - p - 9) as u64 {
                self.report.problem(
                    at,
                    None,
                    format!(
                        "summary record (opcode {opcode:#04x}) of {n} bytes runs into the footer"
                    ),
                );
                break;
            }
            let body = &tail[p + 9..p + 9 + n as usize];
            let total = 9 + n;
            let group = by_opcode.entry(opcode).or_insert((at, 0));
            group.1 = at + total - group.0;
            let record = match crate::mcap_io::parse_record(opcode, body) {
                Ok(r) => r,
                Err(e) => {
                    self.report.problem(
                        at,
                        None,
                        format!("bad summary record (opcode {opcode:#04x}): {e}"),
                    );
                    p += total as usize;
                    continue;
                }
            };
            match record {
                Record::Schema { header, .. } => match self.schema_bodies.get(&header.id) {
                    Some(b) if b == body => {}
                    Some(_) => self.report.problem(
                        at,
                        None,
                        format!("summary schema {} differs from the data's", header.id),
                    ),
                    None => self.report.problem(
                        at,
                        None,
                        format!("summary schema {} is not in the data", header.id),
                    ),
                },
                Record::Channel(c) => match self.channels.get(&c.id) {
                    Some(seen) if seen.body == body => {}
                    Some(_) => self.report.problem(
                        at,
                        None,
                        format!(
                            "summary channel {} ({}) differs from the data's",
                            c.id, c.topic
                        ),
                    ),
                    None => self.report.problem(
                        at,
                        None,
                        format!("summary channel {} ({}) is not in the data", c.id, c.topic),
                    ),
                },
                Record::Statistics(s) => {
                    stats_seen = true;
                    self.statistics(at, &s);
                }
                Record::ChunkIndex(ci) => {
                    chunk_indexes += 1;
                    self.chunk_index(at, &ci);
                }
                Record::AttachmentIndex(ai) => {
                    indexed_attachments += 1;
                    match self.attachments.get(&ai.offset) {
                        Some((l, name)) if *l == ai.length && *name == ai.name => {}
                        _ => self.report.problem(
                            at,
                            None,
                            format!("attachment index {:?} points at byte {}, where no such attachment is", ai.name, ai.offset),
                        ),
                    }
                }
                Record::MetadataIndex(mi) => {
                    indexed_metadata += 1;
                    match self.metadata.get(&mi.offset) {
                        Some((l, name)) if *l == mi.length && *name == mi.name => {}
                        _ => self.report.problem(
                            at,
                            None,
                            format!("metadata index {:?} points at byte {}, where no such metadata record is", mi.name, mi.offset),
                        ),
                    }
                }
                Record::SummaryOffset(so) => {
                    if at < f_offsets {
                        self.report.problem(
                            at,
                            None,
                            "summary offset record before the footer's summary offset start",
                        );
                    }
                    offsets.push((at, so));
                }
                _ => self.report.problem(
                    at,
                    None,
                    format!("record (opcode {opcode:#04x}) does not belong in the summary"),
                ),
            }
            p += total as usize;
        }
        if chunk_indexes > 0 && chunk_indexes != self.chunks.len() as u64 {
            self.report.problem(
                summary_start,
                None,
                format!(
                    "the summary indexes {chunk_indexes} chunks, the data has {}",
                    self.chunks.len()
                ),
            );
        }
        if indexed_attachments > 0 && indexed_attachments != self.attachments.len() as u64 {
            self.report.problem(
                summary_start,
                None,
                format!(
                    "the summary indexes {indexed_attachments} attachments, the data has {}",
                    self.attachments.len()
                ),
            );
        }
        if indexed_metadata > 0 && indexed_metadata != self.metadata.len() as u64 {
            self.report.problem(
                summary_start,
                None,
                format!(
                    "the summary indexes {indexed_metadata} metadata records, the data has {}",
                    self.metadata.len()
                ),
            );
        }
        if !stats_seen {
            self.report
                .note(summary_start, "the summary has no statistics record");
        }
        for (at, so) in offsets {
            match by_opcode.get(&so.group_opcode) {
                Some((s, l)) if *s == so.group_start && *l == so.group_length => {}
                _ => self.report.problem(
                    at,
                    None,
                    format!(
                        "summary offset for opcode {:#04x} says bytes {}+{}, the group is not there",
                        so.group_opcode, so.group_start, so.group_length
                    ),
                ),
            }
        }
        Ok(())
    }

    fn statistics(&mut self, at: u64, s: &mcap::records::Statistics) {
        let mut bad = Vec::new();
        if s.message_count != self.report.messages {
            bad.push(format!(
                "statistics count {} messages, the data holds {}",
                s.message_count, self.report.messages
            ));
        }
        if u64::from(s.chunk_count) != self.chunks.len() as u64 {
            bad.push(format!(
                "statistics count {} chunks, the data holds {}",
                s.chunk_count,
                self.chunks.len()
            ));
        }
        if u64::from(s.channel_count) != self.channels.len() as u64 {
            bad.push(format!(
                "statistics count {} channels, the data holds {}",
                s.channel_count,
                self.channels.len()
            ));
        }
        if u64::from(s.schema_count) != self.schemas.len() as u64 {
            bad.push(format!(
                "statistics count {} schemas, the data holds {}",
                s.schema_count,
                self.schemas.len()
            ));
        }
        if u64::from(s.attachment_count) != self.attachments.len() as u64 {
            bad.push(format!(
                "statistics count {} attachments, the data holds {}",
                s.attachment_count,
                self.attachments.len()
            ));
        }
        if u64::from(s.metadata_count) != self.metadata.len() as u64 {
            bad.push(format!(
                "statistics count {} metadata records, the data holds {}",
                s.metadata_count,
                self.metadata.len()
            ));
        }
        if let Some((a, b)) = self.bounds
            && (s.message_start_time != a || s.message_end_time != b)
        {
            bad.push(format!(
                "statistics give messages {}..{} ns, the data holds {a}..{b}",
                s.message_start_time, s.message_end_time
            ));
        }
        for (c, n) in &self.counts {
            let listed = s.channel_message_counts.get(c).copied().unwrap_or(0);
            if listed != *n {
                let topic = self
                    .channels
                    .get(c)
                    .map(|c| c.topic.clone())
                    .unwrap_or_default();
                bad.push(format!("statistics count {listed} messages on channel {c} ({topic}), the data holds {n}"));
            }
        }
        for (c, n) in &s.channel_message_counts {
            if *n > 0 && !self.counts.contains_key(c) {
                bad.push(format!(
                    "statistics count {n} messages on channel {c}, the data holds none"
                ));
            }
        }
        for b in bad {
            self.report.problem(at, None, b);
        }
    }

    fn chunk_index(&mut self, at: u64, ci: &mcap::records::ChunkIndex) {
        let Some(chunk) = self.chunks.get(&ci.chunk_start_offset) else {
            self.report.problem(
                at,
                None,
                format!(
                    "chunk index points at byte {}, where no chunk starts",
                    ci.chunk_start_offset
                ),
            );
            return;
        };
        let mut bad = Vec::new();
        if ci.chunk_length != chunk.length {
            bad.push(format!(
                "chunk length {}, the chunk is {}",
                ci.chunk_length, chunk.length
            ));
        }
        if (ci.message_start_time, ci.message_end_time) != (chunk.start, chunk.end) {
            bad.push(format!(
                "times {}..{}, the chunk says {}..{}",
                ci.message_start_time, ci.message_end_time, chunk.start, chunk.end
            ));
        }
        if ci.compression != chunk.compression
            || ci.compressed_size != chunk.compressed
            || ci.uncompressed_size != chunk.uncompressed
        {
            bad.push(format!(
                "compression {:?} {}/{} bytes, the chunk has {:?} {}/{}",
                ci.compression,
                ci.compressed_size,
                ci.uncompressed_size,
                chunk.compression,
                chunk.compressed,
                chunk.uncompressed
            ));
        }
        if ci.message_index_offsets != chunk.indexes {
            bad.push(format!(
                "message index offsets {:?}, the chunk is followed by {:?}",
                ci.message_index_offsets, chunk.indexes
            ));
        }
        let index_len = chunk.indexes_end - (ci.chunk_start_offset + chunk.length);
        if ci.message_index_length != index_len {
            bad.push(format!(
                "message index length {}, the indexes take {index_len}",
                ci.message_index_length
            ));
        }
        for b in bad {
            self.report.problem(
                at,
                None,
                format!(
                    "chunk index of the chunk at byte {}: {b}",
                    ci.chunk_start_offset
                ),
            );
        }
    }
}

/// Checks a `ros2msg` schema text: every field line parses, every type it names is a ROS
/// primitive or defined in the text (`MSG: pkg/Type` sections).
pub fn check_ros2msg(name: &str, text: &str) -> std::result::Result<(), String> {
    let separator = "=".repeat(80);
    let mut sections: Vec<(String, Vec<&str>)> = vec![(registry::short_name(name), Vec::new())];
    for line in text.lines() {
        if line.trim() == separator {
            sections.push((String::new(), Vec::new()));
            continue;
        }
        if let Some(last) = sections.last_mut() {
            if last.0.is_empty() {
                match line.trim().strip_prefix("MSG: ") {
                    Some(t) => last.0 = registry::short_name(t.trim()),
                    None if line.trim().is_empty() => {}
                    None => {
                        return Err(format!(
                            "section after a separator has no `MSG:` line: {line:?}"
                        ));
                    }
                }
                continue;
            }
            last.1.push(line);
        }
    }
    let defined: Vec<String> = sections.iter().map(|(n, _)| n.clone()).collect();
    for (section, lines) in &sections {
        let package = section.split('/').next().unwrap_or("");
        for (i, line) in lines.iter().enumerate() {
            let content = line.split('#').next().unwrap_or("").trim();
            if content.is_empty() {
                continue;
            }
            let mut parts = content.split_whitespace();
            let (Some(ty), Some(field)) = (parts.next(), parts.next()) else {
                return Err(format!(
                    "{section}, line {}: {content:?} is not `TYPE NAME`",
                    i + 1
                ));
            };
            let field = field.split('=').next().unwrap_or("");
            if field.is_empty()
                || !field
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_')
                || field.as_bytes()[0].is_ascii_digit()
            {
                return Err(format!(
                    "{section}, line {}: bad field name {field:?}",
                    i + 1
                ));
            }
            let base = ty.split('[').next().unwrap_or("");
            let base = base.split("<=").next().unwrap_or("");
            if PRIMITIVES.contains(&base) {
                continue;
            }
            let full = if base.contains('/') {
                registry::short_name(base)
            } else if base == "Header" {
                "std_msgs/Header".to_string()
            } else {
                format!("{package}/{base}")
            };
            if !defined.contains(&full) {
                return Err(format!(
                    "{section}, line {}: type {base} is neither a primitive nor defined in the schema",
                    i + 1
                ));
            }
        }
    }
    Ok(())
}

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring", "time", "duration",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_flexrec_schema_parses() {
        for (name, _) in registry::DEFINITIONS {
            let text = registry::schema_text(name).expect("schema");
            check_ros2msg(name, &text).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn a_schema_naming_an_undefined_type_is_refused() {
        let err = check_ros2msg("pkg/msg/A", "pkg/B b\n").expect_err("undefined");
        assert!(err.contains("pkg/B"), "{err}");
        assert!(check_ros2msg("pkg/msg/A", "float64 x\nuint8[] data\nstring<=5 s\n").is_ok());
    }
}
