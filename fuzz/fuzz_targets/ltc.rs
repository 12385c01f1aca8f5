//! Fuzz target: LTC audio through the reader and the online clock mapper; frame and timecode parsers.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_sync::fuzz::ltc(data));
