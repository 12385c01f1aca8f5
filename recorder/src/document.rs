//! The session document: a session resolved once — the filled plan, the rig, the clocks of every
//! sequence, the writer policy, the stream table, the static transforms and the calibration —
//! and handed as one serialized document to every device process (and, later, to remote hosts).
//!
//! The recording carries the whole document as the `session.json` attachment, and the session
//! metadata's `config_hash` hashes all of it, so two files with the same hash were recorded with
//! the same settings, and `flexrec session --config session.json` records the same session again.

use crate::convert;
use crate::external::ExternalDevice;
use crate::plan::SessionPlan;
use crate::streams::{DeviceKind, Stream, session_streams};
use crate::writer::ChunkPolicy;
use crate::writer::RecordTopic;
use crate::{RecorderError, Result};
use flexrec_base::LinearClock;
use flexrec_schemas::lab::{EE_FRAME, WORLD_FRAME};
use flexrec_schemas::mcap_io::Attachment;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::topics::StreamClass;
use flexrec_sim::World;
use flexrec_sim::camera::Camera;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use sha2::Digest;
use std::collections::BTreeMap;

/// The document's format; a device refuses any other.
pub const DOCUMENT_FORMAT: &str = "flexrec-session/1";
/// Name of the attachment that holds the document in a recording.
pub const DOCUMENT_ATTACHMENT: &str = "session.json";
/// Name of the calibration attachment.
pub const CALIBRATION_ATTACHMENT: &str = "calibration.json";

/// The timing of one sequence of the session.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SequenceTiming {
    /// First LTC instant of the sequence, ns since the Unix epoch.
    pub start_ltc_ns: i64,
    /// Last LTC instant of the sequence, ns.
    pub end_ltc_ns: i64,
    /// The Kinect PC clock against LTC during the sequence.
    pub kinect_clock: LinearClock,
    /// The robot PC clock against LTC during the sequence.
    pub robot_clock: LinearClock,
    /// The capture system's frame rate (30 for pokes, 60 for drops), Hz.
    pub mvs_fps: u32,
    /// Whether the robot moves in this sequence (it does not in a drop).
    pub robot: bool,
}

/// A resolved session, as every device process receives it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionDocument {
    /// [`DOCUMENT_FORMAT`].
    pub format: String,
    /// The plan with every setting filled.
    pub plan: SessionPlan,
    /// Whether the devices are the simulated lab's stand-ins.
    pub simulated: bool,
    /// The LTC frame rate of the sync box, as `flexrec_sync::FrameRate` prints it.
    pub ltc_fps: String,
    /// The devices the session starts.
    pub devices: Vec<DeviceKind>,
    /// How the writer builds chunks.
    pub writer: ChunkPolicy,
    /// The cameras, with the plan's settings applied.
    pub rig: Vec<Camera>,
    /// The sequences, back to back on LTC.
    pub sequences: Vec<SequenceTiming>,
    /// The last LTC instant the session records, ns.
    pub end_ltc_ns: i64,
    /// Every stream the devices publish, with its bus policy and size.
    pub streams: Vec<Stream>,
    /// The rig's static transforms (`/tf_static`).
    pub static_transforms: TFMessage,
    /// The calibration, as attached to the recording (`calibration.json`).
    pub calibration: serde_json::Value,
    /// A lab's own devices and their topics (`[[device]]` entries with `external = true`,
    /// [`crate::external`]); absent from a document without any.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub external: Vec<ExternalDevice>,
}

