//! The session configuration file (`flexrec session --config FILE`). Every key is optional;
//! command-line options override the file. `FILE` is a TOML file like the one below, or a session
//! document (`session.json`, as every recording carries it), or a recording itself (its attached
//! document): those give back the exact session they describe.
//!
//! ```toml
//! [session]                   # the plan's keys (flexrec_recorder::plan::SessionPlan)
//! object = "foam_dice"        # an object of the PokeFlex table
//! protocol = "poke"           # poke | drop
//! sequences = 2
//! seed = 7
//! duration_s = 10.0           # record only the first 10 s of lab time
//! kinect_clock_offset_s = 3.25
//! kinect_clock_drift_ppm = 390.0
//! ltc_start_ns = 1773480600000000000  # LTC instant of the start (default: now)
//! screen_latency_ms = 23.5    # the sync screen's frame-buffer-to-photon delay
//!
//! [screen]                    # the lab monitor showing the sync screen (a clock of its own)
//! refresh_hz = 144            # nominal refresh, Hz (default 240; the marker advances per refresh)
//! clock_ppm = 35.0            # its refresh clock's error (default 0: locked to LTC)
//! phase = 0.25                # first refresh after the start, in periods (default 0)
//! latency_ms = 23.5           # frame buffer to photons (default: screen_latency_ms)
//! predicted_latency_ms = 20   # what the screen program adds to its present times (default 0)
//! jitter_us = 50              # photon-instant jitter per refresh, standard deviation (default 0)
//!
//! [devices]                   # which device processes to start
//! robot_pc = true
//! kinect_pc = true
//! ltc_reader = true
//! mvs = true
//!
//! [writer]                    # chunk compression per stream class: none | lz4 | zstd
//! compression_depth = "lz4"   # depth images (default lz4)
//! compression_raw_image = "none" # raw colour images (default none: LZ4 saves 2% of them)
//! compression_jpeg = "none"   # JPEG images, already compressed (default none: stored as is)
//! compression_other = "zstd"  # robot, timecode, camera info, meshes (default lz4)
//! compression_level = 1       # level of the zstd classes
//! chunk_size_mib = 4
//! # compression = "zstd"      # every class at once; the per-class keys above win
//!
//! [remote]                    # --remote sessions: compression on the link, none | lz4 | zstd
//! compression_depth = "lz4"   # per class as in [writer] (default none: the file is the same)
//! # compression = "lz4"       # every class at once; the per-class keys win
//!
//! [zenoh]                     # the link's mutual TLS (--remote sessions, flexrec host)
//! tls_root_ca = "labca.pem"   # the lab's CA; paths relative to this file
//! tls_cert = "recorder.pem"   # this host's certificate and key
//! tls_key = "recorder.key"
//!
//! [zenoh.certificate_names]   # names a remote host's certificate may carry (default: its own)
//! kinect-pc = ["kinect.lab"]
//!
//! [cameras.d405_0]            # kinect_0 kinect_1 d405_0 d405_1 mvs_0 mvs_1
//! width = 424                 # colour resolution (intrinsics scaled with it)
//! height = 240
//! depth_width = 424           # depth resolution (cameras with depth)
//! depth_height = 240
//! rate_hz = 15                # the native rate divided by a whole number
//! ```
//!
//! Without `[cameras]` the rig is the simulated lab's (PokeFlex: Kinect colour 1280x720 and depth
//! 640x576, D405 848x480, capture system 1280x720; native rates 30 Hz, capture system 60 Hz for
//! drops). A rate is realised by publishing every k-th frame of the native schedule, so it must
//! divide the native rate. Camera keys are checked against the rig when the plan is resolved
//! ([`SessionPlan::rig`]); errors name the key.

use crate::document::{DOCUMENT_ATTACHMENT, SessionDocument};
use crate::plan::SessionPlan;
use crate::streams::DeviceKind;
use crate::writer::ChunkPolicy;
use crate::{RecorderError, Result};
use flexrec_schemas::mcap_io::Compression;
use serde::Deserialize;
use std::path::Path;

