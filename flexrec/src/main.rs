//! The `flexrec` command line: a thin front over the flexrec libraries.

use clap::{Parser, Subcommand};

mod info;
mod progress;
mod recover;
mod sample;

/// Record, synchronise and replay multimodal lab capture sessions of deformable objects.
#[derive(Debug, Parser)]
#[command(name = "flexrec", version, about, long_about = None)]
struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `debug` or `flexrec_schemas=trace`.
    #[arg(long, global = true, env = "FLEXREC_LOG", default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Summarise an MCAP file: profile, time span, topics with counts, rates, gaps; metadata.
    Info(info::Args),
    /// Write the small sample MCAP that holds every flexrec message type (deterministic).
    SampleLog(sample::Args),
    /// Copy every readable message of a truncated or unfinished file into a valid one.
    Recover(recover::Args),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&cli.log))
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    let result = match cli.command {
        Command::Info(args) => info::run(args),
        Command::SampleLog(args) => sample::run(args),
        Command::Recover(args) => recover::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
