//! Measures the reconstruction model on synthetic data: inference frames/s per input kind and
//! speed lever, and the training step time with the projection to 10k examples.
//!
//! `cargo run -p flexrec-recon --release --example model_bench -- [infer|train|all] [kind...]`
//!
//! The allocator comparison (training step time with the system allocator and with mimalloc,
//! each in fresh processes, alternating): build both binaries, then run `alloc`:
//!
//! ```text
//! cargo build -p flexrec-recon --release --example model_bench --example model_bench_mimalloc
//! target/release/examples/model_bench alloc [rounds] [kind...]
//! ```

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use flexrec_recon::model::{
    ArchConfig, InferenceOptions, InputKind, Reconstructor, TrainConfig, measure_throughput,
    synthetic, train,
};

/// CPU seconds (user + system) of this process so far, from `/proc/self/stat` (Linux): the
/// machine is shared, so wall time alone overstates the cost.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 (utime, stime) are at 11 and 12 after the command name; 100 ticks/s.
    (ticks(11) + ticks(12)) / 100.0
}

/// Wall and CPU seconds per training step (batch 32, default architecture), over the steps
/// after the first.
fn train_step_seconds(kind: InputKind) -> Result<(f64, f64), Box<dyn std::error::Error>> {
    let radii = [0.09, 0.07, 0.06];
    let template = synthetic::ellipsoid_template("egg", radii, 4)?;
    let exs = synthetic::examples(&template, radii, 4, kind, 64, 0, 1);
    let arch = ArchConfig::builder(kind).build()?;
    let cfg = TrainConfig::builder()
        .epochs(4)
        .max_steps(7)
        .batch_size(32)
        .build()?;
    let mut first: Option<(Instant, f64)> = None;
    let mut last = None;
    train(&arch, &cfg, &exs, &[], &mut |e| {
        if let flexrec_recon::model::TrainEvent::Step { global_step, .. } = e {
            let now = (Instant::now(), cpu_seconds());
            if global_step == 1 {
                first = Some(now);
            }
            last = Some((now, global_step));
        }
    })?;
    let ((t0, c0), ((t1, c1), n)) = (first.ok_or("no step")?, last.ok_or("no step")?);
    let steps = (n - 1).max(1) as f64;
    Ok(((t1 - t0).as_secs_f64() / steps, (c1 - c0) / steps))
}

/// `alloc [rounds] [kind...]`: runs `train-step KIND` in this binary (system allocator) and in
/// `model_bench_mimalloc` beside it, alternating, and prints the medians.
fn compare_allocators(args: &[String]) -> Result<(), Box<dyn std::error::Error>> {
    let rounds: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(3);
    let skip = usize::from(args.first().is_some_and(|a| a.parse::<usize>().is_ok()));
    let kinds: Vec<InputKind> = if args.len() > skip {
        args[skip..]
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    } else {
        vec![InputKind::Robot, InputKind::Points]
    };
    let me = std::env::current_exe()?;
    let twin: PathBuf = me.with_file_name("model_bench_mimalloc");
    if !twin.exists() {
        return Err(format!(
            "{} is missing: cargo build -p flexrec-recon --release --example model_bench \
             --example model_bench_mimalloc",
            twin.display()
        )
        .into());
    }
    let run = |exe: &PathBuf, kind: InputKind| -> Result<(f64, f64), Box<dyn std::error::Error>> {
        let out = Command::new(exe)
            .args(["train-step", kind.name()])
            .output()?;
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text
            .lines()
            .find(|l| l.starts_with("train-step "))
            .ok_or_else(|| {
                format!(
                    "{} gave no result: {}",
                    exe.display(),
                    String::from_utf8_lossy(&out.stderr)
                )
            })?;
        let f: Vec<f64> = line
            .split_whitespace()
            .skip(2)
            .map(str::parse)
            .collect::<Result<_, _>>()?;
        Ok((f[0], f[1]))
    };
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    for kind in kinds {
        let (mut sys, mut mi) = (Vec::new(), Vec::new());
        for r in 0..rounds {
            // Alternate which goes first, so that drift in the machine's load hits both.
            let order = if r % 2 == 0 {
                [false, true]
            } else {
                [true, false]
            };
            for use_mi in order {
                let m = run(if use_mi { &twin } else { &me }, kind)?;
                println!(
                    "  {kind} round {r} {:8}: {:.3} s wall, {:.3} CPU-s per step",
                    if use_mi { "mimalloc" } else { "system" },
                    m.0,
                    m.1
                );
                if use_mi { &mut mi } else { &mut sys }.push(m);
            }
        }
        let (sw, sc) = (
            median(sys.iter().map(|m| m.0).collect()),
            median(sys.iter().map(|m| m.1).collect()),
        );
        let (mw, mc) = (
            median(mi.iter().map(|m| m.0).collect()),
            median(mi.iter().map(|m| m.1).collect()),
        );
        println!(
            "alloc {kind:8} median of {rounds}: system {sw:.3} s wall / {sc:.3} CPU-s, mimalloc {mw:.3} s wall / {mc:.3} CPU-s per step ({:+.1} % wall, {:+.1} % CPU)",
            100.0 * (mw / sw - 1.0),
            100.0 * (mc / sc - 1.0)
        );
    }
    Ok(())
}