impl SessionDocument {
    /// Resolves `plan` (filled with its defaults at wall time `now_ns`) for `devices` and
    /// `writer`; returns the document and the worlds it was built from.
    pub fn resolve(
        plan: &SessionPlan,
        devices: &[DeviceKind],
        writer: ChunkPolicy,
        now_ns: i64,
    ) -> Result<(Self, Vec<World>)> {
        if devices.is_empty() {
            return Err(RecorderError::Config {
                field: "[devices]".into(),
                reason: "every device is disabled, nothing would be recorded".into(),
            });
        }
        let plan = plan.filled(now_ns)?;
        let worlds = plan.worlds()?;
        let mut rig = plan.rig(&worlds)?;
        let sequences = timings(&worlds);
        let mvs_rate = rig
            .iter()
            .find(|c| c.id.is_mvs())
            .map(|c| c.frame_rate_hz)
            .unwrap_or(30.0);
        let robot = sequences.iter().any(|s| s.robot);
        let mut devices = devices.to_vec();
        devices.sort();
        devices.dedup();
        if !robot {
            // A drop has no robot in the scene (the lab records drops with the capture system,
            // the Kinects and the LTC reader): the robot PC and its eye-in-hand cameras are not
            // part of the session.
            devices.retain(|d| *d != DeviceKind::RobotPc);
            rig.retain(|c| !c.mount.is_moving());
            if devices.is_empty() {
                return Err(RecorderError::Config {
                    field: "[devices]".into(),
                    reason: format!(
                        "a {} session has no robot, and every other device is disabled",
                        plan.protocol().as_str()
                    ),
                });
            }
        }
        let mut streams = session_streams(&devices, &rig, mvs_rate, robot);
        // Simulated devices pace themselves on simulated time: they can wait for the writer,
        // so a slow machine makes the session take longer instead of losing data.
        for s in &mut streams {
            s.lossless = true;
        }
        let ltc_start = plan.ltc_start_ns();
        let doc = SessionDocument {
            format: DOCUMENT_FORMAT.to_string(),
            simulated: true,
            ltc_fps: plan.ltc_source_options().frame_rate().to_string(),
            devices,
            writer,
            static_transforms: static_transforms(&rig, ltc_start),
            calibration: calibration(&rig, &worlds[0], &plan.screen_timing()?.params()),
            end_ltc_ns: plan.end_ltc_ns(&worlds),
            rig,
            sequences,
            streams,
            plan,
            external: Vec::new(),
        };
        Ok((doc, worlds))
    }

    /// The document with the lab's own devices `external` added; an error names a device or
    /// topic that collides with another.
    pub fn with_external(mut self, external: Vec<ExternalDevice>) -> Result<Self> {
        let builtin: Vec<&str> = self.streams.iter().map(|s| s.topic.as_str()).collect();
        crate::external::check_devices(&external, &builtin)?;
        self.external = external;
        Ok(self)
    }

    /// The external device named `name`.
    pub fn external_device(&self, name: &str) -> Option<&ExternalDevice> {
        self.external.iter().find(|d| d.name == name)
    }

    /// Every topic the writer records: the built-in streams, then the external devices' topics.
    pub fn record_topics(&self) -> Vec<RecordTopic> {
        let mut out: Vec<RecordTopic> = self.streams.iter().map(RecordTopic::from).collect();
        for d in &self.external {
            for t in &d.topics {
                out.push(RecordTopic::external(&d.name, t));
            }
        }
        out
    }

    /// Whether every stream is [lossless](Stream::lossless) (a simulated session's default:
    /// the devices wait for the writer) or only the classes that never drop (`false`, as real
    /// devices behave: the camera streams drop, counted, when the writer falls behind).
    pub fn lossless(mut self, on: bool) -> Self {
        for s in &mut self.streams {
            s.lossless = on;
        }
        self
    }

    /// Whether every stream of the session is [lossless](Stream::lossless).
    pub fn is_lossless(&self) -> bool {
        self.streams.iter().all(|s| s.lossless)
    }

    /// The size the recording will have, estimated from the stream table: every stream at its
    /// rate over the recorded lab time (the sequences, capped at the end), raw colour and depth
    /// at their full size (LZ4 gains little on sensor noise), JPEG at a sixth of their bound
    /// (what the simulated cameras' frames take), everything else at its bound. Bytes.
    pub fn planned_bytes(&self) -> u64 {
        let recorded_s = self.recorded_s();
        let external: f64 = self
            .external
            .iter()
            .flat_map(|d| &d.topics)
            .map(|t| t.rate_hz * recorded_s * t.max_bytes as f64)
            .sum();
        self.planned_builtin_bytes(recorded_s) + external as u64
    }

    /// The lab time the session records, s.
    fn recorded_s(&self) -> f64 {
        self.sequences
            .iter()
            .map(|s| (s.end_ltc_ns.min(self.end_ltc_ns) - s.start_ltc_ns).max(0) as f64 * 1e-9)
            .sum()
    }

