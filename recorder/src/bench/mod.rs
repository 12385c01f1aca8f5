//! The capture benchmarks: `flexrec bench record` (the bus-to-file path) and `flexrec bench
//! align` (the offline alignment on simulated sessions: it needs the simulated lab and the
//! aligner, and this is the crate that has both), and `flexrec bench crash` (kill a session
//! anywhere, recover, check), and `flexrec bench link` (the Kinect PC through the zenoh hop
//! against one host).

pub mod align;
pub mod crash;
pub mod link;
mod record;
pub mod speed;

pub use record::{
    FeedMode, FeederLauncher, IngestReport, Payloads, RecordBenchOptions, bench_document, feed,
    ingest_in_process, load_payloads, record_bench, record_source_session,
};
