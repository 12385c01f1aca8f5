//! `flexrec info`: what a file holds.

use anyhow::Context;
use flexrec_schemas::mcap_io::McapReader;
use flexrec_schemas::summary::FileSummary;
use flexrec_sync::{FrameRate, Timecode};
use std::path::PathBuf;

/// Arguments of `flexrec info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The MCAP file to summarise (finalized or not: files without a summary are scanned).
    pub file: PathBuf,
    /// Print the summary as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Formats ns since the Unix epoch as RFC 3339 UTC.
pub fn utc(ns: u64) -> String {
    chrono::DateTime::from_timestamp((ns / 1_000_000_000) as i64, (ns % 1_000_000_000) as u32)
        .map(|t| t.format("%Y-%m-%dT%H:%M:%S%.6fZ").to_string())
        .unwrap_or_else(|| format!("{ns} ns"))
}

/// The SMPTE timecode (time of day, UTC) of `ns` since the Unix epoch at frame rate `rate`.
pub fn timecode(ns: u64, rate: FrameRate) -> String {
    let ns_of_day = (ns % (86_400 * 1_000_000_000)) as i64;
    Timecode::from_ns_since_midnight(ns_of_day, rate).to_string()
}

fn bytes(n: u64) -> String {
    match n {
        n if n >= 1 << 30 => format!("{:.2} GiB", n as f64 / (1u64 << 30) as f64),
        n if n >= 1 << 20 => format!("{:.2} MiB", n as f64 / (1u64 << 20) as f64),
        n if n >= 1 << 10 => format!("{:.1} KiB", n as f64 / 1024.0),
        n => format!("{n} B"),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let reader = McapReader::open(&args.file)?;
    let bar = crate::progress::bytes_bar(reader.len(), "reading");
    let summary = FileSummary::read(&reader, |done| bar.set_position(done))?;
    bar.finish_and_clear();
    if args.json {
        let mut value = serde_json::to_value(&summary).context("serializing the summary")?;
        if let Some(obj) = value.as_object_mut() {
            obj.insert("duration_s".into(), summary.duration_s().into());
            if let (Some(s), Some(e)) = (summary.start_ns, summary.end_ns) {
                let fps = ltc_fps(&summary);
                obj.insert("start_utc".into(), utc(s).into());
                obj.insert("end_utc".into(), utc(e).into());
                obj.insert("start_timecode".into(), timecode(s, fps).into());
                obj.insert("end_timecode".into(), timecode(e, fps).into());
            }
        }
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    print!("{}", render_text(&summary));
    Ok(())
}

/// Prints the text summary of `file` (what `flexrec info FILE` shows).
pub fn show(file: &std::path::Path) -> anyhow::Result<()> {
    let reader = McapReader::open(file)?;
    let summary = FileSummary::read(&reader, |_| {})?;
    print!("{}", render_text(&summary));
    Ok(())
}

/// The session's LTC rate (`flexrec.session` `ltc_fps`), 30 fps when the file does not say.
fn ltc_fps(summary: &FileSummary) -> FrameRate {
    summary
        .metadata
        .get(flexrec_schemas::mcap_io::SESSION_METADATA)
        .and_then(|m| m.get("ltc_fps"))
        .and_then(|f| f.parse::<FrameRate>().ok())
        .unwrap_or(FrameRate::Fps30)
}

fn render_text(s: &FileSummary) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let state = if s.finalized {
        "finalized"
    } else {
        "not finalized: no summary section"
    };
    let _ = writeln!(
        out,
        "file:        {} ({}, {state})",
        s.path,
        bytes(s.file_bytes)
    );
    let _ = writeln!(out, "profile:     {}", s.profile);
    let _ = writeln!(out, "library:     {}", s.library);
    let fps = ltc_fps(s);
    if let (Some(start), Some(end)) = (s.start_ns, s.end_ns) {
        let _ = writeln!(
            out,
            "start:       {}  TC {}",
            utc(start),
            timecode(start, fps)
        );
        let _ = writeln!(out, "end:         {}  TC {}", utc(end), timecode(end, fps));
    }
    let _ = writeln!(out, "duration:    {:.3} s", s.duration_s());
    let _ = writeln!(out, "messages:    {}", s.message_count);
    let width = s
        .topics
        .iter()
        .map(|t| t.topic.len())
        .max()
        .unwrap_or(5)
        .max(5);
    let type_width = s
        .topics
        .iter()
        .map(|t| t.type_name.len())
        .max()
        .unwrap_or(4)
        .max(4);
    let _ = writeln!(out, "topics:      {}", s.topics.len());
    let _ = writeln!(
        out,
        "  {:width$}  {:type_width$}  {:>8}  {:>9}  {:>9}  {:>5}  {:>10}",
        "topic", "type", "count", "rate Hz", "mean Hz", "gaps", "bytes"
    );
    for t in &s.topics {
        let _ = writeln!(
            out,
            "  {:width$}  {:type_width$}  {:>8}  {:>9.2}  {:>9.2}  {:>5}  {:>10}",
            t.topic,
            t.type_name,
            t.message_count,
            t.rate_hz,
            t.mean_rate_hz,
            t.sequence_gaps,
            bytes(t.bytes)
        );
    }
    if !s.metadata.is_empty() {
        let _ = writeln!(out, "metadata:");
        for (name, values) in &s.metadata {
            let _ = writeln!(out, "  {name}:");
            for (k, v) in values {
                let _ = writeln!(out, "    {k}: {v}");
            }
        }
    }
    if !s.attachments.is_empty() {
        let _ = writeln!(out, "attachments:");
        for a in &s.attachments {
            let _ = writeln!(out, "  {} ({}, {})", a.name, a.media_type, bytes(a.bytes));
        }
    }
    out
}
