//! Fuzz target: `flexrec replay` / `play` reading a recording, and the play announcement.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_replay::fuzz::replay_input(data));
