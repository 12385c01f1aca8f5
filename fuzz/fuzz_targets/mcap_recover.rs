//! Fuzz target: `flexrec recover`, and `doctor` on what it wrote (must be clean).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_schemas::fuzz::mcap_recover(data));
