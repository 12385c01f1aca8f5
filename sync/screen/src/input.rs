//! The audio input time source: the sync box's LTC on a sound card, captured by a subprocess
//! (ALSA's `arecord` by default) that writes raw 16-bit samples to its standard output; each
//! buffer is stamped with the host time of its first sample and decoded live.
//!
//! A subprocess rather than a linked audio library: the default build then needs no system
//! library's development files (ALSA's `alsa-sys` runs `pkg-config alsa` at build time), and any
//! capture tool of the lab's (`arecord`, `pw-record`, `parec`, a script) can stand in for it.

use std::io::Read as _;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flexrec_sync::clock::LtcTimebase;
use flexrec_sync::ltc::AudioBuffer;

use crate::source::{SourceSnapshot, SourceState, lock, new_clock, publish};
use crate::{Result, ScreenError, host_now_ns};

/// The capture command by default: ALSA's `arecord` (Debian's `alsa-utils`), raw signed 16-bit
/// little-endian samples on standard output. `{device}`, `{rate}` and `{channels}` are
/// replaced by the input's device, sample rate and channel count.
pub const DEFAULT_CAPTURE_COMMAND: &str =
    "arecord -q -D {device} -t raw -f S16_LE -r {rate} -c {channels}";

/// Buffers queued between the capture reader and the decoding thread (about 2 s at 10 ms).
const QUEUE_BUFFERS: usize = 200;

/// How long the capture command may take to deliver its first buffer before the input is
/// reported as not there.
const FIRST_BUFFER_TIMEOUT: Duration = Duration::from_secs(5);

/// Buffers dropped because the queue was full (warned at powers of two).
static DROPPED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// One stamped buffer of the LTC channel.
type Stamped = (i64, Vec<f32>);

/// How an audio input is captured.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaptureSpec {
    /// The input device's name as the capture command takes it (`default`, `hw:1,0`, ...).
    pub device: String,
    /// Channel holding the LTC (0-based).
    pub channel: u16,
    /// Channels the command captures (interleaved); at least `channel + 1`.
    pub channels: u16,
    /// Sample rate, Hz.
    pub rate_hz: u32,
    /// The capture command, run by `sh -c` after its placeholders are replaced
    /// ([`DEFAULT_CAPTURE_COMMAND`]).
    pub command: String,
}

impl CaptureSpec {
    /// The command line run for this input.
    pub fn command_line(&self) -> String {
        self.command
            .replace("{device}", &self.device)
            .replace("{rate}", &self.rate_hz.to_string())
            .replace("{channels}", &self.channels.to_string())
    }
}

/// Kills the capture process when the input thread ends.
struct Capture(Child);

