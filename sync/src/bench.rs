//! `flexrec bench ltc`: LTC decoder accuracy against the truth, side by side with libltc on the
//! same audio; decoder throughput; clock-mapping error over a simulated session (through
//! [`crate::sim::LtcSource`], the path sessions record through).

use std::path::PathBuf;
use std::time::Instant;

use crate::error::{Result, SyncError};
use crate::ltc::libltc::LibltcHarness;
use crate::ltc::{AnalogModel, DecoderOptions, EncoderOptions, LtcDecoder, encode_duration};
use crate::sim::{SessionSimOptions, simulate_session};
use crate::{FrameRate, Timecode};
use flexrec_base::bench::{Figure, Report, Target};

/// Options of [`ltc_bench`].
#[derive(Debug, Clone)]
pub struct LtcBenchOptions {
    seconds: f64,
    sample_rate: u32,
    session_s: f64,
    work_dir: Option<PathBuf>,
}

impl Default for LtcBenchOptions {
    fn default() -> Self {
        Self {
            seconds: 60.0,
            sample_rate: 48_000,
            session_s: 600.0,
            work_dir: None,
        }
    }
}

impl LtcBenchOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Seconds of audio per accuracy case. Default: 60.
    pub fn seconds(mut self, s: f64) -> Self {
        self.seconds = s;
        self
    }
    /// Sample rate of the accuracy cases, Hz. Default: 48000.
    pub fn sample_rate(mut self, hz: u32) -> Self {
        self.sample_rate = hz;
        self
    }
    /// Length of the simulated session for the clock mapping, s. Default: 600.
    pub fn session_s(mut self, s: f64) -> Self {
        self.session_s = s;
        self
    }
    /// Directory to build the libltc harness in. Default: a fresh directory under the system
    /// temporary directory, removed afterwards.
    pub fn work_dir(mut self, dir: Option<PathBuf>) -> Self {
        self.work_dir = dir;
        self
    }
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

fn row_text(r: &Row, sample_rate: u32) -> String {
    let us = 1e6 / f64::from(sample_rate);
    format!(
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
    )
}

/// Runs `flexrec bench ltc`; `progress` gets (stage, fraction done). Needs `cc` and libltc to
/// build the reference harness.
pub fn ltc_bench(opts: &LtcBenchOptions, progress: &mut dyn FnMut(&str, f64)) -> Result<Report> {
    let (dir, remove_dir) = match &opts.work_dir {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("flexrec-bench-ltc-{}", std::process::id())),
            true,
        ),
    };
    let harness = LibltcHarness::build(&dir).map_err(|e| SyncError::InvalidOption {
        field: "libltc harness",
        value: dir.display().to_string(),
        reason: format!("building the libltc reference harness (needs cc and libltc-dev): {e}"),
    })?;
    let result = bench(opts, &harness, progress);
    if remove_dir {
        let _ = std::fs::remove_dir_all(&dir);
    }
    result
}

