//! The hand-over between the actor's supervision (tokio tasks on the main thread) and its
//! step loop (a thread of its own): the newest policy from the learner, and a request to
//! stop. The step loop blocks on it (a condition variable) rather than polling, so a
//! lockstep wait costs nothing while the learner trains.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::remote::PolicyUpdate;

/// Why the step loop should stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// SIGINT or SIGTERM.
    Interrupted,
    /// The supervision failed (e.g. the policy subscription broke); it reports why.
    Failed,
}

/// What a [`Mailbox::wait_for`] ended with.
#[derive(Debug, Clone)]
pub enum Wake {
    Policy(Arc<PolicyUpdate>),
    Stop(Stop),
    TimedOut,
}

#[derive(Default)]
struct Inbox {
    newest: Option<Arc<PolicyUpdate>>,
    /// Whether `newest` has not been taken yet.
    fresh: bool,
    stop: Option<Stop>,
}

/// Latest-value hand-over of policies (older ones are overwritten: an actor only ever wants
/// the newest) plus a stop request, shared by both sides.
#[derive(Default)]
pub struct Mailbox {
    inbox: Mutex<Inbox>,
    bell: Condvar,
}

impl Mailbox {
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    fn inbox(&self) -> MutexGuard<'_, Inbox> {
        // A panic while holding the lock leaves only plain values behind: keep using them.
        self.inbox.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Offer `update` as the newest policy, replacing any not taken yet.
    pub fn post(&self, update: PolicyUpdate) {
        let mut inbox = self.inbox();
        inbox.newest = Some(Arc::new(update));
        inbox.fresh = true;
        drop(inbox);
        self.bell.notify_all();
    }

    /// Ask the step loop to stop (the first reason given is kept).
    pub fn stop(&self, why: Stop) {
        let mut inbox = self.inbox();
        inbox.stop.get_or_insert(why);
        drop(inbox);
        self.bell.notify_all();
    }

    pub fn stopped(&self) -> Option<Stop> {
        self.inbox().stop
    }

    /// Whether the learner's final policy has arrived (taken or not): training is over.
    pub fn has_final(&self) -> bool {
        self.inbox().newest.as_ref().is_some_and(|u| u.is_final())
    }

    /// The newest policy if it has not been taken yet.
    pub fn take(&self) -> Option<Arc<PolicyUpdate>> {
        let mut inbox = self.inbox();
        if !inbox.fresh {
            return None;
        }
        inbox.fresh = false;
        inbox.newest.clone()
    }

    /// Block until a policy not taken yet is accepted by `accept` (a final policy always
    /// is) and take it, or until a stop is requested, or `timeout` (`None`: no limit)
    /// passes. A policy that `accept` refuses stays in the mailbox, untaken.
    pub fn wait_for(
        &self,
        timeout: Option<Duration>,
        accept: impl Fn(&PolicyUpdate) -> bool,
    ) -> Wake {
        let deadline = timeout.map(|t| Instant::now() + t);
        let mut inbox = self.inbox();
        loop {
            if let Some(why) = inbox.stop {
                return Wake::Stop(why);
            }
            if inbox.fresh
                && let Some(update) = &inbox.newest
                && (update.is_final() || accept(update))
            {
                let update = update.clone();
                inbox.fresh = false;
                return Wake::Policy(update);
            }
            inbox = match deadline {
                None => self.bell.wait(inbox).unwrap_or_else(|p| p.into_inner()),
                Some(deadline) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        return Wake::TimedOut;
                    }
                    self.bell
                        .wait_timeout(inbox, left)
                        .unwrap_or_else(|p| p.into_inner())
                        .0
                }
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_proto::runtime::PolicyHeader;

    fn update(version: u64, transitions: u64, final_flag: u32) -> PolicyUpdate {
        PolicyUpdate {
            header: PolicyHeader {
                version,
                transitions,
                final_flag,
                ..Default::default()
            },
            params: vec![version as f32],
        }
    }

    fn version(wake: &Wake) -> Option<u64> {
        match wake {
            Wake::Policy(u) => Some(u.header.version),
            _ => None,
        }
    }

    #[test]
    fn only_the_newest_policy_is_taken_and_only_once() {
        let m = Mailbox::new();
        assert!(m.take().is_none());
        m.post(update(1, 1, 0));
        m.post(update(2, 2, 0));
        assert_eq!(m.take().map(|u| u.header.version), Some(2));
        assert!(m.take().is_none(), "taken already");
    }

    #[test]
    fn a_refused_policy_stays_and_the_wait_times_out() {
        let m = Mailbox::new();
        m.post(update(3, 5, 0));
        let t = Instant::now();
        let wake = m.wait_for(Some(Duration::from_millis(30)), |u| {
            u.header.transitions >= 6
        });
        assert!(matches!(wake, Wake::TimedOut), "{wake:?}");
        assert!(t.elapsed() >= Duration::from_millis(30));
        // Still there for a caller that takes any policy.
        assert_eq!(m.take().map(|u| u.header.version), Some(3));
    }

    #[test]
    fn a_waiting_thread_wakes_for_an_accepted_or_final_policy_and_for_a_stop() {
        let m = Mailbox::new();
        let (tx, rx) = std::sync::mpsc::channel();
        let waiter = {
            let m = m.clone();
            std::thread::spawn(move || {
                let waits: [&dyn Fn(&PolicyUpdate) -> bool; 3] =
                    [&|u| u.header.transitions >= 10, &|_| false, &|_| true];
                for accept in waits {
                    if tx.send(m.wait_for(None, accept)).is_err() {
                        return;
                    }
                }
            })
        };
        let quiet = Duration::from_millis(30);
        m.post(update(9, 9, 0)); // refused: the waiter sleeps on
        assert!(rx.recv_timeout(quiet).is_err(), "woke for a refused policy");
        m.post(update(10, 10, 0));
        let first = rx.recv_timeout(Duration::from_secs(5)).expect("first wake");
        assert_eq!(version(&first), Some(10));
        m.post(update(11, 11, 1)); // final: accepted whatever the condition
        let second = rx
            .recv_timeout(Duration::from_secs(5))
            .expect("second wake");
        assert_eq!(version(&second), Some(11));
        assert!(rx.recv_timeout(quiet).is_err(), "woke with nothing new");
        m.stop(Stop::Interrupted);
        m.stop(Stop::Failed);
        let third = rx.recv_timeout(Duration::from_secs(5)).expect("third wake");
        assert!(matches!(third, Wake::Stop(Stop::Interrupted)), "{third:?}");
        assert_eq!(m.stopped(), Some(Stop::Interrupted));
        waiter.join().expect("waiter");
    }
}
