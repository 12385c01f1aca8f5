//! `flexrec doctor` (a file's structural check) and `flexrec clean` (stale bus domains).

use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `flexrec doctor`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The MCAP file to check (never modified).
    pub file: PathBuf,
    /// Also list the notes (sequence gaps, types not decoded); they are never problems.
    #[arg(long)]
    pub notes: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Exit status: 0 clean, 1 problems found, 2 the file cannot be read as MCAP at all.
pub fn run(args: Args) -> ExitCode {
    let report = match flexrec_schemas::doctor::doctor(&args.file) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    if args.json {
        let finding = |f: &flexrec_schemas::doctor::Finding| serde_json::json!({"offset": f.offset, "in_chunk": f.in_chunk, "what": f.what});
        let topics: serde_json::Map<String, serde_json::Value> = report
            .topics
            .iter()
            .map(|(t, c)| {
                (
                    t.clone(),
                    serde_json::json!({"messages": c.messages, "gaps": c.gaps, "missing": c.missing, "undecodable": c.undecodable}),
                )
            })
            .collect();
        let json = serde_json::json!({
            "file": args.file.display().to_string(),
            "bytes": report.file_bytes,
            "finalized": report.finalized,
            "records": report.records,
            "chunks": report.chunks,
            "messages": report.messages,
            "clean": report.is_clean(),
            "problems": report.problems.iter().map(finding).collect::<Vec<_>>(),
            "problems_unlisted": report.problems_unlisted,
            "notes": report.notes.iter().map(finding).collect::<Vec<_>>(),
            "topics": topics,
        });
        println!("{json:#}");
    } else {
        println!(
            "{}: {} bytes, {} records, {} chunks, {} messages on {} topics, {}",
            args.file.display(),
            report.file_bytes,
            report.records,
            report.chunks,
            report.messages,
            report.topics.len(),
            if report.finalized {
                "finalized"
            } else {
                "not finalized"
            }
        );
        for p in &report.problems {
            println!("problem: {p}");
        }
        if report.problems_unlisted > 0 {
            println!("... and {} more problems", report.problems_unlisted);
        }
        if args.notes {
            for n in &report.notes {
                println!("note: {n}");
            }
        } else if !report.notes.is_empty() {
            println!("{} notes (--notes lists them)", report.notes.len());
        }
        if report.is_clean() {
            println!("clean");
        } else {
            println!(
                "{} problems",
                report.problems.len() as u64 + report.problems_unlisted
            );
        }
    }
    if report.is_clean() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

/// Arguments of `flexrec clean`.
#[derive(Debug, clap::Args)]
pub struct CleanArgs {}

/// Removes the bus files of every flexrec domain whose processes are all dead.
pub fn clean(_args: CleanArgs) -> anyhow::Result<()> {
    let c = flexrec_recorder::bus_cleanup()?;
    println!(
        "removed {} files ({:.1} MB) of bus domains whose processes are gone ({} dead nodes cleaned up); {} live nodes left alone",
        c.files_removed,
        c.bytes_freed as f64 / 1e6,
        c.dead_nodes,
        c.alive_nodes
    );
    Ok(())
}
