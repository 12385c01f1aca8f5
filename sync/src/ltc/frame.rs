//! The 80-bit SMPTE 12M LTC frame: bit layout, BCD fields, flags, user bits and sync word.
//!
//! Bit `i` of the `u128` representation is transmission bit `i` (bit 0 is sent first; BCD digits
//! are sent least-significant bit first). Layout:
//!
//! | bits  | field                                    |
//! |-------|------------------------------------------|
//! | 0-3   | frame units                              |
//! | 4-7   | user bits group 1                        |
//! | 8-9   | frame tens                               |
//! | 10    | drop-frame flag                          |
//! | 11    | colour-frame flag                        |
//! | 12-15 | user bits group 2                        |
//! | 16-19 | seconds units                            |
//! | 20-23 | user bits group 3                        |
//! | 24-26 | seconds tens                             |
//! | 27    | polarity correction (BGF0 at 25 fps)     |
//! | 28-31 | user bits group 4                        |
//! | 32-35 | minutes units                            |
//! | 36-39 | user bits group 5                        |
//! | 40-42 | minutes tens                             |
//! | 43    | BGF0 (BGF2 at 25 fps)                    |
//! | 44-47 | user bits group 6                        |
//! | 48-51 | hours units                              |
//! | 52-55 | user bits group 7                        |
//! | 56-57 | hours tens                               |
//! | 58    | BGF1                                     |
//! | 59    | BGF2 (polarity correction at 25 fps)     |
//! | 60-63 | user bits group 8                        |
//! | 64-79 | sync word `0011 1111 1111 1101`          |
//!
//! User bits are packed into a `u32` with group 1 in the least-significant nibble (as libltc's
//! `ltc_frame_get_user_bits`). The polarity-correction bit makes the number of ones in the whole
//! 80-bit frame even, so that every frame starts with a transition in the same direction.

use serde::{Deserialize, Serialize};

use crate::timecode::{FrameRate, Timecode};

/// Number of bits in one LTC frame.
pub const LTC_BITS: usize = 80;
/// The sync word in transmission order: bit 64 is the lowest bit of this value.
pub(crate) const SYNC_WORD_FORWARD: u16 = 0b1011_1111_1111_1100;
/// The sync word as received when the audio plays backwards (bit 79 first).
pub(crate) const SYNC_WORD_REVERSE: u16 = 0b0011_1111_1111_1101;

const USER_BIT_OFFSETS: [u32; 8] = [4, 12, 20, 28, 36, 44, 52, 60];

/// The content of one LTC frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct LtcFrame {
    /// Hours, 0..=23.
    pub hours: u8,
    /// Minutes, 0..=59.
    pub minutes: u8,
    /// Seconds, 0..=59.
    pub seconds: u8,
    /// Frames, 0..=29.
    pub frames: u8,
    /// Drop-frame flag (bit 10).
    pub drop_frame: bool,
    /// Colour-frame flag (bit 11).
    pub color_frame: bool,
    /// The 32 user bits; group 1 in the lowest nibble.
    pub user_bits: u32,
    /// Binary group flags BGF0 (bit 0 of this value), BGF1 (bit 1), BGF2 (bit 2).
    pub binary_group_flags: u8,
    /// The polarity-correction bit (bit 27, or bit 59 at 25 fps).
    pub polarity_correction: bool,
}

impl LtcFrame {
    /// A frame carrying `timecode`, with the drop-frame flag from its rate, no flags, no user
    /// bits and the polarity-correction bit set for even parity.
    pub fn from_timecode(timecode: &Timecode) -> Self {
        let mut f = Self {
            hours: timecode.hours,
            minutes: timecode.minutes,
            seconds: timecode.seconds,
            frames: timecode.frames,
            drop_frame: timecode.rate.is_drop_frame(),
            color_frame: false,
            user_bits: 0,
            binary_group_flags: 0,
            polarity_correction: false,
        };
        f.set_polarity_correction(timecode.rate);
        f
    }

    /// The timecode label at `rate`, or `None` when the fields are out of range for it.
    pub fn timecode(&self, rate: FrameRate) -> Option<Timecode> {
        Timecode::new(self.hours, self.minutes, self.seconds, self.frames, rate).ok()
    }

    /// Set the polarity-correction bit so the 80-bit frame holds an even number of ones.
    pub fn set_polarity_correction(&mut self, rate: FrameRate) {
        self.polarity_correction = false;
        let ones = self.to_bits(rate).count_ones();
        self.polarity_correction = ones % 2 == 1;
    }

    /// Whether the frame holds an even number of ones (polarity bit correct).
    pub fn parity_ok(&self, rate: FrameRate) -> bool {
        self.to_bits(rate).count_ones().is_multiple_of(2)
    }