/// `[devices]`: which device processes run.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DevicesSection {
    /// Robot PC (robot state, D405 cameras).
    pub robot_pc: bool,
    /// Kinect PC (two Azure Kinects).
    pub kinect_pc: bool,
    /// LTC reader.
    pub ltc_reader: bool,
    /// Capture system (cameras, ground-truth meshes).
    pub mvs: bool,
}

impl Default for DevicesSection {
    fn default() -> Self {
        Self {
            robot_pc: true,
            kinect_pc: true,
            ltc_reader: true,
            mvs: true,
        }
    }
}

impl DevicesSection {
    /// The enabled devices.
    pub fn enabled(&self) -> Vec<DeviceKind> {
        let mut out = Vec::new();
        for (on, kind) in [
            (self.robot_pc, DeviceKind::RobotPc),
            (self.kinect_pc, DeviceKind::KinectPc),
            (self.ltc_reader, DeviceKind::LtcReader),
            (self.mvs, DeviceKind::Mvs),
        ] {
            if on {
                out.push(kind);
            }
        }
        out
    }
}

/// `[writer]`: how the file is written.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WriterSection {
    /// `none`, `lz4` or `zstd` for every stream class.
    pub compression: Option<Compression>,
    /// Depth images.
    pub compression_depth: Option<Compression>,
    /// Raw colour images.
    pub compression_raw_image: Option<Compression>,
    /// JPEG images.
    pub compression_jpeg: Option<Compression>,
    /// Robot state, timecode, camera info, meshes, transforms, stream status.
    pub compression_other: Option<Compression>,
    /// zstd level.
    pub compression_level: Option<u32>,
    /// Chunk size, MiB.
    pub chunk_size_mib: Option<u64>,
    /// Chunk size, bytes (as a session document records it; `chunk_size_mib` wins).
    pub chunk_size_bytes: Option<u64>,
}

impl WriterSection {
    /// The keys that give `policy`.
    pub fn from_policy(policy: &ChunkPolicy) -> Self {
        use crate::streams::StreamClass;
        Self {
            compression: None,
            compression_depth: Some(policy.for_class(StreamClass::Depth)),
            compression_raw_image: Some(policy.for_class(StreamClass::RawImage)),
            compression_jpeg: Some(policy.for_class(StreamClass::Jpeg)),
            compression_other: Some(policy.for_class(StreamClass::Robot)),
            compression_level: Some(policy.level()),
            chunk_size_mib: None,
            chunk_size_bytes: Some(policy.size()),
        }
    }
}

/// `[remote]`: how streams that cross hosts travel (source compression on the device's host,
/// decoded back on the recorder's before writing, so the file is the same).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteSection {
    /// `none`, `lz4` or `zstd` for every stream class.
    pub compression: Option<flexrec_link::LinkCompression>,
    /// Depth images.
    pub compression_depth: Option<flexrec_link::LinkCompression>,
    /// Raw colour images.
    pub compression_raw_image: Option<flexrec_link::LinkCompression>,
    /// JPEG images.
    pub compression_jpeg: Option<flexrec_link::LinkCompression>,
    /// Everything else.
    pub compression_other: Option<flexrec_link::LinkCompression>,
}

impl RemoteSection {
    /// The compression of stream class `class`: its own key, else `compression`, else none.
    pub fn for_class(&self, class: crate::streams::StreamClass) -> flexrec_link::LinkCompression {
        use crate::streams::StreamClass;
        let own = match class {
            StreamClass::Depth => self.compression_depth,
            StreamClass::RawImage => self.compression_raw_image,
            StreamClass::Jpeg => self.compression_jpeg,
            _ => self.compression_other,
        };
        own.or(self.compression).unwrap_or_default()
    }
}