impl Drop for Capture {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts the capture command of `spec` and the thread that decodes what it captures; errors
/// (the command is not there, the device cannot be opened, nothing arrives) come back before
/// the screen opens, naming the device and the command.
pub(crate) fn start(
    spec: &CaptureSpec,
    timebase: LtcTimebase,
    shared: Arc<Mutex<SourceSnapshot>>,
    stop: Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<()>> {
    let name = spec.device.clone();
    let err = |reason: String| ScreenError::Audio {
        device: name.clone(),
        reason,
    };
    if spec.channel >= spec.channels {
        return Err(err(format!(
            "channel {} requested but the input captures {} channel(s)",
            spec.channel, spec.channels
        )));
    }
    if spec.rate_hz < 8000 {
        return Err(err(format!(
            "a sample rate of {} Hz cannot carry LTC (8000 Hz at least)",
            spec.rate_hz
        )));
    }
    let line = spec.command_line();
    let mut child = Command::new("sh")
        .args(["-c", &line])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| err(format!("starting `{line}`: {e}")))?;
    let stdout = child.stdout.take().expect("piped stdout");
    let stderr = child.stderr.take().expect("piped stderr");
    let capture = Capture(child);
    // What the command says on its standard error, kept for the error message and logged.
    let said = Arc::new(Mutex::new(String::new()));
    {
        let said = said.clone();
        std::thread::Builder::new()
            .name("screen-ltc-stderr".into())
            .spawn(move || {
                let mut text = String::new();
                let mut stderr = stderr;
                let _ = stderr.read_to_string(&mut text);
                for l in text.lines().filter(|l| !l.trim().is_empty()) {
                    tracing::warn!("LTC capture: {l}");
                }
                *lock_text(&said) = text;
            })
            .map_err(|source| ScreenError::Thread {
                name: "screen-ltc-stderr",
                source,
            })?;
    }
    let (tx, rx) = std::sync::mpsc::sync_channel::<Stamped>(QUEUE_BUFFERS);
    let (c, n) = (usize::from(spec.channel), usize::from(spec.channels));
    let frames_per_buffer = (spec.rate_hz / 100).max(1) as usize;
    let rate = spec.rate_hz;
    std::thread::Builder::new()
        .name("screen-ltc-capture".into())
        .spawn(move || read_capture(stdout, &tx, c, n, frames_per_buffer, rate))
        .map_err(|source| ScreenError::Thread {
            name: "screen-ltc-capture",
            source,
        })?;
    // The first buffer, or the command's own word on why there is none.
    let first = match rx.recv_timeout(FIRST_BUFFER_TIMEOUT) {
        Ok(b) => b,
        Err(e) => {
            drop(capture);
            // The stderr reader ends once the process is gone.
            std::thread::sleep(Duration::from_millis(100));
            let text = lock_text(&said).trim().to_string();
            let what = match e {
                RecvTimeoutError::Timeout => format!(
                    "no audio from `{line}` within {} s",
                    FIRST_BUFFER_TIMEOUT.as_secs()
                ),
                RecvTimeoutError::Disconnected => {
                    format!(
                        "no such input, or it cannot be opened: `{line}` ended before any audio"
                    )
                }
            };
            let hint = if text.contains("not found") && spec.command == DEFAULT_CAPTURE_COMMAND {
                " (install alsa-utils for arecord, or give --ltc-input-command)"
            } else {
                ""
            };
            return Err(err(if text.is_empty() {
                format!("{what}{hint}")
            } else {
                format!("{what}: {text}{hint}")
            }));
        }
    };
    let mut clock = new_clock(rate, timebase, &name)?;
    let channel = spec.channel;
    let thread = std::thread::Builder::new()
        .name("screen-ltc-input".into())
        .spawn(move || {
            let _capture = capture;
            tracing::info!("LTC input {name}: {rate} Hz, channel {channel}");
            let mut next = Some(first);
            while !stop.load(Ordering::Relaxed) {
                let got = match next.take() {
                    Some(b) => Ok(b),
                    None => rx.recv_timeout(Duration::from_millis(100)),
                };
                match got {
                    Ok((host_ns, samples)) => {
                        let frames = clock.push(host_ns, AudioBuffer::F32(&samples));
                        publish(&shared, &clock, &frames);
                    }
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => {
                        lock(&shared).state =
                            SourceState::Failed(format!("input {name}: the capture ended"));
                        return;
                    }
                }
            }
        })
        .map_err(|source| ScreenError::Thread {
            name: "screen-ltc-input",
            source,
        })?;
    Ok(thread)
}

fn lock_text(m: &Mutex<String>) -> std::sync::MutexGuard<'_, String> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Reads 10 ms buffers of interleaved S16_LE frames from the capture's output, keeps channel
/// `c` of `n`, stamps each with the host time of its first sample (now, less the buffer's
/// length: the read returns once its last sample arrived) and queues it; a full queue drops the
/// buffer (the decoder resyncs). Ends when the capture ends or the decoder is gone.
fn read_capture(
    mut stdout: impl std::io::Read,
    tx: &SyncSender<Stamped>,
    c: usize,
    n: usize,
    frames_per_buffer: usize,
    rate_hz: u32,
) {
    let mut bytes = vec![0u8; frames_per_buffer * n * 2];
    let buffer_ns = (frames_per_buffer as f64 / f64::from(rate_hz) * 1e9) as i64;
    loop {
        if stdout.read_exact(&mut bytes).is_err() {
            return;
        }
        let host_ns = host_now_ns() - buffer_ns;
        let mono: Vec<f32> = bytes
            .chunks_exact(2 * n)
            .map(|frame| f32::from(i16::from_le_bytes([frame[2 * c], frame[2 * c + 1]])) / 32768.0)
            .collect();
        match tx.try_send((host_ns, mono)) {
            Ok(()) => {}
            Err(TrySendError::Disconnected(_)) => return,
            Err(TrySendError::Full(_)) => {
                let k = DROPPED.fetch_add(1, Ordering::Relaxed);
                if k == 0 || (k + 1).is_power_of_two() {
                    tracing::warn!(
                        "LTC input: the decoder is behind, {} buffer(s) dropped",
                        k + 1
                    );
                }
            }
        }
    }
}

/// The receiving end, for tests of the reader.
#[cfg(test)]
fn read_all(bytes: Vec<u8>, c: usize, n: usize, frames: usize) -> Vec<Stamped> {
    let (tx, rx) = std::sync::mpsc::sync_channel::<Stamped>(1000);
    read_capture(std::io::Cursor::new(bytes), &tx, c, n, frames, 48_000);
    drop(tx);
    rx.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reader_keeps_its_channel_of_whole_buffers() {
        // Three channels, 480 frames a buffer, two and a half buffers: channel 1 holds k.
        let frames = 1200;
        let mut bytes = Vec::new();
        for k in 0..frames {
            for ch in 0..3i16 {
                let v: i16 = if ch == 1 { k as i16 } else { -7 };
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let got = read_all(bytes, 1, 3, 480);
        assert_eq!(got.len(), 2, "the half buffer at the end is not delivered");
        for (b, (_, s)) in got.iter().enumerate() {
            assert_eq!(s.len(), 480);
            for (i, v) in s.iter().enumerate() {
                assert_eq!(*v, (b * 480 + i) as f32 / 32768.0);
            }
        }
        assert!(got[0].0 <= got[1].0);
    }

    #[test]
    fn the_command_line_fills_its_placeholders() {
        let spec = CaptureSpec {
            device: "hw:1,0".into(),
            channel: 1,
            channels: 2,
            rate_hz: 44_100,
            command: DEFAULT_CAPTURE_COMMAND.into(),
        };
        assert_eq!(
            spec.command_line(),
            "arecord -q -D hw:1,0 -t raw -f S16_LE -r 44100 -c 2"
        );
    }
}
