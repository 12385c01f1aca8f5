//! Streaming LTC decoder (hand-written): audio in chunks, frames out with the sub-sample
//! position of each frame's first transition.
//!
//! Stages, per sample:
//! 1. **Levels.** The high and low plateau levels are estimated from the middle half of each
//!    detected half-cycle (exponential average), so the slicing threshold is their midpoint:
//!    immune to DC offset, gain changes and polarity. If no transition is seen for 3 ms the
//!    levels re-initialise from the last 2 ms of audio (handles sudden level drops, dropouts).
//! 2. **Edges.** A transition is confirmed when the signal passes the midpoint plus a hysteresis
//!    of 30 % of the half-swing; its time is the linear interpolation of the last midpoint
//!    crossing before confirmation.
//! 3. **Bits.** Intervals between transitions are classified against a tracked bit period
//!    (learnt from the first 24 intervals, which are then decoded too): about one period is a `0`, two halves are a
//!    `1`. Anything else resets the bit stream.
//! 4. **Frames.** An 80-bit window ending in the sync word (or, for reverse play, starting in the
//!    reversed sync word) with valid BCD becomes a frame. The frame start is the value at bit 0
//!    of a least-squares line through all of the frame's transition times against their bit
//!    index (bit starts at `b`, mid-bit transitions of ones at `b + 0.5`); this averages the
//!    timing noise of 80-160 edges and follows +-10 % speed.
//!
//! Positions are in samples since the first sample pushed; sample `n` is at time `n`.

use serde::{Deserialize, Serialize};

use crate::error::{Result, SyncError};
use crate::ltc::frame::{LTC_BITS, LtcFrame, SYNC_WORD_FORWARD, SYNC_WORD_REVERSE, reverse_bits80};
use crate::timecode::{FrameRate, Timecode};

const RING: usize = 2048;
const RING_MASK: u64 = RING as u64 - 1;
const BOOTSTRAP_INTERVALS: usize = 24;
const HYSTERESIS: f32 = 0.3;
const LEVEL_ALPHA: f32 = 0.2;
const PERIOD_ALPHA: f64 = 1.0 / 16.0;

/// Options of [`LtcDecoder`].
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderOptions {
    sample_rate: u32,
    rate: Option<FrameRate>,
    min_amplitude: f32,
}

impl DecoderOptions {
    /// Options for audio at `sample_rate` Hz.
    pub fn new(sample_rate: u32) -> Self {
        Self {
            sample_rate,
            rate: None,
            min_amplitude: 0.002,
        }
    }
    /// The expected frame rate; `None` infers it: the drop-frame flag means 29.97; otherwise the
    /// last frame number before a wrap to the next second (23, 24 or 29) decides, and until the
    /// first wrap the nominal rate nearest the measured frame duration that is consistent with
    /// the highest frame number seen (so off-speed audio may be labelled with a wrong rate for
    /// up to one second). Default `None`.
    pub fn rate(mut self, rate: Option<FrameRate>) -> Self {
        self.rate = rate;
        self
    }
    /// Smallest half peak-to-peak amplitude (full scale = 1.0) treated as signal; below it the
    /// input counts as silence. Default 0.002 (-54 dBFS).
    pub fn min_amplitude(mut self, min_amplitude: f32) -> Self {
        self.min_amplitude = min_amplitude;
        self
    }
}

/// One decoded frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DecodedFrame {
    /// The frame content, interpreted at `rate`.
    pub frame: LtcFrame,
    /// The raw 80 bits in transmission order (bit `i` = frame bit `i`).
    pub bits: u128,
    /// The frame rate (given or inferred).
    pub rate: FrameRate,
    /// The timecode label, or `None` when the fields are invalid at `rate`.
    pub timecode: Option<Timecode>,
    /// Sample position of the frame's first transition (the start of bit 0). For reverse play
    /// this is still the transition that begins bit 0 in forward time, which is the frame's last
    /// transition in the reversed audio.
    pub start_sample: f64,
    /// Measured frame duration in samples.
    pub samples_per_frame: f64,
    /// Whether the frame was read from audio playing backwards.
    pub reverse: bool,
    /// Whether the polarity-correction bit gives even parity.
    pub parity_ok: bool,
    /// RMS distance of the frame's transitions from the fitted line, in samples.
    pub timing_residual_samples: f64,
    /// Half peak-to-peak amplitude of the signal (full scale = 1.0).
    pub amplitude: f32,
}

