//! CPU time of the replay's own threads, for `flexrec bench replay`: each thread adds its time
//! when it ends (read by `flexrec_base::cpu`; nothing where the OS does not report it).

use std::sync::Mutex;

static FINISHED: Mutex<Vec<(String, f64)>> = Mutex::new(Vec::new());

/// CPU time the calling thread has used, s.
pub fn current_thread_cpu_s() -> Option<f64> {
    flexrec_base::cpu::thread_cpu_s()
}

/// Records the calling thread's CPU time under its name; called by a thread as it ends.
pub(crate) fn record_current() {
    let Some(cpu_s) = current_thread_cpu_s() else {
        return;
    };
    let name = std::thread::current()
        .name()
        .unwrap_or("unnamed")
        .to_string();
    if let Ok(mut finished) = FINISHED.lock() {
        finished.push((name, cpu_s));
    }
}

/// The threads that ended since the last call, with their CPU time in s.
pub fn take_finished() -> Vec<(String, f64)> {
    FINISHED
        .lock()
        .map(|mut f| std::mem::take(&mut *f))
        .unwrap_or_default()
}
