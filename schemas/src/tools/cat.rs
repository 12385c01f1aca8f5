//! `cat`: every message of a file decoded, one per line, large arrays elided.
//!
//! CDR messages of the flexrec message set are decoded through their Rust types (so the values
//! are what flexrec wrote) and shown as serde's JSON of those types; JSON-encoded channels are
//! parsed as they are; anything else (a foreign type, another encoding) is shown by its size.
//! Arrays longer than the limit are replaced by a marker: `<921600 bytes>` for byte arrays
//! (`uint8[]`, `byte[]`, `char[]`, `int8[]`), `<2562 x geometry_msgs/Point>` for other element
//! types (from the `.msg` definitions), `<N items>` when the type is not known.

use super::TopicSelection;
use crate::mcap_io::{ChannelInfo, FileEvent, McapReader};
use crate::{Error, Result, RosMessage, cdr, msgs::*, registry};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// Options of [`cat`].
#[derive(Debug, Clone)]
pub struct CatOptions {
    topics: TopicSelection,
    array_limit: usize,
}

impl Default for CatOptions {
    fn default() -> Self {
        Self {
            topics: TopicSelection::all(),
            array_limit: 32,
        }
    }
}

impl CatOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Only these topics. Default: every topic.
    pub fn topics(mut self, topics: TopicSelection) -> Self {
        self.topics = topics;
        self
    }
    /// Arrays longer than this are elided; 0 shows every array in full. Default: 32.
    pub fn array_limit(mut self, limit: usize) -> Self {
        self.array_limit = limit;
        self
    }
}

/// One message as `cat` shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CatLine {
    /// Topic name.
    pub topic: String,
    /// The channel's schema name (`""` without a schema).
    #[serde(rename = "type")]
    pub type_name: String,
    /// The message's sequence number.
    pub sequence: u32,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// Publish time, ns.
    pub publish_time_ns: u64,
    /// Payload size in bytes.
    pub bytes: usize,
    /// The decoded message, large arrays elided; absent when it was not decoded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<Value>,
    /// Why the message was not decoded, when it was not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// What [`cat`] showed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CatReport {
    /// Messages shown.
    pub messages: u64,
    /// Messages of types or encodings flexrec does not decode (shown by size).
    pub not_decoded: u64,
    /// Messages whose payload did not decode as their channel's type, per topic.
    pub failed: BTreeMap<String, u64>,
}

/// The result of decoding one payload.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded {
    /// Decoded (large arrays elided).
    Value(Value),
    /// A type or encoding flexrec does not decode; the reason.
    Unknown(String),
    /// The payload does not decode as its channel's type; the error.
    Failed(String),
}

/// Decodes `data`, a message of `channel`, for display; arrays longer than `array_limit` are
/// elided (0: none).
pub fn decode(channel: &ChannelInfo, data: &[u8], array_limit: usize) -> Decoded {
    let type_name = channel.type_name();
    let mut value = match channel.message_encoding.as_str() {
        "cdr" => match decode_cdr(type_name, data) {
            Some(Ok(v)) => v,
            Some(Err(e)) => return Decoded::Failed(e),
            None => {
                return Decoded::Unknown(format!(
                    "type `{type_name}` is not in flexrec's message set"
                ));
            }
        },
        "json" => match serde_json::from_slice(data) {
            Ok(v) => v,
            Err(e) => return Decoded::Failed(format!("invalid JSON: {e}")),
        },
        other => return Decoded::Unknown(format!("message encoding `{other}` is not decoded")),
    };
    let known = registry::definition(type_name).is_ok();
    elide(
        &mut value,
        known.then(|| registry::short_name(type_name)).as_deref(),
        array_limit,
    );
    Decoded::Value(value)
}