/// Counters describing what the decoder has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DecoderStats {
    /// Samples pushed.
    pub samples: u64,
    /// Largest absolute sample value.
    pub peak: f32,
    /// Transitions detected.
    pub edges: u64,
    /// Bits decoded.
    pub bits: u64,
    /// Intervals that fit no bit pattern (bit stream resets).
    pub bit_errors: u64,
    /// 80-bit windows with a sync word.
    pub sync_words: u64,
    /// Frames emitted.
    pub frames: u64,
    /// Sync words whose frame had invalid fields or inconsistent timing.
    pub rejected_frames: u64,
}

#[derive(Debug, Clone, Copy, Default)]
struct BitTimes {
    start: f64,
    mid: Option<f64>,
}

/// The streaming decoder.
#[derive(Debug)]
pub struct LtcDecoder {
    opts: DecoderOptions,
    init_len: usize,
    timeout: u64,
    ring: Box<[f32; RING]>,
    n: u64,
    // Levels.
    levels: Option<(f32, f32)>,
    init_buf: Vec<f32>,
    high_side: Option<bool>,
    last_edge_index: u64,
    last_edge_time: Option<f64>,
    // Bits.
    boot_edges: Vec<f64>,
    period: Option<f64>,
    pending_half: Option<f64>,
    reg: u128,
    valid_bits: usize,
    bit_times: Box<[BitTimes; 128]>,
    bit_counter: u64,
    // Frames.
    max_frame_number: u8,
    /// (frames, seconds) of the previous frame, for spotting the wrap to the next second.
    last_label: Option<(u8, u8)>,
    /// Frames per second seen at a wrap (last frame number + 1).
    wrap_fps: Option<u8>,
    stats: DecoderStats,
}

impl LtcDecoder {
    /// A new decoder; errors name the invalid option.
    pub fn new(opts: DecoderOptions) -> Result<Self> {
        if !(8000..=768_000).contains(&opts.sample_rate) {
            return Err(SyncError::InvalidOption {
                field: "sample_rate",
                value: opts.sample_rate.to_string(),
                reason: "LTC decoding needs 8000..=768000 Hz".into(),
            });
        }
        if !(opts.min_amplitude.is_finite() && opts.min_amplitude > 0.0 && opts.min_amplitude < 1.0)
        {
            return Err(SyncError::InvalidOption {
                field: "min_amplitude",
                value: opts.min_amplitude.to_string(),
                reason: "must be in (0, 1)".into(),
            });
        }
        let rate = f64::from(opts.sample_rate);
        Ok(Self {
            init_len: ((0.002 * rate) as usize).min(RING / 2),
            timeout: ((0.003 * rate) as u64).min(RING as u64 / 2),
            ring: Box::new([0.0; RING]),
            n: 0,
            levels: None,
            init_buf: Vec::new(),
            high_side: None,
            last_edge_index: 0,
            last_edge_time: None,
            boot_edges: Vec::with_capacity(BOOTSTRAP_INTERVALS + 1),
            period: None,
            pending_half: None,
            reg: 0,
            valid_bits: 0,
            bit_times: Box::new([BitTimes::default(); 128]),
            bit_counter: 0,
            max_frame_number: 0,
            last_label: None,
            wrap_fps: None,
            stats: DecoderStats::default(),
            opts,
        })
    }

    /// The sample rate the decoder was built for.
    pub fn sample_rate(&self) -> u32 {
        self.opts.sample_rate
    }

    /// Index of the next sample to be pushed.
    pub fn position(&self) -> u64 {
        self.n
    }

    /// What the decoder has seen so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Decode float samples (full scale +-1.0; NaN and infinities count as 0), appending
    /// finished frames to `out`.
    pub fn push_f32(&mut self, samples: &[f32], out: &mut Vec<DecodedFrame>) {
        for &x in samples {
            let x = if x.is_finite() { x } else { 0.0 };
            self.push_sample(x, out);
        }
    }

    /// Decode 16-bit samples, appending finished frames to `out`.
    pub fn push_i16(&mut self, samples: &[i16], out: &mut Vec<DecodedFrame>) {
        for &x in samples {
            self.push_sample(f32::from(x) / 32768.0, out);
        }
    }

    /// `Ok` when at least one frame was decoded, otherwise [`SyncError::NoLtc`] saying why.
    pub fn check_usable(&self) -> Result<()> {
        let s = &self.stats;
        if s.frames > 0 {
            return Ok(());
        }
        let reason = if s.samples == 0 {
            "no audio".to_string()
        } else if s.peak < self.opts.min_amplitude {
            let db = 20.0 * f64::from(s.peak).log10();
            format!(
                "signal is silent (peak {db:.1} dBFS, below the {:.1} dBFS threshold)",
                20.0 * f64::from(self.opts.min_amplitude).log10()
            )
        } else if s.bits < LTC_BITS as u64 {
            format!(
                "{} transitions but only {} bits: the audio is not a biphase-mark signal (noise?)",
                s.edges, s.bits
            )
        } else if s.sync_words == 0 {
            format!(
                "{} bits decoded ({} bit errors) but no LTC sync word",
                s.bits, s.bit_errors
            )
        } else {
            format!(
                "{} sync words found but every frame had invalid fields or timing",
                s.sync_words
            )
        };
        Err(SyncError::NoLtc {
            samples: s.samples,
            reason,
        })
    }

