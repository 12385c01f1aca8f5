//! `merge`: several recordings of one session (e.g. from several hosts, or pieces cut by
//! `filter`) into one file, messages in log-time order.
//!
//! - **Channels**: one output channel per (topic, schema, message encoding); channel metadata
//!   (QoS) of the first input that has the channel.
//! - **Duplicates**: a message of a later input with the same topic, sequence number, log time
//!   and payload (length and 64-bit SipHash) as one of an earlier input is dropped and counted;
//!   so are metadata records (same name, same values) and attachments (same name, media type and
//!   bytes) already present.
//! - **Conflicts**: the same topic and sequence number with another log time or payload, a
//!   same-name attachment or metadata record with other content, one topic with two schemas or
//!   message encodings. By default the merge fails on the first one (naming the topic, sequence,
//!   record and files) and leaves no output; with [`MergeOptions::force`] the first input's
//!   version is kept (for a message: the earlier in log-time order), the other one dropped,
//!   and every conflict is reported.
//! - **Provenance**: the inputs' `flexrec.filter` and `flexrec.merge` records describe how each
//!   input was made, so they never conflict: they are folded into the output's one
//!   `flexrec.merge` record (`source.<k>` the input's file name, `source.<k>.<record>.<key>`
//!   their values), which also counts what was merged and dropped.
//!
//! Each input needs its summary section (chunk indexes: messages are read in log-time order
//! through them); an unfinished recording is refused, naming the file.

use super::{
    FILTER_METADATA, MERGE_METADATA, Output, OutputOptions, open, read_record, read_summary,
    same_file,
};
use crate::mcap_io::{Attachment, ChannelInfo, McapReader, SchemaInfo};
use crate::{Error, Result};
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::fs::File;
use std::hash::{Hash, Hasher};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Options of [`merge`].
#[derive(Debug, Clone, Default)]
pub struct MergeOptions {
    force: bool,
    output: OutputOptions,
}

impl MergeOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// On a conflict, keep the first input's version and carry on (every conflict is listed in
    /// the report) instead of failing. Default: false.
    pub fn force(mut self, on: bool) -> Self {
        self.force = on;
        self
    }
    /// How the output is written. Default: [`OutputOptions::new`] (zstd, 4 MiB chunks).
    pub fn output(mut self, output: OutputOptions) -> Self {
        self.output = output;
        self
    }
}

/// Progress of a merge: chunk bytes read of all inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MergeProgress {
    /// Compressed chunk bytes read so far.
    pub bytes_read: u64,
    /// Compressed chunk bytes of every input.
    pub bytes_total: u64,
    /// Messages written so far.
    pub messages_written: u64,
}

/// What [`merge`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MergeReport {
    /// Messages read from all inputs.
    pub messages_read: u64,
    /// Messages written.
    pub messages_written: u64,
    /// Messages dropped as exact duplicates of an earlier input's.
    pub duplicates: u64,
    /// Messages dropped because they conflicted (only with `force`).
    pub conflicting_dropped: u64,
    /// Output channels.
    pub channels: u64,
    /// Metadata records written (the added `flexrec.merge` record not counted).
    pub metadata: u64,
    /// Metadata records dropped as duplicates.
    pub metadata_duplicates: u64,
    /// Attachments written.
    pub attachments: u64,
    /// Attachments dropped as duplicates.
    pub attachment_duplicates: u64,
    /// Every conflict, described (only with `force`; without, the first fails the merge).
    pub conflicts: Vec<String>,
}

