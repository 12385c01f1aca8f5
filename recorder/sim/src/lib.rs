//! The simulated PokeFlex lab: a deterministic, physically consistent world for the device stand-ins.

pub mod bench;
pub mod camera;
pub mod clock;
pub mod drop;
pub mod error;
pub mod jpeg;
pub mod mesh;
pub mod noise;
pub mod objects;
pub mod poke;
pub mod raster;
pub mod render;
pub mod robot;
pub mod scene;
pub mod screen;
pub mod shapes;
pub mod simd;
pub mod stiffness;
pub mod truth;
pub mod world;

pub use error::{Result, SimError};
pub use scene::{CameraId, SceneLayout};
pub use world::{Protocol, World, WorldConfig, WorldState};
