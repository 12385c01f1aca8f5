//! The audio input time source: the sync box's LTC on a sound card (through `cpal`), each
//! buffer stamped with the host time of its first sample and decoded live.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use cpal::traits::{DeviceTrait as _, HostTrait as _, StreamTrait as _};
use flexrec_sync::clock::LtcTimebase;
use flexrec_sync::ltc::AudioBuffer;

use crate::source::{SourceSnapshot, SourceState, lock, new_clock, publish};
use crate::{Result, ScreenError, host_now_ns};

/// Buffers queued between the audio callback and the decoding thread (about 2 s at 10 ms).
const QUEUE_BUFFERS: usize = 200;

/// Buffers dropped because the queue was full (warned at powers of two).
static DROPPED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// One stamped buffer of the LTC channel.
type Stamped = (i64, Vec<f32>);

/// Opens `device` and starts the thread that owns its stream and decodes what it captures;
/// errors (no such device, no usable format) come back before the screen opens.
pub(crate) fn start(
    device: &str,
    channel: u16,
    timebase: LtcTimebase,
    shared: Arc<Mutex<SourceSnapshot>>,
    stop: Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<()>> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
    let name = device.to_string();
    let thread = std::thread::Builder::new()
        .name("screen-ltc-input".into())
        .spawn(move || {
            // The stream lives on this thread (cpal streams need not be `Send`).
            let opened = open(&name, channel);
            let (stream, rate, rx) = match opened {
                Ok(v) => v,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let clock = new_clock(rate, timebase, &name);
            let mut clock = match clock {
                Ok(c) => c,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            if let Err(e) = stream.play() {
                let _ = ready_tx.send(Err(ScreenError::Audio {
                    device: name.clone(),
                    reason: format!("starting the stream: {e}"),
                }));
                return;
            }
            let _ = ready_tx.send(Ok(()));
            tracing::info!("LTC input {name}: {rate} Hz, channel {channel}");
            while !stop.load(Ordering::Relaxed) {
                match rx.recv_timeout(Duration::from_millis(100)) {
                    Ok((host_ns, samples)) => {
                        let frames = clock.push(host_ns, AudioBuffer::F32(&samples));
                        publish(&shared, &clock, &frames);
                    }
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => {
                        lock(&shared).state =
                            SourceState::Failed(format!("input {name}: the stream stopped"));
                        return;
                    }
                }
            }
            drop(stream);
        })
        .map_err(|source| ScreenError::Thread {
            name: "screen-ltc-input",
            source,
        })?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(thread),
        Ok(Err(e)) => {
            let _ = thread.join();
            Err(e)
        }
        Err(_) => Err(ScreenError::Audio {
            device: device.to_string(),
            reason: "the input thread ended while opening the device".into(),
        }),
    }
}

/// The device's stream at its default configuration, delivering channel `channel` stamped.
fn open(name: &str, channel: u16) -> Result<(cpal::Stream, u32, Receiver<Stamped>)> {
    let err = |reason: String| ScreenError::Audio {
        device: name.to_string(),
        reason,
    };
    let host = cpal::default_host();
    let device = if name == "default" {
        host.default_input_device()
            .ok_or_else(|| err("the audio system has no default input".into()))?
    } else {
        let devices = host
            .input_devices()
            .map_err(|e| err(format!("listing the inputs: {e}")))?;
        let mut names = Vec::new();
        let mut found = None;
        for d in devices {
            let n = d.name().unwrap_or_default();
            if n == name {
                found = Some(d);
                break;
            }
            names.push(n);
        }
        found.ok_or_else(|| {
            err(format!(
                "no such input; the inputs are: {}",
                names.join(", ")
            ))
        })?
    };
    let config = device
        .default_input_config()
        .map_err(|e| err(format!("no input configuration: {e}")))?;
    let channels = config.channels();
    if channel >= channels {
        return Err(err(format!(
            "channel {channel} requested but the input has {channels} channel(s)"
        )));
    }
    let rate = config.sample_rate().0;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Stamped>(QUEUE_BUFFERS);
    let stream_config: cpal::StreamConfig = config.clone().into();
    let on_error = {
        let name = name.to_string();
        move |e: cpal::StreamError| tracing::warn!("audio input {name}: {e}")
    };
    let (c, n) = (usize::from(channel), usize::from(channels));
    let stream = match config.sample_format() {
        cpal::SampleFormat::F32 => device.build_input_stream(
            &stream_config,
            move |data: &[f32], info: &cpal::InputCallbackInfo| {
                deliver(&tx, info, data.iter().skip(c).step_by(n).copied().collect())
            },
            on_error,
            None,
        ),
        cpal::SampleFormat::I16 => device.build_input_stream(
            &stream_config,
            move |data: &[i16], info: &cpal::InputCallbackInfo| {
                let mono = data
                    .iter()
                    .skip(c)
                    .step_by(n)
                    .map(|&v| f32::from(v) / 32768.0)
                    .collect();
                deliver(&tx, info, mono)
            },
            on_error,
            None,
        ),
        cpal::SampleFormat::I32 => device.build_input_stream(
            &stream_config,
            move |data: &[i32], info: &cpal::InputCallbackInfo| {
                let mono = data
                    .iter()
                    .skip(c)
                    .step_by(n)
                    .map(|&v| v as f32 / 2_147_483_648.0)
                    .collect();
                deliver(&tx, info, mono)
            },
            on_error,
            None,
        ),
        other => return Err(err(format!("sample format {other} is not read"))),
    }
    .map_err(|e| err(format!("opening the stream: {e}")))?;
    Ok((stream, rate, rx))
}

/// Stamps a buffer with the host time of its first sample (now, less the time since the audio
/// system captured it) and queues it; a full queue drops the buffer (the decoder resyncs).
fn deliver(tx: &SyncSender<Stamped>, info: &cpal::InputCallbackInfo, samples: Vec<f32>) {
    let ts = info.timestamp();
    let since_capture_ns = ts
        .callback
        .duration_since(&ts.capture)
        .map_or(0, |d| d.as_nanos() as i64);
    match tx.try_send((host_now_ns() - since_capture_ns, samples)) {
        Ok(()) | Err(TrySendError::Disconnected(_)) => {}
        Err(TrySendError::Full(_)) => {
            let n = DROPPED.fetch_add(1, Ordering::Relaxed);
            if n.is_power_of_two() || n == 0 {
                tracing::warn!(
                    "LTC input: the decoder is behind, {} buffer(s) dropped",
                    n + 1
                );
            }
        }
    }
}
