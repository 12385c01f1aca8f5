//! SMPTE 12M timecode arithmetic: frame rates, drop-frame counting, conversion to and from frame
//! counts and nanoseconds since midnight, and wrapping at midnight.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SyncError};

/// Nanoseconds per second.
pub const NS_PER_S: i64 = 1_000_000_000;
/// Nanoseconds per (wall-clock) day.
pub const NS_PER_DAY: i64 = 86_400 * NS_PER_S;

/// The LTC frame rates flexrec reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum FrameRate {
    /// 24 fps (film).
    Fps24,
    /// 25 fps (PAL / 625-line).
    Fps25,
    /// 30000/1001 fps with drop-frame counting (NTSC / 525-line).
    Fps2997Df,
    /// 30 fps, non-drop.
    Fps30,
}

impl FrameRate {
    /// All supported rates.
    pub const ALL: [FrameRate; 4] = [Self::Fps24, Self::Fps25, Self::Fps2997Df, Self::Fps30];

    /// Frames per timecode second (the frame-number modulus): 24, 25, 30 or 30.
    pub fn nominal_fps(self) -> u32 {
        match self {
            Self::Fps24 => 24,
            Self::Fps25 => 25,
            Self::Fps2997Df | Self::Fps30 => 30,
        }
    }

    /// The exact rate as a fraction `(numerator, denominator)` frames per second.
    pub fn rational(self) -> (i64, i64) {
        match self {
            Self::Fps24 => (24, 1),
            Self::Fps25 => (25, 1),
            Self::Fps2997Df => (30_000, 1001),
            Self::Fps30 => (30, 1),
        }
    }

    /// The exact rate in frames per second (29.97002997... for drop-frame).
    pub fn fps(self) -> f64 {
        let (n, d) = self.rational();
        n as f64 / d as f64
    }

    /// The rate as it is named and published (`29.97` for drop-frame).
    pub fn label_fps(self) -> f64 {
        match self {
            Self::Fps2997Df => 29.97,
            other => other.nominal_fps() as f64,
        }
    }

    /// Whether timecode labels skip frames 0 and 1 at most minute starts.
    pub fn is_drop_frame(self) -> bool {
        matches!(self, Self::Fps2997Df)
    }

    /// Frames in one timecode day (00:00:00:00 to 23:59:59:last).
    pub fn frames_per_day(self) -> i64 {
        match self {
            Self::Fps2997Df => 24 * 6 * FRAMES_PER_10_MIN_DF,
            other => 86_400 * other.nominal_fps() as i64,
        }
    }

    /// Duration of one frame in seconds.
    pub fn frame_duration_s(self) -> f64 {
        1.0 / self.fps()
    }

    /// Audio samples per frame at `sample_rate` Hz (fractional).
    pub fn samples_per_frame(self, sample_rate: f64) -> f64 {
        sample_rate / self.fps()
    }

    /// Whether LTC at this rate uses the 625/50 bit assignment (polarity bit 59, not 27).
    pub(crate) fn is_625_50(self) -> bool {
        matches!(self, Self::Fps25)
    }

    /// Nanoseconds from frame 0 to the start of frame `frame_count` (rounded up to a whole ns).
    pub fn frames_to_ns(self, frame_count: i64) -> i64 {
        let (n, d) = self.rational();
        let num = frame_count as i128 * NS_PER_S as i128 * d as i128;
        div_ceil_i128(num, n as i128) as i64
    }

    /// The frame that contains the instant `ns` nanoseconds after frame 0 (floor).
    pub fn ns_to_frames(self, ns: i64) -> i64 {
        let (n, d) = self.rational();
        let num = ns as i128 * n as i128;
        num.div_euclid(NS_PER_S as i128 * d as i128) as i64
    }
}

const FRAMES_PER_10_MIN_DF: i64 = 17_982;
const FRAMES_PER_MIN_DF: i64 = 1_798;

fn div_ceil_i128(a: i128, b: i128) -> i128 {
    let q = a.div_euclid(b);
    if a.rem_euclid(b) == 0 { q } else { q + 1 }
}

impl fmt::Display for FrameRate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Fps24 => "24",
            Self::Fps25 => "25",
            Self::Fps2997Df => "29.97df",
            Self::Fps30 => "30",
        })
    }
}

impl FromStr for FrameRate {
    type Err = SyncError;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "24" => Ok(Self::Fps24),
            "25" => Ok(Self::Fps25),
            "29.97" | "29.97df" | "2997" | "29.97-df" | "30df" => Ok(Self::Fps2997Df),
            "30" => Ok(Self::Fps30),
            _ => Err(SyncError::UnknownFrameRate {
                text: s.to_string(),
            }),
        }
    }
}