/// `[zenoh]`: the link to other hosts (sessions with `--remote`, `flexrec host`).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// The CA certificate (PEM) both ends' certificates must chain to, for `tls/` endpoints.
    pub tls_root_ca: Option<std::path::PathBuf>,
    /// This host's certificate (PEM).
    pub tls_cert: Option<std::path::PathBuf>,
    /// This host's private key (PEM).
    pub tls_key: Option<std::path::PathBuf>,
    /// The certificate common names each remote host may show, `[zenoh.certificate_names]`
    /// (`kinect-pc = ["kinect-pc.lab"]`): a session admits only the names of the hosts it
    /// runs remotely (`--remote`). A host without an entry shows its own name (`kinect-pc`).
    #[serde(default)]
    pub certificate_names: std::collections::BTreeMap<String, Vec<String>>,
}

impl ZenohSection {
    /// The certificate names admitted for each of `hosts` ([`ZenohSection::certificate_names`]);
    /// an error names an entry for a machine the lab does not have, or an empty name.
    pub fn invited(
        &self,
        hosts: &[DeviceKind],
    ) -> Result<std::collections::BTreeMap<DeviceKind, Vec<String>>> {
        for (key, names) in &self.certificate_names {
            let field = format!("[zenoh.certificate_names] {key}");
            if !DeviceKind::ALL.iter().any(|k| k.as_str() == key) {
                let all: Vec<&str> = DeviceKind::ALL.iter().map(|k| k.as_str()).collect();
                return Err(RecorderError::Config {
                    field,
                    reason: format!("not a machine of the lab (one of {})", all.join(", ")),
                });
            }
            if names.is_empty() || names.iter().any(|n| n.trim().is_empty()) {
                return Err(RecorderError::Config {
                    field,
                    reason: "give at least one certificate name, none empty".into(),
                });
            }
        }
        Ok(hosts
            .iter()
            .map(|h| {
                let names = self
                    .certificate_names
                    .get(h.as_str())
                    .cloned()
                    .unwrap_or_else(|| vec![h.as_str().to_string()]);
                (*h, names)
            })
            .collect())
    }

