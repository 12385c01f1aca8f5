//! The sync box's LTC reaching a host: the audio (SMPTE 12M LTC, with an analog noise model)
//! digitised by a sound card with its own sample-clock error, in buffers the driver stamps with
//! the host clock (offset, drift, scheduling jitter, late wake-ups), decoded and mapped from host
//! time to LTC online ([`LtcClock`]).
//!
//! [`LtcSource`] is that path: the simulated robot PC and LTC reader record their sessions
//! through it, and [`simulate_session`] measures its mapping error against the simulated truth
//! (`flexrec bench ltc`), so the benchmark measures what sessions record.

use chrono::NaiveDate;
use flexrec_base::LinearClock;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use crate::clock::{
    ClockMapping, LtcClock, LtcTimebase, MapperOptions, MappingStatus, OnlineClockMapper,
};
use crate::error::{Result, SyncError};
use crate::ltc::{
    AnalogModel, AudioBuffer, EncoderOptions, LtcEncoder, LtcReader, ReaderOptions, TimecodeSample,
    f32_to_i16,
};
use crate::timecode::{FrameRate, NS_PER_S, Timecode};

/// How the sync box's LTC reaches a host: the audio, the sound card and the driver's stamps.
#[derive(Debug, Clone, PartialEq)]
pub struct LtcSourceOptions {
    sample_rate: u32,
    rate: FrameRate,
    buffer_samples: usize,
    audio_clock_ppm: f64,
    jitter_us: f64,
    late_probability: f64,
    late_max_us: f64,
    snr_db: Option<f64>,
    seed: u64,
}

impl Default for LtcSourceOptions {
    fn default() -> Self {
        Self {
            sample_rate: 48_000,
            rate: FrameRate::Fps30,
            buffer_samples: 480,
            audio_clock_ppm: -15.0,
            jitter_us: 50.0,
            late_probability: 0.02,
            late_max_us: 3_000.0,
            snr_db: Some(30.0),
            seed: 1,
        }
    }
}

impl LtcSourceOptions {
    /// Defaults as stated on each setter: a lab sound card.
    pub fn new() -> Self {
        Self::default()
    }
    /// Sound-card sample rate in Hz. Default 48000.
    pub fn sample_rate(mut self, v: u32) -> Self {
        self.sample_rate = v;
        self
    }
    /// LTC frame rate of the sync box. Default 30 fps.
    pub fn rate(mut self, v: FrameRate) -> Self {
        self.rate = v;
        self
    }
    /// Samples per sound-card buffer. Default 480 (10 ms at 48 kHz).
    pub fn buffer_samples(mut self, v: usize) -> Self {
        self.buffer_samples = v;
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
    /// Random seed (audio noise, jitter, late stamps). Default 1.
    pub fn seed(mut self, v: u64) -> Self {
        self.seed = v;
        self
    }
    /// The sample rate, Hz.
    pub fn sample_rate_hz(&self) -> u32 {
        self.sample_rate
    }
    /// The LTC frame rate.
    pub fn frame_rate(&self) -> FrameRate {
        self.rate
    }
}

/// One sound-card buffer as the host's driver delivered it.
#[derive(Debug, Clone, PartialEq)]
pub struct LtcBuffer {
    /// True LTC instant of the buffer's first sample, ns since the Unix epoch.
    pub first_sample_ltc_ns: i64,
    /// The host clock's true reading at that instant, ns.
    pub first_sample_host_ns: i64,
    /// The stamp the driver gave the buffer (host clock plus jitter and lateness), ns.
    pub stamp_host_ns: i64,
    /// The frames whose decoding this buffer completed.
    pub frames: Vec<TimecodeSample>,
}

/// The sync box's LTC audio arriving at one host, decoded and mapped online.
#[derive(Debug)]
pub struct LtcSource {
    encoder: LtcEncoder,
    sample_rate: u32,
    clock: LtcClock,
    host_clock: LinearClock,
    audio_start_ltc_ns: i64,
    audio_rate: f64,
    samples_done: u64,
    buffer: Vec<f32>,
    pcm: Vec<i16>,
    rng: ChaCha8Rng,
    jitter: Normal<f64>,
    late_probability: f64,
    late_max_ns: f64,
}

impl LtcSource {
    /// Audio from the LTC frame boundary at or before `audio_start_ltc_ns` (ns since the Unix
    /// epoch), read by a host whose clock is `host_clock` (the reference timeline is LTC).
    pub fn new(
        audio_start_ltc_ns: i64,
        host_clock: LinearClock,
        opts: &LtcSourceOptions,
    ) -> Result<Self> {
        if opts.buffer_samples == 0 {
            return Err(SyncError::InvalidOption {
                field: "buffer_samples",
                value: "0".into(),
                reason: "must be >= 1".into(),
            });
        }
        let day_ns = 86_400 * NS_PER_S;
        // Start the audio on the LTC frame boundary at or before the requested instant.
        let since_midnight = audio_start_ltc_ns.rem_euclid(day_ns);
        let frames = opts.rate.ns_to_frames(since_midnight);
        let first_frame_ltc_ns =
            audio_start_ltc_ns - (since_midnight - opts.rate.frames_to_ns(frames));
        let start = Timecode::from_frame_count(frames, opts.rate);
        let audio_rate = 1.0 + opts.audio_clock_ppm * 1e-6;
        // In the sound card's sample domain the LTC runs at speed 1 / audio_rate.
        let encoder = LtcEncoder::new(
            EncoderOptions::new(opts.sample_rate, opts.rate)
                .start(start)
                .speed(1.0 / audio_rate)
                .analog(Some(AnalogModel::new().snr_db(opts.snr_db).seed(opts.seed))),
        )?;
        let date = chrono::DateTime::from_timestamp(first_frame_ltc_ns.div_euclid(NS_PER_S), 0)
            .map(|t| t.date_naive())
            .unwrap_or_default();
        let reader = LtcReader::new(
            ReaderOptions::new(opts.sample_rate, LtcTimebase::new(date))
                .rate(Some(opts.rate))
                .frame_id("ltc"),
        )?;
        let jitter =
            Normal::new(0.0, opts.jitter_us * 1e3).map_err(|e| SyncError::InvalidOption {
                field: "jitter_us",
                value: opts.jitter_us.to_string(),
                reason: e.to_string(),
            })?;
        Ok(Self {
            encoder,
            sample_rate: opts.sample_rate,
            clock: LtcClock::new(reader, OnlineClockMapper::new(MapperOptions::new())?),
            host_clock,
            audio_start_ltc_ns: first_frame_ltc_ns,
            audio_rate,
            samples_done: 0,
            buffer: vec![0.0; opts.buffer_samples],
            pcm: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5eed),
            jitter,
            late_probability: opts.late_probability,
            late_max_ns: opts.late_max_us * 1e3,
        })
    }

