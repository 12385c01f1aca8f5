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

fn decodes<M: crate::RosMessage>(data: &[u8]) -> Option<crate::Result<()>> {
    Some(crate::cdr::decode::<M>(data).map(|_| ()))
}

/// Decodes a CDR payload as the message type named `type_name` (`pkg/msg/Type`) and discards
/// it: `None` when the type is not in flexrec's message set.
pub fn check_cdr(type_name: &str, data: &[u8]) -> Option<crate::Result<()>> {
    match type_name {
        "builtin_interfaces/msg/Time" => decodes::<builtin_interfaces::Time>(data),
        "flexrec_msgs/msg/Contact" => decodes::<flexrec_msgs::Contact>(data),
        "flexrec_msgs/msg/LinkCounters" => decodes::<flexrec_msgs::LinkCounters>(data),
        "flexrec_msgs/msg/Scalars" => decodes::<flexrec_msgs::Scalars>(data),
        "flexrec_msgs/msg/StreamCounters" => decodes::<flexrec_msgs::StreamCounters>(data),
        "flexrec_msgs/msg/StreamStatus" => decodes::<flexrec_msgs::StreamStatus>(data),
        "flexrec_msgs/msg/Timecode" => decodes::<flexrec_msgs::Timecode>(data),
        "flexrec_msgs/msg/TriangleMesh" => decodes::<flexrec_msgs::TriangleMesh>(data),
        "geometry_msgs/msg/Point" => decodes::<geometry_msgs::Point>(data),
        "geometry_msgs/msg/PointStamped" => decodes::<geometry_msgs::PointStamped>(data),
        "geometry_msgs/msg/Pose" => decodes::<geometry_msgs::Pose>(data),
        "geometry_msgs/msg/PoseStamped" => decodes::<geometry_msgs::PoseStamped>(data),
        "geometry_msgs/msg/Quaternion" => decodes::<geometry_msgs::Quaternion>(data),
        "geometry_msgs/msg/Transform" => decodes::<geometry_msgs::Transform>(data),
        "geometry_msgs/msg/TransformStamped" => decodes::<geometry_msgs::TransformStamped>(data),
        "geometry_msgs/msg/Vector3" => decodes::<geometry_msgs::Vector3>(data),
        "geometry_msgs/msg/Wrench" => decodes::<geometry_msgs::Wrench>(data),
        "geometry_msgs/msg/WrenchStamped" => decodes::<geometry_msgs::WrenchStamped>(data),
        "sensor_msgs/msg/CameraInfo" => decodes::<sensor_msgs::CameraInfo>(data),
        "sensor_msgs/msg/CompressedImage" => decodes::<sensor_msgs::CompressedImage>(data),
        "sensor_msgs/msg/Image" => decodes::<sensor_msgs::Image>(data),
        "sensor_msgs/msg/PointCloud2" => decodes::<sensor_msgs::PointCloud2>(data),
        "sensor_msgs/msg/PointField" => decodes::<sensor_msgs::PointField>(data),
        "sensor_msgs/msg/RegionOfInterest" => decodes::<sensor_msgs::RegionOfInterest>(data),
        "std_msgs/msg/Header" => decodes::<std_msgs::Header>(data),
        "tf2_msgs/msg/TFMessage" => decodes::<tf2_msgs::TFMessage>(data),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    //! Every message type survives a CDR round trip, byte for byte.

    use super::*;
    use crate::{RosMessage, cdr};
    use proptest::prelude::*;

    /// A `StreamStatus` as written before `links` was added.
    #[derive(serde::Serialize, serde::Deserialize)]
    struct StreamStatusBeforeLinks {
        header: std_msgs::Header,
        streams: Vec<flexrec_msgs::StreamCounters>,
    }
    impl RosMessage for StreamStatusBeforeLinks {
        const TYPE_NAME: &'static str = "flexrec_msgs/msg/StreamStatus";
    }

    #[test]
    fn a_stream_status_from_before_links_decodes_with_no_links() {
        let streams = vec![flexrec_msgs::StreamCounters {
            topic: "/kinect_0/depth/image_raw".into(),
            published: 30,
            received: 29,
            sequence_gaps: 1,
            alive: true,
            ..Default::default()
        }];
        let old = StreamStatusBeforeLinks {
            header: std_msgs::Header::new(7, "flexrec"),
            streams: streams.clone(),
        };
        let bytes = cdr::encode(&old).expect("encodes");
        let status: flexrec_msgs::StreamStatus = cdr::decode(&bytes).expect("decodes");
        assert_eq!(status.streams, streams);
        assert_eq!(status.header.frame_id, "flexrec");
        assert!(status.links.is_empty());
        // The new layout still carries its links.
        let link = flexrec_msgs::LinkCounters {
            host: "kinect-pc".into(),
            samples: 3,
            outage_start: vec![builtin_interfaces::Time::from_ns(5_000_000_000)],
            outage_duration_s: vec![5.2],
            ..Default::default()
        };
        let new = flexrec_msgs::StreamStatus {
            links: vec![link.clone()],
            ..status
        };
        let back: flexrec_msgs::StreamStatus =
            cdr::decode(&cdr::encode(&new).expect("encodes")).expect("decodes");
        assert_eq!(back.links, vec![link]);
        // A message cut inside `streams` is still an error.
        assert!(cdr::decode::<flexrec_msgs::StreamStatus>(&bytes[..bytes.len() - 3]).is_err());
    }

    fn round_trip<M: RosMessage + std::fmt::Debug>(msg: &M) -> Result<(), TestCaseError> {
        let bytes = cdr::encode(msg).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(&bytes[..4], &cdr::CDR_LE_HEADER[..]);
        prop_assert_eq!(bytes.len(), cdr::encoded_len(msg).expect("length"));
        let back: M = cdr::decode(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let again = cdr::encode(&back).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(bytes, again, "{:?} did not survive", msg);
        Ok(())
    }

    macro_rules! round_trips {
        ($($name:ident: $ty:ty,)*) => {
            proptest! {
                #![proptest_config(ProptestConfig::with_cases(64))]
                $(
                    #[test]
                    fn $name(msg in any::<$ty>()) {
                        round_trip(&msg)?;
                        // A truncated payload is an error, never a panic (unless the cut
                        // leaves a whole message of an earlier layout of the type).
                        let bytes = cdr::encode(&msg).expect("encode");
                        for cut in [0, 3, 4, bytes.len() / 2, bytes.len() - 1] {
                            if cut < bytes.len() {
                                let prefix = &bytes[..cut];
                                prop_assert!(
                                    cdr::decode::<$ty>(prefix).is_err()
                                        || <$ty as RosMessage>::from_earlier_layout(prefix).is_some(),
                                    "prefix of {} bytes decoded", cut
                                );
                            }
                        }
                    }
                )*
            }
        };
    }

    round_trips! {
        time: builtin_interfaces::Time,
        header: std_msgs::Header,
        point: geometry_msgs::Point,
        vector3: geometry_msgs::Vector3,
        quaternion: geometry_msgs::Quaternion,
        pose: geometry_msgs::Pose,
        pose_stamped: geometry_msgs::PoseStamped,
        wrench: geometry_msgs::Wrench,
        wrench_stamped: geometry_msgs::WrenchStamped,
        point_stamped: geometry_msgs::PointStamped,
        transform: geometry_msgs::Transform,
        transform_stamped: geometry_msgs::TransformStamped,
        tf_message: tf2_msgs::TFMessage,
        image: sensor_msgs::Image,
        compressed_image: sensor_msgs::CompressedImage,
        region_of_interest: sensor_msgs::RegionOfInterest,
        camera_info: sensor_msgs::CameraInfo,
        point_field: sensor_msgs::PointField,
        point_cloud2: sensor_msgs::PointCloud2,
        timecode: flexrec_msgs::Timecode,
        contact: flexrec_msgs::Contact,
        triangle_mesh: flexrec_msgs::TriangleMesh,
        stream_counters: flexrec_msgs::StreamCounters,
        link_counters: flexrec_msgs::LinkCounters,
        stream_status: flexrec_msgs::StreamStatus,
        scalars: flexrec_msgs::Scalars,
    }

    #[test]
    fn every_definition_has_a_rust_type_and_a_schema() {
        let names = [
            <builtin_interfaces::Time as RosMessage>::TYPE_NAME,
            <std_msgs::Header as RosMessage>::TYPE_NAME,
            <geometry_msgs::Point as RosMessage>::TYPE_NAME,
            <geometry_msgs::Vector3 as RosMessage>::TYPE_NAME,
            <geometry_msgs::Quaternion as RosMessage>::TYPE_NAME,
            <geometry_msgs::Pose as RosMessage>::TYPE_NAME,
            <geometry_msgs::PoseStamped as RosMessage>::TYPE_NAME,
            <geometry_msgs::Wrench as RosMessage>::TYPE_NAME,
            <geometry_msgs::WrenchStamped as RosMessage>::TYPE_NAME,
            <geometry_msgs::PointStamped as RosMessage>::TYPE_NAME,
            <geometry_msgs::Transform as RosMessage>::TYPE_NAME,
            <geometry_msgs::TransformStamped as RosMessage>::TYPE_NAME,
            <tf2_msgs::TFMessage as RosMessage>::TYPE_NAME,
            <sensor_msgs::Image as RosMessage>::TYPE_NAME,
            <sensor_msgs::CompressedImage as RosMessage>::TYPE_NAME,
            <sensor_msgs::RegionOfInterest as RosMessage>::TYPE_NAME,
            <sensor_msgs::CameraInfo as RosMessage>::TYPE_NAME,
            <sensor_msgs::PointField as RosMessage>::TYPE_NAME,
            <sensor_msgs::PointCloud2 as RosMessage>::TYPE_NAME,
            <flexrec_msgs::Timecode as RosMessage>::TYPE_NAME,
            <flexrec_msgs::Contact as RosMessage>::TYPE_NAME,
            <flexrec_msgs::TriangleMesh as RosMessage>::TYPE_NAME,
            <flexrec_msgs::StreamCounters as RosMessage>::TYPE_NAME,
            <flexrec_msgs::LinkCounters as RosMessage>::TYPE_NAME,
            <flexrec_msgs::StreamStatus as RosMessage>::TYPE_NAME,
            <flexrec_msgs::Scalars as RosMessage>::TYPE_NAME,
        ];
        assert_eq!(names.len(), crate::registry::DEFINITIONS.len());
        for name in names {
            crate::registry::schema_text(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            let short = crate::registry::short_name(name);
            assert!(
                crate::registry::DEFINITIONS
                    .iter()
                    .any(|(n, _)| *n == short),
                "{name} has no .msg definition"
            );
        }
    }
}
