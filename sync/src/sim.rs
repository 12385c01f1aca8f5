//! A simulated LTC-locked session for measuring the clock mapping end to end: a sync box emits
//! LTC, a sound card with its own sample-clock error digitises it in buffers stamped by a host
//! clock with offset, drift and scheduling jitter, and [`LtcClock`] maps host time back to LTC
//! time. The error of that mapping against the simulated truth is the figure of merit.

use chrono::NaiveDate;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use crate::clock::{
    ClockMapping, LtcClock, LtcTimebase, MapperOptions, MappingStatus, OnlineClockMapper,
};
use crate::error::{Result, SyncError};
use crate::ltc::{
    AnalogModel, AudioBuffer, EncoderOptions, LtcEncoder, LtcReader, ReaderOptions, f32_to_i16,
};
use crate::timecode::{FrameRate, NS_PER_S, Timecode};

/// Options of [`simulate_session`].
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSimOptions {
    duration_s: f64,
    sample_rate: u32,
    rate: FrameRate,
    buffer_samples: usize,
    host_offset_ns: i64,
    host_drift_ppm: f64,
    audio_clock_ppm: f64,
    jitter_us: f64,
    late_probability: f64,
    late_max_us: f64,
    snr_db: Option<f64>,
    warmup_s: f64,
    seed: u64,
}

impl Default for SessionSimOptions {
    fn default() -> Self {
        Self {
            duration_s: 600.0,
            sample_rate: 48_000,
            rate: FrameRate::Fps30,
            buffer_samples: 480,
            host_offset_ns: 12_345 * NS_PER_S + 678_901,
            host_drift_ppm: 25.0,
            audio_clock_ppm: -15.0,
            jitter_us: 50.0,
            late_probability: 0.02,
            late_max_us: 3_000.0,
            snr_db: Some(30.0),
            warmup_s: 2.0,
            seed: 1,
        }
    }
}

impl SessionSimOptions {
    /// Defaults as stated on each setter.
    pub fn new() -> Self {
        Self::default()
    }
    /// Session length in seconds. Default 600.
    pub fn duration_s(mut self, v: f64) -> Self {
        self.duration_s = v;
        self
    }
    /// Sound-card sample rate in Hz. Default 48000.
    pub fn sample_rate(mut self, v: u32) -> Self {
        self.sample_rate = v;
        self
    }
    /// LTC frame rate. Default 30 fps.
    pub fn rate(mut self, v: FrameRate) -> Self {
        self.rate = v;
        self
    }
    /// Samples per sound-card buffer. Default 480 (10 ms at 48 kHz).
    pub fn buffer_samples(mut self, v: usize) -> Self {
        self.buffer_samples = v;
        self
    }
    /// Host clock reading at the session start, ns. Default 12 345.000 678 901 s.
    pub fn host_offset_ns(mut self, v: i64) -> Self {
        self.host_offset_ns = v;
        self
    }
    /// Host clock rate error against LTC, ppm. Default 25.
    pub fn host_drift_ppm(mut self, v: f64) -> Self {
        self.host_drift_ppm = v;
        self
    }
    /// Sound-card sample clock rate error against LTC, ppm. Default -15.
    pub fn audio_clock_ppm(mut self, v: f64) -> Self {
        self.audio_clock_ppm = v;
        self
    }
    /// Standard deviation of the buffer timestamp jitter, us. Default 50.
    pub fn jitter_us(mut self, v: f64) -> Self {
        self.jitter_us = v;
        self
    }
    /// Probability that a buffer is stamped late (scheduling delay). Default 0.02.
    pub fn late_probability(mut self, v: f64) -> Self {
        self.late_probability = v;
        self
    }
    /// Largest scheduling delay of a late buffer (uniform), us. Default 3000.
    pub fn late_max_us(mut self, v: f64) -> Self {
        self.late_max_us = v;
        self
    }
    /// SNR of the LTC audio in dB; `None` for a clean signal. Default 30.
    pub fn snr_db(mut self, v: Option<f64>) -> Self {
        self.snr_db = v;
        self
    }
    /// Seconds before the mapping error is measured. Default 2.
    pub fn warmup_s(mut self, v: f64) -> Self {
        self.warmup_s = v;
        self
    }
    /// Random seed. Default 1.
    pub fn seed(mut self, v: u64) -> Self {
        self.seed = v;
        self
    }
}

