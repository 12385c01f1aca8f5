//! `flexrec bench ltc`: LTC decoder accuracy against the truth, side by side with libltc on the
//! same audio; decoder throughput; clock-mapping error over a simulated session.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use flexrec_sync::ltc::libltc::LibltcHarness;
use flexrec_sync::ltc::{AnalogModel, DecoderOptions, EncoderOptions, LtcDecoder, encode_duration};
use flexrec_sync::sim::{SessionSimOptions, simulate_session};
use flexrec_sync::{FrameRate, Timecode};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `flexrec bench ltc`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seconds of audio per accuracy case.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Sample rate of the accuracy cases, Hz.
    #[arg(long, default_value_t = 48_000)]
    rate: u32,
    /// Length of the simulated session for the clock mapping, s.
    #[arg(long, default_value_t = 600.0)]
    session_s: f64,
    /// Directory to build the libltc harness in (default: a fresh directory under the system
    /// temporary directory, removed afterwards).
    #[arg(long)]
    work_dir: Option<PathBuf>,
}

#[derive(Debug, Default)]
struct Stats {
    n: usize,
    expected: usize,
    sum: f64,
    sq: f64,
    max: f64,
}

impl Stats {
    fn add(&mut self, e: f64) {
        self.n += 1;
        self.sum += e;
        self.sq += e * e;
        self.max = self.max.max(e.abs());
    }
    fn mean(&self) -> f64 {
        self.sum / self.n.max(1) as f64
    }
    fn rms(&self) -> f64 {
        (self.sq / self.n.max(1) as f64).sqrt()
    }
}

struct Row {
    audio: String,
    fps: FrameRate,
    decoder: &'static str,
    stats: Stats,
}

fn print_row(r: &Row, sample_rate: u32) {
    let us = 1e6 / f64::from(sample_rate);
    println!(
        "{:<16} {:<8} {:<8} {:>5}/{:<5} {:>+8.3} {:>8.3} {:>8.3} {:>9.2} {:>9.2}",
        r.audio,
        r.fps.to_string(),
        r.decoder,
        r.stats.n,
        r.stats.expected,
        r.stats.mean(),
        r.stats.rms(),
        r.stats.max,
        r.stats.rms() * us,
        r.stats.max * us,
    );
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (dir, remove_dir) = match &args.work_dir {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("flexrec-bench-ltc-{}", std::process::id())),
            true,
        ),
    };
    let harness = LibltcHarness::build(&dir)
        .context("building the libltc reference harness (needs cc and libltc-dev)")?;
    let result = bench(&args, &harness);
    if remove_dir {
        let _ = std::fs::remove_dir_all(&dir);
    }
    result
}