    /// LTC instant of the next audio sample not yet read.
    pub fn next_sample_ltc_ns(&self) -> i64 {
        let sr = f64::from(self.encoder_sample_rate());
        self.audio_start_ltc_ns
            + (self.samples_done as f64 * 1e9 / (sr * self.audio_rate)).round() as i64
    }

    fn encoder_sample_rate(&self) -> u32 {
        self.sample_rate
    }

    /// LTC length of one buffer, ns.
    pub fn buffer_ns(&self) -> i64 {
        let sr = f64::from(self.encoder_sample_rate());
        (self.buffer.len() as f64 * 1e9 / (sr * self.audio_rate)).round() as i64
    }

    /// Reads the next buffer: the driver stamps it, the reader decodes it, the mapping learns.
    pub fn read_buffer(&mut self) -> LtcBuffer {
        let first_ltc = self.next_sample_ltc_ns();
        self.encoder.fill(&mut self.buffer);
        let host_ns = self.host_clock.clock_time_ns(first_ltc);
        let mut stamp_ns = host_ns as f64 + self.jitter.sample(&mut self.rng);
        if self.rng.random::<f64>() < self.late_probability {
            stamp_ns += self.rng.random::<f64>() * self.late_max_ns;
        }
        self.pcm = f32_to_i16(&self.buffer);
        let frames = self
            .clock
            .push(stamp_ns.round() as i64, AudioBuffer::I16(&self.pcm));
        self.samples_done += self.buffer.len() as u64;
        LtcBuffer {
            first_sample_ltc_ns: first_ltc,
            first_sample_host_ns: host_ns,
            stamp_host_ns: stamp_ns.round() as i64,
            frames,
        }
    }

    /// Reads every buffer that has fully arrived by LTC instant `ltc_ns`; returns the decoded frames.
    pub fn advance_to(&mut self, ltc_ns: i64) -> Vec<TimecodeSample> {
        let mut frames = Vec::new();
        while self.next_sample_ltc_ns() + self.buffer_ns() <= ltc_ns {
            frames.extend(self.read_buffer().frames);
        }
        frames
    }

    /// The online host-to-LTC mapping.
    pub fn mapping(&self) -> &LtcClock {
        &self.clock
    }
}

/// Options of [`simulate_session`]: how long, and the host and its sound card.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSimOptions {
    duration_s: f64,
    host_offset_ns: i64,
    host_drift_ppm: f64,
    warmup_s: f64,
    source: LtcSourceOptions,
}

