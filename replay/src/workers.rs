//! A fixed pool of named threads taking jobs from one bounded queue (the cloud builders and the
//! `.rrd` encoders).

use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// Threads of a pool by default: one per core, at most 8.
pub(crate) fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .clamp(1, 8)
}

/// Starts `threads` threads named `<name>-<i>` that run `work` on every job sent to the returned
/// queue (room for `queue` waiting jobs) until the queue is closed or `work` returns `false`.
/// Each thread records its CPU time when it ends ([`crate::thread_cpu`]).
pub(crate) fn spawn<J, F>(
    name: &str,
    threads: usize,
    queue: usize,
    work: F,
) -> std::io::Result<(SyncSender<J>, Vec<JoinHandle<()>>)>
where
    J: Send + 'static,
    F: FnMut(J) -> bool + Clone + Send + 'static,
{
    let (tx, rx) = sync_channel::<J>(queue);
    let rx: Arc<Mutex<Receiver<J>>> = Arc::new(Mutex::new(rx));
    let mut handles = Vec::with_capacity(threads.max(1));
    for i in 0..threads.max(1) {
        let (rx, mut work) = (rx.clone(), work.clone());
        handles.push(
            std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || {
                    loop {
                        let job = match rx.lock() {
                            Ok(rx) => rx.recv(),
                            Err(_) => break,
                        };
                        let Ok(job) = job else { break };
                        if !work(job) {
                            break;
                        }
                    }
                    crate::thread_cpu::record_current();
                })?,
        );
    }
    Ok((tx, handles))
}
