//! Driver for the libltc reference harness (`sync/libltc-harness/ltc_harness.c`), used by the
//! interoperability tests and by `flexrec bench ltc`. It compiles the harness with the system C
//! compiler against the system libltc (`cc ... -lltc -lm`) and exchanges raw float32 audio and
//! JSON lines with it. Nothing in the recording path depends on it.
//!
//! ## Position conventions
//!
//! flexrec puts sample `n` at time `n` and reports the interpolated transition time. libltc
//! thinks of sample `n` as covering `[n, n+1)`: its encoder starts a new level at sample
//! `round(x)` for an ideal transition at `x` (with a filter symmetric about the run, so the
//! mid-level crossing is at `round(x) - 0.5`), and its decoder reports `off_start` as an integer
//! sample index. Hence:
//! * truth for libltc's encoder output: frame `k` starts at `k * samples_per_frame - 0.5`;
//! * libltc's decoded position in flexrec's convention is `off_start - 0.5`
//!   ([`LibltcFrame::start_sample`]).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Deserialize;

use crate::error::{Result, SyncError};
use crate::timecode::{FrameRate, Timecode};

/// The harness source, embedded so the binary can build it anywhere.
pub const HARNESS_SOURCE: &str = include_str!("../../libltc-harness/ltc_harness.c");

/// A built harness executable.
#[derive(Debug, Clone)]
pub struct LibltcHarness {
    exe: PathBuf,
    dir: PathBuf,
}

/// One frame as libltc decoded it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub struct LibltcFrame {
    /// Hours.
    pub hours: u8,
    /// Minutes.
    pub minutes: u8,
    /// Seconds.
    pub seconds: u8,
    /// Frames.
    pub frames: u8,
    /// Drop-frame flag (0/1).
    pub drop_frame: u8,
    /// Colour-frame flag (0/1).
    pub color_frame: u8,
    /// User bits as `ltc_frame_get_user_bits` packs them.
    pub user_bits: u32,
    /// Raw bit 27.
    pub bit27: u8,
    /// Raw bit 43.
    pub bit43: u8,
    /// Raw bit 58.
    pub bit58: u8,
    /// Raw bit 59.
    pub bit59: u8,
    /// libltc's `off_start`.
    pub off_start: i64,
    /// libltc's `off_end`.
    pub off_end: i64,
    /// Non-zero for reverse play (libltc stores the frame length in samples there).
    pub reverse: i64,
}

impl LibltcFrame {
    /// `off_start` in flexrec's convention (see the module docs).
    pub fn start_sample(&self) -> f64 {
        self.off_start as f64 - 0.5
    }
    /// The timecode at `rate`, when valid.
    pub fn timecode(&self, rate: FrameRate) -> Option<Timecode> {
        Timecode::new(self.hours, self.minutes, self.seconds, self.frames, rate).ok()
    }
}

/// Result of a libltc decode run.
#[derive(Debug, Clone, PartialEq)]
pub struct LibltcDecode {
    /// Frames in output order.
    pub frames: Vec<LibltcFrame>,
    /// Wall time libltc spent in `ltc_decoder_write_float`, seconds.
    pub decode_seconds: f64,
}

#[derive(Deserialize)]
struct Done {
    decode_seconds: f64,
}

/// A file name in the harness directory unique to this process and call (calls may run on
/// several threads at once).
fn scratch_name(kind: &str, rate: FrameRate, sample_rate: u32) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(
        "libltc-{kind}-{}-{sample_rate}-{}-{n}.f32",
        fps_arg(rate),
        std::process::id()
    )
}

fn fps_arg(rate: FrameRate) -> &'static str {
    match rate {
        FrameRate::Fps24 => "24",
        FrameRate::Fps25 => "25",
        FrameRate::Fps2997Df => "29.97",
        FrameRate::Fps30 => "30",
    }
}