    /// The TLS files, when all three are given (relative paths from `base`, the configuration
    /// file's directory); an error names the missing or unreadable key.
    pub fn tls(&self, base: &Path) -> Result<Option<flexrec_link::TlsFiles>> {
        let keys = [
            ("tls_root_ca", &self.tls_root_ca),
            ("tls_cert", &self.tls_cert),
            ("tls_key", &self.tls_key),
        ];
        if keys.iter().all(|(_, v)| v.is_none()) {
            return Ok(None);
        }
        let mut paths = Vec::new();
        for (key, value) in keys {
            let Some(path) = value else {
                return Err(RecorderError::Config {
                    field: format!("[zenoh] {key}"),
                    reason: "mutual TLS needs tls_root_ca, tls_cert and tls_key together".into(),
                });
            };
            let path = if path.is_absolute() {
                path.clone()
            } else {
                base.join(path)
            };
            if !path.is_file() {
                return Err(RecorderError::Config {
                    field: format!("[zenoh] {key}"),
                    reason: format!("{} is not a readable file", path.display()),
                });
            }
            paths.push(path);
        }
        let key = paths.pop().expect("three");
        let cert = paths.pop().expect("three");
        let root_ca = paths.pop().expect("three");
        Ok(Some(flexrec_link::TlsFiles { root_ca, cert, key }))
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionConfig {
    /// Per-camera resolution and rate, `[cameras.<name>]`.
    #[serde(default)]
    pub cameras: std::collections::BTreeMap<String, crate::plan::CameraSettings>,
    /// The sync screen's display, `[screen]`.
    #[serde(default)]
    pub screen: crate::plan::ScreenSettings,
    /// What to record: the plan's keys.
    #[serde(default)]
    pub session: SessionPlan,
    /// Which devices run.
    #[serde(default)]
    pub devices: DevicesSection,
    /// How the file is written.
    #[serde(default)]
    pub writer: WriterSection,
    /// The link to other hosts.
    #[serde(default)]
    pub zenoh: ZenohSection,
    /// How streams cross hosts.
    #[serde(default)]
    pub remote: RemoteSection,
    /// A lab's own devices, `[[device]]` with `external = true` ([`crate::external`]).
    #[serde(default)]
    pub device: Vec<crate::external::DeviceEntry>,
    /// The directory of the file this configuration was read from: the commands of external
    /// devices run there.
    #[serde(skip)]
    pub base_dir: Option<std::path::PathBuf>,
}

impl SessionConfig {
    /// Reads and checks `path`: a TOML configuration, a session document (`session.json`, as
    /// `flexrec session` attaches it to every recording), or a recording whose attached document
    /// is taken (`.mcap`). A document gives the plan, the devices and the writer policy it was
    /// recorded with, so the same session is recorded again.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| RecorderError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let name = path.display().to_string();
        if bytes.starts_with(&flexrec_schemas::mcap_io::MCAP_MAGIC) {
            let reader = flexrec_schemas::mcap_io::McapReader::open(path)?;
            let attachment = reader
                .attachment(DOCUMENT_ATTACHMENT)?
                .ok_or_else(|| RecorderError::ConfigFile {
                    path: path.to_path_buf(),
                    reason: format!(
                        "the recording has no {DOCUMENT_ATTACHMENT} attachment (recorded before flexrec attached its session document)"
                    ),
                })?;
            let doc = SessionDocument::from_json(
                &attachment.data,
                &format!("{name} ({DOCUMENT_ATTACHMENT})"),
            )?;
            return Ok(Self::from_document(&doc));
        }
        let text = String::from_utf8(bytes).map_err(|_| RecorderError::ConfigFile {
            path: path.to_path_buf(),
            reason: "not UTF-8 text: expected TOML, a session document (JSON) or an MCAP recording"
                .into(),
        })?;
        if text.trim_start().starts_with('{') {
            let doc = SessionDocument::from_json(text.as_bytes(), &name)?;
            return Ok(Self::from_document(&doc));
        }
        let mut config = Self::parse(&text).map_err(|reason| RecorderError::ConfigFile {
            path: path.to_path_buf(),
            reason,
        })?;
        config.base_dir = Some(
            path.parent()
                .filter(|p| !p.as_os_str().is_empty())
                .map(Path::to_path_buf)
                .unwrap_or_else(|| ".".into()),
        )
        .map(|p| std::fs::canonicalize(&p).unwrap_or(p));
        Ok(config)
    }

    /// The external devices of `[[device]]`, resolved; an error names the entry and field.
    pub fn external_devices(&self) -> Result<Vec<crate::external::ExternalDevice>> {
        self.device
            .iter()
            .enumerate()
            .map(|(i, d)| {
                crate::external::ExternalDevice::from_entry(d, i, self.base_dir.as_deref())
            })
            .collect()
    }

    /// The configuration a session document was resolved from.
    pub fn from_document(doc: &SessionDocument) -> Self {
        let enabled = |k| doc.devices.contains(&k);
        Self {
            cameras: Default::default(),
            screen: Default::default(),
            session: doc.plan.clone(),
            devices: DevicesSection {
                robot_pc: enabled(DeviceKind::RobotPc),
                kinect_pc: enabled(DeviceKind::KinectPc),
                ltc_reader: enabled(DeviceKind::LtcReader),
                mvs: enabled(DeviceKind::Mvs),
            },
            writer: WriterSection::from_policy(&doc.writer),
            zenoh: Default::default(),
            remote: Default::default(),
            device: doc.external.iter().map(|d| d.entry()).collect(),
            base_dir: None,
        }
    }

    /// The plan this configuration describes (`[session]` with `[cameras]` folded in).
    pub fn plan(&self) -> SessionPlan {
        let mut plan = self.session.clone();
        for (name, settings) in &self.cameras {
            plan.cameras.insert(name.clone(), settings.clone());
        }
        plan.screen = self.screen.or(&plan.screen);
        plan
    }

    /// Parses and checks a configuration text.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let config: SessionConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        config
            .session
            .check()
            .map_err(|e| format!("[session] {e}"))?;
        crate::plan::SessionPlan {
            screen: config.screen.clone(),
            ..Default::default()
        }
        .check()
        .map_err(|e| e.to_string())?;
        for (i, d) in config.device.iter().enumerate() {
            crate::external::ExternalDevice::from_entry(d, i, None).map_err(|e| e.to_string())?;
        }
        if config.devices.enabled().is_empty() {
            return Err("[devices]: every device is disabled, nothing would be recorded".into());
        }
        if let Some(level) = config.writer.compression_level
            && !(1..=22).contains(&level)
        {
            return Err(format!(
                "[writer] compression_level = {level}: zstd levels are 1 to 22"
            ));
        }
        if let Some(bytes) = config.writer.chunk_size_bytes
            && !(1024..=1 << 30).contains(&bytes)
        {
            return Err(format!(
                "[writer] chunk_size_bytes = {bytes}: must be 1 KiB to 1 GiB"
            ));
        }
        if let Some(mib) = config.writer.chunk_size_mib
            && !(1..=1024).contains(&mib)
        {
            return Err(format!(
                "[writer] chunk_size_mib = {mib}: must be 1 to 1024"
            ));
        }
        Ok(config)
    }

