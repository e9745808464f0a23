//! Which registered actors are alive, for the status line, the step budget (a dead
//! actor's grant goes to the others) and `--actor-wait-s`.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::PoisonError;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use crate::admission::Registry;

use super::status::{LearnerStatus, unix_ms};
use super::{DistributedError, DistributedOptions};

/// How often the training loop looks at which actors are alive.
pub(super) const LIVENESS_EVERY: Duration = Duration::from_millis(500);

/// An actor whose process the learner does not know (it registered with a killed
/// predecessor after its last checkpoint) counts as alive this long after its last
/// transition.
pub(super) const HEARD_RECENTLY: Duration = Duration::from_secs(10);

/// Which actors are alive, for the status line and `--actor-wait-s`.
pub(super) struct Liveness {
    pub(super) next_look: Instant,
    /// When the last live actor was seen (the learner's start, before any).
    pub(super) alone_since: Option<(Instant, u64)>,
    pub(super) last_heard: BTreeMap<u64, Instant>,
    /// Registered actor ids whose process was gone at the last look.
    pub(super) gone: BTreeSet<u64>,
}

impl Liveness {
    pub(super) fn new() -> Self {
        Self {
            next_look: Instant::now(),
            alone_since: Some((Instant::now(), unix_ms())),
            last_heard: BTreeMap::new(),
            gone: BTreeSet::new(),
        }
    }

    /// Every [`LIVENESS_EVERY`]: count the live actors into `status`; fails once no actor
    /// has been alive for `options.actor_wait`.
    pub(super) fn look(
        &mut self,
        registry: &Registry,
        status: &LearnerStatus,
        options: &DistributedOptions,
    ) -> Result<(), DistributedError> {
        let now = Instant::now();
        if now < self.next_look {
            return Ok(());
        }
        self.next_look = now + LIVENESS_EVERY;
        let heard = |id| {
            self.last_heard
                .get(&id)
                .is_some_and(|t| now.duration_since(*t) < HEARD_RECENTLY)
        };
        let (alive, gone) = registry.liveness(heard);
        status.actors.store(alive.len() as u64, Ordering::Relaxed);
        let gone_text = gone
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", ");
        *status.gone.lock().unwrap_or_else(PoisonError::into_inner) = gone_text.clone();
        self.gone = gone.into_iter().collect();
        if !alive.is_empty() {
            self.alone_since = None;
            status.alone_since.store(0, Ordering::Relaxed);
            return Ok(());
        }
        let (since, since_ms) = *self.alone_since.get_or_insert((now, unix_ms()));
        if status.alone_since.load(Ordering::Relaxed) == 0 {
            tracing::warn!(
                "run {}: no live actor ({}); waiting for one",
                options.run,
                match gone_text.as_str() {
                    "" => "none registered".to_string(),
                    ids => format!("actor {ids} gone"),
                }
            );
        }
        status.alone_since.store(since_ms + 1, Ordering::Relaxed);
        match options.actor_wait {
            Some(limit) if now.duration_since(since) >= limit => {
                Err(DistributedError::ActorsGone {
                    run: options.run.to_string(),
                    waited: limit,
                    who: match gone_text.as_str() {
                        "" => "no actor ever registered".to_string(),
                        ids => format!("actors gone: {ids} (their processes have exited)"),
                    },
                })
            }
            _ => Ok(()),
        }
    }
}
