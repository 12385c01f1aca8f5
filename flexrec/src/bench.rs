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
    /// Offline Kinect alignment from the sync screen: error vs ground truth, frame-level baseline.
    Align(crate::bench_align::Args),
    /// Capture path: writer CPU share, drops and latency in real time; bus ingest against an in-process writer.
    Record(crate::bench_record::Args),
    /// Render rate of every simulated camera against the 30 Hz it needs.
    Sim(crate::bench_sim::Args),
    /// Replay-to-.rrd speed (multiple of real time) and `play` timing error.
    Replay(crate::bench_replay::Args),
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        BenchCommand::Ltc(a) => crate::bench_ltc::run(a),
        BenchCommand::Align(a) => crate::bench_align::run(a),
        BenchCommand::Record(a) => crate::bench_record::run(a),
        BenchCommand::Sim(a) => crate::bench_sim::run(a),
        BenchCommand::Replay(a) => crate::bench_replay::run(a),
    }
}
