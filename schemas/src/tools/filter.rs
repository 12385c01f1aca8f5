//! `filter`: the messages of some topics and a log-time window into a new file, with every
//! metadata record and attachment of the input.

use super::{FILTER_METADATA, Output, OutputOptions, Selection, overview, same_file};
use crate::mcap_io::{FileEvent, McapReader};
use crate::{Error, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Options of [`filter`].
#[derive(Debug, Clone, Default)]
pub struct FilterOptions {
    selection: Selection,
    output: OutputOptions,
}

impl FilterOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Which messages to keep. Default: every message ([`Selection::new`]).
    pub fn selection(mut self, selection: Selection) -> Self {
        self.selection = selection;
        self
    }
    /// How the output is written. Default: [`OutputOptions::new`] (zstd, 4 MiB chunks).
    pub fn output(mut self, output: OutputOptions) -> Self {
        self.output = output;
        self
    }
}

/// What [`filter`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FilterReport {
    /// Messages read from the input.
    pub messages_read: u64,
    /// Messages written to the output.
    pub messages_written: u64,
    /// Channels of the input whose topic was kept (and written).
    pub channels_kept: u64,
    /// Channels of the input whose topic was dropped.
    pub channels_dropped: u64,
    /// Metadata records copied (the added `flexrec.filter` record not counted).
    pub metadata: u64,
    /// Attachments copied.
    pub attachments: u64,
}

/// Copies the messages of `input` that `options`' selection keeps into a new file at `output`,
/// in file order, with their sequence numbers, log and publish times; the schemas and channels
/// of the kept topics only; every metadata record and attachment; and a `flexrec.filter`
/// metadata record saying what was kept (source file, topic patterns, window, counts).
/// `progress` gets the input bytes read so far. A damaged input is an error naming the file
/// (no output is left behind); so is a window outside the file's messages.
pub fn filter(
    input: &Path,
    output: &Path,
    options: &FilterOptions,
    progress: &mut dyn FnMut(u64),
) -> Result<FilterReport> {
    if same_file(input, output) {
        return Err(Error::OutputIsInput {
            path: input.to_path_buf(),
        });
    }
    let reader = McapReader::open(input)?;
    let selection = &options.selection;
    let (start_ns, end_ns) = selection.window_ns();
    if start_ns.is_some() || end_ns.is_some() {
        selection.check_window(input, &overview(input)?)?;
    }
    let mut events = reader.events()?;
    let mut out: Option<Output> = None;
    let mut ids: HashMap<u16, u16> = HashMap::new();
    let mut report = FilterReport::default();
    let mut last_progress = 0u64;
    while let Some(event) = events.next() {
        let event = event?;
        if out.is_none() {
            let profile = match &event {
                FileEvent::Header { profile, .. } => profile.clone(),
                _ => String::new(),
            };
            out = Some(Output::create(output, &profile, &options.output)?);
        }
        let out = out.as_mut().expect("created above");
        match event {
            FileEvent::Header { .. } | FileEvent::DataEnd => {}
            FileEvent::Channel(c) => {
                if selection.accepts_topic(&c.topic) {
                    ids.insert(c.id, out.add_channel(&c)?);
                    report.channels_kept += 1;
                } else {
                    report.channels_dropped += 1;
                }
            }
            FileEvent::Message(m) => {
                report.messages_read += 1;
                if let Some(&id) = ids.get(&m.channel.id)
                    && selection.accepts(&m.channel, m.log_time_ns)
                {
                    out.message(id, m.sequence, m.log_time_ns, m.publish_time_ns, &m.data)?;
                    report.messages_written += 1;
                }
                if events.bytes_read() - last_progress > (4 << 20) {
                    last_progress = events.bytes_read();
                    progress(last_progress);
                }
            }
            FileEvent::Metadata { name, values } => {
                out.metadata(&name, &values)?;
                report.metadata += 1;
            }
            FileEvent::Attachment(a) => {
                out.attach(&a)?;
                report.attachments += 1;
            }
        }
    }
    progress(events.bytes_read());
    let mut out = match out {
        Some(out) => out,
        None => Output::create(output, "", &options.output)?,
    };
    out.metadata(FILTER_METADATA, &record(input, selection, &report))?;
    out.finish()?;
    tracing::debug!(
        "{}: kept {} of {} messages, {} of {} channels",
        input.display(),
        report.messages_written,
        report.messages_read,
        report.channels_kept,
        report.channels_kept + report.channels_dropped
    );
    Ok(report)
}

/// The `flexrec.filter` record: what was kept, from which file.
fn record(input: &Path, selection: &Selection, report: &FilterReport) -> BTreeMap<String, String> {
    let (start, end) = selection.window_ns();
    let opt = |v: Option<u64>| v.map(|v| v.to_string()).unwrap_or_default();
    let topics = selection.topic_selection();
    BTreeMap::from([
        (
            "source".to_string(),
            input
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| input.display().to_string()),
        ),
        (
            "topics".into(),
            topics.include_pattern().unwrap_or_default().to_string(),
        ),
        (
            "exclude".into(),
            topics.exclude_pattern().unwrap_or_default().to_string(),
        ),
        ("start_ns".into(), opt(start)),
        ("end_ns".into(), opt(end)),
        ("latched_kept".into(), selection.keeps_latched().to_string()),
        ("messages_read".into(), report.messages_read.to_string()),
        (
            "messages_written".into(),
            report.messages_written.to_string(),
        ),
        (
            "software_version".into(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
    ])
}
