//! A lab's own devices: processes outside flexrec that publish into a session by the device
//! contract (`docs/device-contract.md`), declared in the session configuration as `[[device]]`
//! entries with `external = true` and the topics they publish:
//!
//! ```toml
//! [[device]]
//! name = "force-sensor"         # its iceoryx2 node name; letters, digits, `_` and `-`
//! external = true
//! command = ["python3", "force_sensor.py"]   # started by the session (cwd: this file's
//!                               # directory); without it the device joins by itself
//! join_timeout_s = 30           # how long the session waits for it to join (default 30)
//!
//! [[device.topic]]
//! topic = "/force/wrench"
//! type = "geometry_msgs/msg/WrenchStamped"   # a type of flexrec's message set
//! class = "never-drop"          # never-drop | bounded (drops counted)
//! rate_hz = 1000
//! max_bytes = 4096              # largest payload (default 4096; images must give it)
//! ```
//!
//! The resolved entries travel in the session document's `external` list, with the bus
//! settings of each topic spelled out so that a process of another language opens the same
//! services flexrec's writer does.

use crate::streams::{LOSSLESS_BLOCK_TIMEOUT, StreamClass, class_qos};
use crate::{RecorderError, Result};
use flexrec_bus::{QosClass, TopicSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How long a session waits for an external device to join by default, s.
pub const DEFAULT_JOIN_TIMEOUT_S: f64 = 30.0;
/// The largest payload a declared topic may claim, bytes.
pub const MAX_DECLARED_BYTES: usize = 256 << 20;
/// The payload bound of a topic that does not give one, bytes.
pub const DEFAULT_MAX_BYTES: usize = 4096;
/// The longest device name (a bus domain's node name, and a `died.<name>` key).
pub const MAX_DEVICE_NAME_LEN: usize = 64;
/// The environment variable that names the join record of the session to a device the session
/// starts.
pub const SESSION_ENV: &str = "FLEXREC_SESSION";
/// The environment variable that names the device entry to a device the session starts.
pub const DEVICE_ENV: &str = "FLEXREC_DEVICE";

/// Whether a declared topic may lose samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DropClass {
    /// Reliable on the bus; the publisher waits up to 10 s for a writer whose queue is full,
    /// and the writer waits for its file.
    NeverDrop,
    /// Images overwrite the oldest queued sample when the writer's queue is full and the writer
    /// refuses them while its file is behind; other types wait at most 1 s per sample. Every
    /// loss is counted.
    Bounded,
}

/// One `[[device.topic]]` entry as written in the configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicEntry {
    /// The ROS 2 topic.
    pub topic: String,
    /// The ROS 2 message type, `pkg/msg/Type`.
    #[serde(rename = "type")]
    pub type_name: String,
    /// `never-drop` or `bounded`.
    pub class: DropClass,
    /// Nominal rate, Hz.
    pub rate_hz: f64,
    /// Largest payload, bytes.
    pub max_bytes: Option<usize>,
}

/// One `[[device]]` entry as written in the configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceEntry {
    /// The device's name: its bus node name.
    pub name: String,
    /// Must be `true`: the built-in devices are chosen in `[devices]`.
    #[serde(default)]
    pub external: bool,
    /// The command that starts it (program and arguments); none: it joins by itself.
    pub command: Option<Vec<String>>,
    /// How long the session waits for it to join, s.
    pub join_timeout_s: Option<f64>,
    /// Its topics.
    #[serde(default, rename = "topic")]
    pub topics: Vec<TopicEntry>,
    /// The directory the command runs in, when known (a configuration file's directory is
    /// given to [`ExternalDevice::from_entry`] instead).
    #[serde(skip)]
    pub workdir: Option<PathBuf>,
}

/// A topic of an external device as the session document carries it: the declaration plus every
/// bus setting a publisher must open its service with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalTopic {
    /// The ROS 2 topic.
    pub topic: String,
    /// The ROS 2 message type, `pkg/msg/Type`.
    pub type_name: String,
    /// `never-drop` or `bounded`.
    pub drop_class: DropClass,
    /// The stream class the type maps to (chunk compression, queue depth).
    pub class: StreamClass,
    /// Nominal rate, Hz.
    pub rate_hz: f64,
    /// Largest payload, bytes: what a publisher reserves per sample.
    pub max_bytes: usize,
    /// The iceoryx2 service name.
    pub service: String,
    /// The service's `subscriber_max_buffer_size`.
    pub queue_depth: usize,
    /// The service's safe overflow (overwrite the oldest queued sample).
    pub safe_overflow: bool,
    /// How long a reliable publisher waits for a full queue before it gives a sample up, ms.
    pub block_timeout_ms: u64,
}