    fn planned_builtin_bytes(&self, recorded_s: f64) -> u64 {
        self.streams
            .iter()
            .map(|s| {
                let per_message = match s.class {
                    StreamClass::Jpeg => s.max_bytes as f64 / 6.0,
                    _ => s.max_bytes as f64,
                };
                s.rate_hz * recorded_s * per_message
            })
            .sum::<f64>() as u64
    }

    /// The data rate device `kind` plans to publish, estimated as [`Self::planned_bytes`]
    /// estimates sizes (JPEG at a sixth of its bound, the rest at its bound), bytes/s.
    pub fn planned_rate_of(&self, kind: DeviceKind) -> f64 {
        self.streams
            .iter()
            .filter(|s| s.device == kind)
            .map(|s| {
                let per_message = match s.class {
                    StreamClass::Jpeg => s.max_bytes as f64 / 6.0,
                    _ => s.max_bytes as f64,
                };
                s.rate_hz * per_message
            })
            .sum()
    }

    /// The document from its JSON `bytes`; `source` (a file, `stdin`, a recording) names it in
    /// errors.
    pub fn from_json(bytes: &[u8], source: &str) -> Result<Self> {
        let doc: SessionDocument =
            serde_json::from_slice(bytes).map_err(|e| RecorderError::Document {
                source_name: source.to_string(),
                reason: e.to_string(),
            })?;
        if doc.format != DOCUMENT_FORMAT {
            return Err(RecorderError::Document {
                source_name: source.to_string(),
                reason: format!(
                    "format {:?}, this flexrec reads {DOCUMENT_FORMAT:?}",
                    doc.format
                ),
            });
        }
        doc.plan.check()?;
        let builtin: Vec<&str> = doc.streams.iter().map(|s| s.topic.as_str()).collect();
        crate::external::check_devices(&doc.external, &builtin).map_err(|e| {
            RecorderError::Document {
                source_name: source.to_string(),
                reason: e.to_string(),
            }
        })?;
        Ok(doc)
    }

    /// Checks that this document is the one its own plan resolves to (the rig, the sequences,
    /// the stream table up to each stream's [lossless](Stream::lossless) flag, the static
    /// transforms and the calibration), so a document from another host claims no camera size,
    /// stream, rate or message size the plan does not give: every size in it is then bounded by
    /// the plan's checked settings. `source` names the document in the error.
    pub fn check_resolves(&self, source: &str) -> Result<()> {
        let (fresh, _worlds) = Self::resolve(&self.plan, &self.devices, self.writer, 0)?;
        // Through JSON as `self` came, so the floats compare as printed.
        let fresh = Self::from_json(&serde_json::to_vec(&fresh).unwrap_or_default(), source)?;
        let streams = |d: &Self| -> Vec<Stream> {
            d.streams
                .iter()
                .cloned()
                .map(|s| Stream {
                    lossless: false,
                    ..s
                })
                .collect()
        };
        let differs = if fresh.rig != self.rig {
            Some("rig")
        } else if fresh.sequences != self.sequences {
            Some("sequences")
        } else if fresh.end_ltc_ns != self.end_ltc_ns {
            Some("end_ltc_ns")
        } else if streams(&fresh) != streams(self) {
            Some("streams")
        } else if fresh.static_transforms != self.static_transforms {
            Some("static_transforms")
        } else if fresh.calibration != self.calibration {
            Some("calibration")
        } else if fresh.ltc_fps != self.ltc_fps || fresh.simulated != self.simulated {
            Some("ltc_fps")
        } else {
            None
        };
        match differs {
            None => Ok(()),
            Some(field) => Err(RecorderError::Document {
                source_name: source.to_string(),
                reason: format!(
                    "its `{field}` is not what its plan resolves to (another flexrec version, or a forged document)"
                ),
            }),
        }
    }

    /// The document as pretty-printed JSON (what `session.json` holds).
    pub fn to_json(&self) -> Vec<u8> {
        // Every field is plain data: serialising cannot fail.
        serde_json::to_vec_pretty(self).unwrap_or_default()
    }

    /// The hash of the whole document (SHA-256 of its compact JSON, first 16 hex digits): equal
    /// for equal documents, different when any setting differs.
    pub fn config_hash(&self) -> String {
        let bytes = serde_json::to_vec(self).unwrap_or_default();
        format!("{:x}", sha2::Sha256::digest(&bytes))[..16].to_string()
    }

