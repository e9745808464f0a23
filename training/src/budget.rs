//! The run's step budget, granted to the actors one by one.
//!
//! Each live actor the learner can place gets a grant: a sequence number its transitions
//! may reach. A grant is counted from the actor's own sequence numbers, so the steps it
//! took after the learner last counted (transitions still on their way) are inside the
//! grant, not on top of it; and a grant is never taken back. The learner keeps
//!
//! ```text
//! inserted + held + Σ_actors (until − taken) ≤ steps
//! ```
//!
//! (`held`: transitions received and not yet inserted; `taken`: an actor's last sequence
//! number the learner has seen), so the actors together never step past the budget. Grants
//! are topped up to a window of `window` outstanding steps per actor, which also keeps an
//! actor from running far ahead of the policy. A transition the learner refuses, or one
//! that is lost, frees its step for a later grant; a dead actor's grant is released.

use std::collections::BTreeMap;

use lcrl_proto::runtime::{MAX_ACTORS, PolicyHeader, StepGrant};

/// An actor the learner may grant steps to: a live registered incarnation and the last
/// sequence number the learner has seen from it; `None` when the learner cannot place it
/// (it sent to a learner this one replaced and has not been heard from since). A new
/// incarnation that has sent nothing yet is at 0. `idle`: nothing heard from it for a
/// while; with a grant it does not use (a machine fault it waits out, a stuck client),
/// its grant goes back when the budget runs out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Candidate {
    pub actor_id: u64,
    pub incarnation: u64,
    pub taken: Option<u64>,
    pub idle: bool,
}

/// The grants of a run, kept across publications.
#[derive(Debug, Clone)]
pub struct StepBudget {
    steps: u64,
    window: u64,
    /// Actor id → (incarnation, until).
    granted: BTreeMap<u64, (u64, u64)>,
    /// Where the next round of grants starts, so that a remainder smaller than the number
    /// of actors goes to each in turn.
    turn: u64,
    /// Whether an actor that is not listed may take a step (see [`StepBudget::grant`]).
    unlisted_step: bool,
}

impl StepBudget {
    /// A budget of `steps` transitions in all, at most `window` outstanding per actor.
    /// `resumed`: the learner replaced a killed one, so actors it cannot place may exist.
    pub fn new(steps: u64, window: u64, resumed: bool) -> Self {
        Self {
            steps,
            window: window.max(1),
            granted: BTreeMap::new(),
            turn: 0,
            unlisted_step: resumed,
        }
    }

    /// Top up the grants of `candidates` and write them into `header`; `inserted` and
    /// `held` are the transitions the learner has inserted and holds (whoever sent them).
    /// Candidates it cannot place, and those past the header's table, get no grant. After a
    /// resume, `unlisted_steps` lets each such actor take one step while the budget has
    /// room, so that the learner hears from it and can place it: the one inexact case, by
    /// at most a step per such actor and header. Otherwise an actor waits for its grant (a
    /// registered actor is listed in the next header), since a step it took on a header
    /// from before its registration would count against no grant.
    pub fn grant(
        &mut self,
        header: &mut PolicyHeader,
        inserted: u64,
        held: u64,
        candidates: &[Candidate],
    ) {
        // Placed candidates, each with its grant so far (never below what it has sent).
        let mut placed: Vec<(Candidate, u64, u64)> = candidates
            .iter()
            .filter_map(|c| c.taken.map(|taken| (*c, taken)))
            .take(MAX_ACTORS)
            .map(|(c, taken)| {
                let until = match self.granted.get(&c.actor_id) {
                    Some(&(incarnation, until)) if incarnation == c.incarnation => until.max(taken),
                    _ => taken,
                };
                (c, taken, until)
            })
            .collect();
        let left = self.steps.saturating_sub(inserted.saturating_add(held));
        let outstanding = |placed: &[(Candidate, u64, u64)]| -> u64 {
            placed.iter().map(|&(_, taken, until)| until - taken).sum()
        };
        // With the budget all granted, an idle actor's unused grant would hold up the end of
        // the run (for ever, for a client that never steps again): it goes back. Of this
        // budget's guarantees this is the one it gives up, should that actor step again
        // before it reads the header that withdraws its grant.
        // Idle with a grant it does not use: stalled. (An idle actor without one is waiting
        // for its grant, and gets it.) Stalled actors get no more until they step again.
        for (c, taken, until) in &mut placed {
            c.idle &= until > taken;
        }
        if outstanding(&placed) >= left {
            for (c, taken, until) in &mut placed {
                if c.idle {
                    *until = *taken;
                }
            }
        }
        let mut pool = left.saturating_sub(outstanding(&placed));
        // Equal shares of what is left, each up to its window, for the actors that step; a
        // remainder goes round in turn.
        let n = placed.len();
        if n > 0 {
            let start = (self.turn % n as u64) as usize;
            self.turn = self.turn.wrapping_add(1);
            loop {
                let wanting = placed
                    .iter()
                    .filter(|&&(c, taken, until)| !c.idle && until - taken < self.window)
                    .count() as u64;
                if pool == 0 || wanting == 0 {
                    break;
                }
                let share = (pool / wanting).max(1);
                for k in 0..n {
                    let (c, taken, until) = &mut placed[(start + k) % n];
                    if c.idle {
                        continue;
                    }
                    let give = (self.window - (*until - *taken).min(self.window))
                        .min(share)
                        .min(pool);
                    *until += give;
                    pool -= give;
                }
            }
        }
        self.granted = placed
            .iter()
            .map(|&(c, _, until)| (c.actor_id, (c.incarnation, until)))
            .collect();
        header.budget = 1;
        header.grant_count = placed.len() as u32;
        for (slot, &(c, _, until)) in header.grants.iter_mut().zip(&placed) {
            *slot = StepGrant {
                actor_id: c.actor_id,
                incarnation: c.incarnation,
                until,
            };
        }
        header.unlisted_steps = u32::from(self.unlisted_step && pool > 0);
    }