/// An external device as the session document carries it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalDevice {
    /// The device's name: its bus node name.
    pub name: String,
    /// The command the session starts it with; none: it joins by itself.
    pub command: Option<Vec<String>>,
    /// The directory the command runs in (the configuration file's).
    pub workdir: Option<PathBuf>,
    /// How long the session waits for it to join, s.
    pub join_timeout_s: f64,
    /// Its topics.
    pub topics: Vec<ExternalTopic>,
}

/// The stream class a declared type records as: raw images, compressed images and point clouds
/// like the cameras' streams, everything else like the robot's.
pub fn class_of_type(type_name: &str) -> StreamClass {
    match type_name {
        "sensor_msgs/msg/Image" => StreamClass::RawImage,
        "sensor_msgs/msg/CompressedImage" => StreamClass::Jpeg,
        "sensor_msgs/msg/PointCloud2" => StreamClass::Depth,
        _ => StreamClass::Robot,
    }
}

/// Types whose payload size depends on the sensor: their topics must give `max_bytes`.
fn sized_by_sensor(type_name: &str) -> bool {
    matches!(
        class_of_type(type_name),
        StreamClass::RawImage | StreamClass::Jpeg | StreamClass::Depth
    )
}

fn check_name(name: &str, field: &str) -> Result<()> {
    let bad = |reason: String| RecorderError::Config {
        field: field.to_string(),
        reason,
    };
    if name.is_empty() || name.len() > MAX_DEVICE_NAME_LEN {
        return Err(bad(format!(
            "{name:?}: a device name has 1 to {MAX_DEVICE_NAME_LEN} characters"
        )));
    }
    if !name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        return Err(bad(format!(
            "{name:?}: a device name has only ASCII letters, digits, `_` and `-`"
        )));
    }
    if crate::streams::DeviceKind::ALL
        .iter()
        .any(|k| k.as_str() == name)
        || name == "writer"
    {
        return Err(bad(format!(
            "{name:?} is a built-in device's name (or the writer's); choose it in [devices]"
        )));
    }
    Ok(())
}

impl ExternalTopic {
    /// The bus topic a publisher and the writer open for it.
    pub fn bus_topic(&self) -> std::result::Result<TopicSpec, flexrec_bus::BusError> {
        let qos = if self.safe_overflow {
            QosClass::BestEffort {
                depth: self.queue_depth,
            }
        } else {
            QosClass::Reliable {
                depth: self.queue_depth,
            }
        };
        Ok(TopicSpec::new(&self.topic, qos)?
            .initial_max_len(self.max_bytes)
            .block_timeout(Duration::from_millis(self.block_timeout_ms)))
    }

    fn from_entry(entry: &TopicEntry, field: &str) -> Result<Self> {
        let bad = |what: &str, reason: String| RecorderError::Config {
            field: format!("{field} {what}"),
            reason,
        };
        let spec = TopicSpec::new(&entry.topic, QosClass::Reliable { depth: 1 })
            .map_err(|e| bad("topic", e.to_string()))?;
        if flexrec_schemas::registry::schema_text(&entry.type_name).is_err()
            || flexrec_schemas::msgs::check_cdr(&entry.type_name, &[]).is_none()
        {
            return Err(bad(
                "type",
                format!(
                    "{:?} is not a type of flexrec's message set (pkg/msg/Type, for example geometry_msgs/msg/WrenchStamped)",
                    entry.type_name
                ),
            ));
        }
        if !(entry.rate_hz.is_finite() && entry.rate_hz > 0.0 && entry.rate_hz <= 100_000.0) {
            return Err(bad(
                "rate_hz",
                format!("{}: a rate is above 0 and at most 100 kHz", entry.rate_hz),
            ));
        }
        let max_bytes = match entry.max_bytes {
            Some(b) => b,
            None if sized_by_sensor(&entry.type_name) => {
                return Err(bad(
                    "max_bytes",
                    format!(
                        "a {} topic gives its largest payload (for raw RGB: width * height * 3 + 4096)",
                        entry.type_name
                    ),
                ));
            }
            None => DEFAULT_MAX_BYTES,
        };
        if !(1..=MAX_DECLARED_BYTES).contains(&max_bytes) {
            return Err(bad("max_bytes", format!("{max_bytes}: 1 byte to 256 MiB")));
        }
        let class = class_of_type(&entry.type_name);
        let never_drop = entry.class == DropClass::NeverDrop;
        let qos = class_qos(class);
        let block = if never_drop {
            LOSSLESS_BLOCK_TIMEOUT
        } else {
            Duration::from_secs(1)
        };
        Ok(Self {
            topic: entry.topic.clone(),
            type_name: entry.type_name.clone(),
            drop_class: entry.class,
            class,
            rate_hz: entry.rate_hz,
            max_bytes,
            service: spec.service_name(),
            queue_depth: qos.depth(),
            safe_overflow: qos.overwrites_oldest() && !never_drop,
            block_timeout_ms: block.as_millis() as u64,
        })
    }

