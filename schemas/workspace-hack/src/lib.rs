//! One set of dependency features for the whole workspace, so `cargo run -p flexrec` and `cargo test --workspace` share every compiled dependency (kept by `cargo hakari`).
