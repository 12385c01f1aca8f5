//! The LTC reader device logic: sound-card buffers stamped with the host clock in, decoded
//! frames stamped with the host time of their first transition out.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::clock::LtcTimebase;
use crate::error::Result;
use crate::ltc::decoder::{DecodedFrame, DecoderOptions, LtcDecoder};
use crate::ltc::frame::LtcFrame;
use crate::timecode::{FrameRate, NS_PER_S, Timecode};

/// One sound-card buffer of mono samples.
#[derive(Debug, Clone, Copy)]
pub enum AudioBuffer<'a> {
    /// 16-bit PCM.
    I16(&'a [i16]),
    /// Float, full scale +-1.0.
    F32(&'a [f32]),
}

impl AudioBuffer<'_> {
    /// Number of samples.
    pub fn len(&self) -> usize {
        match self {
            Self::I16(s) => s.len(),
            Self::F32(s) => s.len(),
        }
    }
    /// Whether the buffer holds no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Options of [`LtcReader`].
#[derive(Debug, Clone, PartialEq)]
pub struct ReaderOptions {
    sample_rate: u32,
    rate: Option<FrameRate>,
    timebase: LtcTimebase,
    frame_id: String,
}

impl ReaderOptions {
    /// A reader of audio at `sample_rate` Hz whose timecode is time of day on `timebase`'s date.
    pub fn new(sample_rate: u32, timebase: LtcTimebase) -> Self {
        Self {
            sample_rate,
            rate: None,
            timebase,
            frame_id: "ltc".to_string(),
        }
    }
    /// Expected frame rate; `None` infers it. Default `None`.
    pub fn rate(mut self, rate: Option<FrameRate>) -> Self {
        self.rate = rate;
        self
    }
    /// `frame_id` put on published samples. Default `"ltc"`.
    pub fn frame_id(mut self, frame_id: impl Into<String>) -> Self {
        self.frame_id = frame_id.into();
        self
    }
}

/// One decoded frame as the reader publishes it: the plain-data form of the
/// `flexrec_msgs/Timecode` message plus the LTC time it stands for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimecodeSample {
    /// Frame id of the publishing device.
    pub frame_id: String,
    /// Hours of the timecode.
    pub hours: u8,
    /// Minutes of the timecode.
    pub minutes: u8,
    /// Seconds of the timecode.
    pub seconds: u8,
    /// Frames of the timecode.
    pub frames: u8,
    /// Nominal frame rate (29.97 for drop-frame).
    pub rate: f64,
    /// Drop-frame flag.
    pub drop_frame: bool,
    /// Colour-frame flag.
    pub color_frame: bool,
    /// The 32 user bits.
    pub user_bits: u32,
    /// Host clock at the frame's first transition, ns.
    pub host_time_ns: i64,
    /// Audio sample index of the frame's first transition (fractional).
    pub sample_position: f64,
    /// Audio sample rate in Hz.
    pub sample_rate: u32,
    /// LTC time of the frame start: ns since the Unix epoch (session date + time of day).
    pub ltc_time_ns: i64,
    /// Whether the audio played backwards.
    pub reverse: bool,
    /// The full decoded frame.
    pub frame: LtcFrame,
    /// The frame rate as an enum.
    pub frame_rate: FrameRate,
}

/// The LTC reader: decodes stamped buffers into [`TimecodeSample`]s.
#[derive(Debug)]
pub struct LtcReader {
    opts: ReaderOptions,
    decoder: LtcDecoder,
    /// (first sample index, host time ns) of recent buffers.
    buffers: VecDeque<(u64, i64)>,
    timebase: LtcTimebase,
    scratch: Vec<DecodedFrame>,
}

impl LtcReader {
    /// A new reader; errors name an invalid option.
    pub fn new(opts: ReaderOptions) -> Result<Self> {
        let decoder = LtcDecoder::new(DecoderOptions::new(opts.sample_rate).rate(opts.rate))?;
        Ok(Self {
            timebase: opts.timebase.clone(),
            decoder,
            buffers: VecDeque::new(),
            scratch: Vec::new(),
            opts,
        })
    }

    /// The decoder (for its statistics).
    pub fn decoder(&self) -> &LtcDecoder {
        &self.decoder
    }

    /// Decode one buffer whose first sample was taken at `host_time_ns`; returns the frames that
    /// completed in it.
    pub fn push(&mut self, host_time_ns: i64, buffer: AudioBuffer<'_>) -> Vec<TimecodeSample> {
        if buffer.is_empty() {
            return Vec::new();
        }
        self.buffers
            .push_back((self.decoder.position(), host_time_ns));
        self.scratch.clear();
        let mut frames = std::mem::take(&mut self.scratch);
        match buffer {
            AudioBuffer::I16(s) => self.decoder.push_i16(s, &mut frames),
            AudioBuffer::F32(s) => self.decoder.push_f32(s, &mut frames),
        }
        let out = frames.iter().filter_map(|f| self.sample_of(f)).collect();
        self.scratch = frames;
        // Keep about two seconds of buffer stamps.
        let keep_from = self
            .decoder
            .position()
            .saturating_sub(2 * u64::from(self.opts.sample_rate));
        while self.buffers.len() > 1 && self.buffers[1].0 <= keep_from {
            self.buffers.pop_front();
        }
        out
    }

    /// Host time of (fractional) sample position `p`, from the stamp of the buffer holding it.
    fn host_time_of(&self, p: f64) -> Option<i64> {
        let idx = self
            .buffers
            .iter()
            .rposition(|&(first, _)| first as f64 <= p)
            .or_else(|| (!self.buffers.is_empty()).then_some(0))?;
        let (first, host) = self.buffers[idx];
        let dt_s = (p - first as f64) / f64::from(self.opts.sample_rate);
        Some(host + (dt_s * NS_PER_S as f64).round() as i64)
    }

    fn sample_of(&mut self, f: &DecodedFrame) -> Option<TimecodeSample> {
        let tc: Timecode = f.timecode?;
        let host_time_ns = self.host_time_of(f.start_sample)?;
        let ltc_time_ns = self.timebase.ltc_time_ns(&tc);
        Some(TimecodeSample {
            frame_id: self.opts.frame_id.clone(),
            hours: tc.hours,
            minutes: tc.minutes,
            seconds: tc.seconds,
            frames: tc.frames,
            rate: f.rate.label_fps(),
            drop_frame: f.frame.drop_frame,
            color_frame: f.frame.color_frame,
            user_bits: f.frame.user_bits,
            host_time_ns,
            sample_position: f.start_sample,
            sample_rate: self.opts.sample_rate,
            ltc_time_ns,
            reverse: f.reverse,
            frame: f.frame,
            frame_rate: f.rate,
        })
    }
}

impl From<&TimecodeSample> for flexrec_schemas::flexrec_msgs::Timecode {
    /// The ROS message; `header.stamp` is the host time of the frame's first transition.
    fn from(s: &TimecodeSample) -> Self {
        Self {
            header: flexrec_schemas::std_msgs::Header {
                stamp: flexrec_schemas::builtin_interfaces::Time::from_ns(s.host_time_ns),
                frame_id: s.frame_id.clone(),
            },
            hours: s.hours,
            minutes: s.minutes,
            seconds: s.seconds,
            frames: s.frames,
            rate: s.rate,
            drop_frame: s.drop_frame,
            color_frame: s.color_frame,
            user_bits: s.user_bits,
            host_time_ns: s.host_time_ns,
            sample_position: s.sample_position,
            sample_rate: s.sample_rate,
        }
    }
}
