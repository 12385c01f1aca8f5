//! The capture benchmarks: `flexrec bench record` (the bus-to-file path) and `flexrec bench
//! align` (the offline alignment on simulated sessions: it needs the simulated lab and the
//! aligner, and this is the crate that has both).

pub mod align;
mod record;

pub use record::{
    FeedMode, FeederLauncher, IngestReport, Payloads, RecordBenchOptions, bench_document, feed,
    ingest_in_process, load_payloads, record_bench, record_source_session,
};