/// Merges `inputs` into a new file at `output`; see the [module documentation](self).
pub fn merge(
    inputs: &[PathBuf],
    output: &Path,
    options: &MergeOptions,
    progress: &mut dyn FnMut(MergeProgress),
) -> Result<MergeReport> {
    if inputs.is_empty() {
        return Err(Error::Summary {
            path: output.to_path_buf(),
            reason: "nothing to merge: no input files".into(),
        });
    }
    if let Some(input) = inputs.iter().find(|i| same_file(i, output)) {
        return Err(Error::OutputIsInput {
            path: input.clone(),
        });
    }
    let mut sources = Vec::with_capacity(inputs.len());
    for path in inputs {
        sources.push(Source::open(path)?);
    }
    let mut report = MergeReport::default();
    let mut conflicts = Conflicts {
        force: options.force,
        list: Vec::new(),
    };
    let names: Vec<String> = sources.iter().map(|s| s.name.clone()).collect();

    // Channels: one per (topic, schema, encoding); a topic with two is a conflict.
    let mut channel_keys: Vec<(Arc<ChannelInfo>, usize)> = Vec::new(); // (first channel, source)
    let mut channel_map: HashMap<(usize, u16), Option<usize>> = HashMap::new();
    for (k, source) in sources.iter().enumerate() {
        for channel in &source.channels {
            let same = channel_keys
                .iter()
                .position(|(c, _)| same_channel(c, channel));
            let slot = match same {
                Some(i) => Some(i),
                None => match channel_keys.iter().find(|(c, _)| c.topic == channel.topic) {
                    Some((other, j)) => {
                        conflicts.add(format!(
                            "topic {} is {} in {} but {} in {}",
                            channel.topic,
                            describe_channel(other),
                            names[*j],
                            describe_channel(channel),
                            names[k]
                        ))?;
                        None
                    }
                    None => {
                        channel_keys.push((channel.clone(), k));
                        Some(channel_keys.len() - 1)
                    }
                },
            };
            channel_map.insert((k, channel.id), slot);
        }
    }

    // Metadata: duplicates dropped, provenance folded into the merge record.
    let mut merge_record = BTreeMap::new();
    let mut metadata: Vec<(String, BTreeMap<String, String>, usize)> = Vec::new();
    for (k, source) in sources.iter().enumerate() {
        merge_record.insert(format!("source.{k}"), source.name.clone());
        for (name, values) in &source.metadata {
            if name == FILTER_METADATA || name == MERGE_METADATA {
                for (key, value) in values {
                    merge_record.insert(format!("source.{k}.{name}.{key}"), value.clone());
                }
                continue;
            }
            let earlier: Vec<&(String, BTreeMap<String, String>, usize)> = metadata
                .iter()
                .filter(|(n, _, j)| n == name && *j != k)
                .collect();
            if earlier.iter().any(|(_, v, _)| v == values) {
                report.metadata_duplicates += 1;
            } else if let Some((_, v, j)) = earlier.first() {
                conflicts.add(format!(
                    "metadata {name} differs between {} and {} (keys {})",
                    names[*j],
                    names[k],
                    differing_keys(v, values)
                ))?;
            } else {
                metadata.push((name.clone(), values.clone(), k));
            }
        }
    }

    // Attachments: by name.
    let mut attachments: Vec<(Attachment, usize)> = Vec::new();
    for (k, source) in sources.iter_mut().enumerate() {
        for index in std::mem::take(&mut source.attachment_offsets) {
            let a = source.attachment(index)?;
            match attachments.iter().find(|(b, _)| b.name == a.name) {
                Some((b, _)) if b.media_type == a.media_type && b.data == a.data => {
                    report.attachment_duplicates += 1;
                }
                Some((b, j)) => {
                    conflicts.add(format!(
                        "attachment {} differs between {} ({}, {} bytes) and {} ({}, {} bytes)",
                        a.name,
                        names[*j],
                        b.media_type,
                        b.data.len(),
                        names[k],
                        a.media_type,
                        a.data.len()
                    ))?;
                }
                None => attachments.push((a, k)),
            }
        }
    }

    let profile = sources[0].profile.clone();
    let mut out = Output::create(output, &profile, &options.output)?;
    let mut out_ids = Vec::with_capacity(channel_keys.len());
    for (channel, _) in &channel_keys {
        out_ids.push(out.add_channel(channel)?);
    }
    report.channels = out_ids.len() as u64;
    for (name, values, _) in &metadata {
        out.metadata(name, values)?;
    }
    report.metadata = metadata.len() as u64;
    for (a, _) in &attachments {
        out.attach(a)?;
    }
    report.attachments = attachments.len() as u64;
    drop(attachments);

    // Messages: a k-way merge of the inputs' log-time-ordered streams.
    let bytes_total: u64 = sources.iter().map(|s| s.chunk_bytes).sum();
    let mut streams = Vec::with_capacity(sources.len());
    for source in &sources {
        streams.push(source.messages()?);
    }
    let mut heap = BinaryHeap::new();
    let mut heads: Vec<Option<Message>> = Vec::with_capacity(streams.len());
    for (k, stream) in streams.iter_mut().enumerate() {
        let head = stream.next().transpose()?;
        if let Some(m) = &head {
            heap.push(std::cmp::Reverse((m.log_time_ns, k)));
        }
        heads.push(head);
    }
    let mut seen: HashMap<(usize, u32), Vec<Seen>> = HashMap::new();
    let mut last_progress = 0u64;
    while let Some(std::cmp::Reverse((_, k))) = heap.pop() {
        let m = heads[k].take().expect("a queued input has a head");
        if let Some(next) = streams[k].next().transpose()? {
            heap.push(std::cmp::Reverse((next.log_time_ns, k)));
            heads[k] = Some(next);
        }
        report.messages_read += 1;
        let Some(&slot) = channel_map.get(&(k, m.channel_id)) else {
            return Err(Error::Summary {
                path: sources[k].path.clone(),
                reason: format!(
                    "message {} names channel {}, which the summary does not declare",
                    m.sequence, m.channel_id
                ),
            });
        };
        let Some(slot) = slot else {
            report.conflicting_dropped += 1;
            continue;
        };
        let this = Seen {
            source: k,
            log_time_ns: m.log_time_ns,
            len: m.data.len(),
            hash: payload_hash(&m.data),
        };
        let entries = seen.entry((slot, m.sequence)).or_default();
        let others: Vec<&Seen> = entries.iter().filter(|s| s.source != k).collect();
        if others.iter().any(|s| s.same_message(&this)) {
            report.duplicates += 1;
            continue;
        }
        if let Some(first) = others.first() {
            conflicts.add(format!(
                "topic {} sequence {}: {} has log time {} ns and {} payload bytes, {} has log time {} ns and {} payload bytes",
                channel_keys[slot].0.topic,
                m.sequence,
                names[first.source],
                first.log_time_ns,
                first.len,
                names[k],
                m.log_time_ns,
                m.data.len()
            ))?;
            report.conflicting_dropped += 1;
            continue;
        }
        entries.push(this);
        out.message(
            out_ids[slot],
            m.sequence,
            m.log_time_ns,
            m.publish_time_ns,
            &m.data,
        )?;
        report.messages_written += 1;
        let bytes_read: u64 = streams.iter().map(|s| s.bytes_read).sum();
        if bytes_read - last_progress > (4 << 20) {
            last_progress = bytes_read;
            progress(MergeProgress {
                bytes_read,
                bytes_total,
                messages_written: report.messages_written,
            });
        }
    }
    for (source, stream) in sources.iter().zip(&streams) {
        if let Some(expected) = source.message_count
            && stream.yielded != expected
        {
            return Err(Error::Summary {
                path: source.path.clone(),
                reason: format!(
                    "its statistics count {expected} messages but its chunk indexes lead to {}: messages outside indexed chunks cannot be merged in log-time order",
                    stream.yielded
                ),
            });
        }
    }
    progress(MergeProgress {
        bytes_read: bytes_total,
        bytes_total,
        messages_written: report.messages_written,
    });
    report.conflicts = conflicts.list;
    for (key, value) in [
        ("messages_read", report.messages_read.to_string()),
        ("messages_written", report.messages_written.to_string()),
        ("duplicates_dropped", report.duplicates.to_string()),
        (
            "conflicting_dropped",
            report.conflicting_dropped.to_string(),
        ),
        (
            "metadata_duplicates",
            report.metadata_duplicates.to_string(),
        ),
        (
            "attachment_duplicates",
            report.attachment_duplicates.to_string(),
        ),
        ("conflicts", report.conflicts.len().to_string()),
        ("forced", options.force.to_string()),
        ("software_version", env!("CARGO_PKG_VERSION").to_string()),
    ] {
        merge_record.insert(key.to_string(), value);
    }
    out.metadata(MERGE_METADATA, &merge_record)?;
    out.finish()?;
    for c in &report.conflicts {
        tracing::warn!("merge conflict (kept the first): {c}");
    }
    Ok(report)
}