    /// Whether a grant may be released at the next [`StepBudget::grant`] with these
    /// candidates (its actor dead, or replaced by a new incarnation): what that actor sent
    /// must then be counted as held first, or its steps would be granted again.
    /// An idle actor's grant may be withdrawn too: the same holds.
    pub fn may_release(&self, candidates: &[Candidate]) -> bool {
        self.granted
            .iter()
            .any(|(&actor_id, &(incarnation, until))| {
                !candidates.iter().any(|c| {
                    c.actor_id == actor_id
                        && c.incarnation == incarnation
                        && c.taken.is_some_and(|taken| !c.idle || until <= taken)
                })
            })
    }

    /// The final header: no more steps for anyone.
    pub fn close(&mut self, header: &mut PolicyHeader) {
        header.budget = 1;
        header.grant_count = 0;
        header.unlisted_steps = 0;
        self.granted.clear();
    }
}

#[cfg(test)]
mod tests {
    use lcrl_proto::runtime::StepLimit;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn placed(actor_id: u64, taken: u64) -> Candidate {
        Candidate {
            actor_id,
            incarnation: 100 + actor_id,
            taken: Some(taken),
            idle: false,
        }
    }

    fn until(header: &PolicyHeader, c: &Candidate) -> u64 {
        match header.step_limit(c.actor_id, c.incarnation) {
            StepLimit::Until(u) => u,
            other => panic!("actor {} has no grant: {other:?}", c.actor_id),
        }
    }

    #[test]
    fn grants_fill_windows_early_and_share_the_rest_near_the_end() {
        let mut budget = StepBudget::new(1000, 128, false);
        let mut header = PolicyHeader::default();
        let actors = [placed(0, 0), placed(1, 0)];
        budget.grant(&mut header, 0, 0, &actors);
        assert_eq!(
            (until(&header, &actors[0]), until(&header, &actors[1])),
            (128, 128)
        );
        assert_eq!(header.step_limit(7, 107), StepLimit::Steps(0));
        // 990 inserted, 3 held, both actors' last transitions seen at 500 and 493: 7 left.
        let actors = [placed(0, 500), placed(1, 493)];
        budget.grant(&mut header, 990, 3, &actors);
        let (a, b) = (until(&header, &actors[0]), until(&header, &actors[1]));
        assert_eq!((a - 500) + (b - 493), 7);
        assert!((a - 500).abs_diff(b - 493) <= 1, "{a} {b}");
    }

    #[test]
    fn a_grant_is_never_taken_back_and_counts_what_is_on_its_way() {
        let mut budget = StepBudget::new(100, 64, false);
        let mut header = PolicyHeader::default();
        budget.grant(&mut header, 0, 0, &[placed(0, 0), placed(1, 0)]);
        // Actor 0 is far ahead: the learner saw 50 of it, actor 1 nothing yet. Actor 1's
        // grant of 50 stays; actor 0 gets nothing beyond its 50 (the budget is spent).
        let actors = [placed(0, 50), placed(1, 0)];
        budget.grant(&mut header, 50, 0, &actors);
        assert_eq!(until(&header, &actors[0]), 50);
        assert_eq!(until(&header, &actors[1]), 50);
    }

    #[test]
    fn a_dead_or_replaced_actors_grant_is_released() {
        let mut budget = StepBudget::new(100, 64, false);
        let mut header = PolicyHeader::default();
        budget.grant(&mut header, 0, 0, &[placed(0, 0), placed(1, 0)]);
        assert!(!budget.may_release(&[placed(0, 5), placed(1, 7)]));
        // Actor 1 died after 10 transitions, all inserted: its 40 unused steps go to actor 0.
        let a = placed(0, 20);
        assert!(budget.may_release(&[a]));
        budget.grant(&mut header, 30, 0, &[a]);
        assert_eq!(until(&header, &a), 20 + 64);
        // Actor 0 restarts: a new incarnation starts from 0 with the old one's grant released.
        let restarted = Candidate {
            incarnation: 999,
            ..placed(0, 0)
        };
        assert!(budget.may_release(&[restarted]));
        budget.grant(&mut header, 40, 0, &[restarted]);
        assert_eq!(until(&header, &restarted), 60);
        assert_eq!(header.step_limit(0, 100), StepLimit::Steps(0));
    }

