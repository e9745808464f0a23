//! What arrived from the actors, [`TransportStats`]: inserted per actor, each actor's
//! incarnation and last sequence number, gaps, duplicates, restarts and refusals. The
//! distributed learner keeps it, `transport.json` shows it, and every checkpoint carries it,
//! so that a resumed learner tells transitions lost with a killed learner from gaps.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::admission::{Refusal, Registry};

/// What arrived from the actors (`transport.json`; also part of every checkpoint).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransportStats {
    /// Transitions inserted into the replay buffer, per actor id.
    pub received_per_actor: BTreeMap<u64, u64>,
    /// The last sequence number accepted from each actor's current incarnation (inserted
    /// or refused).
    #[serde(default)]
    pub last_sequence: BTreeMap<u64, u64>,
    /// Each actor's current incarnation (the process start its transitions carry). A
    /// checkpoint keeps it, so an actor that outlived a killed learner is the same
    /// incarnation to the resumed one.
    #[serde(default)]
    pub incarnation: BTreeMap<u64, u64>,
    /// Per actor, the incarnation before the current one and its last sequence number:
    /// its transitions still in the learner's buffer when the restarted actor's first one
    /// arrived are checked against it (not gaps or duplicates of the new incarnation).
    #[serde(default)]
    pub previous_incarnation: BTreeMap<u64, (u64, u64)>,
    /// Actors restarted under the same id (a later incarnation appeared): each one resets
    /// that actor's sequence numbers, and is neither a gap nor a duplicate.
    #[serde(default)]
    pub restarts: u64,
    pub inserted: u64,
    /// Sequence numbers skipped (transitions lost between actor and learner).
    pub gaps: u64,
    /// Sequence numbers seen again (transitions delivered twice); not inserted.
    pub duplicates: u64,
    /// Transitions refused (see `refused_by_reason`); not inserted.
    pub refused: u64,
    /// Refused transitions by [`Refusal::name`]: `version`, `layout`, `unregistered`,
    /// `non_finite`, `out_of_bounds`, `too_large`.
    #[serde(default)]
    pub refused_by_reason: BTreeMap<String, u64>,
    /// The actors registered with this run's learner and the key of their tokens (0 in
    /// `transport.json`; kept in `state.bin`).
    #[serde(default)]
    pub registry: Registry,
    /// Transitions that arrived after the run's last step; not inserted.
    pub after_end: u64,
    /// Sequence numbers an actor used while its learner was dead or restarting: sent to a
    /// learner killed after its last checkpoint (received after it, or still in its buffer),
    /// they died with it. The first jump of each actor after a resume.
    #[serde(default)]
    pub lost_at_restart: u64,
    /// The steps of the checkpoints this run was resumed from, in order.
    #[serde(default)]
    pub resumed_from: Vec<u64>,
    pub policies_published: u64,
}

/// What to do with an arriving transition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// New: insert it.
    Insert,
    /// Seen already (its sender's incarnation had a sequence number at least as high).
    Duplicate,
}

impl TransportStats {
    /// Account for a transition from `actor`'s `incarnation` with `sequence`: a later
    /// incarnation than the current one is a restart (its sequence numbers start afresh),
    /// a transition of the one before is checked against that one's own sequence numbers,
    /// and within an incarnation a repeated number is a duplicate and a skipped one a gap.
    /// `first_since_resume`: this is the actor's first transition to a resumed learner, so
    /// a jump is what died with the previous learner (`lost_at_restart`), not a gap.
    pub fn arrival(
        &mut self,
        actor: u64,
        incarnation: u64,
        sequence: u64,
        first_since_resume: bool,
    ) -> Arrival {
        match self.incarnation.get(&actor).copied() {
            None => {
                self.incarnation.insert(actor, incarnation);
            }
            Some(current) if incarnation > current => {
                let last = self.last_sequence.insert(actor, 0).unwrap_or(0);
                self.previous_incarnation.insert(actor, (current, last));
                self.incarnation.insert(actor, incarnation);
                self.restarts += 1;
                tracing::info!(
                    "actor {actor} restarted: incarnation {current:#018x} (last sequence \
                     {last}) replaced by {incarnation:#018x}, whose sequence numbers start afresh"
                );
            }
            Some(current) if incarnation < current => {
                return self.late_arrival(actor, incarnation, sequence);
            }
            Some(_) => {}
        }
        let last = self.last_sequence.get(&actor).copied().unwrap_or(0);
        if sequence <= last {
            self.duplicates += 1;
            tracing::warn!(actor, sequence, last, "duplicate transition");
            return Arrival::Duplicate;
        }
        if sequence > last + 1 {
            let missing = sequence - last - 1;
            if first_since_resume {
                self.lost_at_restart += missing;
                tracing::info!(
                    actor,
                    from = last + 1,
                    to = sequence - 1,
                    "transitions sent to the previous learner after its checkpoint are lost"
                );
            } else {
                self.gaps += missing;
                tracing::warn!(
                    actor,
                    from = last + 1,
                    to = sequence - 1,
                    "transitions missing"
                );
            }
        }
        self.last_sequence.insert(actor, sequence);
        Arrival::Insert
    }

    /// Count a refused transition from `actor` (its claimed id: the refused may lie).
    pub fn refuse(&mut self, actor: u64, reason: Refusal) {
        self.refused += 1;
        let count = self
            .refused_by_reason
            .entry(reason.name().to_string())
            .or_insert(0);
        *count += 1;
        // A flood of refusals is logged sparsely: the counts are in transport.json.
        if *count <= 10 || count.is_power_of_two() {
            tracing::warn!(
                actor,
                reason = reason.name(),
                count = *count,
                "transition refused, not inserted"
            );
        }
    }

    /// What `transport.json` shows: everything but the registration key.
    pub fn public(&self) -> Self {
        let mut shown = self.clone();
        shown.registry.key = 0;
        shown
    }

    /// A transition of an incarnation older than `actor`'s current one, still in the buffer
    /// when the restarted actor's first transition was taken: real, and inserted, unless
    /// the previous incarnation had sent that number already.
    fn late_arrival(&mut self, actor: u64, incarnation: u64, sequence: u64) -> Arrival {
        let Some(&(previous, last)) = self.previous_incarnation.get(&actor) else {
            return Arrival::Insert;
        };
        if previous != incarnation {
            // Older still (two restarts within one buffer's drain): nothing to check against.
            return Arrival::Insert;
        }
        if sequence <= last {
            self.duplicates += 1;
            tracing::warn!(
                actor,
                sequence,
                last,
                "duplicate transition of a previous incarnation"
            );
            return Arrival::Duplicate;
        }
        if sequence > last + 1 {
            self.gaps += sequence - last - 1;
            tracing::warn!(
                actor,
                from = last + 1,
                to = sequence - 1,
                "transitions of a previous incarnation missing"
            );
        }
        self.previous_incarnation
            .insert(actor, (previous, sequence));
        Arrival::Insert
    }
}