struct Conflicts {
    force: bool,
    list: Vec<String>,
}

impl Conflicts {
    /// Records a conflict; without `force` the merge ends here.
    fn add(&mut self, what: String) -> Result<()> {
        if !self.force {
            return Err(Error::MergeConflict {
                count: 1,
                first: what,
            });
        }
        self.list.push(what);
        Ok(())
    }
}

/// A message already written: enough to recognise its duplicate.
struct Seen {
    source: usize,
    log_time_ns: u64,
    len: usize,
    hash: u64,
}

impl Seen {
    fn same_message(&self, other: &Seen) -> bool {
        self.log_time_ns == other.log_time_ns && self.len == other.len && self.hash == other.hash
    }
}

fn payload_hash(data: &[u8]) -> u64 {
    let mut h = std::hash::DefaultHasher::new();
    data.hash(&mut h);
    h.finish()
}

fn same_schema(a: &Option<Arc<SchemaInfo>>, b: &Option<Arc<SchemaInfo>>) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(a), Some(b)) => a.name == b.name && a.encoding == b.encoding && a.data == b.data,
        _ => false,
    }
}

fn same_channel(a: &ChannelInfo, b: &ChannelInfo) -> bool {
    a.topic == b.topic
        && a.message_encoding == b.message_encoding
        && same_schema(&a.schema, &b.schema)
}

