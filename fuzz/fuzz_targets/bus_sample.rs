//! Fuzz target: bus sample headers as the receiver and the writer handle them.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_recorder::fuzz::bus_sample(data));
