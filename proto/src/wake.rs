//! The tokio side of an lcrl process: awaiting an iceoryx2 [`Listener`] and the process's
//! [`Termination`].
//!
//! iceoryx2 has no async API, but an ipc listener is backed by a file descriptor that turns
//! readable when a notifier fires, so a task can await it with [`AsyncFd`] instead of
//! parking a thread in `timed_wait`.

use std::os::fd::{AsRawFd, RawFd};
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::FileDescriptorBased as _;
use iceoryx2::service::ipc::Service as Ipc;
use tokio::io::unix::AsyncFd;

use crate::Termination;
use crate::runtime::RuntimeError;

/// Resolves once SIGINT or SIGTERM has arrived (the [`Termination`] flag is set).
///
/// The flag stays the one record of a signal ([`Termination::install`] explains why it is
/// not left to iceoryx2 or to tokio alone); tokio's signal streams, registered after it,
/// chain to that handler and only wake this task at once. The flag is also polled, for a
/// signal that came before the streams existed. Install the termination first.
pub async fn terminated(termination: Termination) {
    use tokio::signal::unix::{SignalKind, signal};
    let mut interrupt = signal(SignalKind::interrupt()).ok();
    let mut terminate = signal(SignalKind::terminate()).ok();
    let mut poll = tokio::time::interval(Duration::from_millis(100));
    while !termination.requested() {
        tokio::select! {
            _ = async { interrupt.as_mut()?.recv().await }, if interrupt.is_some() => {}
            _ = async { terminate.as_mut()?.recv().await }, if terminate.is_some() => {}
            _ = poll.tick() => {}
        }
    }
}

/// The listener's fd, for [`AsyncFd`]; it never changes while the listener lives.
struct ListenerFd(Listener<Ipc>);

impl AsRawFd for ListenerFd {
    fn as_raw_fd(&self) -> RawFd {
        // SAFETY: the fd stays owned by the listener, which outlives every use here.
        unsafe { self.0.file_descriptor().native_handle() }
    }
}

/// A listener that a tokio task awaits. Must be used inside a tokio runtime with IO enabled.
pub struct AsyncListener {
    fd: AsyncFd<ListenerFd>,
}

impl AsyncListener {
    pub fn new(listener: Listener<Ipc>) -> Result<Self, RuntimeError> {
        // SAFETY: the fd is the listener's own, open and unchanged while the listener
        // lives, and the `AsyncFd` owns the listener.
        let fd = unsafe {
            AsyncFd::register_with_interest(ListenerFd(listener), tokio::io::Interest::READABLE)
        }
        .map_err(|e| RuntimeError::Ipc {
            during: "registering a listener with tokio".into(),
            reason: e.to_string(),
        })?;
        Ok(Self { fd })
    }

    /// Wait until at least one event arrived; drains every pending event (an undrained
    /// listener stays readable and the task would spin). Returns how many were drained.
    pub async fn wait(&self) -> Result<usize, RuntimeError> {
        loop {
            let mut guard = self.fd.readable().await.map_err(|e| RuntimeError::Ipc {
                during: "waiting on a listener".into(),
                reason: e.to_string(),
            })?;
            let mut events = 0;
            guard
                .get_inner()
                .0
                .try_wait(|_| events += 1)
                .map_err(|e| RuntimeError::Ipc {
                    during: "draining a listener".into(),
                    reason: format!("{e:?}"),
                })?;
            guard.clear_ready();
            if events > 0 {
                return Ok(events);
            }
        }
    }

    /// [`Self::wait`] with a deadline: `Ok(None)` when nothing arrived in `timeout`.
    pub async fn wait_timeout(&self, timeout: Duration) -> Result<Option<usize>, RuntimeError> {
        match tokio::time::timeout(timeout, self.wait()).await {
            Ok(r) => r.map(Some),
            Err(_) => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RunId;
    use crate::runtime::{listener, notifier, run_node};

    #[test]
    fn a_notification_wakes_the_task_and_silence_times_out() {
        let run = RunId::new(&format!("wk{}", std::process::id())).expect("run id");
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async {
            let node = run_node(&run).expect("node");
            let l = AsyncListener::new(listener(&node, "wake/test").expect("listener"))
                .expect("async listener");
            let n = notifier(&node, "wake/test").expect("notifier");
            // Nothing sent: the wait times out.
            let quiet = l
                .wait_timeout(Duration::from_millis(50))
                .await
                .expect("wait");
            assert_eq!(quiet, None);
            // Three notifications before the wait: one wake drains them all.
            for _ in 0..3 {
                n.notify().expect("notify");
            }
            let woke = l.wait_timeout(Duration::from_secs(5)).await.expect("wait");
            assert!(woke.is_some_and(|k| k >= 1), "woke {woke:?}");
            // Drained: the next wait is quiet again rather than spinning on old events.
            let again = l
                .wait_timeout(Duration::from_millis(50))
                .await
                .expect("wait");
            assert_eq!(again, None);
        });
        let _ = run.release();
    }
}
