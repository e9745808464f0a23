//! The learner's intake of transitions from its actors.
//!
//! iceoryx2's `receive` serves the first publisher that has data. When the learner is the
//! slow side (the normal case, one update per inserted transition), the actor whose
//! connection comes first refills its queue as fast as the learner empties it, and the
//! others starve: a two-actor run was seen inserting 60 of 12,000 transitions from one of
//! them. So the learner takes everything waiting whenever its intake runs dry, and the
//! intake hands it out round-robin over the actors: each gets an equal share of the
//! inserts. One actor's transitions keep their order (sequence numbers, lockstep).

use std::collections::{BTreeMap, VecDeque};

use lcrl_proto::runtime::TransitionMsg;

/// Transitions received but not yet inserted, one queue per actor id.
#[derive(Debug, Default)]
pub struct Intake {
    queues: BTreeMap<u64, VecDeque<TransitionMsg>>,
    /// The actor id to serve next (or the next one above it that has a transition).
    next: u64,
    len: usize,
}

impl Intake {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, msg: TransitionMsg) {
        self.queues.entry(msg.actor_id).or_default().push_back(msg);
        self.len += 1;
    }

    /// The oldest transition of the next actor in turn.
    pub fn pop(&mut self) -> Option<TransitionMsg> {
        let actor = self
            .queues
            .range(self.next..)
            .next()
            .or_else(|| self.queues.iter().next())
            .map(|(&id, _)| id)?;
        let queue = self.queues.get_mut(&actor)?;
        let msg = queue.pop_front()?;
        if queue.is_empty() {
            self.queues.remove(&actor);
        }
        self.next = actor.wrapping_add(1);
        self.len -= 1;
        Some(msg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(actor_id: u64, sequence: u64) -> TransitionMsg {
        let mut m = TransitionMsg::zeroed();
        m.actor_id = actor_id;
        m.sequence = sequence;
        m
    }

    #[test]
    fn actors_take_turns_and_each_keeps_its_order() {
        let mut intake = Intake::new();
        // Arrival as iceoryx2 serves it: everything of actor 0 first, then actor 5, then 2.
        for s in 1..=4 {
            intake.push(msg(0, s));
        }
        for s in 1..=2 {
            intake.push(msg(5, s));
        }
        intake.push(msg(2, 1));
        assert_eq!(intake.len(), 7);
        let order: Vec<(u64, u64)> = std::iter::from_fn(|| intake.pop())
            .map(|m| (m.actor_id, m.sequence))
            .collect();
        assert_eq!(
            order,
            vec![(0, 1), (2, 1), (5, 1), (0, 2), (5, 2), (0, 3), (0, 4)]
        );
        assert!(intake.is_empty());
        assert!(intake.pop().is_none());
    }

    #[test]
    fn the_turn_carries_over_refills() {
        let mut intake = Intake::new();
        intake.push(msg(0, 1));
        intake.push(msg(1, 1));
        assert_eq!(intake.pop().map(|m| m.actor_id), Some(0));
        // Actor 0 refills before actor 1 was served: actor 1 still goes first.
        intake.push(msg(0, 2));
        assert_eq!(intake.pop().map(|m| m.actor_id), Some(1));
        assert_eq!(intake.pop().map(|m| (m.actor_id, m.sequence)), Some((0, 2)));
        // The largest id wraps around to the smallest.
        intake.push(msg(u64::MAX, 1));
        intake.push(msg(3, 1));
        assert_eq!(intake.pop().map(|m| m.actor_id), Some(3));
        assert_eq!(intake.pop().map(|m| m.actor_id), Some(u64::MAX));
        intake.push(msg(7, 1));
        assert_eq!(intake.pop().map(|m| m.actor_id), Some(7));
    }

    #[test]
    fn shares_stay_equal_when_one_actor_always_arrives_first() {
        // Each drain finds actor 0's queue full (as many as the buffer holds) and actor 1's
        // with a few: over many drains both get inserted alike while both have data.
        let mut intake = Intake::new();
        let (mut seq0, mut seq1) = (0, 0);
        let mut inserted = [0u64; 2];
        for _ in 0..100 {
            while intake.len() < 8 {
                seq0 += 1;
                intake.push(msg(0, seq0));
            }
            seq1 += 1;
            intake.push(msg(1, seq1));
            for _ in 0..2 {
                let m = intake.pop().expect("a transition");
                inserted[m.actor_id as usize] += 1;
            }
        }
        assert_eq!(inserted, [100, 100]);
    }
}
