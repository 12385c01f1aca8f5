//! Fuzz target: the session configuration (TOML or session document).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_recorder::fuzz::session_config(data));