impl Default for SessionSimOptions {
    fn default() -> Self {
        Self {
            duration_s: 600.0,
            host_offset_ns: 12_345 * NS_PER_S + 678_901,
            host_drift_ppm: 25.0,
            warmup_s: 2.0,
            source: LtcSourceOptions::default(),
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
    /// Host clock reading minus LTC time of day at the session start, ns. Default 12 345.000 678 901 s.
    pub fn host_offset_ns(mut self, v: i64) -> Self {
        self.host_offset_ns = v;
        self
    }
    /// Host clock rate error against LTC, ppm. Default 25.
    pub fn host_drift_ppm(mut self, v: f64) -> Self {
        self.host_drift_ppm = v;
        self
    }
    /// Seconds before the mapping error is measured. Default 2.
    pub fn warmup_s(mut self, v: f64) -> Self {
        self.warmup_s = v;
        self
    }
    /// The LTC path (sound card, stamps, audio). Default: [`LtcSourceOptions::default`].
    pub fn source(mut self, v: LtcSourceOptions) -> Self {
        self.source = v;
        self
    }
    /// Shorthand for the source's sample rate. Default 48000.
    pub fn sample_rate(mut self, v: u32) -> Self {
        self.source = self.source.sample_rate(v);
        self
    }
    /// Shorthand for the source's stamp jitter, us. Default 50.
    pub fn jitter_us(mut self, v: f64) -> Self {
        self.source = self.source.jitter_us(v);
        self
    }
    /// Shorthand for the source's late-stamp probability. Default 0.02.
    pub fn late_probability(mut self, v: f64) -> Self {
        self.source = self.source.late_probability(v);
        self
    }
    /// Shorthand for the source's SNR, dB. Default 30.
    pub fn snr_db(mut self, v: Option<f64>) -> Self {
        self.source = self.source.snr_db(v);
        self
    }
    /// Shorthand for the source's seed. Default 1.
    pub fn seed(mut self, v: u64) -> Self {
        self.source = self.source.seed(v);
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

/// Runs the simulated session (10:00:00:00 on 2026-12-13 onwards) through [`LtcSource`] and
/// measures the mapping at every buffer's true host time after the warm-up; `progress` is called
/// with the fraction done.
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
    let date = NaiveDate::from_ymd_opt(2026, 12, 13).unwrap_or_default();
    let start_ltc_ns = LtcTimebase::new(date).midnight_ns() + 10 * 3600 * NS_PER_S;
    let host_clock = LinearClock::new(
        opts.host_offset_ns - 10 * 3600 * NS_PER_S,
        opts.host_drift_ppm,
        start_ltc_ns,
    );
    let mut source = LtcSource::new(start_ltc_ns, host_clock, &opts.source)?;
    let end_ltc_ns = start_ltc_ns + (opts.duration_s * 1e9) as i64;
    let warmup_end_ns = start_ltc_ns + (opts.warmup_s * 1e9) as i64;
    let (mut frames, mut queries, mut sq, mut max) = (0u64, 0u64, 0.0f64, 0.0f64);
    let mut buffers = 0u64;
    let mut next_progress = 0.0;
    while source.next_sample_ltc_ns() < end_ltc_ns {
        let b = source.read_buffer();
        buffers += 1;
        frames += b.frames.len() as u64;
        if b.first_sample_ltc_ns > warmup_end_ns {
            // Query the mapping at this buffer's true host time.
            if let Some(mapped) = source.mapping().to_ltc_ns(b.first_sample_host_ns) {
                let err = (mapped - b.first_sample_ltc_ns) as f64;
                sq += err * err;
                max = max.max(err.abs());
                queries += 1;
            }
        }
        let frac =
            (b.first_sample_ltc_ns - start_ltc_ns) as f64 / (end_ltc_ns - start_ltc_ns) as f64;
        if frac >= next_progress {
            progress(frac.min(1.0));
            next_progress += 0.01;
        }
    }
    let samples = buffers * opts.source.buffer_samples as u64;
    let status = source.mapping().status().ok_or_else(|| SyncError::NoLtc {
        samples,
        reason: "the clock mapping never established".into(),
    })?;
    if queries == 0 {
        return Err(SyncError::NoLtc {
            samples,
            reason: "no mapping queries after warm-up".into(),
        });
    }
    progress(1.0);
    Ok(SessionSimReport {
        duration_s: opts.duration_s,
        frames,
        queries,
        mapping_rms_ns: (sq / queries as f64).sqrt(),
        mapping_max_ns: max,
        status,
    })
}
