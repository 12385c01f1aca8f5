//! LTC encoder: 80-bit frames rendered as biphase-mark audio at any sample rate, with sub-sample
//! edge placement and an optional analogue model of a sync box output (rise time, gain, DC
//! offset, noise).
//!
//! Sample `n` of the output is the continuous signal at time `n` (in samples). Frame `k` starts
//! (its first transition, the start of bit 0) at exactly
//! `start_offset_samples + k * sample_rate / (fps * speed)`. Each transition is centred on its
//! ideal time, so the mid-level crossing sits exactly at the true edge:
//! * without the analogue model, a linear ramp 2 samples wide (a narrower edge would quantise
//!   to whole samples and lose its sub-sample position);
//! * with it, a raised-cosine edge whose 10 %-90 % rise time is the configured one (at least 2
//!   samples wide), which a decoder interpolating linearly between samples does not fit exactly.

use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::error::{Result, SyncError};
use crate::ltc::frame::{LTC_BITS, LtcFrame};
use crate::timecode::{FrameRate, Timecode};

/// Fraction of a raised-cosine edge's width between its 10 % and 90 % points:
/// `(acos(-0.8) - acos(0.8)) / pi`.
const COSINE_10_90: f64 = 0.590_334_470_601_733;

/// The analogue output stage of a simulated sync box.
#[derive(Debug, Clone, PartialEq)]
pub struct AnalogModel {
    rise_time_us: f64,
    gain: f64,
    dc_offset: f64,
    snr_db: Option<f64>,
    seed: u64,
}

impl Default for AnalogModel {
    fn default() -> Self {
        Self {
            rise_time_us: 40.0,
            gain: 1.0,
            dc_offset: 0.0,
            snr_db: None,
            seed: 0,
        }
    }
}

impl AnalogModel {
    /// A model with the defaults stated on each setter.
    pub fn new() -> Self {
        Self::default()
    }
    /// 10 %-90 % rise time of each transition in microseconds (SMPTE 12M: 40 +- 10). Default 40.
    pub fn rise_time_us(mut self, rise_time_us: f64) -> Self {
        self.rise_time_us = rise_time_us;
        self
    }
    /// Linear gain applied to the signal. Default 1.0.
    pub fn gain(mut self, gain: f64) -> Self {
        self.gain = gain;
        self
    }
    /// DC offset added after the gain, in full-scale units. Default 0.0.
    pub fn dc_offset(mut self, dc_offset: f64) -> Self {
        self.dc_offset = dc_offset;
        self
    }
    /// Signal-to-noise ratio of added white Gaussian noise in dB (signal power over noise power);
    /// `None` adds no noise. Default `None`.
    pub fn snr_db(mut self, snr_db: Option<f64>) -> Self {
        self.snr_db = snr_db;
        self
    }
    /// Seed of the noise generator. Default 0.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// Options of [`LtcEncoder`].
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderOptions {
    sample_rate: u32,
    rate: FrameRate,
    start: Timecode,
    user_bits: u32,
    color_frame: bool,
    binary_group_flags: u8,
    amplitude: f64,
    speed: f64,
    start_offset_samples: f64,
    invert: bool,
    analog: Option<AnalogModel>,
}

impl EncoderOptions {
    /// Options for `rate` at `sample_rate` Hz, starting at 00:00:00:00.
    pub fn new(sample_rate: u32, rate: FrameRate) -> Self {
        Self {
            sample_rate,
            rate,
            start: Timecode::midnight(rate),
            user_bits: 0,
            color_frame: false,
            binary_group_flags: 0,
            amplitude: 0.5,
            speed: 1.0,
            start_offset_samples: 0.0,
            invert: false,
            analog: None,
        }
    }
    /// Timecode of the first frame (its rate is replaced by the encoder's rate). Default midnight.
    pub fn start(mut self, start: Timecode) -> Self {
        self.start = Timecode {
            rate: self.rate,
            ..start
        };
        self
    }
    /// User bits of every frame (group 1 in the lowest nibble). Default 0.
    pub fn user_bits(mut self, user_bits: u32) -> Self {
        self.user_bits = user_bits;
        self
    }
    /// Colour-frame flag of every frame. Default false.
    pub fn color_frame(mut self, color_frame: bool) -> Self {
        self.color_frame = color_frame;
        self
    }
    /// Binary group flags BGF0..BGF2 (bits 0..2). Default 0.
    pub fn binary_group_flags(mut self, flags: u8) -> Self {
        self.binary_group_flags = flags & 0b111;
        self
    }
    /// Peak amplitude in full-scale units before the analogue model. Default 0.5 (-6 dBFS).
    pub fn amplitude(mut self, amplitude: f64) -> Self {
        self.amplitude = amplitude;
        self
    }
    /// Playback speed (1.0 = real time; 1.1 = 10 % fast). Default 1.0.
    pub fn speed(mut self, speed: f64) -> Self {
        self.speed = speed;
        self
    }
    /// Position in samples of the first frame's first transition. Default 0.0.
    pub fn start_offset_samples(mut self, offset: f64) -> Self {
        self.start_offset_samples = offset;
        self
    }
    /// Invert the waveform (frames start with a falling instead of a rising edge). Default false.
    pub fn invert(mut self, invert: bool) -> Self {
        self.invert = invert;
        self
    }
    /// Analogue output model; `None` renders ideal 2-sample transitions at unit gain, no offset,
    /// no noise. Default `None`.
    pub fn analog(mut self, analog: Option<AnalogModel>) -> Self {
        self.analog = analog;
        self
    }
    /// The configured frame rate.
    pub fn rate(&self) -> FrameRate {
        self.rate
    }
    /// The configured sample rate in Hz.
    pub fn sample_rate(&self) -> u32 {
        self.sample_rate
    }
}

/// One frame as the encoder emitted it: the ground truth for decoder tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncodedFrame {
    /// Index of the frame since the encoder started.
    pub index: u64,
    /// The frame content.
    pub frame: LtcFrame,
    /// The timecode label.
    pub timecode: Timecode,
    /// Exact position (in samples) of the frame's first transition.
    pub start_sample: f64,
}