fn describe_channel(c: &ChannelInfo) -> String {
    match &c.schema {
        Some(s) => format!(
            "{} ({} schema of {} bytes, {} messages)",
            s.name,
            s.encoding,
            s.data.len(),
            c.message_encoding
        ),
        None => format!("schemaless ({} messages)", c.message_encoding),
    }
}

fn differing_keys(a: &BTreeMap<String, String>, b: &BTreeMap<String, String>) -> String {
    let mut keys: Vec<&str> = a
        .keys()
        .chain(b.keys())
        .filter(|k| a.get(*k) != b.get(*k))
        .map(String::as_str)
        .collect();
    keys.sort_unstable();
    keys.dedup();
    let more = keys.len().saturating_sub(5);
    let mut text = keys.into_iter().take(5).collect::<Vec<_>>().join(", ");
    if more > 0 {
        text.push_str(&format!(" and {more} more"));
    }
    text
}

/// One input: its summary, metadata and attachment offsets, read before any message.
struct Source {
    path: PathBuf,
    name: String,
    profile: String,
    summary: mcap::Summary,
    channels: Vec<Arc<ChannelInfo>>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    attachment_offsets: Vec<u64>,
    message_count: Option<u64>,
    chunk_bytes: u64,
    file: File,
}

impl Source {
    fn open(path: &Path) -> Result<Self> {
        let reader = McapReader::open(path)?;
        let profile = match reader.events()?.next() {
            Some(Ok(crate::mcap_io::FileEvent::Header { profile, .. })) => profile,
            Some(Err(e)) => return Err(e),
            _ => String::new(),
        };
        let mut file = open(path)?;
        let summary = read_summary(path, &mut file)?.ok_or_else(|| Error::Summary {
            path: path.to_path_buf(),
            reason: "no summary section (an unfinished or truncated recording): merging reads messages in log-time order through the chunk indexes; `flexrec recover` writes a finalized copy".into(),
        })?;
        let mut schemas = HashMap::new();
        for (id, s) in &summary.schemas {
            schemas.insert(
                *id,
                Arc::new(SchemaInfo {
                    id: *id,
                    name: s.name.clone(),
                    encoding: s.encoding.clone(),
                    data: s.data.to_vec(),
                }),
            );
        }
        let mut channels: Vec<Arc<ChannelInfo>> = summary
            .channels
            .values()
            .map(|c| {
                Arc::new(ChannelInfo {
                    id: c.id,
                    topic: c.topic.clone(),
                    message_encoding: c.message_encoding.clone(),
                    schema: c.schema.as_ref().and_then(|s| schemas.get(&s.id).cloned()),
                    metadata: c.metadata.clone(),
                })
            })
            .collect();
        channels.sort_by_key(|c| c.id);
        let mut metadata = Vec::new();
        let mut indexes = summary.metadata_indexes.clone();
        indexes.sort_by_key(|i| i.offset);
        for index in &indexes {
            match read_record(path, &mut file, index.offset)? {
                mcap::records::Record::Metadata(m) => metadata.push((m.name, m.metadata)),
                other => {
                    return Err(Error::Summary {
                        path: path.to_path_buf(),
                        reason: format!(
                            "the metadata index {} points to a record of opcode {:#04x}",
                            index.name,
                            other.opcode()
                        ),
                    });
                }
            }
        }
        let mut attachment_offsets: Vec<u64> = summary
            .attachment_indexes
            .iter()
            .map(|i| i.offset)
            .collect();
        attachment_offsets.sort_unstable();
        Ok(Self {
            path: path.to_path_buf(),
            name: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| path.display().to_string()),
            profile,
            message_count: summary.stats.as_ref().map(|s| s.message_count),
            chunk_bytes: summary
                .chunk_indexes
                .iter()
                .map(|c| c.compressed_size)
                .sum(),
            channels,
            metadata,
            attachment_offsets,
            summary,
            file,
        })
    }

    fn attachment(&mut self, offset: u64) -> Result<Attachment> {
        match read_record(&self.path, &mut self.file, offset)? {
            mcap::records::Record::Attachment { header, data, .. } => Ok(Attachment {
                name: header.name,
                media_type: header.media_type,
                log_time_ns: header.log_time,
                create_time_ns: header.create_time,
                data: data.into_owned(),
            }),
            other => Err(Error::Summary {
                path: self.path.clone(),
                reason: format!(
                    "an attachment index points to a record of opcode {:#04x}",
                    other.opcode()
                ),
            }),
        }
    }

    fn messages(&self) -> Result<Messages> {
        let reader = mcap::sans_io::indexed_reader::IndexedReader::new_with_options(
            &self.summary,
            mcap::sans_io::indexed_reader::IndexedReaderOptions::new()
                .with_order(mcap::sans_io::indexed_reader::ReadOrder::LogTime),
        )
        .map_err(|e| Error::Summary {
            path: self.path.clone(),
            reason: format!("cannot read its chunk indexes: {e}"),
        })?;
        Ok(Messages {
            path: self.path.clone(),
            file: open(&self.path)?,
            reader,
            buffer: Vec::new(),
            bytes_read: 0,
            yielded: 0,
        })
    }
}