    #[test]
    fn after_a_resume_an_actor_it_cannot_place_gets_one_step_while_there_is_room() {
        let mut budget = StepBudget::new(10, 64, true);
        let mut header = PolicyHeader::default();
        let unknown = Candidate {
            actor_id: 5,
            incarnation: 7,
            taken: None,
            idle: false,
        };
        budget.grant(&mut header, 0, 0, &[unknown]);
        assert_eq!(header.grant_count, 0);
        assert_eq!(header.step_limit(5, 7), StepLimit::Steps(1));
        budget.grant(&mut header, 10, 0, &[unknown]);
        assert_eq!(header.step_limit(5, 7), StepLimit::Steps(0));
    }

    #[test]
    fn an_idle_actors_grant_goes_back_once_the_budget_is_all_granted() {
        let mut budget = StepBudget::new(200, 64, false);
        let mut header = PolicyHeader::default();
        budget.grant(&mut header, 0, 0, &[placed(0, 0), placed(1, 0)]);
        // Actor 1 sent 3 and went quiet. While the budget has room it keeps its grant.
        let idle = Candidate {
            idle: true,
            ..placed(1, 3)
        };
        budget.grant(&mut header, 20, 0, &[placed(0, 17), idle]);
        assert_eq!(until(&header, &idle), 64);
        // Actor 0 went on to 147; the 61 steps actor 1 holds are more than the 50 left.
        assert!(budget.may_release(&[placed(0, 147), idle]));
        budget.grant(&mut header, 150, 0, &[placed(0, 147), idle]);
        assert_eq!(until(&header, &idle), 3);
        assert_eq!(until(&header, &placed(0, 147)), 197);
        // Idle at its grant (waiting for one, the learner busy): it gets one. (Actor 0 is
        // gone, its grant released.)
        budget.grant(&mut header, 180, 0, &[idle]);
        assert_eq!(until(&header, &idle), 3 + 20);
    }

    /// Actors that obey their grants, taking steps at random speeds, with the learner
    /// inserting at random times, some transitions refused: exactly `steps` are inserted
    /// and no actor is ever left waiting while the run wants more.
    #[test]
    fn simulated_actors_never_step_past_the_budget() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for trial in 0..200 {
            let steps = rng.random_range(1..400u64);
            let n = rng.random_range(1..6usize);
            let window = rng.random_range(1..40u64);
            let mut budget = StepBudget::new(steps, window, false);
            let mut header = PolicyHeader::default();
            // Per actor: sent (its last sequence number) and what the learner has seen.
            let mut sent = vec![0u64; n];
            let mut seen = vec![0u64; n];
            let (mut inserted, mut refused) = (0u64, 0u64);
            let mut queue: Vec<(usize, u64)> = Vec::new();
            let candidates = |seen: &[u64]| -> Vec<Candidate> {
                (0..n).map(|k| placed(k as u64, seen[k])).collect()
            };
            budget.grant(&mut header, 0, 0, &candidates(&seen));
            let mut rounds = 0;
            while inserted < steps {
                rounds += 1;
                assert!(
                    rounds < 100_000,
                    "trial {trial}: the run stalled at {inserted}"
                );
                for (k, sent) in sent.iter_mut().enumerate() {
                    let limit = header.step_limit(k as u64, 100 + k as u64);
                    for _ in 0..rng.random_range(0..4) {
                        let more = match limit {
                            StepLimit::Until(u) => *sent < u,
                            StepLimit::Steps(_) | StepLimit::Unlimited => false,
                        };
                        if more {
                            *sent += 1;
                            queue.push((k, *sent));
                        }
                    }
                }
                // The learner takes some of the queue (in order per actor), refusing a few.
                let take = rng.random_range(0..=queue.len());
                for (k, sequence) in queue.drain(..take) {
                    seen[k] = sequence;
                    if rng.random_bool(0.05) {
                        refused += 1;
                    } else {
                        inserted += 1;
                    }
                }
                assert!(inserted <= steps, "trial {trial}: {inserted} of {steps}");
                budget.grant(
                    &mut header,
                    inserted,
                    queue.len() as u64,
                    &candidates(&seen),
                );
            }
            let taken: u64 = sent.iter().sum();
            assert_eq!(inserted, steps, "trial {trial}");
            assert_eq!(
                taken,
                steps + refused,
                "trial {trial}: steps past the budget"
            );
        }
    }
}
