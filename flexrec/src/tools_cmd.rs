//! `flexrec filter`, `flexrec cat` and `flexrec merge`: the toolbelt over recordings, and the
//! message selection (`--topics`, `--exclude`, `--start`, `--end`) `replay` shares.

use anyhow::{Context, bail};
use flexrec_schemas::mcap_io::Compression;
use flexrec_schemas::tools::cat::{self, CatLine, CatOptions};
use flexrec_schemas::tools::filter::{self, FilterOptions};
use flexrec_schemas::tools::merge::{self, MergeOptions};
use flexrec_schemas::tools::{FileOverview, OutputOptions, Selection, TopicSelection, overview};
use flexrec_sync::{FrameRate, Timecode};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Which messages of a recording to use: topics and a log-time window.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SelectArgs {
    /// Only topics matching this regular expression, matched anywhere in the name (anchor with
    /// `^...$`), e.g. `^/robot/` [default: every topic].
    #[arg(long, value_name = "RE")]
    pub topics: Option<String>,
    /// No topic matching this regular expression (applied after --topics) [default: none].
    #[arg(long, value_name = "RE")]
    pub exclude: Option<String>,
    /// Only messages from this log time on: an LTC timecode `HH:MM:SS:FF` of the session's day
    /// (at the file's `ltc_fps`, 30 when it does not say) or seconds after the file's first
    /// message, e.g. `1.5` [default: from the first message].
    #[arg(long, value_name = "TC|s")]
    pub start: Option<String>,
    /// Only messages before this log time (same forms as --start) [default: to the last
    /// message].
    #[arg(long, value_name = "TC|s")]
    pub end: Option<String>,
    /// With --start, also drop the latched topics' (`/tf_static`) messages from before the
    /// window [default: they are kept, as a late-joining ROS 2 subscriber gets them].
    #[arg(long)]
    pub no_latched: bool,
}

impl SelectArgs {
    /// Whether every message is selected.
    pub fn is_all(&self) -> bool {
        self.topics.is_none()
            && self.exclude.is_none()
            && self.start.is_none()
            && self.end.is_none()
    }

    /// The selection these arguments make of `file` (a window is checked against its messages).
    pub fn selection(&self, file: &Path) -> anyhow::Result<Selection> {
        let mut topics = TopicSelection::all();
        if let Some(re) = &self.topics {
            topics = topics.include(re)?;
        }
        if let Some(re) = &self.exclude {
            topics = topics.exclude(re)?;
        }
        let mut selection = Selection::new()
            .topics(topics)
            .keep_latched(!self.no_latched);
        if self.start.is_some() || self.end.is_some() {
            let o = overview(file)?;
            let start_ns = o.start_ns.with_context(|| {
                format!(
                    "{}: the file has no messages to select a window of",
                    file.display()
                )
            })?;
            let rate = ltc_rate(&o);
            if let Some(text) = &self.start {
                selection = selection.start_ns(bound_ns("--start", text, start_ns, rate)?);
            }
            if let Some(text) = &self.end {
                selection = selection.end_ns(bound_ns("--end", text, start_ns, rate)?);
            }
            selection.check_window(file, &o)?;
        }
        Ok(selection)
    }
}

fn ltc_rate(o: &FileOverview) -> FrameRate {
    o.ltc_fps
        .as_deref()
        .and_then(|f| f.parse().ok())
        .unwrap_or(FrameRate::Fps30)
}

/// A window bound: an LTC timecode of the day of `first_ns` (the file's first log time; a
/// timecode more than 12 h before it is taken on the next day, for sessions over midnight) or
/// seconds after `first_ns`.
pub(crate) fn bound_ns(
    option: &str,
    text: &str,
    first_ns: u64,
    rate: FrameRate,
) -> anyhow::Result<u64> {
    const DAY: u64 = 86_400_000_000_000;
    if text.contains([':', ';']) {
        let tc = Timecode::parse(text, rate).with_context(|| {
            format!("{option} `{text}`: expected an LTC timecode HH:MM:SS:FF at {rate} fps or seconds from the file's start")
        })?;
        let day_start = first_ns - first_ns % DAY;
        let mut t = day_start + tc.to_ns_since_midnight() as u64;
        if t + DAY / 2 < first_ns {
            t += DAY;
        }
        return Ok(t);
    }
    let secs: f64 = text.trim().parse().ok().filter(|s: &f64| s.is_finite() && *s >= 0.0).with_context(|| {
        format!("{option} `{text}`: expected an LTC timecode HH:MM:SS:FF or seconds (>= 0) from the file's start")
    })?;
    Ok(first_ns + (secs * 1e9).round() as u64)
}

