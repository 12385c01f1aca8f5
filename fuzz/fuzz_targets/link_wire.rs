//! Fuzz target: one zenoh sample a peer sent on the link, through the downlink's checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_link::fuzz::link_wire(data));
