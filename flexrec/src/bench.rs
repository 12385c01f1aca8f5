//! `flexrec bench`: benchmarks that print their speed and accuracy targets as measured ratios.

/// Arguments of `flexrec bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Debug, clap::Subcommand)]
enum BenchCommand {
    /// LTC decoder accuracy and throughput against libltc, and clock-mapping error.
    Ltc(crate::bench_ltc::Args),
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        BenchCommand::Ltc(a) => crate::bench_ltc::run(a),
    }
}
