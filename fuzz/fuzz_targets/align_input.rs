//! Fuzz target: `flexrec align` reading a recording and its calibration.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_sync::fuzz::align_input(data));
