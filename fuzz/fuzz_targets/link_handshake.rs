//! Fuzz target: the link's handshake, the launch a host fetches (its session plan) and the
//! status report and liveliness key the recording host reads.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_recorder::fuzz::link_handshake(data));
