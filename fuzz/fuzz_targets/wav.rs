//! Fuzz target: WAV files (`flexrec ltc decode`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_sync::fuzz::wav(data));
