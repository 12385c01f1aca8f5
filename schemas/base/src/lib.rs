//! The primitives every flexrec crate shares: the linear clock model, the deterministic random
//! generator, CPU-time readers and benchmark figures with their targets.
//!
//! - [`clock`]: [`LinearClock`], a free-running clock against a reference timeline (offset and
//!   drift), the one model of the simulated lab, the online LTC mapping and the offline alignment.
//! - [`rng`]: [`SplitMix64`], the small reproducible generator and its 64-bit mixer.
//! - [`cpu`]: CPU time of this process and of the calling thread (Linux `/proc`; `None` elsewhere).
//! - [`bench`]: figures with units and targets, and the report every `flexrec bench` prints.

pub mod bench;
pub mod clock;
pub mod cpu;
pub mod rng;

pub use clock::LinearClock;
pub use rng::SplitMix64;