    /// The worlds of the sequences, rebuilt from the plan and checked against the document's
    /// timings, so a device built by another flexrec version cannot record a different lab.
    pub fn worlds(&self) -> Result<Vec<World>> {
        let worlds = self.plan.worlds()?;
        let rebuilt = timings(&worlds);
        if rebuilt != self.sequences {
            let k = rebuilt
                .iter()
                .zip(&self.sequences)
                .position(|(a, b)| a != b)
                .unwrap_or(rebuilt.len().min(self.sequences.len()));
            return Err(RecorderError::Document {
                source_name: "the session document".into(),
                reason: format!(
                    "this flexrec builds a different lab from the plan (sequence {k}: {:?}, the document has {:?}); run the same flexrec version on every host",
                    rebuilt.get(k),
                    self.sequences.get(k)
                ),
            });
        }
        Ok(worlds)
    }

    /// The streams device `kind` publishes.
    pub fn streams_of(&self, kind: DeviceKind) -> Vec<Stream> {
        self.streams
            .iter()
            .filter(|s| s.device == kind)
            .cloned()
            .collect()
    }

    /// The rig's cameras run by device `kind`.
    pub fn cameras_of(&self, kind: DeviceKind) -> Vec<Camera> {
        self.rig
            .iter()
            .filter(|c| c.id.device() == kind)
            .cloned()
            .collect()
    }

    /// The session metadata record `flexrec.session`.
    pub fn session_metadata(&self) -> BTreeMap<String, String> {
        let p = &self.plan;
        let mut m = BTreeMap::new();
        m.insert("object".into(), p.object().to_string());
        m.insert("protocol".into(), p.protocol().as_str().into());
        m.insert("sequence".into(), format!("0..{}", p.sequences()));
        m.insert("sequences".into(), p.sequences().to_string());
        m.insert("seed".into(), p.seed().to_string());
        m.insert("config_hash".into(), self.config_hash());
        m.insert(
            "software_version".into(),
            format!("flexrec {}", env!("CARGO_PKG_VERSION")),
        );
        m.insert("ltc_fps".into(), self.ltc_fps.clone());
        m.insert("simulated".into(), self.simulated.to_string());
        // `lossless`: the devices waited for the writer, nothing could be dropped;
        // `realtime`: camera streams were best effort, drops counted in flexrec.stream_status.
        m.insert(
            "bus_policy".into(),
            if self.is_lossless() {
                "lossless"
            } else {
                "realtime"
            }
            .into(),
        );
        m.insert(
            "devices".into(),
            self.devices
                .iter()
                .map(|d| d.as_str())
                .collect::<Vec<_>>()
                .join(","),
        );
        m.insert("document".into(), DOCUMENT_ATTACHMENT.into());
        m
    }

    /// The recording's attachments: the calibration, the object's template mesh and this
    /// document.
    pub fn attachments(&self, worlds: &[World], create_time_ns: u64) -> Vec<Attachment> {
        let log_time_ns = self.plan.ltc_start_ns().max(0) as u64;
        let attach = |name: String, media_type: &str, data: Vec<u8>| Attachment {
            name,
            media_type: media_type.into(),
            log_time_ns,
            create_time_ns,
            data,
        };
        let mut out = vec![attach(
            CALIBRATION_ATTACHMENT.into(),
            "application/json",
            serde_json::to_vec_pretty(&self.calibration).unwrap_or_default(),
        )];
        if let Some(w) = worlds.first() {
            out.push(attach(
                format!("template_{}.obj", self.plan.object()),
                "model/obj",
                template_obj(self.plan.object(), w),
            ));
        }
        out.push(attach(
            DOCUMENT_ATTACHMENT.into(),
            "application/json",
            self.to_json(),
        ));
        out
    }
}

fn timings(worlds: &[World]) -> Vec<SequenceTiming> {
    worlds
        .iter()
        .map(|w| {
            let c = w.clocks();
            SequenceTiming {
                start_ltc_ns: w.session_start_ltc_ns(),
                end_ltc_ns: w.session_end_ltc_ns(),
                kinect_clock: c.kinect_clock,
                robot_clock: c.robot_clock,
                mvs_fps: c.mvs_fps,
                robot: w.robot_sample_count() > 0,
            }
        })
        .collect()
}

