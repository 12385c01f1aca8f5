//! Real-time scheduling for the threads on a bus hot path (the writer's receive loop, `play`'s
//! sender): `SCHED_FIFO` at the lowest real-time level where the OS allows it, so a busy machine
//! does not delay their wake-up. Such threads sleep between samples; heavy work stays on
//! normal-priority threads ([`leave_realtime`] for threads spawned from one, which inherit it).

use thread_priority::{
    NormalThreadSchedulePolicy, RealtimeThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy,
    get_current_thread_priority, set_thread_priority_and_policy, thread_native_id,
    thread_schedule_policy,
};

/// The calling thread runs `SCHED_FIFO` while this lives; its previous policy comes back on drop.
#[derive(Debug)]
pub struct RealtimeGuard {
    previous: Option<(ThreadSchedulePolicy, ThreadPriority)>,
}

impl RealtimeGuard {
    /// Puts the calling thread on `SCHED_FIFO`; without the permission it logs a warning naming
    /// `role` (e.g. `writer`) and leaves the thread as it is.
    pub fn enter(role: &str) -> Self {
        let previous = match (thread_schedule_policy(), get_current_thread_priority()) {
            (Ok(policy), Ok(priority)) => Some((policy, priority)),
            _ => None,
        };
        let fifo = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
        match set_thread_priority_and_policy(thread_native_id(), ThreadPriority::Min, fifo) {
            Ok(()) => {
                tracing::debug!("{role}: running on a SCHED_FIFO thread");
                Self { previous }
            }
            Err(e) => {
                tracing::warn!(
                    "{role}: cannot run at real-time priority ({e:?}); timing will suffer on a busy machine"
                );
                Self { previous: None }
            }
        }
    }
}

impl Drop for RealtimeGuard {
    fn drop(&mut self) {
        if let Some((policy, priority)) = self.previous.take()
            && let Err(e) = set_thread_priority_and_policy(thread_native_id(), priority, policy)
        {
            tracing::warn!("cannot restore the thread's scheduling policy: {e:?}");
        }
    }
}

/// Puts the calling thread back on the normal time-sharing policy if it runs real-time (for a
/// thread spawned from a real-time one).
pub fn leave_realtime() {
    if matches!(
        thread_schedule_policy(),
        Ok(ThreadSchedulePolicy::Realtime(_))
    ) {
        let other = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other);
        if let Err(e) = set_thread_priority_and_policy(
            thread_native_id(),
            ThreadPriority::Crossplatform(0u8.try_into().unwrap_or_default()),
            other,
        ) {
            tracing::warn!("cannot lower the thread's priority: {e:?}");
        }
    }
}
