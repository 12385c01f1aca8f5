//! Fuzz target: `flexrec info` (the summary pass), the toolbelt's overview and `cat`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| flexrec_schemas::fuzz::mcap_summary(data));
