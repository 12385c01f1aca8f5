//! CPU time of the replay's own threads, for `flexrec bench replay`: each thread adds its time
//! when it ends (`/proc/thread-self/stat`, Linux; nothing elsewhere).

use std::sync::Mutex;

static FINISHED: Mutex<Vec<(String, f64)>> = Mutex::new(Vec::new());

/// CPU time (user + system) the calling thread has used, s.
pub fn current_thread_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    // Clock ticks: 100 per second on Linux (USER_HZ).
    Some((utime + stime) / 100.0)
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
