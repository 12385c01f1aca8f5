//! Prints the bus throughput between two processes for 1 MB and 2.7 MB (1280x720 rgb8) payloads.
//!
//! `cargo run --release -p flexrec-bus --example bus_bench`

use std::process::Command;

use flexrec_bus::bench::{self, BenchOptions};

fn main() -> anyhow::Result<()> {
    if let Some(outcome) = bench::peer_main_from_env() {
        return Ok(outcome?);
    }
    let exe = std::env::current_exe()?;
    println!("payload_bytes  copy_out  samples  received  dropped  MB/s      samples/s");
    for payload_len in [1_000_000, 1280 * 720 * 3] {
        for copy_out in [false, true] {
            let opts = BenchOptions::new(payload_len)
                .samples(400)
                .copy_out(copy_out);
            let r = bench::throughput(&opts, Command::new(&exe))?;
            println!(
                "{:<13}  {:<8}  {:<7}  {:<8}  {:<7}  {:<8.0}  {:.0}",
                r.payload_len,
                r.copy_out,
                r.samples,
                r.received,
                r.dropped,
                r.mb_per_s,
                r.samples_per_s
            );
        }
    }
    Ok(())
}
