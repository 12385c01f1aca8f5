//! Fuzz target: the sync-screen reader on arbitrary JPEG bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_sync::fuzz::sync_screen(data));
