//! Clock synchronisation: SMPTE linear timecode, host-clock-to-LTC mapping and offline alignment.

pub mod align;
pub mod bench;
pub mod clock;
pub mod error;
pub mod fuzz;
pub mod ltc;
pub mod plot;
pub mod sim;
pub mod timecode;

pub use clock::{
    ClockMapping, LinearClockMapping, LtcClock, LtcTimebase, MapperOptions, MappingStatus,
    Observation, OnlineClockMapper,
};
pub use error::{Result, SyncError};
pub use timecode::{FrameRate, Timecode};