/// The benchmark (also the `main` of `model_bench_mimalloc`).
pub fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mode = args.first().map_or("all", String::as_str).to_owned();
    if mode == "train-step" {
        let kind: InputKind = args.get(1).ok_or("train-step KIND")?.parse()?;
        let (wall, cpu) = train_step_seconds(kind)?;
        println!("train-step {kind} {wall} {cpu}");
        return Ok(());
    }
    if mode == "alloc" {
        return compare_allocators(&args[1..]);
    }
    let kinds: Vec<InputKind> = if args.len() > 1 {
        args[1..]
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    } else {
        InputKind::ALL.to_vec()
    };
    let radii = [0.09, 0.07, 0.06];
    let template = synthetic::ellipsoid_template("egg", radii, 4)?;
    for kind in kinds {
        let exs = synthetic::examples(&template, radii, 4, kind, 64, 0, 1);
        if mode == "infer" || mode == "all" {
            let arch = ArchConfig::builder(kind).build()?;
            let base = Reconstructor::untrained(&arch, 1)?;
            let obj = base.prepare(&template);
            let h = &exs[0].history;
            let variants = [
                ("default (fold, decimated)", InferenceOptions::default()),
                (
                    "no bias fold",
                    InferenceOptions::builder().fold_bias(false).build(),
                ),
                (
                    "flow on full template",
                    InferenceOptions::builder().flow_on_full(true).build(),
                ),
                (
                    "no fold + full template",
                    InferenceOptions::builder()
                        .fold_bias(false)
                        .flow_on_full(true)
                        .build(),
                ),
            ];
            let frames = if kind.nominal_points() >= 5000 {
                40
            } else {
                300
            };
            for (name, o) in variants {
                let m = base.clone().with_options(o);
                let r = measure_throughput(&m, &obj, h, frames, &[1, 2])?;
                println!(
                    "infer {kind:14} {name:28} flow verts {:5}: 1 thread {:7.1} fps (mean {:.2} ms, median {:.2} ms), 2 threads {:7.1} fps (mean {:.2} ms, median {:.2} ms)",
                    if o.flow_on_full {
                        template.mesh().vertices.len()
                    } else {
                        obj.flow_vertices()
                    },
                    r[0].frames_per_second,
                    r[0].mean_ms,
                    r[0].median_ms,
                    r[1].frames_per_second,
                    r[1].mean_ms,
                    r[1].median_ms
                );
            }
        }
        if mode == "encoder" && kind.uses_points() {
            for (knn, pts) in [(16, 1024), (8, 1024), (1, 1024), (16, 512), (16, 2048)] {
                let arch = ArchConfig::builder(kind)
                    .knn(knn)
                    .cloud_points(pts)
                    .build()?;
                let m = Reconstructor::untrained(&arch, 1)?;
                let obj = m.prepare(&template);
                let r = measure_throughput(&m, &obj, &exs[0].history, 40, &[1, 2])?;
                println!(
                    "encoder {kind} knn {knn:2} points {pts:4}: 1 thread median {:.2} ms, 2 threads median {:.2} ms",
                    r[0].median_ms, r[1].median_ms
                );
            }
        }
        if mode == "train" || mode == "all" {
            let arch = ArchConfig::builder(kind).build()?;
            let cfg = TrainConfig::builder()
                .epochs(3)
                .max_steps(6)
                .batch_size(32)
                .build()?;
            let t0 = Instant::now();
            let mut cpu_first = None;
            let rep = train(&arch, &cfg, &exs, &[], &mut |e| {
                if let flexrec_recon::model::TrainEvent::Step { global_step: 1, .. } = e {
                    cpu_first = Some(cpu_seconds());
                }
            })?;
            let cpu_step =
                (cpu_seconds() - cpu_first.unwrap_or(0.0)) / (rep.steps - 1).max(1) as f64;
            let steps_10k = 10_000usize.div_ceil(32);
            let epoch_s = rep.mean_step_seconds * steps_10k as f64;
            println!(
                "train {kind:14} params {:6}  step {:.3} s wall, {:.3} CPU-s (batch 32)  epoch of 10k {:.0} s  epochs in 55 min {:.1}  (run {:.1} s, {} steps)",
                rep.parameters,
                rep.mean_step_seconds,
                cpu_step,
                epoch_s,
                55.0 * 60.0 / epoch_s,
                t0.elapsed().as_secs_f64(),
                rep.steps
            );
        }
    }
    Ok(())
}