    /// The chunk policy this configuration asks for.
    pub fn chunk_policy(&self) -> ChunkPolicy {
        let w = &self.writer;
        let mut p = ChunkPolicy::default();
        if let Some(c) = w.compression {
            p = p.all(c);
        }
        if let Some(c) = w.compression_depth {
            p = p.depth(c);
        }
        if let Some(c) = w.compression_raw_image {
            p = p.raw_image(c);
        }
        if let Some(c) = w.compression_jpeg {
            p = p.jpeg(c);
        }
        if let Some(c) = w.compression_other {
            p = p.other(c);
        }
        if let Some(level) = w.compression_level {
            p = p.zstd_level(level);
        }
        if let Some(bytes) = w.chunk_size_bytes {
            p = p.chunk_size(bytes);
        }
        if let Some(mib) = w.chunk_size_mib {
            p = p.chunk_size(mib << 20);
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The annotated example of `docs/configuration.md` is a configuration this code reads, with
    /// the values its comments give.
    #[test]
    fn the_documented_configuration_parses_with_its_values() {
        let page = include_str!("../../docs/configuration.md");
        let start = page.find("```toml\n").expect("a toml block") + "```toml\n".len();
        let end = start + page[start..].find("```").expect("the block's end");
        let c = SessionConfig::parse(&page[start..end]).unwrap();
        let plan = c.plan();
        assert_eq!(plan.object.as_deref(), Some("foam_dice"));
        assert_eq!(plan.sequences, Some(2));
        assert_eq!(plan.screen.refresh_hz, Some(144.0));
        assert_eq!(plan.screen.jitter_us, Some(50.0));
        assert_eq!(plan.cameras["d405_0"].rate_hz, Some(15.0));
        let plan = plan.filled(1_773_480_600_000_000_000).unwrap();
        let worlds = plan.worlds().unwrap();
        let rig = plan
            .rig(&worlds)
            .expect("the documented cameras are the rig's");
        let d405 = rig
            .iter()
            .find(|cam| cam.id.as_str() == "d405_0")
            .expect("d405_0");
        assert_eq!((d405.color.width, d405.frame_rate_hz), (424, 15.0));
        assert_eq!(
            c.chunk_policy()
                .for_class(crate::streams::StreamClass::Robot),
            Compression::Zstd
        );
        assert_eq!(
            c.remote.for_class(crate::streams::StreamClass::Depth),
            flexrec_link::LinkCompression::Lz4
        );
        assert_eq!(
            c.remote.for_class(crate::streams::StreamClass::Jpeg),
            flexrec_link::LinkCompression::None
        );
        assert_eq!(c.zenoh.tls_root_ca.as_deref(), Some(Path::new("labca.pem")));
        let invited = c.zenoh.invited(&[DeviceKind::KinectPc]).unwrap();
        assert!(format!("{invited:?}").contains("kinect.lab"), "{invited:?}");
        let external = c.external_devices().unwrap();
        assert_eq!(external.len(), 1);
        let ft = &external[0];
        assert_eq!(
            (ft.name.as_str(), ft.join_timeout_s, ft.topics[0].rate_hz),
            ("ft-sensor", 30.0, 1000.0)
        );
        assert_eq!(
            (ft.topics[0].queue_depth, ft.topics[0].safe_overflow),
            (512, false)
        );
    }

    /// A session document with external devices gives them back, with their bus settings, and
    /// the same document again.
    #[test]
    fn external_devices_travel_in_the_document_and_back() {
        let c = SessionConfig::parse(
            "[session]\nsequences = 1\nltc_start_ns = 1773480600000000000\n[devices]\nrobot_pc = false\nkinect_pc = false\nmvs = false\n\
             [[device]]\nname = \"cam\"\nexternal = true\ncommand = [\"cam\"]\n[[device.topic]]\ntopic = \"/cam/image\"\ntype = \"sensor_msgs/msg/Image\"\nclass = \"bounded\"\nrate_hz = 30\nmax_bytes = 1000000\n",
        )
        .unwrap();
        let (doc, _) =
            SessionDocument::resolve(&c.plan(), &c.devices.enabled(), c.chunk_policy(), 0).unwrap();
        let doc = doc.with_external(c.external_devices().unwrap()).unwrap();
        let back = SessionDocument::from_json(&doc.to_json(), "test").unwrap();
        assert_eq!(back, doc);
        let topics = back.record_topics();
        let cam = topics.iter().find(|t| t.topic == "/cam/image").unwrap();
        assert_eq!(cam.checked_device.as_deref(), Some("cam"));
        assert!(!cam.lossless);
        assert!(doc.planned_bytes() > 30 * 1_000_000);
        let again = SessionConfig::from_document(&back);
        assert_eq!(again.external_devices().unwrap(), back.external);
        // A document whose topic asks for other bus settings than its declaration is refused.
        let mut forged = doc.clone();
        forged.external[0].topics[0].queue_depth = 4096;
        let e = SessionDocument::from_json(&forged.to_json(), "forged.json").unwrap_err();
        assert!(e.to_string().contains("forged.json"), "{e}");
        // Nor may an external topic take a built-in one.
        let mut taken = c.device.clone();
        taken[0].topics[0].topic = "/ltc/timecode".into();
        let devices: Vec<_> = taken
            .iter()
            .enumerate()
            .map(|(i, d)| crate::external::ExternalDevice::from_entry(d, i, None).unwrap())
            .collect();
        let e = doc.clone().with_external(devices).unwrap_err().to_string();
        assert!(e.contains("/ltc/timecode"), "{e}");
    }

    #[test]
    fn full_file_parses() {
        let c = SessionConfig::parse(
            "[session]\nobject = \"foam_dice\"\nsequences = 2\n[devices]\nmvs = false\n[writer]\ncompression = \"lz4\"\nchunk_size_mib = 8\n",
        )
        .unwrap();
        assert_eq!(c.session.object.as_deref(), Some("foam_dice"));
        assert_eq!(
            c.devices.enabled(),
            vec![
                DeviceKind::RobotPc,
                DeviceKind::KinectPc,
                DeviceKind::LtcReader
            ]
        );
        assert_eq!(c.writer.compression, Some(Compression::Lz4));
    }

    #[test]
    fn per_class_keys_refine_the_file_wide_compression() {
        use crate::streams::StreamClass;
        let c = SessionConfig::parse(
            "[writer]\ncompression = \"zstd\"\ncompression_jpeg = \"none\"\ncompression_depth = \"lz4\"\n",
        )
        .unwrap();
        let p = c.chunk_policy();
        assert_eq!(p.for_class(StreamClass::Jpeg), Compression::None);
        assert_eq!(p.for_class(StreamClass::Depth), Compression::Lz4);
        assert_eq!(p.for_class(StreamClass::RawImage), Compression::Zstd);
        assert_eq!(p.for_class(StreamClass::Robot), Compression::Zstd);
        let d = SessionConfig::default().chunk_policy();
        assert_eq!(d.for_class(StreamClass::Jpeg), Compression::None);
        assert_eq!(d.for_class(StreamClass::Depth), Compression::Lz4);
        let c = SessionConfig::parse("[cameras.d405_0]\nwidth = 424\nrate_hz = 15\n").unwrap();
        assert_eq!(c.cameras["d405_0"].width, Some(424));
    }

    #[test]
    fn the_screen_section_sets_the_display_and_its_errors_name_the_key() {
        let c = SessionConfig::parse(
            "[session]\nltc_start_ns = 1773480600000000000\n[screen]\nrefresh_hz = 144\nclock_ppm = -40.0\nphase = 0.5\npredicted_latency_ms = 12\n",
        )
        .unwrap();
        let plan = c.plan();
        let t = plan.screen_timing().unwrap();
        assert_eq!(
            (t.refresh_hz(), t.clock_ppm(), t.marker_rate_hz()),
            (144.0, -40.0, 144)
        );
        // The first refresh after the start comes half a period after it.
        let start = 1_773_480_600_000_000_000i64;
        let k = t.last_refresh_index(start);
        let period = t.refresh_time_ns(k + 2) - t.refresh_time_ns(k + 1);
        let after = t.refresh_time_ns(k + 1) - start;
        assert!(
            (after - period / 2).abs() <= 1,
            "{after} ns after the start, period {period}"
        );
        assert_eq!(t.params().predicted_latency_ms, 12.0);
        assert_eq!(t.params().display_clock_tolerance_ppm, 100.0);
        // Without [screen]: the locked 240 Hz panel.
        let t = SessionConfig::parse("")
            .unwrap()
            .plan()
            .screen_timing()
            .unwrap();
        assert_eq!(t, flexrec_sim::screen::SyncScreenTiming::default());
        for (text, key) in [
            ("[screen]\nphase = 1.5\n", "phase"),
            ("[screen]\nrefresh_hz = 0\n", "refresh_hz"),
            ("[screen]\nclock_ppm = 5000.0\n", "clock_ppm"),
            ("[screen]\njitter_us = -1.0\n", "jitter_us"),
            ("[screen]\nrefresh = 60\n", "refresh"),
        ] {
            let e = SessionConfig::parse(text).unwrap_err();
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn errors_name_the_key() {
        let e = SessionConfig::parse("[session]\nobjekt = \"x\"\n").unwrap_err();
        assert!(e.contains("objekt"), "{e}");
        let e = SessionConfig::parse("[writer]\ncompression = \"brotli\"\n").unwrap_err();
        assert!(e.contains("brotli") || e.contains("compression"), "{e}");
        let e = SessionConfig::parse(
            "[devices]\nrobot_pc = false\nkinect_pc = false\nltc_reader = false\nmvs = false\n",
        )
        .unwrap_err();
        assert!(e.contains("disabled"), "{e}");
        let e = SessionConfig::parse("[writer]\ncompression_level = 40\n").unwrap_err();
        assert!(e.contains("compression_level"), "{e}");
        let e = SessionConfig::parse("[cameras.kinect_0]\nwidht = 640\n").unwrap_err();
        assert!(e.contains("widht"), "{e}");
        let e = SessionConfig::parse("[writer]\ncompression_jpeg = \"jpeg\"\n").unwrap_err();
        assert!(e.contains("compression_jpeg"), "{e}");
    }
}
