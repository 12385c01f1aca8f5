//! Fuzz target: `flexrec doctor`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_schemas::fuzz::mcap_doctor(data));
