//! `flexrec sample-log`: regenerate the sample file of `sample-logs/`.

use anyhow::Context;
use std::path::PathBuf;

/// Arguments of `flexrec sample-log`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output file; the same bytes on every run.
    #[arg(short, long, default_value = "sample-logs/flexrec-sample.mcap")]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let file = std::fs::File::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let file = flexrec_schemas::sample::write_sample(std::io::BufWriter::new(file))?;
    let file = file.into_inner().context("flushing the sample file")?;
    file.sync_all().context("syncing the sample file")?;
    let len = file.metadata()?.len();
    tracing::info!("wrote {} ({len} bytes)", args.out.display());
    Ok(())
}
