//! `model_bench` with mimalloc as the global allocator, for `model_bench alloc` (the training
//! step time with the system allocator against mimalloc). Same modes as `model_bench`.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[path = "model_bench.rs"]
mod bench;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    bench::main()
}
