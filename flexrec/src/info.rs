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

/// Log times before this (one day after the Unix epoch) are not on any session timebase: a
/// message stamped so was written without a clock (flexrec files before the one-clock rule wrote
/// a final status at 0).
const UNTIMED_BEFORE_NS: u64 = 86_400 * 1_000_000_000;

/// The time span `info` reports: from the topics' log times on a timebase, leaving out the
/// topics whose messages are all stamped before [`UNTIMED_BEFORE_NS`].
#[derive(Debug, Default)]
struct Span {
    /// First and last log time on a timebase, ns.
    range_ns: Option<(u64, u64)>,
    /// Topics with messages stamped before any timebase.
    untimed: Vec<String>,
    /// Topics lying apart from the busiest topic's span by more than [`APART_NS`].
    apart: Vec<String>,
}

/// How far a topic may lie outside the busiest topic's span before `info` says so.
const APART_NS: u64 = 10_000_000_000;

fn span(s: &FileSummary) -> Span {
    let mut span = Span::default();
    for t in &s.topics {
        let (Some(first), Some(last)) = (t.first_log_time_ns, t.last_log_time_ns) else {
            continue;
        };
        if first < UNTIMED_BEFORE_NS {
            span.untimed.push(t.topic.clone());
        }
        if last < UNTIMED_BEFORE_NS {
            continue;
        }
        let first = if first < UNTIMED_BEFORE_NS {
            last
        } else {
            first
        };
        span.range_ns = Some(
            span.range_ns
                .map_or((first, last), |(a, b)| (a.min(first), b.max(last))),
        );
    }
    if let Some(busiest) = s
        .topics
        .iter()
        .filter(|t| t.last_log_time_ns.is_some_and(|l| l >= UNTIMED_BEFORE_NS))
        .max_by_key(|t| t.message_count)
        && let (Some(b0), Some(b1)) = (busiest.first_log_time_ns, busiest.last_log_time_ns)
    {
        for t in &s.topics {
            let (Some(first), Some(last)) = (t.first_log_time_ns, t.last_log_time_ns) else {
                continue;
            };
            if last >= UNTIMED_BEFORE_NS
                && (last.saturating_add(APART_NS) < b0 || first > b1.saturating_add(APART_NS))
            {
                span.apart.push(t.topic.clone());
            }
        }
    }
    span
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let reader = McapReader::open(&args.file)?;
    let bar = crate::progress::bytes_bar(reader.len(), "reading");
    let summary = FileSummary::read(&reader, |done| bar.set_position(done))?;
    bar.finish_and_clear();
    if args.json {
        let mut value = serde_json::to_value(&summary).context("serializing the summary")?;
        if let Some(obj) = value.as_object_mut() {
            let span = span(&summary);
            let duration_s = span.range_ns.map_or(0.0, |(s, e)| (e - s) as f64 * 1e-9);
            obj.insert("duration_s".into(), duration_s.into());
            obj.insert("start_ns".into(), span.range_ns.map(|(s, _)| s).into());
            obj.insert("end_ns".into(), span.range_ns.map(|(_, e)| e).into());
            obj.insert("untimed_topics".into(), span.untimed.clone().into());
            obj.insert("apart_topics".into(), span.apart.clone().into());
            if let Some((s, e)) = span.range_ns {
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
    let span = span(s);
    match (s.message_count, span.range_ns) {
        (0, _) => {
            let _ = writeln!(out, "span:        none (the file holds no messages)");
        }
        (1, Some((t, _))) => {
            let _ = writeln!(out, "time:        {}  TC {}", utc(t), timecode(t, fps));
            let _ = writeln!(out, "duration:    none (a single message)");
        }
        (_, Some((start, end))) => {
            let _ = writeln!(
                out,
                "start:       {}  TC {}",
                utc(start),
                timecode(start, fps)
            );
            let _ = writeln!(out, "end:         {}  TC {}", utc(end), timecode(end, fps));
            if start == end {
                let _ = writeln!(out, "duration:    none (every message at one instant)");
            } else {
                let _ = writeln!(out, "duration:    {:.3} s", (end - start) as f64 * 1e-9);
            }
        }
        (_, None) => {
            let _ = writeln!(
                out,
                "span:        none (no message is stamped on a timebase)"
            );
        }
    }
    if !span.untimed.is_empty() {
        let _ = writeln!(
            out,
            "note:        {} stamped before any timebase (log time near 0, 1970); left out of the span",
            span.untimed.join(", ")
        );
    }
    if !span.apart.is_empty() {
        let _ = writeln!(
            out,
            "note:        {} more than {} s apart from the other topics: written on another clock?",
            span.apart.join(", "),
            APART_NS / 1_000_000_000
        );
    }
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
