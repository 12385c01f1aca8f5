//! `flexrec bench sim` without the rest of flexrec, for quick iteration on the renderer:
//! `cargo run --release -p flexrec-sim --example bench_sim -- [object] [frames]`.

fn main() {
    let mut args = std::env::args().skip(1);
    let object = args.next().unwrap_or_else(|| "sponge".into());
    let frames = args.next().and_then(|f| f.parse().ok()).unwrap_or(90);
    match flexrec_sim::bench::sim_bench(&object, frames) {
        Ok(report) => print!("{}", report.render()),
        Err(e) => {
            eprintln!("bench sim: {e}");
            std::process::exit(1);
        }
    }
}