fn output_options(compression: Compression) -> OutputOptions {
    OutputOptions::new().compression(compression)
}

/// Arguments of `flexrec filter`.
#[derive(Debug, clap::Args)]
pub struct FilterArgs {
    /// The recording to read (never modified).
    pub input: PathBuf,
    /// The file to write.
    #[arg(short, long, value_name = "OUT.mcap")]
    pub out: PathBuf,
    #[command(flatten)]
    pub select: SelectArgs,
    /// Chunk compression of the output: none, lz4 or zstd (level 1).
    #[arg(long, default_value = "zstd", value_name = "KIND")]
    pub compression: Compression,
}

/// `flexrec filter`.
pub fn filter_cmd(args: FilterArgs) -> anyhow::Result<()> {
    let selection = args.select.selection(&args.input)?;
    let total = std::fs::metadata(&args.input)
        .with_context(|| format!("reading {}", args.input.display()))?
        .len();
    let bar = crate::progress::bytes_bar(total, "filter");
    let started = std::time::Instant::now();
    let report = filter::filter(
        &args.input,
        &args.out,
        &FilterOptions::new()
            .selection(selection)
            .output(output_options(args.compression)),
        &mut |done| bar.set_position(done),
    )
    .with_context(|| format!("filtering {}", args.input.display()))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    println!(
        "kept {} of {} messages ({} of {} channels), {} metadata records, {} attachments into {}",
        report.messages_written,
        report.messages_read,
        report.channels_kept,
        report.channels_kept + report.channels_dropped,
        report.metadata,
        report.attachments,
        args.out.display()
    );
    println!(
        "read {:.1} MiB in {secs:.2} s ({:.0} MiB/s)",
        total as f64 / (1 << 20) as f64,
        total as f64 / (1 << 20) as f64 / secs.max(1e-9)
    );
    Ok(())
}

/// Arguments of `flexrec merge`.
#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The recordings to merge (finalized files; never modified), e.g. one per host.
    #[arg(required = true, num_args = 1.., value_name = "FILE")]
    pub inputs: Vec<PathBuf>,
    /// The file to write.
    #[arg(short, long, value_name = "OUT.mcap")]
    pub out: PathBuf,
    /// On a conflict (same topic and sequence with another log time or payload, same-name
    /// attachment or metadata with other content, one topic with two schemas) keep the first
    /// input's version, drop the other and list every conflict [default: the first conflict
    /// fails the merge and no output is written].
    #[arg(long)]
    pub force: bool,
    /// Chunk compression of the output: none, lz4 or zstd (level 1).
    #[arg(long, default_value = "zstd", value_name = "KIND")]
    pub compression: Compression,
}

/// `flexrec merge`.
pub fn merge_cmd(args: MergeArgs) -> anyhow::Result<()> {
    let bar = crate::progress::bytes_bar(0, "merge");
    let started = std::time::Instant::now();
    let result = merge::merge(
        &args.inputs,
        &args.out,
        &MergeOptions::new()
            .force(args.force)
            .output(output_options(args.compression)),
        &mut |p| {
            bar.set_length(p.bytes_total);
            bar.set_position(p.bytes_read);
        },
    );
    bar.finish_and_clear();
    let report = match result {
        Err(e @ flexrec_schemas::Error::MergeConflict { .. }) => {
            bail!("{e}; nothing written (--force keeps the first input's version)")
        }
        other => other.context("merging")?,
    };
    let secs = started.elapsed().as_secs_f64();
    println!(
        "merged {} inputs into {}: {} messages written of {} read, {} duplicates dropped, {} channels, {} metadata records ({} duplicates), {} attachments ({} duplicates)",
        args.inputs.len(),
        args.out.display(),
        report.messages_written,
        report.messages_read,
        report.duplicates,
        report.channels,
        report.metadata,
        report.metadata_duplicates,
        report.attachments,
        report.attachment_duplicates
    );
    if !report.conflicts.is_empty() {
        println!(
            "{} conflicts, the first input's version kept ({} messages dropped):",
            report.conflicts.len(),
            report.conflicting_dropped
        );
        for c in &report.conflicts {
            println!("  {c}");
        }
    }
    println!("in {secs:.2} s");
    Ok(())
}

