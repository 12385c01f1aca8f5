//! ROS 2 message types, their CDR encoding and the MCAP file layer that every flexrec crate shares.
//!
//! - [`msgs`]: Rust types of the message set (`schemas/msg/*.msg` is the source of truth).
//! - [`cdr`]: XCDR1 little-endian encoding with the encapsulation header.
//! - [`registry`]: the `ros2msg` schema text ROS 2 tools expect.
//! - [`mcap_io`]: the typed MCAP writer and reader, session metadata and attachments.
//! - [`mcap_chunked`]: the capture writer (chunk compression per channel, off the ingest thread).
//! - [`doctor`]: the structural check of a file (`flexrec doctor`).
//! - [`decompress`]: bounded decompression of chunks and link payloads (claims checked first).
//! - [`summary`]: what `flexrec info` shows about a file.
//! - [`lab`]: the lab's machines, cameras, frames and stick; [`topics`]: the typed topic catalogue.
//! - [`sync_screen`]: the sync screen's layout (drawn by the simulator, read by the aligner).
//! - [`tools`]: the toolbelt over files: filter, merge, cat.
//! - [`live`]: the live tap, a never-blocking copy of what a recorder took in, for a viewer.
//! - [`fuzz`]: the fuzz targets' entry points over the input paths (also replayed by the tests).

pub mod cdr;
pub mod decompress;
pub mod doctor;
mod error;
pub mod fuzz;
pub mod lab;
pub mod live;
pub mod mcap_chunked;
pub mod mcap_io;
pub mod msgs;
pub mod registry;
pub mod sample;
pub mod summary;
pub mod sync_screen;
pub mod tools;
pub mod topics;

pub use error::{Error, Result};
pub use msgs::*;

/// A message of the flexrec message set: serde-encodable to CDR, with a ROS 2 type name.
pub trait RosMessage: serde::Serialize + serde::de::DeserializeOwned {
    /// Full ROS 2 type name, e.g. `sensor_msgs/msg/Image`.
    const TYPE_NAME: &'static str;

    /// The `ros2msg` schema text of this type (definition plus dependencies).
    fn schema_text() -> String {
        registry::schema_text(Self::TYPE_NAME)
            .unwrap_or_else(|e| panic!("built-in definition of {} is broken: {e}", Self::TYPE_NAME))
    }

    /// A CDR payload (header included) of an earlier layout of this type, one that files
    /// written before a field was appended hold, decoded: tried when the current layout does
    /// not decode. `None` (the default) when there is none, or the payload is not one.
    fn from_earlier_layout(_cdr: &[u8]) -> Option<Self> {
        None
    }
}
