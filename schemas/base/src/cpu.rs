//! CPU time from Linux's `/proc`: of this process (`/proc/self/stat`) and of the calling thread
//! (`/proc/thread-self/schedstat`, ns resolution). Elsewhere, or when `/proc` cannot be read, the
//! readers return `None`, and callers report the figure as unknown, never as 0.

/// CPU time (user + system) this process has used, s (10 ms resolution: USER_HZ ticks).
pub fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    stat_cpu_s(&stat)
}

/// CPU time the calling thread has spent running, ns (the scheduler's own account).
pub fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// CPU time the calling thread has spent running, s.
pub fn thread_cpu_s() -> Option<f64> {
    thread_cpu_ns().map(|ns| ns as f64 * 1e-9)
}

/// CPU time of this process's children that have ended and been waited for, s (`cutime` +
/// `cstime`).
pub fn children_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    stat_children_cpu_s(&stat)
}

/// cutime + cstime of a `/proc/.../stat` line, s.
fn stat_children_cpu_s(stat: &str) -> Option<f64> {
    stat_ticks_s(stat, 13)
}

/// utime + stime of a `/proc/.../stat` line, s.
fn stat_cpu_s(stat: &str) -> Option<f64> {
    stat_ticks_s(stat, 11)
}

/// The sum of the two clock-tick fields at `first` and `first + 1` after the parenthesised
/// command name (which may hold spaces) of a `/proc/.../stat` line, s: utime and stime are
/// fields 14 and 15 of the line (11 and 12 after the name), cutime and cstime 16 and 17.
fn stat_ticks_s(stat: &str, first: usize) -> Option<f64> {
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let a: f64 = fields.get(first)?.parse().ok()?;
    let b: f64 = fields.get(first + 1)?.parse().ok()?;
    // Clock ticks: 100 per second on Linux (USER_HZ).
    Some((a + b) / 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_stat_line_with_spaces_in_the_name() {
        let line = "1234 (flexrec (x) y) S 1 2 3 4 5 6 7 8 9 10 250 50 0 0 20 0 1 0";
        assert_eq!(stat_cpu_s(line), Some(3.0));
        assert_eq!(stat_cpu_s("garbage"), None);
        let line = "1234 (flexrec (x) y) S 1 2 3 4 5 6 7 8 9 10 250 50 70 30 20 0 1 0";
        assert_eq!(stat_children_cpu_s(line), Some(1.0));
        assert_eq!(stat_children_cpu_s("garbage"), None);
    }

    #[test]
    fn thread_time_grows_with_work() {
        let Some(before) = thread_cpu_ns() else {
            return; // no /proc here: nothing to measure
        };
        let mut x = 0u64;
        let start = std::time::Instant::now();
        while start.elapsed() < std::time::Duration::from_millis(30) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        assert!(thread_cpu_ns().expect("readable") > before);
    }
}