/// Arguments of `flexrec cat`.
#[derive(Debug, clap::Args)]
pub struct CatArgs {
    /// The recording to print.
    pub file: PathBuf,
    /// Only topics matching this regular expression (matched anywhere in the name)
    /// [default: every topic].
    #[arg(long, value_name = "RE")]
    pub topics: Option<String>,
    /// One JSON object per line: topic, type, sequence, log_time_ns, publish_time_ns, bytes,
    /// message (or note when not decoded).
    #[arg(long)]
    pub json: bool,
    /// Arrays longer than this are elided (`<921600 bytes>`, `<2562 x geometry_msgs/Point>`);
    /// 0 prints every array in full.
    #[arg(long, default_value_t = 32, value_name = "N")]
    pub array_limit: usize,
}

/// `flexrec cat`.
pub fn cat_cmd(args: CatArgs) -> anyhow::Result<()> {
    let mut topics = TopicSelection::all();
    if let Some(re) = &args.topics {
        topics = topics.include(re)?;
    }
    let options = CatOptions::new()
        .topics(topics)
        .array_limit(args.array_limit);
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut write_error: Option<std::io::Error> = None;
    let result = cat::cat(&args.file, &options, &mut |line| {
        let written = if args.json {
            serde_json::to_vec(line)
                .map_err(std::io::Error::other)
                .and_then(|mut bytes| {
                    bytes.push(b'\n');
                    out.write_all(&bytes)
                })
        } else {
            writeln!(out, "{}", text_line(line))
        };
        match written {
            Ok(()) => true,
            Err(e) => {
                write_error = Some(e);
                false
            }
        }
    });
    let flushed = out.flush();
    match write_error.or(flushed.err()) {
        // The reader went away (`| head`): not an error.
        Some(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
        Some(e) => return Err(e).context("writing to standard output"),
        None => {}
    }
    let report = result.with_context(|| format!("reading {}", args.file.display()))?;
    if !report.failed.is_empty() {
        let topics: Vec<String> = report
            .failed
            .iter()
            .map(|(t, n)| format!("{t} ({n})"))
            .collect();
        bail!(
            "{}: messages that do not decode as their channel's type on {}",
            args.file.display(),
            topics.join(", ")
        );
    }
    Ok(())
}

/// `TOPIC  LOG_TIME  #SEQ  TYPE  {message}` with log time as seconds.nanoseconds.
fn text_line(line: &CatLine) -> String {
    let t = line.log_time_ns;
    let body = match (&line.message, &line.note) {
        (Some(v), _) => flow(v),
        (None, Some(note)) => format!("<{} bytes: {note}>", line.bytes),
        (None, None) => format!("<{} bytes>", line.bytes),
    };
    format!(
        "{}  {}.{:09}  #{}  {}  {body}",
        line.topic,
        t / 1_000_000_000,
        t % 1_000_000_000,
        line.sequence,
        line.type_name
    )
}

/// A value in a compact flow style: `{key: value, ...}`, strings quoted, elided arrays bare.
fn flow(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Object(map) => {
            let items: Vec<String> = map
                .iter()
                .map(|(k, v)| format!("{k}: {}", flow(v)))
                .collect();
            format!("{{{}}}", items.join(", "))
        }
        Value::Array(items) => {
            format!(
                "[{}]",
                items.iter().map(flow).collect::<Vec<_>>().join(", ")
            )
        }
        Value::String(s) if cat::is_elision_marker(s) => s.clone(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_are_timecodes_of_the_files_day_or_seconds() {
        let day = 1_797_120_000_000_000_000u64; // a midnight
        let first = day + 36_000 * 1_000_000_000; // 10:00:00:00
        let tc = bound_ns("--start", "10:00:01:15", first, FrameRate::Fps30).expect("tc");
        assert_eq!(tc, first + 1_500_000_000);
        let s = bound_ns("--start", "0.25", first, FrameRate::Fps30).expect("s");
        assert_eq!(s, first + 250_000_000);
        // Just after midnight, for a session that started before it.
        let late = day + 86_399 * 1_000_000_000;
        let next = bound_ns("--end", "00:00:01:00", late, FrameRate::Fps30).expect("tc");
        assert_eq!(next, day + 86_401 * 1_000_000_000);
        for bad in ["10:00:01:30", "25:00:00:00", "soon", "-1", "NaN"] {
            let err = bound_ns("--start", bad, first, FrameRate::Fps30).expect_err(bad);
            assert!(format!("{err:#}").contains("--start"), "{err:#}");
        }
    }
}