/// What [`simulate_session`] measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SessionSimReport {
    /// Simulated seconds.
    pub duration_s: f64,
    /// Frames decoded by the reader.
    pub frames: u64,
    /// Mapping queries evaluated (one per buffer after warm-up).
    pub queries: u64,
    /// RMS of `to_ltc_ns(host) - truth`, ns.
    pub mapping_rms_ns: f64,
    /// Largest `|to_ltc_ns(host) - truth|`, ns.
    pub mapping_max_ns: f64,
    /// The fit at the end.
    pub status: MappingStatus,
}

/// Run the simulated session; `progress` is called with the fraction done.
pub fn simulate_session(
    opts: &SessionSimOptions,
    progress: &mut dyn FnMut(f64),
) -> Result<SessionSimReport> {
    if !(opts.duration_s.is_finite() && opts.duration_s > opts.warmup_s) {
        return Err(SyncError::InvalidOption {
            field: "duration_s",
            value: opts.duration_s.to_string(),
            reason: format!("must exceed the warm-up of {} s", opts.warmup_s),
        });
    }
    if opts.buffer_samples == 0 {
        return Err(SyncError::InvalidOption {
            field: "buffer_samples",
            value: "0".into(),
            reason: "must be >= 1".into(),
        });
    }
    let sr = f64::from(opts.sample_rate);
    let audio_rate = 1.0 + opts.audio_clock_ppm * 1e-6;
    let host_rate = 1.0 + opts.host_drift_ppm * 1e-6;
    let start = Timecode::parse("10:00:00:00", opts.rate)?;
    let first_edge = 10.0;
    // In the sound card's sample domain the LTC runs at speed 1 / audio_rate.
    let enc_opts = EncoderOptions::new(opts.sample_rate, opts.rate)
        .start(start)
        .speed(1.0 / audio_rate)
        .start_offset_samples(first_edge)
        .analog(Some(AnalogModel::new().snr_db(opts.snr_db).seed(opts.seed)));
    let mut encoder = LtcEncoder::new(enc_opts)?;
    let date = NaiveDate::from_ymd_opt(2026, 12, 13).unwrap_or_default();
    let timebase = LtcTimebase::new(date);
    let ltc_at = |tau_s: f64| {
        timebase.midnight_ns() + start.to_ns_since_midnight() + (tau_s * 1e9).round() as i64
    };
    let host_at = |tau_s: f64| opts.host_offset_ns + (tau_s * 1e9 * host_rate).round() as i64;
    let reader = LtcReader::new(
        ReaderOptions::new(opts.sample_rate, timebase.clone()).rate(Some(opts.rate)),
    )?;
    let mut clock = LtcClock::new(reader, OnlineClockMapper::new(MapperOptions::new())?);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5eed);
    let jitter = Normal::new(0.0, opts.jitter_us * 1e3).map_err(|e| SyncError::InvalidOption {
        field: "jitter_us",
        value: opts.jitter_us.to_string(),
        reason: e.to_string(),
    })?;
    let total = (opts.duration_s * sr) as u64;
    let mut buf = vec![0f32; opts.buffer_samples];
    let (mut frames, mut queries, mut sq, mut max) = (0u64, 0u64, 0.0f64, 0.0f64);
    let mut n = 0u64;
    let mut next_progress = 0.0;
    while n < total {
        encoder.fill(&mut buf);
        let tau = (n as f64 - first_edge) / (sr * audio_rate);
        let mut stamp_ns = host_at(tau) as f64 + jitter.sample(&mut rng);
        if rng.random::<f64>() < opts.late_probability {
            stamp_ns += rng.random::<f64>() * opts.late_max_us * 1e3;
        }
        let pcm = f32_to_i16(&buf);
        frames += clock
            .push(stamp_ns.round() as i64, AudioBuffer::I16(&pcm))
            .len() as u64;
        if tau > opts.warmup_s {
            // Query the mapping at this buffer's true host time.
            if let Some(mapped) = clock.to_ltc_ns(host_at(tau)) {
                let err = (mapped - ltc_at(tau)) as f64;
                sq += err * err;
                max = max.max(err.abs());
                queries += 1;
            }
        }
        n += opts.buffer_samples as u64;
        let frac = n as f64 / total as f64;
        if frac >= next_progress {
            progress(frac.min(1.0));
            next_progress += 0.01;
        }
    }
    let status = clock.status().ok_or_else(|| SyncError::NoLtc {
        samples: n,
        reason: "the clock mapping never established".into(),
    })?;
    if queries == 0 {
        return Err(SyncError::NoLtc {
            samples: n,
            reason: "no mapping queries after warm-up".into(),
        });
    }
    Ok(SessionSimReport {
        duration_s: opts.duration_s,
        frames,
        queries,
        mapping_rms_ns: (sq / queries as f64).sqrt(),
        mapping_max_ns: max,
        status,
    })
}
