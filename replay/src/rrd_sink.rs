//! A rerun sink writing an `.rrd` file, optionally without LZ4 compression.
//!
//! The SDK's own `FileSink` always LZ4-compresses every chunk on its writing thread; for raw
//! camera data that compression costs more CPU than everything else of a replay together, while
//! the images barely shrink. This sink is the same writing thread around the SDK's `Encoder`,
//! with the compression a choice.

use rerun::external::re_log_encoding::{EncodingOptions, rrd::Encoder};
use rerun::log::LogMsg;
use rerun::sink::{LogSink, SinkFlushError};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::Duration;

enum Command {
    Send(LogMsg),
    Flush(SyncSender<Result<(), String>>),
    Finish,
}

/// Writes the log stream to an `.rrd` file on a named thread (`rrd-writer`).
pub struct RrdFileSink {
    tx: Mutex<SyncSender<Command>>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    path: PathBuf,
}

impl std::fmt::Debug for RrdFileSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RrdFileSink")
            .field("path", &self.path)
            .finish()
    }
}

impl RrdFileSink {
    /// Creates `path` and starts the writing thread; `compress` LZ4-compresses every message.
    pub fn create(path: &Path, compress: bool) -> std::io::Result<Self> {
        let options = if compress {
            EncodingOptions::PROTOBUF_COMPRESSED
        } else {
            EncodingOptions::PROTOBUF_UNCOMPRESSED
        };
        let file = File::create(path)?;
        let encoder = Encoder::new_eager(
            rerun::external::re_build_info::CrateVersion::LOCAL,
            options,
            BufWriter::with_capacity(1 << 20, file),
        )
        .map_err(std::io::Error::other)?;
        let (tx, rx) = sync_channel(1024);
        let target = path.display().to_string();
        let thread = std::thread::Builder::new()
            .name("rrd-writer".into())
            .spawn(move || write_loop(encoder, rx, &target))?;
        Ok(Self {
            tx: Mutex::new(tx),
            thread: Mutex::new(Some(thread)),
            path: path.to_path_buf(),
        })
    }

    fn command(&self, c: Command) -> bool {
        match self.tx.lock() {
            Ok(tx) => tx.send(c).is_ok(),
            Err(_) => false,
        }
    }
}

fn write_loop(mut encoder: Encoder<BufWriter<File>>, rx: Receiver<Command>, target: &str) {
    let mut failed: Option<String> = None;
    while let Ok(command) = rx.recv() {
        match command {
            Command::Send(msg) => {
                if failed.is_none()
                    && let Err(e) = encoder.append(&msg)
                {
                    let reason = format!("writing {target}: {e}");
                    tracing::error!("{reason}");
                    failed = Some(reason);
                }
            }
            Command::Flush(done) => {
                let result = match &failed {
                    Some(reason) => Err(reason.clone()),
                    None => encoder
                        .flush_blocking()
                        .map_err(|e| format!("flushing {target}: {e}")),
                };
                let _ = done.send(result);
            }
            Command::Finish => break,
        }
    }
    if failed.is_none()
        && let Err(e) = encoder.finish()
    {
        tracing::error!("finishing {target}: {e}");
    }
}

impl LogSink for RrdFileSink {
    fn send(&self, msg: LogMsg) {
        self.command(Command::Send(msg));
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        let (done_tx, done_rx) = sync_channel(1);
        if !self.command(Command::Flush(done_tx)) {
            return Err(SinkFlushError::failed("the .rrd writing thread stopped"));
        }
        let result = if timeout == Duration::MAX {
            done_rx.recv().map_err(|_| ())
        } else {
            done_rx.recv_timeout(timeout).map_err(|_| ())
        };
        match result {
            Ok(Ok(())) => Ok(()),
            Ok(Err(reason)) => Err(SinkFlushError::failed(reason)),
            Err(()) => Err(SinkFlushError::Timeout),
        }
    }

    fn defers_finalization_to_shutdown(&self) -> bool {
        true
    }
}

impl Drop for RrdFileSink {
    fn drop(&mut self) {
        self.command(Command::Finish);
        if let Ok(mut thread) = self.thread.lock()
            && let Some(handle) = thread.take()
        {
            let _ = handle.join();
        }
    }
}