/// Shows every message of `path` on a kept topic, in file order: `line` gets each one and
/// returns whether to go on (false: stop early, e.g. the reader of the output went away).
/// Payloads that do not decode are shown with the reason and counted per topic; a damaged file
/// is an error naming it, after every message before the damage was shown.
pub fn cat(
    path: &Path,
    options: &CatOptions,
    line: &mut dyn FnMut(&CatLine) -> bool,
) -> Result<CatReport> {
    let reader = McapReader::open(path)?;
    let mut report = CatReport::default();
    for event in reader.events()? {
        let FileEvent::Message(m) = event? else {
            continue;
        };
        if !options.topics.accepts(&m.channel.topic) {
            continue;
        }
        let (message, note) = match decode(&m.channel, &m.data, options.array_limit) {
            Decoded::Value(v) => (Some(v), None),
            Decoded::Unknown(why) => {
                report.not_decoded += 1;
                (None, Some(why))
            }
            Decoded::Failed(why) => {
                let count = report.failed.entry(m.channel.topic.clone()).or_insert(0);
                if *count == 0 {
                    tracing::warn!(
                        "{}",
                        Error::Message {
                            path: path.to_path_buf(),
                            topic: m.channel.topic.clone(),
                            log_time_ns: m.log_time_ns,
                            source: Box::new(Error::ChannelType {
                                topic: m.channel.topic.clone(),
                                expected: format!("a {} payload", m.channel.type_name()),
                                found: why.clone(),
                            }),
                        }
                    );
                }
                *count += 1;
                (None, Some(format!("cannot decode: {why}")))
            }
        };
        report.messages += 1;
        let shown = CatLine {
            topic: m.channel.topic.clone(),
            type_name: m.channel.type_name().to_string(),
            sequence: m.sequence,
            log_time_ns: m.log_time_ns,
            publish_time_ns: m.publish_time_ns,
            bytes: m.data.len(),
            message,
            note,
        };
        if !line(&shown) {
            break;
        }
    }
    Ok(report)
}

/// Decodes a CDR payload of `type_name` through its Rust type; `None` for types outside the
/// flexrec message set.
fn decode_cdr(type_name: &str, data: &[u8]) -> Option<std::result::Result<Value, String>> {
    fn as_value<M: RosMessage>(data: &[u8]) -> std::result::Result<Value, String> {
        let msg: M = cdr::decode(data).map_err(|e| e.to_string())?;
        serde_json::to_value(&msg).map_err(|e| e.to_string())
    }
    let full = registry::full_name(type_name);
    let type_name = full.as_str();
    macro_rules! by_name {
        ($($ty:ty),* $(,)?) => {
            $(
                if type_name == <$ty as RosMessage>::TYPE_NAME {
                    return Some(as_value::<$ty>(data));
                }
            )*
        };
    }
    by_name!(
        builtin_interfaces::Time,
        std_msgs::Header,
        geometry_msgs::Point,
        geometry_msgs::Vector3,
        geometry_msgs::Quaternion,
        geometry_msgs::Pose,
        geometry_msgs::PoseStamped,
        geometry_msgs::Wrench,
        geometry_msgs::WrenchStamped,
        geometry_msgs::PointStamped,
        geometry_msgs::Transform,
        geometry_msgs::TransformStamped,
        tf2_msgs::TFMessage,
        sensor_msgs::Image,
        sensor_msgs::CompressedImage,
        sensor_msgs::RegionOfInterest,
        sensor_msgs::CameraInfo,
        sensor_msgs::PointField,
        sensor_msgs::PointCloud2,
        flexrec_msgs::Timecode,
        flexrec_msgs::Contact,
        flexrec_msgs::TriangleMesh,
        flexrec_msgs::StreamCounters,
        flexrec_msgs::LinkCounters,
        flexrec_msgs::StreamStatus,
        flexrec_msgs::Scalars,
    );
    None
}

const BYTE_TYPES: &[&str] = &["uint8", "byte", "char", "int8"];
const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
];

/// A field of a definition: its name, element type (`pkg/Type` for messages) and whether it
/// is an array.
struct Field {
    name: String,
    base: String,
    array: bool,
}

/// The fields of `pkg/Type` from its `.msg` definition (constants skipped).
fn fields(type_short: &str) -> Vec<Field> {
    let Ok(text) = registry::definition(type_short) else {
        return Vec::new();
    };
    let package = type_short.split('/').next().unwrap_or_default();
    let mut out = Vec::new();
    for raw in text.lines() {
        let line = raw.split('#').next().unwrap_or_default().trim();
        if line.is_empty() || line.contains('=') {
            continue;
        }
        let mut words = line.split_whitespace();
        let (Some(ty), Some(name)) = (words.next(), words.next()) else {
            continue;
        };
        let array = ty.contains('[');
        let base = ty.split('[').next().unwrap_or(ty);
        let base = base.split("<=").next().unwrap_or(base);
        let base = if PRIMITIVES.contains(&base) || base.contains('/') {
            base.to_string()
        } else if base == "Header" {
            "std_msgs/Header".to_string()
        } else {
            format!("{package}/{base}")
        };
        out.push(Field {
            name: name.to_string(),
            base,
            array,
        });
    }
    out
}