/// Static transforms of the rig: fixed cameras in `world`, eye-in-hand cameras in `ee`.
fn static_transforms(rig: &[Camera], stamp_ns: i64) -> TFMessage {
    let mut transforms = Vec::new();
    let identity = Isometry3::identity();
    for cam in rig {
        let parent = if cam.mount.is_moving() {
            EE_FRAME
        } else {
            WORLD_FRAME
        };
        transforms.push(convert::transform(
            stamp_ns,
            parent,
            &cam.id.color_frame(),
            &cam.world_from_color(&identity),
        ));
        if let Some(depth) = cam.world_from_depth(&identity) {
            transforms.push(convert::transform(
                stamp_ns,
                parent,
                &cam.id.depth_frame(),
                &depth,
            ));
        }
    }
    TFMessage { transforms }
}

/// `calibration.json`: every camera's intrinsics, distortion and pose (in `world`, or on the end
/// effector `ee`), the sync screen's corners, and where the object's template rests in the world.
/// `flexrec dataset sim` writes the same for the Kinect clouds it renders without recording.
pub fn calibration(
    rig: &[Camera],
    world: &World,
    screen: &flexrec_schemas::sync_screen::ScreenParams,
) -> serde_json::Value {
    let identity = Isometry3::identity();
    let mut out = serde_json::Map::new();
    for cam in rig {
        let pose = |iso: Isometry3<f64>| {
            let p = convert::pose(&iso);
            serde_json::json!({"translation": [p.position.x, p.position.y, p.position.z],
                               "rotation_xyzw": [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]})
        };
        let color = cam.color_camera_info();
        let mut entry = serde_json::json!({
            "parent_frame": if cam.mount.is_moving() { EE_FRAME } else { WORLD_FRAME },
            "color": {"width": color.width, "height": color.height, "k": color.k, "d": color.d,
                      "distortion_model": color.distortion_model, "pose": pose(cam.world_from_color(&identity))},
            "frame_rate_hz": cam.frame_rate_hz,
        });
        if let (Some(info), Some(iso)) = (cam.depth_camera_info(), cam.world_from_depth(&identity))
        {
            entry["depth"] = serde_json::json!({"width": info.width, "height": info.height, "k": info.k, "d": info.d,
                                                "distortion_model": info.distortion_model, "pose": pose(iso)});
        }
        out.insert(cam.id.as_str().to_string(), entry);
    }
    let corners: Vec<[f64; 3]> = world
        .layout()
        .screen
        .corners_world()
        .iter()
        .map(|c| [c.x, c.y, c.z])
        .collect();
    let rest = convert::pose(&world.layout().object_rest_pose);
    // The template's extent along the object frame's axes (a viewer frames the object with it).
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for v in &world.template().vertices {
        for (k, c) in [v.x, v.y, v.z].into_iter().enumerate() {
            lo[k] = lo[k].min(c);
            hi[k] = hi[k].max(c);
        }
    }
    let size: Vec<f64> = (0..3).map(|k| (hi[k] - lo[k]).max(0.0)).collect();
    serde_json::json!({
        "cameras": out,
        "sync_screen": {"corners_world": corners, "marker_rate_hz": screen.marker_rate_hz,
            "marker_cells": screen.marker_cells, "refresh_hz": screen.refresh_hz,
            "predicted_latency_ms": screen.predicted_latency_ms,
            "display_clock_tolerance_ppm": screen.display_clock_tolerance_ppm},
        // Where the template (`template_<object>.obj`, object frame) rests in the world.
        "object": {"name": world.object().name, "size_m": size, "rest_pose": {
            "translation": [rest.position.x, rest.position.y, rest.position.z],
            "rotation_xyzw": [rest.orientation.x, rest.orientation.y, rest.orientation.z, rest.orientation.w]}},
    })
}