    /// Whether the writer may refuse a sample of it while its file is behind (counted).
    pub fn droppable(&self) -> bool {
        self.safe_overflow
    }
}

impl ExternalDevice {
    /// Resolves configuration entry `entry` (number `index`); a relative command runs in `base`.
    pub fn from_entry(entry: &DeviceEntry, index: usize, base: Option<&Path>) -> Result<Self> {
        let field = format!("[[device]] {} ({:?})", index + 1, entry.name);
        check_name(&entry.name, &format!("{field} name"))?;
        if !entry.external {
            return Err(RecorderError::Config {
                field: format!("{field} external"),
                reason: "a [[device]] entry declares a lab's own device and says external = true; the built-in devices are chosen in [devices]".into(),
            });
        }
        if let Some(cmd) = &entry.command
            && (cmd.is_empty() || cmd[0].trim().is_empty())
        {
            return Err(RecorderError::Config {
                field: format!("{field} command"),
                reason: "give the program and its arguments, or leave command out for a device that joins by itself".into(),
            });
        }
        let timeout = entry.join_timeout_s.unwrap_or(DEFAULT_JOIN_TIMEOUT_S);
        if !(timeout.is_finite() && timeout > 0.0 && timeout <= 3600.0) {
            return Err(RecorderError::Config {
                field: format!("{field} join_timeout_s"),
                reason: format!("{timeout}: above 0 and at most 3600 s"),
            });
        }
        if entry.topics.is_empty() {
            return Err(RecorderError::Config {
                field: format!("{field} topic"),
                reason: "a device publishes at least one [[device.topic]]".into(),
            });
        }
        let topics = entry
            .topics
            .iter()
            .enumerate()
            .map(|(k, t)| {
                ExternalTopic::from_entry(t, &format!("{field} [[device.topic]] {}", k + 1))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            name: entry.name.clone(),
            command: entry.command.clone(),
            workdir: entry
                .command
                .as_ref()
                .and(entry.workdir.clone().or(base.map(Path::to_path_buf))),
            join_timeout_s: timeout,
            topics,
        })
    }

    /// The configuration entry this device was resolved from.
    pub fn entry(&self) -> DeviceEntry {
        DeviceEntry {
            name: self.name.clone(),
            external: true,
            command: self.command.clone(),
            join_timeout_s: Some(self.join_timeout_s),
            topics: self
                .topics
                .iter()
                .map(|t| TopicEntry {
                    topic: t.topic.clone(),
                    type_name: t.type_name.clone(),
                    class: t.drop_class,
                    rate_hz: t.rate_hz,
                    max_bytes: Some(t.max_bytes),
                })
                .collect(),
            workdir: self.workdir.clone(),
        }
    }

    /// How long the session waits for it to join.
    pub fn join_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.join_timeout_s)
    }
}