/// A streaming LTC encoder (hand-written; see the module docs for the waveform model).
#[derive(Debug)]
pub struct LtcEncoder {
    opts: EncoderOptions,
    samples_per_frame: f64,
    ramp_width: f64,
    cosine_edges: bool,
    /// Edges not yet fully settled: (time in samples, level change).
    edges: VecDeque<(f64, f64)>,
    settled_level: f64,
    generated_level: f64,
    next_frame: u64,
    next_sample: u64,
    noise: Option<(ChaCha8Rng, Normal<f64>)>,
    gain: f64,
    dc_offset: f64,
}

impl LtcEncoder {
    /// A new encoder; errors name the out-of-range option.
    pub fn new(opts: EncoderOptions) -> Result<Self> {
        let bad = |field: &'static str, value: String, reason: &str| SyncError::InvalidOption {
            field,
            value,
            reason: reason.to_string(),
        };
        if opts.sample_rate < 8000 {
            return Err(bad(
                "sample_rate",
                opts.sample_rate.to_string(),
                "must be at least 8000 Hz",
            ));
        }
        if !(opts.speed.is_finite() && opts.speed > 0.1 && opts.speed < 10.0) {
            return Err(bad("speed", opts.speed.to_string(), "must be in (0.1, 10)"));
        }
        if !(opts.amplitude.is_finite() && opts.amplitude > 0.0 && opts.amplitude <= 1.0) {
            return Err(bad(
                "amplitude",
                opts.amplitude.to_string(),
                "must be in (0, 1]",
            ));
        }
        if !opts.start_offset_samples.is_finite() || opts.start_offset_samples < 0.0 {
            return Err(bad(
                "start_offset_samples",
                opts.start_offset_samples.to_string(),
                "must be finite and >= 0",
            ));
        }
        let samples_per_frame =
            opts.rate.samples_per_frame(f64::from(opts.sample_rate)) / opts.speed;
        let half_bit = samples_per_frame / (2 * LTC_BITS) as f64;
        let min_width = 2.0f64.min(half_bit);
        let (ramp_width, gain, dc_offset, noise) = match &opts.analog {
            None => (min_width, 1.0, 0.0, None),
            Some(a) => {
                if !(a.rise_time_us.is_finite() && a.rise_time_us >= 0.0) {
                    return Err(bad(
                        "rise_time_us",
                        a.rise_time_us.to_string(),
                        "must be >= 0",
                    ));
                }
                let rise_samples = a.rise_time_us * 1e-6 * f64::from(opts.sample_rate);
                // A raised cosine rises from 10 % to 90 % over 0.5903 of its width.
                let width = (rise_samples / COSINE_10_90).max(min_width);
                if width > half_bit {
                    return Err(bad(
                        "rise_time_us",
                        a.rise_time_us.to_string(),
                        &format!("ramp of {width:.1} samples exceeds half a bit ({half_bit:.1})"),
                    ));
                }
                let noise = match a.snr_db {
                    None => None,
                    Some(snr) if snr.is_finite() => {
                        let sigma = opts.amplitude * a.gain.abs() / 10f64.powf(snr / 20.0);
                        let normal = Normal::new(0.0, sigma)
                            .map_err(|e| bad("snr_db", snr.to_string(), &e.to_string()))?;
                        Some((ChaCha8Rng::seed_from_u64(a.seed), normal))
                    }
                    Some(snr) => return Err(bad("snr_db", snr.to_string(), "must be finite")),
                };
                (width, a.gain, a.dc_offset, noise)
            }
        };
        let low = if opts.invert {
            opts.amplitude
        } else {
            -opts.amplitude
        };
        Ok(Self {
            samples_per_frame,
            ramp_width,
            cosine_edges: opts.analog.is_some(),
            edges: VecDeque::new(),
            settled_level: low,
            generated_level: low,
            next_frame: 0,
            next_sample: 0,
            noise,
            gain,
            dc_offset,
            opts,
        })
    }

    /// Samples per frame after the speed factor.
    pub fn samples_per_frame(&self) -> f64 {
        self.samples_per_frame
    }

    /// Exact position of frame `index`'s first transition, in samples.
    pub fn frame_start_sample(&self, index: u64) -> f64 {
        self.opts.start_offset_samples + index as f64 * self.samples_per_frame
    }

    /// The frame the encoder emits as number `index`.
    pub fn frame(&self, index: u64) -> EncodedFrame {
        let timecode = self.opts.start.add_frames(index as i64);
        let mut frame = LtcFrame::from_timecode(&timecode);
        frame.user_bits = self.opts.user_bits;
        frame.color_frame = self.opts.color_frame;
        frame.binary_group_flags = self.opts.binary_group_flags;
        frame.set_polarity_correction(self.opts.rate);
        EncodedFrame {
            index,
            frame,
            timecode,
            start_sample: self.frame_start_sample(index),
        }
    }

    /// Index of the next sample [`fill`](Self::fill) produces.
    pub fn position(&self) -> u64 {
        self.next_sample
    }

    fn push_frame_edges(&mut self) {
        let f = self.frame(self.next_frame);
        let bits = f.frame.to_bits(self.opts.rate);
        let bit_len = self.samples_per_frame / LTC_BITS as f64;
        for b in 0..LTC_BITS {
            let t = f.start_sample + b as f64 * bit_len;
            self.toggle_at(t);
            if (bits >> b) & 1 == 1 {
                self.toggle_at(t + 0.5 * bit_len);
            }
        }
        self.next_frame += 1;
    }

    fn toggle_at(&mut self, t: f64) {
        let new = -self.generated_level;
        self.edges.push_back((t, new - self.generated_level));
        self.generated_level = new;
    }

    /// Render the next `out.len()` samples.
    pub fn fill(&mut self, out: &mut [f32]) {
        let half = 0.5 * self.ramp_width;
        for slot in out.iter_mut() {
            let t = self.next_sample as f64;
            while self.edges.back().is_none_or(|&(e, _)| e - half <= t + 1.0) {
                self.push_frame_edges();
            }
            while let Some(&(e, d)) = self.edges.front() {
                if e + half <= t {
                    self.settled_level += d;
                    self.edges.pop_front();
                } else {
                    break;
                }
            }
            let mut v = self.settled_level;
            for &(e, d) in &self.edges {
                if e - half >= t {
                    break;
                }
                let u = (t - e) / self.ramp_width + 0.5;
                v += d * if self.cosine_edges {
                    0.5 - 0.5 * (std::f64::consts::PI * u).cos()
                } else {
                    u
                };
            }
            v = v * self.gain + self.dc_offset;
            if let Some((rng, normal)) = &mut self.noise {
                v += normal.sample(rng);
            }
            *slot = v.clamp(-1.0, 1.0) as f32;
            self.next_sample += 1;
        }
    }

    /// Render `n` samples into a new vector.
    pub fn render(&mut self, n: usize) -> Vec<f32> {
        let mut v = vec![0.0; n];
        self.fill(&mut v);
        v
    }

    /// The frames whose first transition lies in `[0, up_to_sample)`.
    pub fn frames_before(&self, up_to_sample: f64) -> Vec<EncodedFrame> {
        (0..)
            .map(|k| self.frame(k))
            .take_while(|f| f.start_sample < up_to_sample)
            .collect()
    }
}

/// Encode `duration_s` seconds with `opts`: the audio and the frames that are complete within it
/// (including the transition that ends them, which is the next frame's first).
pub fn encode_duration(
    opts: EncoderOptions,
    duration_s: f64,
) -> Result<(Vec<f32>, Vec<EncodedFrame>)> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(SyncError::InvalidOption {
            field: "duration",
            value: duration_s.to_string(),
            reason: "must be a positive number of seconds".into(),
        });
    }
    let n = (duration_s * f64::from(opts.sample_rate)).round() as usize;
    let mut enc = LtcEncoder::new(opts)?;
    let audio = enc.render(n);
    let spf = enc.samples_per_frame();
    let frames = enc.frames_before(n as f64 - spf - 2.0);
    Ok((audio, frames))
}

/// Convert `[-1, 1]` float samples to i16 with rounding and clipping.
pub fn f32_to_i16(samples: &[f32]) -> Vec<i16> {
    samples
        .iter()
        .map(|&s| (f64::from(s) * 32767.0).round().clamp(-32768.0, 32767.0) as i16)
        .collect()
}
