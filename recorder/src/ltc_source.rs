//! The sync box as a device sees it: LTC audio arriving in sound-card buffers stamped with the
//! host clock, decoded and fitted to a host-to-LTC clock mapping (the online sync).

use crate::Result;
use flexrec_sim::clock::LinearClock;
use flexrec_sync::ltc::{
    AnalogModel, AudioBuffer, EncoderOptions, LtcEncoder, LtcReader, ReaderOptions, TimecodeSample,
};
use flexrec_sync::{
    ClockMapping, FrameRate, LtcClock, LtcTimebase, MapperOptions, OnlineClockMapper, Timecode,
};

/// Audio sample rate of the sound cards, Hz.
pub const SAMPLE_RATE: u32 = 48_000;
/// Samples per sound-card buffer (10 ms).
pub const BUFFER_SAMPLES: usize = 480;
/// LTC frame rate of the sync box.
pub const LTC_RATE: FrameRate = FrameRate::Fps30;

/// LTC audio from the sync box into one host, decoded online.
#[derive(Debug)]
pub struct LtcSource {
    encoder: LtcEncoder,
    clock: LtcClock,
    host_clock: LinearClock,
    audio_start_ltc_ns: i64,
    samples_done: u64,
    buffer: Vec<f32>,
    jitter_state: u64,
}

impl LtcSource {
    /// Audio starting at `audio_start_ltc_ns` (a frame boundary is not required), read by a
    /// host whose clock is `host_clock`.
    pub fn new(audio_start_ltc_ns: i64, host_clock: LinearClock, seed: u64) -> Result<Self> {
        let day_ns = 86_400 * 1_000_000_000i64;
        // Start the audio on the LTC frame boundary at or before the requested instant.
        let since_midnight = audio_start_ltc_ns.rem_euclid(day_ns);
        let frames = LTC_RATE.ns_to_frames(since_midnight);
        let first_frame_ltc_ns =
            audio_start_ltc_ns - (since_midnight - LTC_RATE.frames_to_ns(frames));
        let start = Timecode::from_frame_count(frames, LTC_RATE);
        let encoder = LtcEncoder::new(
            EncoderOptions::new(SAMPLE_RATE, LTC_RATE)
                .start(start)
                .analog(Some(AnalogModel::new().snr_db(Some(40.0)).seed(seed))),
        )?;
        let date = chrono_date(first_frame_ltc_ns);
        let reader = LtcReader::new(
            ReaderOptions::new(SAMPLE_RATE, LtcTimebase::new(date))
                .rate(Some(LTC_RATE))
                .frame_id("ltc"),
        )?;
        let mapper = OnlineClockMapper::new(MapperOptions::new())?;
        Ok(Self {
            encoder,
            clock: LtcClock::new(reader, mapper),
            host_clock,
            audio_start_ltc_ns: first_frame_ltc_ns,
            samples_done: 0,
            buffer: vec![0.0; BUFFER_SAMPLES],
            jitter_state: seed ^ 0xA5A5_5A5A,
        })
    }

    /// LTC instant of the next audio sample not yet read.
    pub fn next_sample_ltc_ns(&self) -> i64 {
        self.audio_start_ltc_ns
            + (self.samples_done as i128 * 1_000_000_000 / SAMPLE_RATE as i128) as i64
    }

    /// Reads every buffer that has fully arrived by LTC instant `ltc_ns`; returns the decoded frames.
    pub fn advance_to(&mut self, ltc_ns: i64) -> Vec<TimecodeSample> {
        let mut frames = Vec::new();
        let buffer_ns = BUFFER_SAMPLES as i64 * 1_000_000_000 / SAMPLE_RATE as i64;
        while self.next_sample_ltc_ns() + buffer_ns <= ltc_ns {
            let first_ltc = self.next_sample_ltc_ns();
            self.encoder.fill(&mut self.buffer);
            // The driver stamps the buffer with the host clock, plus scheduling jitter (<= 50 us).
            self.jitter_state = self
                .jitter_state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let jitter_ns = ((self.jitter_state >> 33) % 50_000) as i64;
            let host_ns = self.host_clock.device_time_ns(first_ltc) + jitter_ns;
            frames.extend(self.clock.push(host_ns, AudioBuffer::F32(&self.buffer)));
            self.samples_done += BUFFER_SAMPLES as u64;
        }
        frames
    }

    /// The online host-to-LTC mapping.
    pub fn mapping(&self) -> &impl ClockMapping {
        &self.clock
    }
}

fn chrono_date(ltc_ns: i64) -> chrono::NaiveDate {
    chrono::DateTime::from_timestamp(ltc_ns.div_euclid(1_000_000_000), 0)
        .map(|t| t.date_naive())
        .unwrap_or_default()
}