fn bench(args: &Args, harness: &LibltcHarness) -> anyhow::Result<()> {
    let sr = args.rate;
    let cases: Vec<(FrameRate, Option<f64>)> = FrameRate::ALL
        .iter()
        .flat_map(|&r| [(r, None), (r, Some(20.0))])
        .collect();
    let bar = ProgressBar::new((cases.len() + FrameRate::ALL.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len}")?.progress_chars("=> "),
    );
    bar.set_message("accuracy cases");
    let mut rows = Vec::new();
    let (mut audio_s, mut flexrec_s, mut libltc_s) = (0.0f64, 0.0f64, 0.0f64);

    // 1. flexrec's simulated sync box (40 us rise time), clean and at 20 dB SNR.
    for (i, &(rate, snr)) in cases.iter().enumerate() {
        let start = Timecode::parse("10:00:00:00", rate)?;
        let analog = AnalogModel::new()
            .rise_time_us(40.0)
            .snr_db(snr)
            .seed(i as u64 + 1);
        let opts = EncoderOptions::new(sr, rate)
            .start(start)
            .user_bits(0x2026_1213)
            .start_offset_samples(0.37 + i as f64 * 0.11)
            .analog(Some(analog));
        let (audio, truth) = encode_duration(opts, args.seconds)?;
        let t0 = Instant::now();
        let mut dec = LtcDecoder::new(DecoderOptions::new(sr))?;
        let mut frames = Vec::new();
        for c in audio.chunks(1024) {
            dec.push_f32(c, &mut frames);
        }
        flexrec_s += t0.elapsed().as_secs_f64();
        audio_s += audio.len() as f64 / f64::from(sr);
        let label = if snr.is_some() {
            "flexrec 20 dB"
        } else {
            "flexrec clean"
        };
        let mut fx = Stats {
            expected: truth.len(),
            ..Stats::default()
        };
        for d in &frames {
            let Some(tc) = d.timecode else { continue };
            let k = (tc.frame_count() - start.frame_count()) as usize;
            if let Some(t) = truth.get(k).filter(|t| t.frame == d.frame) {
                fx.add(d.start_sample - t.start_sample);
            }
        }
        let lib = harness.decode(sr, rate, &audio, 1024)?;
        libltc_s += lib.decode_seconds;
        let mut lx = Stats {
            expected: truth.len(),
            ..Stats::default()
        };
        for f in &lib.frames {
            let Some(tc) = f.timecode(rate) else { continue };
            let k = (tc.frame_count() - start.frame_count()) as usize;
            if let Some(t) = truth.get(k).filter(|t| t.frame.user_bits == f.user_bits) {
                lx.add(f.start_sample() - t.start_sample);
            }
        }
        rows.push(Row {
            audio: label.into(),
            fps: rate,
            decoder: "flexrec",
            stats: fx,
        });
        rows.push(Row {
            audio: label.into(),
            fps: rate,
            decoder: "libltc",
            stats: lx,
        });
        bar.inc(1);
    }

    // 2. libltc's own encoder output (truth: frame k starts at k * samples_per_frame - 0.5).
    for rate in FrameRate::ALL {
        let start = Timecode::parse("10:00:00:00", rate)?;
        let n_frames = (args.seconds * rate.fps()) as u64;
        let audio = harness.encode(sr, start, n_frames, 0x2026_1213, None)?;
        let spf = rate.samples_per_frame(f64::from(sr));
        let mut dec = LtcDecoder::new(DecoderOptions::new(sr))?;
        let mut frames = Vec::new();
        for c in audio.chunks(1024) {
            dec.push_f32(c, &mut frames);
        }
        let mut fx = Stats {
            expected: n_frames as usize,
            ..Stats::default()
        };
        for d in &frames {
            if let Some(tc) = d.timecode {
                let k = (tc.frame_count() - start.frame_count()) as f64;
                fx.add(d.start_sample - (k * spf - 0.5));
            }
        }
        let lib = harness.decode(sr, rate, &audio, 1024)?;
        let mut lx = Stats {
            expected: n_frames as usize,
            ..Stats::default()
        };
        for f in &lib.frames {
            if let Some(tc) = f.timecode(rate) {
                let k = (tc.frame_count() - start.frame_count()) as f64;
                lx.add(f.start_sample() - (k * spf - 0.5));
            }
        }
        rows.push(Row {
            audio: "libltc encoder".into(),
            fps: rate,
            decoder: "flexrec",
            stats: fx,
        });
        rows.push(Row {
            audio: "libltc encoder".into(),
            fps: rate,
            decoder: "libltc",
            stats: lx,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();

    println!(
        "LTC frame-start error against the truth: {sr} Hz, {} s per case, errors in samples and us",
        args.seconds
    );
    println!(
        "(libltc positions are off_start - 0.5: libltc counts sample n as [n, n+1), flexrec puts it at time n)"
    );
    println!(
        "{:<16} {:<8} {:<8} {:>11} {:>8} {:>8} {:>8} {:>9} {:>9}",
        "audio", "fps", "decoder", "frames", "mean", "RMS", "max", "RMS us", "max us"
    );
    for r in &rows {
        print_row(r, sr);
    }

    // Targets on the flexrec-encoded cases.
    let mut failures = Vec::new();
    for pair in rows.chunks(2) {
        let (fx, lx) = (&pair[0], &pair[1]);
        let limit = if fx.audio.contains("20 dB") { 3.0 } else { 1.0 };
        if fx.audio.starts_with("flexrec") && fx.stats.rms() > limit {
            failures.push(format!(
                "{} {}: RMS {:.3} > {limit} samples",
                fx.audio,
                fx.fps,
                fx.stats.rms()
            ));
        }
        if fx.stats.rms() > lx.stats.rms() + 1e-9 {
            failures.push(format!(
                "{} {}: flexrec RMS {:.3} worse than libltc {:.3}",
                fx.audio,
                fx.fps,
                fx.stats.rms(),
                lx.stats.rms()
            ));
        }
        if fx.stats.n + 2 < fx.stats.expected {
            failures.push(format!(
                "{} {}: flexrec decoded {} of {} frames",
                fx.audio, fx.fps, fx.stats.n, fx.stats.expected
            ));
        }
    }

    // 3. Throughput (single thread, this process).
    let flexrec_ratio = audio_s / flexrec_s;
    let libltc_ratio = audio_s / libltc_s;
    println!();
    println!(
        "decoder throughput: flexrec {flexrec_ratio:.0}x real time ({audio_s:.0} s of audio in {flexrec_s:.3} s, one core); libltc {libltc_ratio:.0}x (same audio, time inside ltc_decoder_write_float)"
    );
    if flexrec_ratio < 100.0 {
        failures.push(format!("throughput {flexrec_ratio:.0}x < 100x real time"));
    }

    // 4. Clock mapping over a simulated session.
    let sim = SessionSimOptions::new()
        .duration_s(args.session_s)
        .sample_rate(sr);
    let bar = ProgressBar::new(1000);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {percent}% ({eta})")?.progress_chars("=> "),
    );
    bar.set_message("simulated session");
    let report = simulate_session(&sim, &mut |f| bar.set_position((f * 1000.0) as u64))?;
    bar.finish_and_clear();
    println!();
    println!(
        "clock mapping over a simulated {:.0} s session ({sr} Hz, 30 fps, 30 dB SNR; host clock offset 12345.000678901 s, drift +25 ppm; sound card -15 ppm; buffer stamps 10 ms apart with 50 us jitter and 2 % up to 3 ms late):",
        report.duration_s
    );
    println!(
        "  mapping error: RMS {:.2} us, max {:.2} us over {} queries after 2 s warm-up; {} frames; host clock rate error fitted {:+.3} ppm (true +25); residual RMS {:.1} us; {} stamps rejected as outliers",
        report.mapping_rms_ns / 1e3,
        report.mapping_max_ns / 1e3,
        report.queries,
        report.frames,
        -report.status.drift_ppm,
        report.status.residual_rms_ns / 1e3,
        report.status.rejected
    );
    if report.mapping_max_ns > 50_000.0 {
        failures.push(format!(
            "mapping max error {:.1} us > 50 us",
            report.mapping_max_ns / 1e3
        ));
    }

    println!();
    if failures.is_empty() {
        println!(
            "targets: all met (RMS <= 1 sample clean, <= 3 samples at 20 dB, no worse than libltc, >= 100x real time, mapping <= 50 us)"
        );
        Ok(())
    } else {
        for f in &failures {
            println!("target missed: {f}");
        }
        anyhow::bail!("{} target(s) missed", failures.len())
    }
}
