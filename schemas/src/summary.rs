//! What `flexrec info` reports about a file, computed in one front-to-back pass.

use crate::Result;
use crate::mcap_io::{FileEvent, McapReader};
use serde::Serialize;
use std::collections::BTreeMap;

/// Per-topic statistics.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TopicSummary {
    /// Topic name.
    pub topic: String,
    /// Message type, e.g. `sensor_msgs/msg/Image`.
    pub type_name: String,
    /// Message encoding, `cdr` for flexrec files.
    pub message_encoding: String,
    /// Messages on the topic.
    pub message_count: u64,
    /// The rate the stream runs at: one over the median interval between consecutive log
    /// times, Hz (pauses between sequences do not lower it); 0 below two messages.
    pub rate_hz: f64,
    /// Messages per second over the topic's span: `(count - 1) / (last - first)`, Hz; 0 below
    /// two messages.
    pub mean_rate_hz: f64,
    /// Sequence numbers missing between consecutive messages.
    pub sequence_gaps: u64,
    /// Payload bytes (encoded CDR).
    pub bytes: u64,
    /// First log time, ns.
    pub first_log_time_ns: Option<u64>,
    /// Last log time, ns.
    pub last_log_time_ns: Option<u64>,
    #[serde(skip)]
    last_sequence: Option<u32>,
    #[serde(skip)]
    log_times_ns: Vec<u64>,
}

/// An attachment's description.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct AttachmentSummary {
    /// File name.
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// Everything `flexrec info` shows.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FileSummary {
    /// The file.
    pub path: String,
    /// Size in bytes.
    pub file_bytes: u64,
    /// MCAP profile.
    pub profile: String,
    /// Writing library.
    pub library: String,
    /// Earliest log time, ns since the Unix epoch.
    pub start_ns: Option<u64>,
    /// Latest log time, ns since the Unix epoch.
    pub end_ns: Option<u64>,
    /// Messages in the file.
    pub message_count: u64,
    /// Whether the data section was closed and a summary followed.
    pub finalized: bool,
    /// Topics in order of registration.
    pub topics: Vec<TopicSummary>,
    /// Metadata records, by name (a repeated name keeps the last).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Attachments.
    pub attachments: Vec<AttachmentSummary>,
}

impl FileSummary {
    /// Duration between the first and last log time, seconds.
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(s), Some(e)) => (e.saturating_sub(s)) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// The topic named `topic`.
    pub fn topic(&self, topic: &str) -> Option<&TopicSummary> {
        self.topics.iter().find(|t| t.topic == topic)
    }

    /// Reads `reader`'s file once; `progress` gets the bytes consumed so far.
    pub fn read(reader: &McapReader, mut progress: impl FnMut(u64)) -> Result<Self> {
        let mut summary = FileSummary {
            path: reader.path().display().to_string(),
            file_bytes: reader.len(),
            ..Default::default()
        };
        let mut index: BTreeMap<u16, usize> = BTreeMap::new();
        let mut events = reader.events()?;
        let mut last_report = 0u64;
        while let Some(event) = events.next() {
            match event? {
                FileEvent::Header { profile, library } => {
                    summary.profile = profile;
                    summary.library = library;
                }
                FileEvent::Channel(c) => {
                    index.insert(c.id, summary.topics.len());
                    summary.topics.push(TopicSummary {
                        topic: c.topic.clone(),
                        type_name: c.type_name().to_string(),
                        message_encoding: c.message_encoding.clone(),
                        ..Default::default()
                    });
                }
                FileEvent::Message(m) => {
                    summary.message_count += 1;
                    summary.start_ns = Some(
                        summary
                            .start_ns
                            .map_or(m.log_time_ns, |s| s.min(m.log_time_ns)),
                    );
                    summary.end_ns = Some(
                        summary
                            .end_ns
                            .map_or(m.log_time_ns, |e| e.max(m.log_time_ns)),
                    );
                    let t = &mut summary.topics[index[&m.channel.id]];
                    t.message_count += 1;
                    t.bytes += m.data.len() as u64;
                    t.first_log_time_ns = Some(
                        t.first_log_time_ns
                            .map_or(m.log_time_ns, |f| f.min(m.log_time_ns)),
                    );
                    t.last_log_time_ns = Some(
                        t.last_log_time_ns
                            .map_or(m.log_time_ns, |l| l.max(m.log_time_ns)),
                    );
                    if let Some(prev) = t.last_sequence {
                        let step = m.sequence.wrapping_sub(prev);
                        // A step beyond half the range is a reordering, not a gap.
                        if step > 1 && step < u32::MAX / 2 {
                            t.sequence_gaps += u64::from(step - 1);
                        }
                    }
                    t.last_sequence = Some(m.sequence);
                    t.log_times_ns.push(m.log_time_ns);
                }
                FileEvent::Metadata { name, values } => {
                    summary.metadata.insert(name, values);
                }
                FileEvent::Attachment(a) => summary.attachments.push(AttachmentSummary {
                    name: a.name,
                    media_type: a.media_type,
                    bytes: a.data.len() as u64,
                }),
                FileEvent::DataEnd => summary.finalized = true,
            }
            let consumed = events.bytes_read();
            if consumed - last_report > (4 << 20) {
                progress(consumed);
                last_report = consumed;
            }
        }
        progress(events.bytes_read());
        for t in &mut summary.topics {
            if let (Some(first), Some(last)) = (t.first_log_time_ns, t.last_log_time_ns)
                && t.message_count > 1
                && last > first
            {
                t.mean_rate_hz = (t.message_count - 1) as f64 / ((last - first) as f64 * 1e-9);
            }
            let mut times = std::mem::take(&mut t.log_times_ns);
            times.sort_unstable();
            let mut intervals: Vec<u64> = times.windows(2).map(|w| w[1] - w[0]).collect();
            if !intervals.is_empty() {
                let mid = intervals.len() / 2;
                let (_, median, _) = intervals.select_nth_unstable(mid);
                if *median > 0 {
                    t.rate_hz = 1e9 / *median as f64;
                }
            }
        }
        Ok(summary)
    }
}