    fn push_sample(&mut self, x: f32, out: &mut Vec<DecodedFrame>) {
        self.stats.samples += 1;
        self.stats.peak = self.stats.peak.max(x.abs());
        if self.levels.is_none() {
            self.init_buf.push(x);
            self.n += 1;
            if self.init_buf.len() >= self.init_len {
                let buf = std::mem::take(&mut self.init_buf);
                let first = self.n - buf.len() as u64;
                if self.init_levels(&buf) {
                    for (i, &v) in buf.iter().enumerate() {
                        self.detect(v, first + i as u64, out);
                    }
                } else {
                    for (i, &v) in buf.iter().enumerate() {
                        self.ring[((first + i as u64) & RING_MASK) as usize] = v;
                    }
                    self.init_buf = buf;
                    self.init_buf.clear();
                }
            }
            return;
        }
        let n = self.n;
        self.n += 1;
        self.detect(x, n, out);
    }

    /// Set the levels from a block of samples; false when the block is silent.
    fn init_levels(&mut self, buf: &[f32]) -> bool {
        let (lo, hi) = buf
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        if hi - lo < 2.0 * self.opts.min_amplitude || hi.is_nan() || lo.is_nan() {
            return false;
        }
        self.levels = Some((lo, hi));
        self.high_side = None;
        true
    }

    fn reset_bits(&mut self) {
        self.pending_half = None;
        self.valid_bits = 0;
    }

    fn detect(&mut self, x: f32, n: u64, out: &mut Vec<DecodedFrame>) {
        self.ring[(n & RING_MASK) as usize] = x;
        let Some((lo, hi)) = self.levels else { return };
        let mid = 0.5 * (lo + hi);
        let h = HYSTERESIS * 0.5 * (hi - lo);
        match self.high_side {
            None => {
                if x > mid + h {
                    self.high_side = Some(true);
                } else if x < mid - h {
                    self.high_side = Some(false);
                }
                self.last_edge_index = n;
            }
            Some(high) => {
                let crossed = if high { x < mid - h } else { x > mid + h };
                if crossed {
                    let t = self.crossing_time(n, mid, !high);
                    self.update_level(high, t);
                    self.high_side = Some(!high);
                    self.last_edge_index = n;
                    self.stats.edges += 1;
                    self.on_edge(t, out);
                } else if n - self.last_edge_index > self.timeout {
                    self.on_timeout(n);
                }
            }
        }
    }

    fn on_timeout(&mut self, n: u64) {
        tracing::debug!(
            "no LTC transition for {} samples at sample {n}: re-initialising levels",
            self.timeout
        );
        self.reset_bits();
        self.last_edge_time = None;
        self.last_edge_index = n;
        let len = self.init_len as u64;
        let block: Vec<f32> = (n + 1 - len..=n)
            .map(|i| self.ring[(i & RING_MASK) as usize])
            .collect();
        if !self.init_levels(&block) {
            self.levels = None;
            self.init_buf.clear();
        }
    }

    /// Time of the last midpoint crossing at or before sample `n`, interpolated linearly.
    fn crossing_time(&self, n: u64, mid: f32, rising: bool) -> f64 {
        let floor = self.last_edge_index.max(n.saturating_sub(64));
        let mut m = n;
        while m > floor {
            let a = self.ring[((m - 1) & RING_MASK) as usize];
            let b = self.ring[(m & RING_MASK) as usize];
            let crosses = if rising {
                a <= mid && b > mid
            } else {
                a >= mid && b < mid
            };
            if crosses {
                let frac = f64::from((mid - a) / (b - a));
                return (m - 1) as f64 + frac.clamp(0.0, 1.0);
            }
            m -= 1;
        }
        n as f64 - 0.5
    }