/// A SMPTE time-of-day label `HH:MM:SS:FF` at a given frame rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Timecode {
    /// Hours, 0..=23.
    pub hours: u8,
    /// Minutes, 0..=59.
    pub minutes: u8,
    /// Seconds, 0..=59.
    pub seconds: u8,
    /// Frame within the second, 0..nominal_fps.
    pub frames: u8,
    /// The frame rate the label counts in.
    pub rate: FrameRate,
}

impl Timecode {
    /// A validated timecode; errors name the field that is out of range.
    pub fn new(hours: u8, minutes: u8, seconds: u8, frames: u8, rate: FrameRate) -> Result<Self> {
        let err = |reason: String| SyncError::InvalidTimecode {
            label: format_label(hours, minutes, seconds, frames, ':'),
            rate: rate.to_string(),
            reason,
        };
        if hours > 23 {
            return Err(err(format!("hours {hours} > 23")));
        }
        if minutes > 59 {
            return Err(err(format!("minutes {minutes} > 59")));
        }
        if seconds > 59 {
            return Err(err(format!("seconds {seconds} > 59")));
        }
        if u32::from(frames) >= rate.nominal_fps() {
            return Err(err(format!(
                "frames {frames} >= {} fps",
                rate.nominal_fps()
            )));
        }
        if rate.is_drop_frame() && seconds == 0 && frames < 2 && !minutes.is_multiple_of(10) {
            return Err(err(format!(
                "frame {frames} is dropped at the start of minute {minutes} in drop-frame counting"
            )));
        }
        Ok(Self {
            hours,
            minutes,
            seconds,
            frames,
            rate,
        })
    }

    /// Midnight, 00:00:00:00.
    pub fn midnight(rate: FrameRate) -> Self {
        Self {
            hours: 0,
            minutes: 0,
            seconds: 0,
            frames: 0,
            rate,
        }
    }

    /// Parse `HH:MM:SS:FF` (separators `:`, `;`, `.` or `,` accepted before the frames).
    pub fn parse(text: &str, rate: FrameRate) -> Result<Self> {
        let syntax = || SyncError::TimecodeSyntax {
            text: text.to_string(),
        };
        let parts: Vec<&str> = text.trim().split([':', ';', '.', ',']).collect();
        if parts.len() != 4 || parts.iter().any(|p| p.is_empty() || p.len() > 2) {
            return Err(syntax());
        }
        let mut v = [0u8; 4];
        for (slot, p) in v.iter_mut().zip(&parts) {
            *slot = p.parse().map_err(|_| syntax())?;
        }
        Self::new(v[0], v[1], v[2], v[3], rate)
    }

    /// Frames since 00:00:00:00 of the same day (drop-frame labels skipped).
    pub fn frame_count(&self) -> i64 {
        let fps = i64::from(self.rate.nominal_fps());
        let total_minutes = 60 * i64::from(self.hours) + i64::from(self.minutes);
        let labels = (total_minutes * 60 + i64::from(self.seconds)) * fps + i64::from(self.frames);
        if self.rate.is_drop_frame() {
            labels - 2 * (total_minutes - total_minutes / 10)
        } else {
            labels
        }
    }

    /// The label of frame `frame_count` after midnight, wrapping modulo one timecode day
    /// (negative counts wrap backwards).
    pub fn from_frame_count(frame_count: i64, rate: FrameRate) -> Self {
        let mut n = frame_count.rem_euclid(rate.frames_per_day());
        if rate.is_drop_frame() {
            let tens = n / FRAMES_PER_10_MIN_DF;
            let rem = n % FRAMES_PER_10_MIN_DF;
            n += 18 * tens;
            if rem >= 2 {
                n += 2 * ((rem - 2) / FRAMES_PER_MIN_DF);
            }
        }
        let fps = i64::from(rate.nominal_fps());
        let frames = n % fps;
        let total_s = n / fps;
        Self {
            hours: (total_s / 3600) as u8,
            minutes: (total_s / 60 % 60) as u8,
            seconds: (total_s % 60) as u8,
            frames: frames as u8,
            rate,
        }
    }

    /// Nanoseconds from midnight to the start of this frame (frame count times frame duration,
    /// rounded up to a whole ns).
    pub fn to_ns_since_midnight(&self) -> i64 {
        self.rate.frames_to_ns(self.frame_count())
    }

