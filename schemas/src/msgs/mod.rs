//! Rust types of the flexrec message set, one module per ROS package.
//!
//! Field names and order follow the `.msg` files under `schemas/msg/`, which are the source of
//! truth for the schema text written into MCAP files.

pub mod builtin_interfaces;
pub mod flexrec_msgs;
pub mod geometry_msgs;
pub mod sensor_msgs;
pub mod std_msgs;
pub mod tf2_msgs;

/// Implements [`crate::RosMessage`] for a type.
macro_rules! ros_message {
    ($ty:ty, $name:literal) => {
        impl $crate::RosMessage for $ty {
            const TYPE_NAME: &'static str = $name;
        }
    };
}
pub(crate) use ros_message;
