//! `flexrec bench record`: the capture path measured in one run.
//!
//! (a) Real time: payloads of a recorded session are fed through iceoryx2 at their recorded rate
//! by a separate feeder process while the writer records them: the writer's CPU share, drops and
//! publish-to-written latency. (b) As fast as possible: the same payloads fed without pacing,
//! against the same payloads written by an in-process MCAP writer, as a ratio.

use anyhow::Context;
use flexrec_recorder::bench::{FeedMode, feed, ingest_in_process, load_payloads, process_cpu_s};
use flexrec_recorder::plan::SessionPlan;
use flexrec_recorder::sim::Protocol;
use flexrec_recorder::writer::{RecordOptions, record};
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `flexrec bench record`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seconds of real-time feeding for (a).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Passes over the payloads for (b).
    #[arg(long, default_value_t = 3)]
    pub loops: u32,
    /// A recorded session to take the payloads from [default: record a 2 s session first].
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Directory for the bench's files [default: a temporary directory].
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Internal: run as the feeder process on this bus domain.
    #[arg(long, hide = true)]
    pub feeder_domain: Option<String>,
    /// Internal: the feeder runs as fast as possible.
    #[arg(long, hide = true)]
    pub feeder_fast: bool,
}

fn plan() -> SessionPlan {
    let mut plan = SessionPlan::new("sponge", Protocol::Poke, 1_773_480_600_000_000_000);
    plan.sequences = 1;
    plan
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let streams = flexrec_recorder::device::plan_streams(&plan())?;
    if let Some(domain) = &args.feeder_domain {
        let source = args.source.as_ref().context("the feeder needs --source")?;
        let payloads = load_payloads(source, &streams)?;
        let mode = if args.feeder_fast {
            FeedMode::Fast { loops: args.loops }
        } else {
            FeedMode::Realtime {
                seconds: args.seconds,
            }
        };
        feed(&payloads, domain, mode, &AtomicBool::new(false))?;
        return Ok(());
    }
    let tmp = tempfile_dir(args.dir.clone())?;
    let exe = std::env::current_exe()?;
    let source = match &args.source {
        Some(s) => s.clone(),
        None => {
            let path = tmp.join("source.mcap");
            println!("recording a 2 s source session for real payloads ...");
            let status = Command::new(&exe)
                .args([
                    "session",
                    "--object",
                    "sponge",
                    "--sequences",
                    "1",
                    "--duration",
                    "2",
                    "--fast",
                    "--log",
                    "warn",
                    "-o",
                ])
                .arg(&path)
                .stdout(std::process::Stdio::null())
                .status()?;
            anyhow::ensure!(
                status.success(),
                "recording the source session failed: {status}"
            );
            path
        }
    };
    let payloads = load_payloads(&source, &streams)?;
    println!(
        "payloads: {} samples, {:.1} MB over {:.2} s of session time ({:.1} MB/s recorded rate), {} streams",
        payloads.samples.len(),
        payloads.bytes as f64 / 1e6,
        payloads.duration_ns as f64 * 1e-9,
        payloads.bytes as f64 / 1e6 / (payloads.duration_ns as f64 * 1e-9),
        streams.len()
    );

    let run_pass = |fast: bool,
                    out: PathBuf|
     -> anyhow::Result<(flexrec_recorder::writer::RecordReport, f64, f64)> {
        let domain = format!(
            "flexrec_bench_{}_{}",
            std::process::id(),
            if fast { "fast" } else { "rt" }
        );
        let mut cmd = Command::new(&exe);
        cmd.args(["bench", "record", "--feeder-domain", &domain, "--source"])
            .arg(&source);
        cmd.args([
            "--seconds",
            &args.seconds.to_string(),
            "--loops",
            &args.loops.to_string(),
        ]);
        if fast {
            cmd.arg("--feeder-fast");
        }
        let options = RecordOptions::new(&out, &domain, streams.clone()).lossless_bus(fast);
        let stop = AtomicBool::new(false);
        let cpu0 = process_cpu_s().unwrap_or(0.0);
        let wall0 = Instant::now();
        let mut child = None;
        let report = std::thread::scope(|s| -> anyhow::Result<_> {
            let writer = std::thread::Builder::new()
                .name("writer".into())
                .spawn_scoped(s, || record(options, &stop, |_| {}))?;
            std::thread::sleep(std::time::Duration::from_millis(300));
            child = Some(cmd.spawn().context("starting the feeder")?);
            let report = writer
                .join()
                .map_err(|_| anyhow::anyhow!("writer panicked"))??;
            Ok(report)
        })?;
        let wall = wall0.elapsed().as_secs_f64();
        let cpu = process_cpu_s().unwrap_or(0.0) - cpu0;
        if let Some(mut c) = child {
            let status = c.wait()?;
            anyhow::ensure!(status.success(), "feeder failed: {status}");
        }
        if let Ok(d) = flexrec_bus::BusDomain::new(&domain) {
            let _ = flexrec_bus::remove_domain_files(&d);
        }
        Ok((report, cpu, wall))
    };

    // (a) real time
    let (rt, cpu, wall) = run_pass(false, tmp.join("realtime.mcap"))?;
    let dropped: u64 = rt
        .stats
        .streams
        .iter()
        .map(|s| s.transport_dropped + s.writer_dropped)
        .sum();
    let p50 = rt.stats.latency.quantile_s(0.5).unwrap_or(f64::NAN) * 1e3;
    let p99 = rt.stats.latency.quantile_s(0.99).unwrap_or(f64::NAN) * 1e3;
    println!(
        "\n(a) real time, {:.1} s at the recorded rate ({:.1} MB/s):",
        args.seconds,
        rt.stats.bytes_written as f64 / 1e6 / wall
    );
    println!(
        "    writer CPU           {:>8.1} % of one core   (target < 50 %)",
        100.0 * cpu / wall
    );
    println!(
        "    drops                {:>8}                (target 0)",
        dropped
    );
    let t50 = rt
        .stats
        .transport_latency
        .quantile_s(0.5)
        .unwrap_or(f64::NAN)
        * 1e3;
    let t99 = rt
        .stats
        .transport_latency
        .quantile_s(0.99)
        .unwrap_or(f64::NAN)
        * 1e3;
    let c50 = rt.stats.chunk_latency.quantile_s(0.5).unwrap_or(f64::NAN) * 1e3;
    let c99 = rt.stats.chunk_latency.quantile_s(0.99).unwrap_or(f64::NAN) * 1e3;
    println!(
        "    publish-to-written   p50 {p50:.3} ms, p99 {p99:.3} ms (target p99 <= 2 ms), {} samples",
        rt.stats.latency.count()
    );
    println!(
        "      written = the sample's MCAP record is in its open chunk's buffer, copied out of shared memory"
    );
    println!("    publish-to-received  p50 {t50:.3} ms, p99 {t99:.3} ms (the bus alone)");
    println!(
        "    chunk close-to-file  p50 {c50:.3} ms, p99 {c99:.3} ms over {} chunks (compressed by mcap-chunks, handed to the OS; chunks close at 4 MiB or every second)",
        rt.stats.chunk_latency.count()
    );

    // (b) as fast as possible, against the in-process writer
    let (fast, _, _) = run_pass(true, tmp.join("fast.mcap"))?;
    // First sample to last sample in the file (see `ingest_seconds`): not the feeder's linger.
    let bus_s = fast.stats.ingest_s.max(1e-9);
    let bus_mbps = fast.stats.bytes_written as f64 / bus_s / 1e6;
    let reference = ingest_in_process(
        &payloads,
        args.loops,
        &tmp.join("inprocess.mcap"),
        flexrec_recorder::writer::ChunkPolicy::default(),
    )?;
    let dropped_fast: u64 = fast
        .stats
        .streams
        .iter()
        .map(|s| s.transport_dropped + s.writer_dropped)
        .sum();
    println!(
        "\n(b) as fast as possible, {} passes ({:.1} MB):",
        args.loops,
        reference.bytes as f64 / 1e6
    );
    println!(
        "    through iceoryx2 into the writer   {:>8.1} MB/s ({} dropped; every stream reliable here)",
        bus_mbps, dropped_fast
    );
    println!(
        "    in-process MCAP writer             {:>8.1} MB/s",
        reference.mb_per_s()
    );
    println!(
        "    ratio                              {:>8.2}      (target >= 0.9)",
        bus_mbps / reference.mb_per_s()
    );
    println!(
        "    both: the same capture writer, chunk policy (per-class compression, 4 MiB chunks), messages and times;"
    );
    println!(
        "    the ratio is what the bus costs: the feeder process copying into shared memory and the writer's receive path"
    );
    if args.dir.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    Ok(())
}

fn tempfile_dir(dir: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    let dir = match dir {
        Some(d) => d,
        None => std::env::temp_dir().join(format!("flexrec-bench-record-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
