//! The `flexrec` command line: a thin front over the flexrec libraries.

use clap::{Parser, Subcommand};

/// mimalloc as the allocator: training allocates and frees many large tensors per step, which
/// glibc's allocator maps and unmaps each time (measured: 34% less time per robot training
/// step, 16% per point-cloud step). Device processes run it without transparent huge pages
/// (`MIMALLOC_ALLOW_THP=0`, set by the session's launcher; ARCHITECTURE.md, the simulator's speed).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod align_cmd;
mod bench;
mod capture;
mod doctor;
mod info;
mod live;
mod ltc;
mod progress;
mod recon_cmd;
mod recover;
mod replay_cmd;
mod sample;
mod screen_cmd;
mod tools_cmd;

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
    /// Run a simulated capture session end to end: every device process and the writer, on this
    /// host (with --remote, some devices on other hosts over the link).
    Session(capture::SessionArgs),
    /// Run one device stand-in process (started by `flexrec session`).
    Device(capture::DeviceArgs),
    /// Run this host's devices for a session recorded on another host (`flexrec session
    /// --remote DEVICES --listen ENDPOINT` there): fetch the session over the link, start the
    /// devices here, send their streams up. The link is mutual TLS (--config with a `[zenoh]`
    /// table of this host's certificate, named as the session invites it); plain TCP only
    /// with --insecure.
    Host(capture::HostArgs),
    /// Record a session's streams from the bus into an MCAP file.
    Record(capture::RecordArgs),
    /// Summarise an MCAP file: profile, time span, topics with counts, rates, gaps; metadata.
    Info(info::Args),
    /// Write the small sample MCAP that holds every flexrec message type (deterministic).
    SampleLog(sample::Args),
    /// Copy every readable message of a truncated or unfinished file into a valid one.
    Recover(recover::Args),
    /// Check a file's structure record by record (magic, framing, CRCs, summary against data,
    /// per-topic sequence and log time, schemas, message decoding); exit 0 clean, 1 problems,
    /// 2 unreadable.
    Doctor(doctor::Args),
    /// Remove the bus files (/dev/shm, iceoryx2's directory) of every flexrec bus domain whose
    /// processes are all dead (a session does this at its start too).
    Clean(doctor::CleanArgs),
    /// SMPTE linear timecode: encode LTC audio to WAV, decode LTC from WAV.
    Ltc(ltc::Args),
    /// Put the Kinect streams on the LTC timebase by reading the sync screen's timecode.
    Align(align_cmd::Args),
    /// Show the sync screen (timecode and marker) on this host's monitor at its refresh rate,
    /// driven by LTC (--ltc-input, --bus, --ltc-wav), for `flexrec align` to read off the cameras' images.
    Screen(screen_cmd::Args),
    /// Benchmarks that print measured speed and accuracy against their targets.
    Bench(bench::Args),
    /// Replay a recording: log it to rerun (--rrd/--spawn/--connect) and/or run plugins
    /// (--plugin stiffness|recon[:MODEL]|eval[:TOPIC] [--out OUT.mcap]).
    Replay(replay_cmd::ReplayArgs),
    /// Republish a recording onto the iceoryx2 bus at the recorded timing (like `ros2 bag play`).
    Play(replay_cmd::PlayArgs),
    /// Export recordings: `flexrec export dataset FILE... -o DIR` (training frames for the
    /// reconstruction model).
    Export(recon_cmd::ExportCmd),
    /// Datasets: `flexrec dataset make -o DIR` records, aligns and exports a simulated dataset.
    Dataset(recon_cmd::DatasetCmd),
    /// Score a mesh topic against the ground truth per frame, beside the template baseline.
    Eval(recon_cmd::EvalArgs),
    /// The reconstruction model: `flexrec recon train --data DIR --input KIND -o MODEL`.
    Recon(recon_cmd::ReconCmd),
    /// Copy some topics and/or a time window of a recording into a new file (metadata and
    /// attachments kept).
    Filter(tools_cmd::FilterArgs),
    /// Print a recording's messages decoded, one per line (large arrays elided; --json).
    Cat(tools_cmd::CatArgs),
    /// Merge recordings of one session (e.g. one per host) into one file in log-time order,
    /// dropping duplicates and reporting conflicts.
    Merge(tools_cmd::MergeArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    {
        use tracing_subscriber::Layer;
        use tracing_subscriber::layer::SubscriberExt;
        use tracing_subscriber::util::SubscriberInitExt;
        // The log as --log filters it, and beside it the count of TLS handshakes the link
        // refused (zenoh's warnings, counted whatever --log shows).
        tracing_subscriber::registry()
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_target(false)
                    .with_filter(tracing_subscriber::EnvFilter::new(&cli.log)),
            )
            .with(flexrec_link::handshake_refusals_layer())
            .init();
    }
    let result = match cli.command {
        Command::Session(args) => capture::session(args),
        Command::Device(args) => capture::device(args),
        Command::Host(args) => capture::host(args),
        Command::Record(args) => capture::record_cmd(args),
        Command::Info(args) => info::run(args),
        Command::SampleLog(args) => sample::run(args),
        Command::Recover(args) => recover::run(args),
        Command::Doctor(args) => return doctor::run(args),
        Command::Clean(args) => doctor::clean(args),
        Command::Ltc(args) => ltc::run(args),
        Command::Align(args) => align_cmd::run(args),
        Command::Screen(args) => screen_cmd::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Replay(args) => replay_cmd::replay(args),
        Command::Play(args) => replay_cmd::play_cmd(args),
        Command::Export(args) => recon_cmd::export(args),
        Command::Dataset(args) => recon_cmd::dataset(args),
        Command::Eval(args) => recon_cmd::eval(args),
        Command::Recon(args) => recon_cmd::recon(args),
        Command::Filter(args) => tools_cmd::filter_cmd(args),
        Command::Cat(args) => tools_cmd::cat_cmd(args),
        Command::Merge(args) => tools_cmd::merge_cmd(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
