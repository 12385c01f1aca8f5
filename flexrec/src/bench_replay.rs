//! `flexrec bench replay`: replay-to-.rrd speed as a multiple of real time, and `play` timing
//! error against the recorded timing.

use anyhow::Context;
use flexrec_replay::rrd_sink::RrdCompression;
use flexrec_replay::thread_cpu;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `flexrec bench replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Recording to replay [default: record a 3 s simulated session into a temporary directory].
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Seconds of the session to record when no input is given.
    #[arg(long, default_value_t = 3.0)]
    pub duration: f64,
    /// Seconds of the file to play in the timing benchmark (from its start).
    #[arg(long, default_value_t = 3.0)]
    pub play_seconds: f64,
}

/// Target: replay to .rrd at least this many times faster than real time.
const REPLAY_TARGET_X: f64 = 5.0;
/// Target: 99th percentile of the play timing error, µs.
const PLAY_P99_TARGET_US: f64 = 1000.0;

pub fn run(args: Args) -> anyhow::Result<()> {
    let work = std::env::temp_dir().join(format!("flexrec-bench-replay-{}", std::process::id()));
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    let result = bench(&args, &work);
    let _ = std::fs::remove_dir_all(&work);
    result
}

fn bench(args: &Args, work: &std::path::Path) -> anyhow::Result<()> {
    let input = match &args.input {
        Some(p) => p.clone(),
        None => {
            let path = work.join("session.mcap");
            let exe = std::env::current_exe().context("locating the flexrec binary")?;
            eprintln!(
                "recording a {} s session into {} ...",
                args.duration,
                path.display()
            );
            let status = std::process::Command::new(exe)
                .args([
                    "session",
                    "--sequences",
                    "1",
                    "--fast",
                    "--seed",
                    "1",
                    "--duration",
                ])
                .arg(args.duration.to_string())
                .arg("-o")
                .arg(&path)
                .stdout(std::process::Stdio::null())
                .status()
                .context("running flexrec session")?;
            anyhow::ensure!(status.success(), "flexrec session failed: {status}");
            path
        }
    };
    let bytes = std::fs::metadata(&input)?.len();

    // Replay to .rrd, with the default compression and, for comparison, the two others.
    let rrd = work.join("bench.rrd");
    let replay_args = crate::replay_cmd::ReplayArgs {
        file: input.clone(),
        rrd: Some(rrd.clone()),
        rrd_compression: Some(RrdCompression::Auto),
        rrd_uncompressed: false,
        spawn: false,
        connect: None,
        plugins: vec!["stiffness".into()],
        out: None,
        point_stride: 4,
        no_clouds: false,
        no_blueprint: false,
        threads: None,
    };
    // Every run reads the input from the page cache: read it once before the first.
    {
        use std::io::Read as _;
        let mut f =
            std::fs::File::open(&input).with_context(|| format!("reading {}", input.display()))?;
        let mut buf = vec![0u8; 8 << 20];
        while f.read(&mut buf)? > 0 {}
    }
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut first = true;
    let (mut session_s_default, mut default_wall_s) = (0.0, f64::NAN);
    for (mode, label) in [
        (RrdCompression::Auto, "--rrd-compression auto (default)"),
        (
            RrdCompression::Lz4,
            "--rrd-compression lz4 (every message, as the SDK's file sink)",
        ),
        (RrdCompression::Off, "--rrd-compression off"),
    ] {
        let _ = std::fs::remove_file(&rrd);
        let args = crate::replay_cmd::ReplayArgs {
            rrd_compression: Some(mode),
            ..replay_args.clone()
        };
        let _ = thread_cpu::take_finished();
        let cpu_before = flexrec_recorder::bench::process_cpu_s();
        let main_before = thread_cpu::current_thread_cpu_s();
        let started = Instant::now();
        let summary = crate::replay_cmd::replay_run(&args, false)?;
        let wall_s = started.elapsed().as_secs_f64();
        let main_s = thread_cpu::current_thread_cpu_s()
            .zip(main_before)
            .map(|(after, before)| after - before);
        let threads = thread_cpu::take_finished();
        let cpu_s = flexrec_recorder::bench::process_cpu_s()
            .zip(cpu_before)
            .map(|(after, before)| after - before);
        let session_s = summary.session_duration_s();
        let rrd_bytes = std::fs::metadata(&rrd).map(|m| m.len()).unwrap_or(0);
        let speed = session_s / wall_s;
        if mode == RrdCompression::Auto {
            session_s_default = session_s;
            default_wall_s = wall_s;
        }
        if first {
            first = false;
            println!(
                "replay to .rrd ({}, {:.1} MiB, {} messages, session {:.3} s, {cores} cores)",
                input.display(),
                bytes as f64 / 1048576.0,
                summary.messages,
                session_s
            );
        }
        let cpu = match cpu_s {
            Some(c) => format!(
                "CPU {c:.2} s = {:.2} s per session second, {:.2} of {cores} cores busy",
                c / session_s,
                c / wall_s
            ),
            None => "CPU time unknown".to_string(),
        };
        println!("  {label}:");
        println!(
            "    {wall_s:.3} s wall: {speed:.2}x real time{}  [{:.0} MiB/s in, .rrd {:.1} MiB]",
            if mode == RrdCompression::Auto {
                format!(
                    " (target >= {REPLAY_TARGET_X}x) {}",
                    if speed >= REPLAY_TARGET_X {
                        "PASS"
                    } else {
                        "MISS"
                    }
                )
            } else {
                String::new()
            },
            bytes as f64 / 1048576.0 / wall_s,
            rrd_bytes as f64 / 1048576.0
        );
        println!("    {cpu}");
        if let (Some(total), Some(main_s)) = (cpu_s, main_s) {
            // Per thread role: pools summed; the busiest single thread bounds the speed on any
            // number of cores.
            let mut roles: Vec<(String, usize, f64, f64)> =
                vec![("main".into(), 1, main_s, main_s)];
            for (name, s) in &threads {
                let role = name
                    .trim_end_matches(|c: char| c.is_ascii_digit())
                    .trim_end_matches('-');
                match roles.iter_mut().find(|r| r.0 == role) {
                    Some(r) => {
                        r.1 += 1;
                        r.2 += s;
                        r.3 = r.3.max(*s);
                    }
                    None => roles.push((role.to_string(), 1, *s, *s)),
                }
            }
            let tracked: f64 = roles.iter().map(|r| r.2).sum();
            let listed: Vec<String> = roles
                .iter()
                .map(|(role, n, sum, _)| {
                    if *n > 1 {
                        format!("{role} x{n} {sum:.2}")
                    } else {
                        format!("{role} {sum:.2}")
                    }
                })
                .collect();
            println!(
                "    threads, CPU s: {}, other (rerun's batcher, exited helpers) {:.2}",
                listed.join(", "),
                (total - tracked).max(0.0)
            );
            if let Some((role, _, _, max)) = roles
                .iter()
                .filter(|r| r.1 == 1)
                .max_by(|a, b| a.3.total_cmp(&b.3))
            {
                println!(
                    "    busiest single thread: {role} {max:.2} s, so at most {:.1}x on any number of cores",
                    session_s / max.max(1e-3)
                );
            }
        }
        if mode == RrdCompression::Auto
            && let Some(c) = cpu_s
        {
            // What the target needs of this machine: the CPU time spread over every core.
            let needed_cores = REPLAY_TARGET_X * c / session_s;
            println!(
                "    {REPLAY_TARGET_X}x needs {needed_cores:.1} cores fully busy at this CPU cost per session second"
            );
        }
    }

    // Scaling: the default run again, pinned to one core (needs `taskset`, util-linux).
    if cores >= 2 {
        let _ = std::fs::remove_file(&rrd);
        let exe = std::env::current_exe().context("locating the flexrec binary")?;
        let started = Instant::now();
        let pinned = std::process::Command::new("taskset")
            .args(["-c", "0"])
            .arg(&exe)
            .args(["replay", "--plugin", "stiffness", "--rrd"])
            .arg(&rrd)
            .arg(&input)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status();
        let pinned_s = started.elapsed().as_secs_f64();
        match pinned {
            Ok(status) if status.success() => println!(
                "  the default run pinned to one core (taskset -c 0): {pinned_s:.3} s wall: {:.2}x real time; {cores} cores make it {:.2}x faster",
                session_s_default / pinned_s,
                pinned_s / default_wall_s
            ),
            Ok(status) => println!("  pinned to one core: flexrec replay failed ({status})"),
            Err(e) => println!("  pinned to one core: not measured (taskset: {e})"),
        }
    }

    // Play timing.
    let play_args = crate::replay_cmd::PlayArgs {
        file: input.clone(),
        rate: 1.0,
        looped: false,
        start: None,
        end: Some(args.play_seconds.to_string()),
        topics: Vec::new(),
        domain: format!("flexrec_bench_play_{}", std::process::id()),
    };
    let options = crate::replay_cmd::play_options(&play_args)?;
    let stop = AtomicBool::new(false);
    let played =
        flexrec_replay::play::play(&input, &play_args.domain, &options, &stop, &mut |_, _| {})?;
    let p50 = played.timing_error_quantile_us(0.5).unwrap_or(f64::NAN);
    let p99 = played.timing_error_quantile_us(0.99).unwrap_or(f64::NAN);
    let max = played.timing_error_quantile_us(1.0).unwrap_or(f64::NAN);
    println!(
        "play onto the bus ({} samples, first {} s, rate 1)",
        played.published, args.play_seconds
    );
    println!(
        "  timing error |actual - recorded|: p50 {p50:.0} us, p99 {p99:.0} us (target <= {PLAY_P99_TARGET_US:.0} us) {}, max {max:.0} us",
        if p99 <= PLAY_P99_TARGET_US {
            "PASS"
        } else {
            "MISS"
        }
    );
    Ok(())
}