/// Replaces arrays longer than `limit` in `value` (a message of `type_short`, `None` when not
/// known) by a marker naming their length and element type.
fn elide(value: &mut Value, type_short: Option<&str>, limit: usize) {
    match value {
        Value::Object(map) => {
            let fields = type_short.map(fields).unwrap_or_default();
            for (key, v) in map.iter_mut() {
                match fields.iter().find(|f| f.name == *key) {
                    Some(f) if f.array => elide_array(v, Some(&f.base), limit),
                    Some(f) if !PRIMITIVES.contains(&f.base.as_str()) => {
                        elide(v, Some(&f.base), limit)
                    }
                    Some(_) => {}
                    None => elide(v, None, limit),
                }
            }
        }
        Value::Array(_) => elide_array(value, None, limit),
        _ => {}
    }
}

fn elide_array(value: &mut Value, element: Option<&str>, limit: usize) {
    let Value::Array(items) = value else {
        return;
    };
    if limit > 0 && items.len() > limit {
        let n = items.len();
        *value = Value::String(match element {
            Some(b) if BYTE_TYPES.contains(&b) => format!("<{n} bytes>"),
            Some(b) => format!("<{n} x {b}>"),
            None => format!("<{n} items>"),
        });
        return;
    }
    let nested = element.filter(|b| !PRIMITIVES.contains(b));
    for item in items.iter_mut() {
        elide(item, nested, limit);
    }
}

/// Whether `s` is a marker [`decode`] put in place of an elided array.
pub fn is_elision_marker(s: &str) -> bool {
    s.len() > 2
        && s.starts_with('<')
        && s.ends_with('>')
        && s[1..].starts_with(|c: char| c.is_ascii_digit())
        && (s.ends_with(" bytes>") || s.ends_with(" items>") || s.contains(" x "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mcap_io::SchemaInfo;
    use std::sync::Arc;

    fn channel(type_name: &str, encoding: &str) -> ChannelInfo {
        ChannelInfo {
            id: 1,
            topic: "/t".into(),
            message_encoding: encoding.into(),
            schema: Some(Arc::new(SchemaInfo {
                id: 1,
                name: type_name.into(),
                encoding: "ros2msg".into(),
                data: Vec::new(),
            })),
            metadata: BTreeMap::new(),
        }
    }

    #[test]
    fn large_arrays_are_elided_by_element_type() {
        let mesh = flexrec_msgs::TriangleMesh {
            vertices: vec![geometry_msgs::Point::default(); 40],
            triangles: vec![0, 1, 2],
            vertex_colors: vec![7; 120],
            ..Default::default()
        };
        let data = cdr::encode(&mesh).expect("encode");
        let Decoded::Value(v) = decode(&channel("flexrec_msgs/msg/TriangleMesh", "cdr"), &data, 32)
        else {
            panic!("not decoded");
        };
        assert_eq!(v["vertices"], "<40 x geometry_msgs/Point>");
        assert_eq!(v["vertex_colors"], "<120 bytes>");
        assert_eq!(v["triangles"], serde_json::json!([0, 1, 2]));
        assert!(is_elision_marker("<120 bytes>") && !is_elision_marker("<b>"));
        let Decoded::Value(full) =
            decode(&channel("flexrec_msgs/msg/TriangleMesh", "cdr"), &data, 0)
        else {
            panic!("not decoded");
        };
        assert_eq!(full["vertex_colors"].as_array().map(Vec::len), Some(120));
    }

    #[test]
    fn foreign_and_damaged_payloads_are_reported_not_panicked_on() {
        let unknown = decode(&channel("acme_msgs/msg/Thing", "cdr"), &[0, 1, 0, 0, 5], 32);
        assert!(matches!(unknown, Decoded::Unknown(ref w) if w.contains("acme_msgs/msg/Thing")));
        let other = decode(&channel("x", "protobuf"), &[1, 2], 32);
        assert!(matches!(other, Decoded::Unknown(ref w) if w.contains("protobuf")));
        let cut = decode(
            &channel("sensor_msgs/msg/Image", "cdr"),
            &[0, 1, 0, 0, 9],
            32,
        );
        assert!(matches!(cut, Decoded::Failed(_)), "{cut:?}");
        let json = decode(&channel("x", "json"), br#"{"a": [1, 2]}"#, 32);
        assert_eq!(json, Decoded::Value(serde_json::json!({"a": [1, 2]})));
    }
}