fn run(cmd: &mut Command) -> Result<String> {
    let line = format!("{cmd:?}");
    let out = cmd.output().map_err(|source| SyncError::Io {
        what: format!("running {line}"),
        source,
    })?;
    if !out.status.success() {
        return Err(SyncError::Harness(format!(
            "{line} failed with {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn write_f32(path: &Path, samples: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = samples.iter().flat_map(|s| s.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|source| SyncError::Io {
        what: format!("writing {}", path.display()),
        source,
    })
}

fn read_f32(path: &Path) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).map_err(|source| SyncError::Io {
        what: format!("reading {}", path.display()),
        source,
    })?;
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

impl LibltcHarness {
    /// Write the harness source into `dir` and compile it with `cc` (or `$CC`) against libltc.
    pub fn build(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|source| SyncError::Io {
            what: format!("creating {}", dir.display()),
            source,
        })?;
        let src = dir.join("ltc_harness.c");
        std::fs::write(&src, HARNESS_SOURCE).map_err(|source| SyncError::Io {
            what: format!("writing {}", src.display()),
            source,
        })?;
        let exe = dir.join("ltc_harness");
        let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
        run(Command::new(cc)
            .arg("-O2")
            .arg("-o")
            .arg(&exe)
            .arg(&src)
            .arg("-lltc")
            .arg("-lm"))?;
        Ok(Self {
            exe,
            dir: dir.to_path_buf(),
        })
    }

    /// Encode `frames` frames from `start` with libltc's encoder; returns the audio.
    /// `filter_us` sets the encoder's rise time (libltc's default when `None`).
    pub fn encode(
        &self,
        sample_rate: u32,
        start: Timecode,
        frames: u64,
        user_bits: u32,
        filter_us: Option<f64>,
    ) -> Result<Vec<f32>> {
        let out = self.dir.join(scratch_name("enc", start.rate, sample_rate));
        let mut cmd = Command::new(&self.exe);
        cmd.arg("encode")
            .args(["--rate", &sample_rate.to_string()])
            .args(["--fps", fps_arg(start.rate)])
            .args([
                "--start",
                &crate::timecode::format_label(
                    start.hours,
                    start.minutes,
                    start.seconds,
                    start.frames,
                    ':',
                ),
            ])
            .args(["--frames", &frames.to_string()])
            .args(["--user-bits", &user_bits.to_string()]);
        if let Some(f) = filter_us {
            cmd.args(["--filter", &f.to_string()]);
        }
        cmd.arg(&out);
        run(&mut cmd)?;
        let audio = read_f32(&out);
        let _ = std::fs::remove_file(&out);
        audio
    }

    /// Decode `samples` with libltc's decoder, fed in chunks of `chunk` samples.
    pub fn decode(
        &self,
        sample_rate: u32,
        rate: FrameRate,
        samples: &[f32],
        chunk: usize,
    ) -> Result<LibltcDecode> {
        let input = self.dir.join(scratch_name("dec", rate, sample_rate));
        write_f32(&input, samples)?;
        let stdout = run(Command::new(&self.exe)
            .arg("decode")
            .args(["--rate", &sample_rate.to_string()])
            .args(["--fps", fps_arg(rate)])
            .args(["--chunk", &chunk.to_string()])
            .arg(&input));
        let _ = std::fs::remove_file(&input);
        let stdout = stdout?;
        let mut frames = Vec::new();
        let mut decode_seconds = f64::NAN;
        for line in stdout.lines() {
            if line.contains("\"done\"") {
                let d: Done = serde_json::from_str(line)
                    .map_err(|e| SyncError::Harness(format!("bad summary line {line:?}: {e}")))?;
                decode_seconds = d.decode_seconds;
            } else {
                frames
                    .push(serde_json::from_str(line).map_err(|e| {
                        SyncError::Harness(format!("bad frame line {line:?}: {e}"))
                    })?);
            }
        }
        Ok(LibltcDecode {
            frames,
            decode_seconds,
        })
    }
}