    /// The frame containing the instant `ns_since_midnight` (wrapping modulo one timecode day).
    pub fn from_ns_since_midnight(ns_since_midnight: i64, rate: FrameRate) -> Self {
        Self::from_frame_count(rate.ns_to_frames(ns_since_midnight), rate)
    }

    /// This label moved by `delta` frames, wrapping at midnight.
    pub fn add_frames(&self, delta: i64) -> Self {
        Self::from_frame_count(self.frame_count() + delta, self.rate)
    }

    /// The next frame's label (23:59:59:last wraps to 00:00:00:00).
    pub fn succ(&self) -> Self {
        self.add_frames(1)
    }

    /// The previous frame's label (00:00:00:00 wraps to 23:59:59:last).
    pub fn pred(&self) -> Self {
        self.add_frames(-1)
    }

    /// The eight decimal digits `HHMMSSFF` in display order (the sync screen's digits).
    pub fn digits(&self) -> [u8; 8] {
        [self.hours, self.minutes, self.seconds, self.frames]
            .map(|v| [v / 10, v % 10])
            .concat()
            .try_into()
            .unwrap_or([0; 8])
    }
}

/// The timecode the sync screen shows as frame `frame_index`: 30 fps non-drop
/// (`flexrec_schemas::sync_screen::TIMECODE_FPS`), frames since midnight, wrapping at 24 h.
pub fn screen_timecode(frame_index: i64) -> Timecode {
    Timecode::from_frame_count(frame_index, FrameRate::Fps30)
}

/// `HH:MM:SS<separator>FF`: flexrec's one formatting of a timecode label (`:` non-drop, `;`
/// drop-frame; `flexrec ltc decode` prints `?` for a frame whose fields are out of range).
pub fn format_label(hours: u8, minutes: u8, seconds: u8, frames: u8, separator: char) -> String {
    format!("{hours:02}:{minutes:02}:{seconds:02}{separator}{frames:02}")
}

impl fmt::Display for Timecode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let sep = if self.rate.is_drop_frame() { ';' } else { ':' };
        f.write_str(&format_label(
            self.hours,
            self.minutes,
            self.seconds,
            self.frames,
            sep,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drop_frame_known_labels() {
        let r = FrameRate::Fps2997Df;
        // One minute in: 00:00:59;29 is followed by 00:01:00;02.
        let a = Timecode::parse("00:00:59;29", r).unwrap();
        assert_eq!(a.succ().to_string(), "00:01:00;02");
        assert_eq!(a.frame_count(), 1799);
        // Ten minutes: no drop.
        let b = Timecode::parse("00:09:59;29", r).unwrap();
        assert_eq!(b.succ().to_string(), "00:10:00;00");
        assert_eq!(
            Timecode::parse("00:10:00;00", r).unwrap().frame_count(),
            17_982
        );
        assert_eq!(
            Timecode::parse("01:00:00;00", r).unwrap().frame_count(),
            107_892
        );
        assert!(Timecode::parse("00:01:00;00", r).is_err());
        assert!(Timecode::parse("00:01:00;01", r).is_err());
        assert_eq!(r.frames_per_day(), 2_589_408);
    }

    #[test]
    fn midnight_wraps() {
        for rate in FrameRate::ALL {
            let last = Timecode::midnight(rate).pred();
            assert_eq!(last.hours, 23);
            assert_eq!(last.minutes, 59);
            assert_eq!(last.seconds, 59);
            assert_eq!(u32::from(last.frames), rate.nominal_fps() - 1);
            assert_eq!(last.succ(), Timecode::midnight(rate));
        }
    }

    #[test]
    fn ns_conversion() {
        let r = FrameRate::Fps2997Df;
        let tc = Timecode::parse("01:00:00;00", r).unwrap();
        // 107892 frames * 1001/30000 s = 3599.9964 s.
        assert_eq!(tc.to_ns_since_midnight(), 3_599_996_400_000);
        let tc = Timecode::parse("10:00:00:12", FrameRate::Fps24).unwrap();
        assert_eq!(tc.to_ns_since_midnight(), 36_000 * NS_PER_S + 500_000_000);
    }

    #[test]
    fn bad_fields_are_named() {
        let e = Timecode::parse("24:00:00:00", FrameRate::Fps25).unwrap_err();
        assert!(e.to_string().contains("hours 24 > 23"), "{e}");
        let e = Timecode::parse("00:00:00:25", FrameRate::Fps25).unwrap_err();
        assert!(e.to_string().contains("frames 25 >= 25 fps"), "{e}");
        assert!(Timecode::parse("1:2:3", FrameRate::Fps25).is_err());
        assert!("31".parse::<FrameRate>().is_err());
    }
}