/// The template mesh as Wavefront OBJ, in the object frame.
fn template_obj(object: &str, world: &World) -> Vec<u8> {
    use std::fmt::Write;
    let mesh = world.template();
    let mut obj = format!("# flexrec template mesh of {object}\n");
    for v in &mesh.vertices {
        let _ = writeln!(obj, "v {} {} {}", v.x, v.y, v.z);
    }
    for t in &mesh.triangles {
        let _ = writeln!(obj, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    obj.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use flexrec_sim::Protocol;

    fn doc(plan: &SessionPlan) -> SessionDocument {
        SessionDocument::resolve(
            plan,
            &DeviceKind::ALL,
            ChunkPolicy::default(),
            1_773_480_600_000_000_000,
        )
        .expect("resolves")
        .0
    }

    #[test]
    fn a_drop_document_has_no_robot_pc_and_no_eye_in_hand_cameras() {
        let mut plan = SessionPlan::new("plush_octopus", Protocol::Drop);
        plan.sequences = Some(2);
        let d = doc(&plan);
        assert_eq!(
            d.devices,
            vec![DeviceKind::KinectPc, DeviceKind::LtcReader, DeviceKind::Mvs]
        );
        assert!(d.rig.iter().all(|c| !c.mount.is_moving()), "{:?}", d.rig);
        assert_eq!(d.rig.len(), 4);
        assert!(d.streams.iter().all(|s| s.device != DeviceKind::RobotPc));
        let cameras = d.calibration.as_object().expect("calibration");
        assert!(
            !cameras.keys().any(|k| k.starts_with("d405")),
            "{cameras:?}"
        );
        assert!(d.sequences.iter().all(|s| s.mvs_fps == 60 && !s.robot));
        // Only the robot PC enabled: nothing is left to record, and the error says why.
        let err =
            SessionDocument::resolve(&plan, &[DeviceKind::RobotPc], ChunkPolicy::default(), 0)
                .expect_err("nothing to record");
        assert!(err.to_string().contains("no robot"), "{err}");
        // A poke keeps all four machines.
        let mut poke = plan.clone();
        poke.protocol = Some(Protocol::Poke);
        assert_eq!(doc(&poke).devices.len(), 4);
    }

    #[test]
    fn the_document_round_trips_and_its_hash_follows_every_setting() {
        let mut plan = SessionPlan::new("foam_dice", Protocol::Poke);
        plan.sequences = Some(1);
        let a = doc(&plan);
        let back = SessionDocument::from_json(&a.to_json(), "test").expect("parses");
        assert_eq!(back, a);
        assert_eq!(back.config_hash(), a.config_hash());
        // Re-resolving the attached plan gives the same document.
        assert_eq!(doc(&a.plan), a);
        let mut changed = plan.clone();
        changed.kinect_clock_drift_ppm = Some(100.0);
        assert_ne!(doc(&changed).config_hash(), a.config_hash());
        changed = plan.clone();
        changed.cameras.insert(
            "d405_0".into(),
            crate::plan::CameraSettings {
                width: Some(424),
                ..Default::default()
            },
        );
        assert_ne!(doc(&changed).config_hash(), a.config_hash());
        let other_writer = SessionDocument::resolve(
            &plan,
            &DeviceKind::ALL,
            ChunkPolicy::default().chunk_size(8 << 20),
            1_773_480_600_000_000_000,
        )
        .expect("resolves")
        .0;
        assert_ne!(other_writer.config_hash(), a.config_hash());
        let meta = a.session_metadata();
        assert_eq!(meta["ltc_fps"], "30");
        assert_eq!(meta["simulated"], "true");
        assert_eq!(meta["bus_policy"], "lossless");
        assert_eq!(meta["config_hash"], a.config_hash());
        let realtime = a.clone().lossless(false);
        assert_eq!(realtime.session_metadata()["bus_policy"], "realtime");
        assert!(realtime.streams.iter().any(|s| s.droppable()));
        assert!(a.streams.iter().all(|s| !s.droppable()));
    }

    #[test]
    fn a_foreign_or_broken_document_is_refused_naming_its_source() {
        let e = SessionDocument::from_json(b"{\"format\": 3}", "plan.json")
            .expect_err("refused")
            .to_string();
        assert!(e.contains("plan.json"), "{e}");
        let mut plan = SessionPlan::new("sponge", Protocol::Poke);
        plan.sequences = Some(1);
        let mut d = doc(&plan);
        d.format = "flexrec-session/99".into();
        let e = SessionDocument::from_json(&d.to_json(), "stdin")
            .expect_err("refused")
            .to_string();
        assert!(
            e.contains("stdin") && e.contains("flexrec-session/99"),
            "{e}"
        );
        let mut d = doc(&plan);
        d.sequences[0].start_ltc_ns += 1;
        let e = d.worlds().expect_err("mismatch").to_string();
        assert!(e.contains("same flexrec version"), "{e}");
    }
}