    /// The 80 transmission bits (bit `i` of the result is bit `i` of the frame), including the
    /// sync word. `rate` chooses the 25 fps or 24/30 fps flag assignment.
    pub fn to_bits(&self, rate: FrameRate) -> u128 {
        let mut b: u128 = 0;
        let mut put = |offset: u32, width: u32, value: u32| {
            let mask = (1u128 << width) - 1;
            b |= (u128::from(value) & mask) << offset;
        };
        put(0, 4, u32::from(self.frames % 10));
        put(8, 2, u32::from(self.frames / 10));
        put(10, 1, self.drop_frame.into());
        put(11, 1, self.color_frame.into());
        put(16, 4, u32::from(self.seconds % 10));
        put(24, 3, u32::from(self.seconds / 10));
        put(32, 4, u32::from(self.minutes % 10));
        put(40, 3, u32::from(self.minutes / 10));
        put(48, 4, u32::from(self.hours % 10));
        put(56, 2, u32::from(self.hours / 10));
        for (i, off) in USER_BIT_OFFSETS.iter().enumerate() {
            put(*off, 4, self.user_bits >> (4 * i));
        }
        let bgf = |i: u8| u32::from((self.binary_group_flags >> i) & 1);
        let pol = u32::from(self.polarity_correction);
        if rate.is_625_50() {
            put(27, 1, bgf(0));
            put(43, 1, bgf(2));
            put(58, 1, bgf(1));
            put(59, 1, pol);
        } else {
            put(27, 1, pol);
            put(43, 1, bgf(0));
            put(58, 1, bgf(1));
            put(59, 1, bgf(2));
        }
        put(64, 16, u32::from(SYNC_WORD_FORWARD));
        b
    }

    /// Parse 80 transmission bits. Returns `None` when the sync word is wrong or a BCD digit is
    /// out of range (hours > 23, minutes or seconds > 59, frames > 29).
    pub fn from_bits(bits: u128, rate: FrameRate) -> Option<Self> {
        let get = |offset: u32, width: u32| ((bits >> offset) & ((1u128 << width) - 1)) as u8;
        if u16::from(get(64, 8)) | (u16::from(get(72, 8)) << 8) != SYNC_WORD_FORWARD {
            return None;
        }
        let digit = |offset: u32, width: u32, max: u8| {
            let v = get(offset, width);
            (v <= max).then_some(v)
        };
        let frames = digit(8, 2, 2)? * 10 + digit(0, 4, 9)?;
        let seconds = digit(24, 3, 5)? * 10 + digit(16, 4, 9)?;
        let minutes = digit(40, 3, 5)? * 10 + digit(32, 4, 9)?;
        let hours = digit(56, 2, 2)? * 10 + digit(48, 4, 9)?;
        if hours > 23 || frames > 29 {
            return None;
        }
        let mut user_bits = 0u32;
        for (i, off) in USER_BIT_OFFSETS.iter().enumerate() {
            user_bits |= u32::from(get(*off, 4)) << (4 * i);
        }
        let bit = |i: u32| get(i, 1) == 1;
        let (bgf0, bgf1, bgf2, pol) = if rate.is_625_50() {
            (bit(27), bit(58), bit(43), bit(59))
        } else {
            (bit(43), bit(58), bit(59), bit(27))
        };
        Some(Self {
            hours,
            minutes,
            seconds,
            frames,
            drop_frame: bit(10),
            color_frame: bit(11),
            user_bits,
            binary_group_flags: u8::from(bgf0) | (u8::from(bgf1) << 1) | (u8::from(bgf2) << 2),
            polarity_correction: pol,
        })
    }
}

/// Reverse the order of the low 80 bits.
pub(crate) fn reverse_bits80(bits: u128) -> u128 {
    bits.reverse_bits() >> 48
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sync_word_bits_in_transmission_order() {
        let f = LtcFrame::from_timecode(&Timecode::midnight(FrameRate::Fps30));
        let bits = f.to_bits(FrameRate::Fps30);
        let sync: String = (64..80)
            .map(|i| if (bits >> i) & 1 == 1 { '1' } else { '0' })
            .collect();
        assert_eq!(sync, "0011111111111101");
        assert_eq!(reverse_bits80(bits) & 0xffff, u128::from(SYNC_WORD_REVERSE));
    }

    #[test]
    fn fields_round_trip_and_parity() {
        for rate in FrameRate::ALL {
            let tc = Timecode::parse("23:59:58:12", rate).unwrap();
            let mut f = LtcFrame::from_timecode(&tc);
            f.user_bits = 0xdead_beef;
            f.binary_group_flags = 0b101;
            f.color_frame = true;
            f.set_polarity_correction(rate);
            assert!(f.parity_ok(rate));
            let back = LtcFrame::from_bits(f.to_bits(rate), rate).unwrap();
            assert_eq!(back, f);
        }
    }

    #[test]
    fn bad_bcd_is_rejected() {
        let rate = FrameRate::Fps25;
        let f = LtcFrame::from_timecode(&Timecode::midnight(rate));
        let bits = f.to_bits(rate) | (0b1010 << 48); // hours units = 10
        assert!(LtcFrame::from_bits(bits, rate).is_none());
        let bits = f.to_bits(rate) ^ (1 << 70); // broken sync word
        assert!(LtcFrame::from_bits(bits, rate).is_none());
    }
}