/// A message of an input, owned.
struct Message {
    channel_id: u16,
    sequence: u32,
    log_time_ns: u64,
    publish_time_ns: u64,
    data: Vec<u8>,
}

/// The messages of one input in log-time order, through its chunk indexes.
struct Messages {
    path: PathBuf,
    file: File,
    reader: mcap::sans_io::indexed_reader::IndexedReader,
    buffer: Vec<u8>,
    bytes_read: u64,
    yielded: u64,
}

impl Messages {
    fn bad(&self, reason: String) -> Error {
        Error::Summary {
            path: self.path.clone(),
            reason: format!(
                "reading messages in log-time order (after {} messages): {reason}",
                self.yielded
            ),
        }
    }

    fn next(&mut self) -> Option<Result<Message>> {
        use mcap::sans_io::indexed_reader::IndexedReadEvent;
        loop {
            let (offset, length) = match self.reader.next_event()? {
                Err(e) => return Some(Err(self.bad(e.to_string()))),
                Ok(IndexedReadEvent::Message { header, data }) => {
                    self.yielded += 1;
                    return Some(Ok(Message {
                        channel_id: header.channel_id,
                        sequence: header.sequence,
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        data: data.to_vec(),
                    }));
                }
                Ok(IndexedReadEvent::ReadChunkRequest { offset, length }) => (offset, length),
            };
            self.buffer.resize(length, 0);
            if let Err(e) = self
                .file
                .seek(SeekFrom::Start(offset))
                .and_then(|_| self.file.read_exact(&mut self.buffer))
            {
                return Some(Err(self.bad(format!(
                    "cannot read the chunk at byte {offset} ({length} bytes): {e}"
                ))));
            }
            self.bytes_read += length as u64;
            if let Err(e) = self.reader.insert_chunk_record_data(offset, &self.buffer) {
                return Some(Err(self.bad(format!("the chunk at byte {offset}: {e}"))));
            }
        }
    }
}