    /// Update the plateau level of the half-cycle that just ended at time `t_end`.
    fn update_level(&mut self, was_high: bool, t_end: f64) {
        let (Some(t_start), Some((lo, hi))) = (self.last_edge_time, self.levels) else {
            return;
        };
        let q = 0.25 * (t_end - t_start);
        let a = (t_start + q).ceil() as u64;
        let b = (t_end - q).floor() as u64;
        if b < a || b - a >= RING as u64 / 2 {
            return;
        }
        let mut sum = 0.0f32;
        for i in a..=b {
            sum += self.ring[(i & RING_MASK) as usize];
        }
        let mean = sum / (b - a + 1) as f32;
        let (mut lo, mut hi) = (lo, hi);
        if was_high {
            hi += LEVEL_ALPHA * (mean - hi);
        } else {
            lo += LEVEL_ALPHA * (mean - lo);
        }
        if hi - lo >= 2.0 * self.opts.min_amplitude {
            self.levels = Some((lo, hi));
        }
    }

    fn on_edge(&mut self, t: f64, out: &mut Vec<DecodedFrame>) {
        let Some(prev) = self.last_edge_time.replace(t) else {
            self.boot_edges.clear();
            self.boot_edges.push(t);
            return;
        };
        if self.period.is_none() {
            self.bootstrap(prev, t, out);
            return;
        }
        self.on_interval(prev, t, out);
    }

    fn on_interval(&mut self, prev: f64, t: f64, out: &mut Vec<DecodedFrame>) {
        let Some(period) = self.period else { return };
        let d = t - prev;
        let ratio = d / period;
        if (0.3..0.72).contains(&ratio) {
            match self.pending_half.take() {
                None => self.pending_half = Some(prev),
                Some(start) => {
                    self.period = Some(period + PERIOD_ALPHA * (t - start - period));
                    self.push_bit(true, start, Some(prev), out);
                }
            }
        } else if (0.78..1.35).contains(&ratio) {
            if self.pending_half.is_some() {
                self.bit_error();
                return;
            }
            self.period = Some(period + PERIOD_ALPHA * (d - period));
            self.push_bit(false, prev, None, out);
        } else {
            self.bit_error();
            if !(0.3..1.35).contains(&ratio) {
                // Far outside: the bit period may be lost; re-learn it from this edge on.
                self.period = None;
                self.boot_edges.clear();
                self.boot_edges.push(t);
            }
        }
    }

    fn bit_error(&mut self) {
        self.stats.bit_errors += 1;
        self.reset_bits();
    }

    /// Learn the bit period from the first intervals, then decode them.
    fn bootstrap(&mut self, prev: f64, t: f64, out: &mut Vec<DecodedFrame>) {
        let max_period = f64::from(self.opts.sample_rate) / (20.0 * LTC_BITS as f64);
        if t - prev > 1.2 * max_period || self.boot_edges.is_empty() {
            self.boot_edges.clear();
            self.boot_edges.push(t);
            return;
        }
        self.boot_edges.push(t);
        if self.boot_edges.len() <= BOOTSTRAP_INTERVALS {
            return;
        }
        let intervals: Vec<f64> = self.boot_edges.windows(2).map(|w| w[1] - w[0]).collect();
        let (min, max) = intervals
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
        if !(1.6..2.6).contains(&(max / min)) {
            self.boot_edges.remove(0);
            return;
        }
        let split = 0.5 * (min + max);
        let (mut long_sum, mut long_n, mut short_sum, mut short_n) = (0.0, 0usize, 0.0, 0usize);
        for &v in &intervals {
            if v > split {
                long_sum += v;
                long_n += 1;
            } else {
                short_sum += 2.0 * v;
                short_n += 1;
            }
        }
        self.period = Some((long_sum + short_sum) / (long_n + short_n) as f64);
        self.reset_bits();
        let edges = std::mem::take(&mut self.boot_edges);
        for w in edges.windows(2) {
            self.on_interval(w[0], w[1], out);
        }
    }

    fn push_bit(&mut self, one: bool, start: f64, mid: Option<f64>, out: &mut Vec<DecodedFrame>) {
        self.stats.bits += 1;
        self.reg = (self.reg >> 1) | (u128::from(one) << (LTC_BITS - 1));
        self.bit_times[(self.bit_counter & 127) as usize] = BitTimes { start, mid };
        self.bit_counter += 1;
        self.valid_bits += 1;
        if self.valid_bits < LTC_BITS {
            return;
        }
        let reg = self.reg & ((1u128 << LTC_BITS) - 1);
        if (reg >> 64) as u16 == SYNC_WORD_FORWARD {
            self.stats.sync_words += 1;
            self.emit(reg, false, out);
        } else if reg as u16 == SYNC_WORD_REVERSE {
            self.stats.sync_words += 1;
            self.emit(reverse_bits80(reg), true, out);
        }
    }

