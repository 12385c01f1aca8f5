//! `flexrec recover`: salvage a truncated or unfinished recording.

use std::path::PathBuf;

/// Arguments of `flexrec recover`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The damaged MCAP file (never modified).
    pub input: PathBuf,
    /// Where to write the recovered, finalized file.
    #[arg(short, long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.input != args.out,
        "refusing to overwrite the input {}: choose another --out",
        args.input.display()
    );
    let report = flexrec_schemas::mcap_io::recover(
        &args.input,
        &args.out,
        flexrec_schemas::mcap_io::WriterOptions::new(),
    )?;
    println!(
        "recovered {} messages, {} metadata records, {} attachments into {}",
        report.messages,
        report.metadata,
        report.attachments,
        args.out.display()
    );
    if let Some(reason) = report.stopped {
        println!("reading stopped early: {reason}");
    }
    Ok(())
}
