//! The session configuration file (`flexrec session --config FILE.toml`). Every key is optional;
//! command-line options override the file.
//!
//! ```toml
//! [session]
//! object = "foam_dice"        # an object of the PokeFlex table
//! protocol = "poke"           # poke | drop
//! sequences = 2
//! seed = 7
//! duration_s = 10.0           # record only the first 10 s of lab time
//! kinect_clock_offset_s = 3.25
//! kinect_clock_drift_ppm = 390.0
//!
//! [devices]                   # which device processes to start
//! robot_pc = true
//! kinect_pc = true
//! ltc_reader = true
//! mvs = true
//!
//! [writer]
//! compression = "lz4"         # none | lz4 | zstd (default lz4 for live capture)
//! compression_level = 1
//! chunk_size_mib = 4
//! ```
//!
//! Camera resolutions and rates are those of the simulated lab's rig (PokeFlex: Kinect colour
//! 1280x720 and depth 640x576, D405 848x480, capture system 1280x720; 30 Hz, capture system
//! 60 Hz for drops) and are not configurable.

use crate::streams::DeviceKind;
use crate::{RecorderError, Result};
use flexrec_schemas::mcap_io::{Compression, WriterOptions};
use serde::Deserialize;
use std::path::Path;

/// `[session]`: what to record.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionSection {
    /// Object name.
    pub object: Option<String>,
    /// `poke` or `drop`.
    pub protocol: Option<String>,
    /// Sequences to record.
    pub sequences: Option<u32>,
    /// Seed.
    pub seed: Option<u64>,
    /// Lab time to record, s.
    pub duration_s: Option<f64>,
    /// Kinect PC clock offset at the start, s.
    pub kinect_clock_offset_s: Option<f64>,
    /// Kinect PC clock drift, ppm.
    pub kinect_clock_drift_ppm: Option<f64>,
}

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
    /// `none`, `lz4` or `zstd`.
    pub compression: Option<Compression>,
    /// zstd level.
    pub compression_level: Option<u32>,
    /// Chunk size, MiB.
    pub chunk_size_mib: Option<u64>,
}

/// The whole configuration file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionConfig {
    /// What to record.
    #[serde(default)]
    pub session: SessionSection,
    /// Which devices run.
    #[serde(default)]
    pub devices: DevicesSection,
    /// How the file is written.
    #[serde(default)]
    pub writer: WriterSection,
}

impl SessionConfig {
    /// Reads and checks `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| RecorderError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text).map_err(|reason| RecorderError::ConfigFile {
            path: path.to_path_buf(),
            reason,
        })
    }

    /// Parses and checks a configuration text.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let config: SessionConfig = toml::from_str(text).map_err(|e| e.to_string())?;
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
        if let Some(mib) = config.writer.chunk_size_mib
            && !(1..=1024).contains(&mib)
        {
            return Err(format!(
                "[writer] chunk_size_mib = {mib}: must be 1 to 1024"
            ));
        }
        Ok(config)
    }

    /// The writer options this configuration asks for.
    pub fn writer_options(&self) -> WriterOptions {
        let mut options = WriterOptions::live_capture();
        if let Some(c) = self.writer.compression {
            options = options.compression(c);
        }
        if let Some(level) = self.writer.compression_level {
            options = options.compression_level(level);
        }
        if let Some(mib) = self.writer.chunk_size_mib {
            options = options.chunk_size(mib << 20);
        }
        options
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let e = SessionConfig::parse("[cameras.kinect_0]\nwidth = 640\n").unwrap_err();
        assert!(e.contains("cameras"), "{e}");
    }
}
