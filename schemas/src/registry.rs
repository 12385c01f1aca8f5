//! The `.msg` definitions of the message set and the ROS 2 schema text built from them.
//!
//! ROS 2 tools (rosbag2, Foxglove, rerun, `mcap-ros2-support`, `rosbags`) expect a schema record of
//! encoding `ros2msg` whose text is the type's own definition followed, for every type it uses
//! (transitively), by a line of 80 `=`, a line `MSG: pkg/Type` and that type's definition.

use crate::{Error, Result};

/// Every definition under `schemas/msg/`, as `("pkg/Type", text)`.
pub const DEFINITIONS: &[(&str, &str)] = &[
    (
        "builtin_interfaces/Time",
        include_str!("../msg/builtin_interfaces/Time.msg"),
    ),
    (
        "std_msgs/Header",
        include_str!("../msg/std_msgs/Header.msg"),
    ),
    (
        "geometry_msgs/Point",
        include_str!("../msg/geometry_msgs/Point.msg"),
    ),
    (
        "geometry_msgs/Vector3",
        include_str!("../msg/geometry_msgs/Vector3.msg"),
    ),
    (
        "geometry_msgs/Quaternion",
        include_str!("../msg/geometry_msgs/Quaternion.msg"),
    ),
    (
        "geometry_msgs/Pose",
        include_str!("../msg/geometry_msgs/Pose.msg"),
    ),
    (
        "geometry_msgs/PoseStamped",
        include_str!("../msg/geometry_msgs/PoseStamped.msg"),
    ),
    (
        "geometry_msgs/Wrench",
        include_str!("../msg/geometry_msgs/Wrench.msg"),
    ),
    (
        "geometry_msgs/WrenchStamped",
        include_str!("../msg/geometry_msgs/WrenchStamped.msg"),
    ),
    (
        "geometry_msgs/PointStamped",
        include_str!("../msg/geometry_msgs/PointStamped.msg"),
    ),
    (
        "geometry_msgs/Transform",
        include_str!("../msg/geometry_msgs/Transform.msg"),
    ),
    (
        "geometry_msgs/TransformStamped",
        include_str!("../msg/geometry_msgs/TransformStamped.msg"),
    ),
    (
        "tf2_msgs/TFMessage",
        include_str!("../msg/tf2_msgs/TFMessage.msg"),
    ),
    (
        "sensor_msgs/Image",
        include_str!("../msg/sensor_msgs/Image.msg"),
    ),
    (
        "sensor_msgs/CompressedImage",
        include_str!("../msg/sensor_msgs/CompressedImage.msg"),
    ),
    (
        "sensor_msgs/RegionOfInterest",
        include_str!("../msg/sensor_msgs/RegionOfInterest.msg"),
    ),
    (
        "sensor_msgs/CameraInfo",
        include_str!("../msg/sensor_msgs/CameraInfo.msg"),
    ),
    (
        "sensor_msgs/PointField",
        include_str!("../msg/sensor_msgs/PointField.msg"),
    ),
    (
        "sensor_msgs/PointCloud2",
        include_str!("../msg/sensor_msgs/PointCloud2.msg"),
    ),
    (
        "flexrec_msgs/Timecode",
        include_str!("../msg/flexrec_msgs/Timecode.msg"),
    ),
    (
        "flexrec_msgs/Contact",
        include_str!("../msg/flexrec_msgs/Contact.msg"),
    ),
    (
        "flexrec_msgs/TriangleMesh",
        include_str!("../msg/flexrec_msgs/TriangleMesh.msg"),
    ),
    (
        "flexrec_msgs/StreamCounters",
        include_str!("../msg/flexrec_msgs/StreamCounters.msg"),
    ),
    (
        "flexrec_msgs/LinkCounters",
        include_str!("../msg/flexrec_msgs/LinkCounters.msg"),
    ),
    (
        "flexrec_msgs/StreamStatus",
        include_str!("../msg/flexrec_msgs/StreamStatus.msg"),
    ),
    (
        "flexrec_msgs/Scalars",
        include_str!("../msg/flexrec_msgs/Scalars.msg"),
    ),
];

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
];

/// The short name `pkg/Type` of a full ROS 2 name `pkg/msg/Type` (short names pass through).
pub fn short_name(type_name: &str) -> String {
    match type_name.split('/').collect::<Vec<_>>().as_slice() {
        [package, "msg", ty] => format!("{package}/{ty}"),
        _ => type_name.to_string(),
    }
}

/// The full ROS 2 name `pkg/msg/Type` of `pkg/Type` (full names pass through).
pub fn full_name(type_name: &str) -> String {
    match type_name.split('/').collect::<Vec<_>>().as_slice() {
        [package, ty] => format!("{package}/msg/{ty}"),
        _ => type_name.to_string(),
    }
}

/// The definition text of `pkg/Type` (or `pkg/msg/Type`).
pub fn definition(type_name: &str) -> Result<&'static str> {
    let short = short_name(type_name);
    DEFINITIONS
        .iter()
        .find(|(name, _)| *name == short.as_str())
        .map(|(_, text)| *text)
        .ok_or_else(|| Error::UnknownType(type_name.to_string()))
}

/// The non-primitive types a definition uses directly, as `pkg/Type`, in order of first use.
pub fn direct_dependencies(type_name: &str) -> Result<Vec<String>> {
    let short = short_name(type_name);
    let text = definition(&short)?;
    let package = short.split('/').next().unwrap_or_default();
    let mut deps = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let mut words = line.split_whitespace();
        let field_type = words.next().unwrap_or_default();
        let Some(field_name) = words.next() else {
            return Err(Error::Definition {
                type_name: short.to_string(),
                line: index + 1,
                reason: format!("expected `TYPE NAME`, found `{line}`"),
            });
        };
        if field_name.contains('=') || words.next() == Some("=") || line.contains('=') {
            // A constant: `uint8 INT8 = 1`.
            continue;
        }
        let base = field_type.split('[').next().unwrap_or(field_type);
        let base = base.split("<=").next().unwrap_or(base);
        if PRIMITIVES.contains(&base) {
            continue;
        }
        let full = if base.contains('/') {
            base.to_string()
        } else if base == "Header" {
            "std_msgs/Header".to_string()
        } else {
            format!("{package}/{base}")
        };
        definition(&full).map_err(|_| Error::Definition {
            type_name: short.to_string(),
            line: index + 1,
            reason: format!("field type `{base}` is not a known message"),
        })?;
        if !deps.contains(&full) {
            deps.push(full);
        }
    }
    Ok(deps)
}

/// The full `ros2msg` schema text of `type_name`: its definition, then every dependency.
pub fn schema_text(type_name: &str) -> Result<String> {
    let short = short_name(type_name);
    let mut order = Vec::new();
    collect(&short, &mut order)?;
    let mut text = String::from(definition(&short)?);
    for dep in order.iter().filter(|d| **d != short) {
        if !text.ends_with('\n') {
            text.push('\n');
        }
        text.push_str(&"=".repeat(80));
        text.push('\n');
        text.push_str("MSG: ");
        text.push_str(dep);
        text.push('\n');
        text.push_str(definition(dep)?);
    }
    Ok(text)
}

fn collect(type_name: &str, order: &mut Vec<String>) -> Result<()> {
    for dep in direct_dependencies(type_name)? {
        if !order.contains(&dep) {
            order.push(dep.clone());
            collect(&dep, order)?;
        }
    }
    Ok(())
}