    /// Least-squares line through the window's transitions: (time at index 0, slope, residual).
    fn fit_window(&self) -> (f64, f64, f64) {
        let first = self.bit_counter - LTC_BITS as u64;
        let t0 = self.bit_times[(first & 127) as usize].start;
        let (mut sw, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut points = [(0.0f64, 0.0f64); 2 * LTC_BITS];
        let mut np = 0;
        for j in 0..LTC_BITS as u64 {
            let bt = self.bit_times[((first + j) & 127) as usize];
            points[np] = (j as f64, bt.start - t0);
            np += 1;
            if let Some(m) = bt.mid {
                points[np] = (j as f64 + 0.5, m - t0);
                np += 1;
            }
        }
        for &(x, y) in &points[..np] {
            sw += 1.0;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let slope = (sw * sxy - sx * sy) / (sw * sxx - sx * sx);
        let intercept = (sy - slope * sx) / sw;
        let ss: f64 = points[..np]
            .iter()
            .map(|&(x, y)| (y - intercept - slope * x).powi(2))
            .sum();
        (t0 + intercept, slope, (ss / sw).sqrt())
    }

    fn infer_rate(&mut self, frame: &LtcFrame, samples_per_frame: f64) -> FrameRate {
        if let Some(rate) = self.opts.rate {
            return rate;
        }
        if frame.drop_frame {
            return FrameRate::Fps2997Df;
        }
        self.max_frame_number = self.max_frame_number.max(frame.frames);
        // A wrap to the next second (forward: last..=0; reverse: 0..=last) names the rate.
        let label = (frame.frames, frame.seconds);
        if let Some((f_prev, s_prev)) = self.last_label.replace(label) {
            let (last, first) = if label.0 == 0 && (s_prev + 1) % 60 == label.1 {
                (f_prev, 0)
            } else if f_prev == 0 && (label.1 + 1) % 60 == s_prev {
                (label.0, 0)
            } else {
                (0, 1)
            };
            if first == 0 && matches!(last, 23 | 24 | 29) {
                self.wrap_fps = Some(last + 1);
            }
        }
        match self.wrap_fps {
            Some(24) => return FrameRate::Fps24,
            Some(25) => return FrameRate::Fps25,
            Some(30) => return FrameRate::Fps30,
            _ => {}
        }
        let fps = f64::from(self.opts.sample_rate) / samples_per_frame;
        [FrameRate::Fps24, FrameRate::Fps25, FrameRate::Fps30]
            .into_iter()
            .filter(|r| u32::from(self.max_frame_number) < r.nominal_fps())
            .min_by(|a, b| {
                let ea = (fps / a.fps()).ln().abs();
                let eb = (fps / b.fps()).ln().abs();
                ea.total_cmp(&eb)
            })
            .unwrap_or(FrameRate::Fps30)
    }

    fn emit(&mut self, bits: u128, reverse: bool, out: &mut Vec<DecodedFrame>) {
        let (t_first, slope, residual) = self.fit_window();
        let samples_per_frame = slope * LTC_BITS as f64;
        let fps = f64::from(self.opts.sample_rate) / samples_per_frame;
        if !(18.0..36.0).contains(&fps) || residual > 0.15 * slope {
            self.stats.rejected_frames += 1;
            return;
        }
        // Interpret with a provisional rate first: the 25 fps flag layout only moves flag bits,
        // which do not affect the BCD validity check.
        let Some(provisional) =
            LtcFrame::from_bits(bits, self.opts.rate.unwrap_or(FrameRate::Fps30))
        else {
            self.stats.rejected_frames += 1;
            return;
        };
        let rate = self.infer_rate(&provisional, samples_per_frame);
        let frame = LtcFrame::from_bits(bits, rate).unwrap_or(provisional);
        let start_sample = if reverse {
            t_first + slope * LTC_BITS as f64
        } else {
            t_first
        };
        let amplitude = self.levels.map_or(0.0, |(lo, hi)| 0.5 * (hi - lo));
        self.stats.frames += 1;
        out.push(DecodedFrame {
            frame,
            bits,
            rate,
            timecode: frame.timecode(rate),
            start_sample,
            samples_per_frame,
            reverse,
            parity_ok: frame.parity_ok(rate),
            timing_residual_samples: residual,
            amplitude,
        });
    }
}

/// Decode a whole buffer of float samples: every frame, or [`SyncError::NoLtc`] when there is
/// none.
pub fn decode_all(opts: DecoderOptions, samples: &[f32]) -> Result<Vec<DecodedFrame>> {
    let mut dec = LtcDecoder::new(opts)?;
    let mut out = Vec::new();
    dec.push_f32(samples, &mut out);
    dec.check_usable()?;
    Ok(out)
}
