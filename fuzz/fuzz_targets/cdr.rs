//! Fuzz target: CDR decoding of every message type.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_schemas::fuzz::cdr(data));