fn bench(
    opts: &LtcBenchOptions,
    harness: &LibltcHarness,
    progress: &mut dyn FnMut(&str, f64),
) -> Result<Report> {
    let sr = opts.sample_rate;
    let cases: Vec<(FrameRate, Option<f64>)> = FrameRate::ALL
        .iter()
        .flat_map(|&r| [(r, None), (r, Some(20.0))])
        .collect();
    let n_cases = (cases.len() + FrameRate::ALL.len()) as f64;
    let mut done = 0.0;
    let mut rows = Vec::new();
    let (mut audio_s, mut flexrec_s, mut libltc_s) = (0.0f64, 0.0f64, 0.0f64);

    // 1. flexrec's simulated sync box (40 us rise time), clean and at 20 dB SNR.
    for (i, &(rate, snr)) in cases.iter().enumerate() {
        let start = Timecode::parse("10:00:00:00", rate)?;
        let analog = AnalogModel::new()
            .rise_time_us(40.0)
            .snr_db(snr)
            .seed(i as u64 + 1);
        let enc = EncoderOptions::new(sr, rate)
            .start(start)
            .user_bits(0x2026_1213)
            .start_offset_samples(0.37 + i as f64 * 0.11)
            .analog(Some(analog));
        let (audio, truth) = encode_duration(enc, opts.seconds)?;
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
        done += 1.0;
        progress("accuracy cases", done / n_cases);
    }

    // 2. libltc's own encoder output (truth: frame k starts at k * samples_per_frame - 0.5).
    for rate in FrameRate::ALL {
        let start = Timecode::parse("10:00:00:00", rate)?;
        let n_frames = (opts.seconds * rate.fps()) as u64;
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
        done += 1.0;
        progress("accuracy cases", done / n_cases);
    }
    let mut report = Report::new("bench ltc");
    let sec = report.section(format!(
        "LTC frame-start error against the truth: {sr} Hz, {} s per case, errors in samples and us",
        opts.seconds
    ));
    sec.text("(libltc positions are off_start - 0.5: libltc counts sample n as [n, n+1), flexrec puts it at time n)");
    sec.text(format!(
        "{:<16} {:<8} {:<8} {:>11} {:>8} {:>8} {:>8} {:>9} {:>9}",
        "audio", "fps", "decoder", "frames", "mean", "RMS", "max", "RMS us", "max us"
    ));
    for r in &rows {
        sec.text(row_text(r, sr));
    }
    // Targets on the flexrec-encoded cases, worst case of each kind.
    let worst = |pred: &dyn Fn(&Row) -> bool| {
        rows.chunks(2)
            .filter(|p| pred(&p[0]))
            .map(|p| p[0].stats.rms())
            .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
    };
    let worse_than_libltc = rows
        .chunks(2)
        .map(|p| p[0].stats.rms() - p[1].stats.rms())
        .fold(f64::NEG_INFINITY, f64::max);
    let most_missed = rows
        .chunks(2)
        .map(|p| p[0].stats.expected.saturating_sub(p[0].stats.n) as f64)
        .fold(0.0, f64::max);
    sec.figure(
        Figure::maybe(
            "worst flexrec RMS, clean flexrec audio",
            worst(&|r| r.audio == "flexrec clean"),
            "samples",
            "no case",
        )
        .target(Target::AtMost(1.0)),
    )
    .figure(
        Figure::maybe(
            "worst flexrec RMS, flexrec audio at 20 dB",
            worst(&|r| r.audio == "flexrec 20 dB"),
            "samples",
            "no case",
        )
        .target(Target::AtMost(3.0)),
    )
    .figure(
        Figure::new(
            "worst flexrec RMS minus libltc RMS",
            worse_than_libltc,
            "samples",
        )
        .target(Target::AtMost(1e-9))
        .note("flexrec no worse than libltc on the same audio"),
    )
    .figure(
        Figure::new(
            "most frames flexrec missed in a case",
            most_missed,
            "frames",
        )
        .target(Target::AtMost(2.0)),
    );

    // 3. Throughput (single thread, this process).
    let flexrec_ratio = (flexrec_s > 0.0).then(|| audio_s / flexrec_s);
    let libltc_ratio = (libltc_s > 0.0).then(|| audio_s / libltc_s);
    report
        .section("decoder throughput, one core")
        .figure(
            Figure::maybe("flexrec", flexrec_ratio, "x real time", "no time measured")
                .target(Target::AtLeast(100.0))
                .note(format!("{audio_s:.0} s of audio in {flexrec_s:.3} s")),
        )
        .figure(
            Figure::maybe("libltc", libltc_ratio, "x real time", "no time measured")
                .note("same audio, time inside ltc_decoder_write_float"),
        );

    // 4. Clock mapping over a simulated session: the LTC path sessions record through.
    let sim = SessionSimOptions::new()
        .duration_s(opts.session_s)
        .sample_rate(sr);
    let r = simulate_session(&sim, &mut |f| progress("simulated session", f))?;
    report
        .section(format!(
            "clock mapping over a simulated {:.0} s session ({sr} Hz, 30 fps, 30 dB SNR; host clock offset 12345.000678901 s, drift +25 ppm; sound card -15 ppm; buffer stamps 10 ms apart with 50 us jitter and 2 % up to 3 ms late)",
            r.duration_s
        ))
        .figure(
            Figure::new("mapping error, max", r.mapping_max_ns / 1e3, "us")
                .target(Target::AtMost(50.0)),
        )
        .figure(Figure::new("mapping error, RMS", r.mapping_rms_ns / 1e3, "us"))
        .text(format!(
            "{} queries after 2 s warm-up; {} frames; host clock rate error fitted {:+.3} ppm (true +25); residual RMS {:.1} us; {} stamps rejected as outliers",
            r.queries,
            r.frames,
            -r.status.drift_ppm,
            r.status.residual_rms_ns / 1e3,
            r.status.rejected
        ));
    Ok(report)
}