/// Checks a document's external devices against each other and the built-in streams, and that
/// each entry is what its declaration resolves to (a document names every bus setting, and a
/// forged one must not ask the writer for other settings than the declaration's). `builtin`
/// are the built-in streams' topics.
pub fn check_devices(devices: &[ExternalDevice], builtin: &[&str]) -> Result<()> {
    let (status, tf_static) = (
        flexrec_schemas::topics::STREAM_STATUS,
        flexrec_schemas::topics::TF_STATIC,
    );
    let mut topics: Vec<&str> = builtin.to_vec();
    topics.push(status.name());
    topics.push(tf_static.name());
    for (i, d) in devices.iter().enumerate() {
        let again = ExternalDevice::from_entry(&d.entry(), i, d.workdir.as_deref())?;
        let field = format!("[[device]] {} ({:?})", i + 1, d.name);
        if again.topics != d.topics {
            return Err(RecorderError::Config {
                field,
                reason: "its topics' bus settings are not what their declaration gives".into(),
            });
        }
        if devices[..i].iter().any(|o| o.name == d.name) {
            return Err(RecorderError::Config {
                field: format!("{field} name"),
                reason: "two devices of the same name".into(),
            });
        }
        for t in &d.topics {
            if topics.contains(&t.topic.as_str()) {
                return Err(RecorderError::Config {
                    field: format!("{field} topic {}", t.topic),
                    reason: "published by another device of the session (or flexrec's own)".into(),
                });
            }
            topics.push(&t.topic);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(text: &str) -> Result<Vec<ExternalDevice>> {
        #[derive(Deserialize)]
        struct File {
            device: Vec<DeviceEntry>,
        }
        let f: File = toml::from_str(text).map_err(|e| RecorderError::Config {
            field: "toml".into(),
            reason: e.to_string(),
        })?;
        let devices = f
            .device
            .iter()
            .enumerate()
            .map(|(i, d)| ExternalDevice::from_entry(d, i, None))
            .collect::<Result<Vec<_>>>()?;
        check_devices(&devices, &["/robot/wrench"])?;
        Ok(devices)
    }

    #[test]
    fn a_declared_camera_and_force_sensor_get_the_bus_settings_of_their_class() {
        let d = entry(
            "[[device]]\nname = \"cam\"\nexternal = true\n[[device.topic]]\ntopic = \"/cam/image\"\ntype = \"sensor_msgs/msg/Image\"\nclass = \"bounded\"\nrate_hz = 30\nmax_bytes = 2768896\n\
             [[device]]\nname = \"ft\"\nexternal = true\ncommand = [\"python3\", \"ft.py\"]\n[[device.topic]]\ntopic = \"/ft/wrench\"\ntype = \"geometry_msgs/msg/WrenchStamped\"\nclass = \"never-drop\"\nrate_hz = 1000\n",
        )
        .unwrap();
        let cam = &d[0].topics[0];
        assert_eq!(
            (
                cam.class,
                cam.queue_depth,
                cam.safe_overflow,
                cam.block_timeout_ms
            ),
            (StreamClass::RawImage, 8, true, 1000)
        );
        assert_eq!(cam.service, "flexrec/cam/image");
        let ft = &d[1].topics[0];
        assert_eq!(
            (
                ft.class,
                ft.queue_depth,
                ft.safe_overflow,
                ft.max_bytes,
                ft.block_timeout_ms
            ),
            (StreamClass::Robot, 512, false, 4096, 10_000)
        );
        assert_eq!(d[0].join_timeout_s, DEFAULT_JOIN_TIMEOUT_S);
        let spec = ft.bus_topic().unwrap();
        assert!(!spec.qos().overwrites_oldest());
        assert_eq!(spec.qos().depth(), 512);
    }

    #[test]
    fn bad_declarations_are_refused_naming_the_entry_and_field() {
        let topic = "[[device.topic]]\ntopic = \"/x/y\"\ntype = \"geometry_msgs/msg/WrenchStamped\"\nclass = \"bounded\"\nrate_hz = 10\n";
        for (text, needle) in [
            (format!("[[device]]\nname = \"x\"\n{topic}"), "external"),
            (
                format!("[[device]]\nname = \"robot-pc\"\nexternal = true\n{topic}"),
                "built-in",
            ),
            (
                format!("[[device]]\nname = \"a b\"\nexternal = true\n{topic}"),
                "name",
            ),
            (
                "[[device]]\nname = \"x\"\nexternal = true\n".to_string(),
                "topic",
            ),
            (
                format!("[[device]]\nname = \"x\"\nexternal = true\ncommand = []\n{topic}"),
                "command",
            ),
            (
                format!(
                    "[[device]]\nname = \"x\"\nexternal = true\n{}",
                    topic.replace("geometry_msgs/msg/WrenchStamped", "my_msgs/msg/Thing")
                ),
                "my_msgs/msg/Thing",
            ),
            (
                format!(
                    "[[device]]\nname = \"x\"\nexternal = true\n{}",
                    topic.replace("/x/y", "/robot/wrench")
                ),
                "another device",
            ),
            (
                format!(
                    "[[device]]\nname = \"x\"\nexternal = true\n{}",
                    topic.replace("rate_hz = 10", "rate_hz = 0")
                ),
                "rate_hz",
            ),
            (
                format!(
                    "[[device]]\nname = \"x\"\nexternal = true\n{}",
                    topic.replace("/x/y", "/x/2y")
                ),
                "topic",
            ),
            (
                format!(
                    "[[device]]\nname = \"x\"\nexternal = true\n{}",
                    topic.replace("geometry_msgs/msg/WrenchStamped", "sensor_msgs/msg/Image")
                ),
                "max_bytes",
            ),
            (
                format!(
                    "[[device]]\nname = \"x\"\nexternal = true\n{topic}[[device]]\nname = \"x\"\nexternal = true\n{}",
                    topic.replace("/x/y", "/x/z")
                ),
                "same name",
            ),
        ] {
            let e = entry(&text).expect_err(&text).to_string();
            assert!(e.contains(needle), "{text}\n=> {e}");
            assert!(
                e.contains("[[device]]") || needle == "external" && e.contains("external"),
                "{e}"
            );
        }
    }
}
