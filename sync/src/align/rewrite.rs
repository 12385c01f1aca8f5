//! Writing the aligned copy: Kinect messages get `log_time` and `header.stamp` on the LTC
//! timebase, their raw Kinect PC times go to `publish_time`; everything else is copied as is.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use flexrec_schemas::cdr;
use flexrec_schemas::mcap_io::{
    ALIGNMENT_METADATA, FileEvent, McapReader, McapWriter, Qos, WriterOptions, qos_of,
};
use flexrec_schemas::sensor_msgs::{CameraInfo, CompressedImage, Image};

use super::{AlignError, ClockFit};

/// Counts of what [`rewrite`] wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RewriteCounts {
    /// Kinect messages retimed.
    pub kinect_messages: u64,
    /// Other messages copied.
    pub other_messages: u64,
}

/// Whether a topic belongs to a Kinect (all its streams run on the Kinect PC clock).
pub fn is_kinect_topic(topic: &str) -> bool {
    flexrec_schemas::topics::camera_of_topic(topic).is_some_and(|(c, _)| c.is_kinect())
}

/// Writes `output` from `input` with the Kinect streams retimed by `fit`, adding an
/// [`ALIGNMENT_METADATA`] record with `metadata` and the per-frame residuals on
/// [`flexrec_schemas::topics::ALIGNMENT_RESIDUALS`] (`cameras` names the fit's camera indices). Writes to a
/// temporary file next to `output` and renames it at the end, so a failure leaves nothing
/// behind.
pub fn rewrite(
    input: &Path,
    output: &Path,
    fit: &ClockFit,
    cameras: &[String],
    metadata: &BTreeMap<String, String>,
) -> Result<RewriteCounts, AlignError> {
    let reader = McapReader::open(input)?;
    let tmp = output.with_extension("mcap.partial");
    let result = (|| {
        let mut writer = McapWriter::create(&tmp, WriterOptions::default())?;
        // First, so a reader of the file's head knows it is aligned before the first message.
        writer.add_metadata(ALIGNMENT_METADATA, metadata)?;
        // The residuals' channel before the data too (its messages come at the end): a replay
        // lays out its views from the channels it has seen when the first message arrives.
        let residuals = writer.add_topic::<flexrec_schemas::flexrec_msgs::Scalars>(
            flexrec_schemas::topics::ALIGNMENT_RESIDUALS.name(),
            Qos::Reliable,
        )?;
        let mut ids: HashMap<u16, u16> = HashMap::new();
        let mut counts = RewriteCounts::default();
        for event in reader.events()? {
            match event? {
                FileEvent::Channel(c) => {
                    let id = writer.add_topic_by_name(&c.topic, c.type_name(), qos_of(&c))?;
                    ids.insert(c.id, id);
                }
                FileEvent::Message(m) => {
                    let id = ids[&m.channel.id];
                    if is_kinect_topic(&m.channel.topic) {
                        let raw_ns = m.log_time_ns;
                        let ltc = fit.ltc_time_ns(raw_ns as i64).max(0) as u64;
                        let data = restamp(m.channel.type_name(), &m.data, fit)?;
                        writer.write_raw(id, m.sequence, ltc, raw_ns, &data)?;
                        counts.kinect_messages += 1;
                    } else {
                        writer.write_raw(
                            id,
                            m.sequence,
                            m.log_time_ns,
                            m.publish_time_ns,
                            &m.data,
                        )?;
                        counts.other_messages += 1;
                    }
                }
                FileEvent::Metadata { name, values } => writer.add_metadata(&name, &values)?,
                FileEvent::Attachment(a) => writer.attach(&a)?,
                _ => {}
            }
        }
        write_residuals(&mut writer, &residuals, fit, cameras)?;
        writer.finish()?;
        Ok::<_, AlignError>(counts)
    })();
    match result {
        Ok(counts) => {
            std::fs::rename(&tmp, output).map_err(|source| AlignError::Io {
                path: output.to_path_buf(),
                source,
            })?;
            Ok(counts)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// One `Scalars` per fitted Kinect frame, in LTC order.
fn write_residuals<W: std::io::Write + std::io::Seek>(
    writer: &mut McapWriter<W>,
    topic: &flexrec_schemas::mcap_io::Topic<flexrec_schemas::flexrec_msgs::Scalars>,
    fit: &ClockFit,
    cameras: &[String],
) -> Result<(), AlignError> {
    use flexrec_schemas::builtin_interfaces::Time;
    use flexrec_schemas::flexrec_msgs::Scalars;
    use flexrec_schemas::std_msgs::Header;
    let mut frames: Vec<_> = fit.residuals.iter().collect();
    frames.sort_by(|a, b| a.ltc_since_t0_s.total_cmp(&b.ltc_since_t0_s));
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    for r in frames {
        let t_ns = (fit.t0_ltc_ns + (r.ltc_since_t0_s * 1e9).round() as i64).max(0);
        let msg = Scalars {
            header: Header {
                stamp: Time::from_ns(t_ns),
                frame_id: cameras
                    .get(r.camera)
                    .cloned()
                    .unwrap_or_else(|| format!("camera_{}", r.camera)),
            },
            names: [
                "residual_ms",
                "allowed_lo_ms",
                "allowed_hi_ms",
                "inlier",
                "blended",
            ]
            .map(String::from)
            .to_vec(),
            values: vec![
                r.residual_ns * 1e-6,
                r.allowed_ns[0] * 1e-6,
                r.allowed_ns[1] * 1e-6,
                flag(r.inlier),
                flag(r.blended),
            ],
        };
        writer.write(topic, t_ns as u64, t_ns as u64, &msg)?;
    }
    Ok(())
}

/// Re-encodes a Kinect message with `header.stamp` on LTC; other types pass unchanged.
fn restamp(type_name: &str, data: &[u8], fit: &ClockFit) -> Result<Vec<u8>, AlignError> {
    use flexrec_schemas::builtin_interfaces::Time;
    let fix = |t: Time| Time::from_ns(fit.ltc_time_ns(t.to_ns()));
    Ok(match type_name {
        "sensor_msgs/msg/CompressedImage" => {
            let mut m: CompressedImage = cdr::decode(data)?;
            m.header.stamp = fix(m.header.stamp);
            cdr::encode(&m)?
        }
        "sensor_msgs/msg/Image" => {
            let mut m: Image = cdr::decode(data)?;
            m.header.stamp = fix(m.header.stamp);
            cdr::encode(&m)?
        }
        "sensor_msgs/msg/CameraInfo" => {
            let mut m: CameraInfo = cdr::decode(data)?;
            m.header.stamp = fix(m.header.stamp);
            cdr::encode(&m)?
        }
        _ => data.to_vec(),
    })
}
