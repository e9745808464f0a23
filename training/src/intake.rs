//! The learner's intake of transitions from its actors.
//!
//! iceoryx2's `receive` serves the first publisher that has data. When the learner is the
//! slow side (the normal case, one update per inserted transition), the actor whose
//! connection comes first refills its queue as fast as the learner empties it, and the
//! others starve: a two-actor run was seen inserting 60 of 12,000 transitions from one of
//! them. So the learner takes everything waiting whenever its intake runs dry, and the
//! intake hands it out round-robin over the actors: each gets an equal share of the
//! inserts. One actor's transitions keep their order (sequence numbers, lockstep).
//!
//! An actor's queue stays when it runs empty: it refills on the next drain, and keeping
//! it keeps its memory (some hundred kB at the learner's buffer of 3 kB transitions)
//! instead of freeing and growing it again every drain.

use std::collections::{BTreeMap, VecDeque};

use lcrl_proto::runtime::{MAX_ACTORS, TransitionMsg};

/// Transitions received but not yet inserted, one queue per actor id (empty ones kept).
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
        if !self.queues.contains_key(&msg.actor_id) && self.queues.len() >= 2 * MAX_ACTORS {
            // Actor ids come and go (restarts under new ids): forget the idle ones' queues
            // rather than keep one per id ever seen. Rare, so their memory may go.
            self.queues.retain(|_, queue| !queue.is_empty());
        }
        self.queues.entry(msg.actor_id).or_default().push_back(msg);
        self.len += 1;
    }

    /// The oldest transition of the next actor in turn: the first with one from `next` up,
    /// else from the smallest id up.
    pub fn pop(&mut self) -> Option<TransitionMsg> {
        if self.len == 0 {
            return None;
        }
        let waiting =
            |(&id, queue): (&u64, &VecDeque<TransitionMsg>)| (!queue.is_empty()).then_some(id);
        let actor = self
            .queues
            .range(self.next..)
            .find_map(waiting)
            .or_else(|| self.queues.iter().find_map(waiting))?;
        let msg = self.queues.get_mut(&actor)?.pop_front()?;
        self.next = actor.wrapping_add(1);
        self.len -= 1;
        Some(msg)
    }

    /// Transitions the queue of `actor` has room for without growing (0 without a queue).
    #[cfg(test)]
    fn capacity(&self, actor: u64) -> usize {
        self.queues.get(&actor).map_or(0, VecDeque::capacity)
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

    #[test]
    fn an_emptied_queue_keeps_its_turn_and_its_memory() {
        let mut intake = Intake::new();
        for s in 1..=3 {
            intake.push(msg(1, s));
        }
        intake.push(msg(4, 1));
        intake.push(msg(9, 1));
        // One round: 1, 4, 9; then actor 4 and 9 are empty and actor 1 is next.
        let take = |intake: &mut Intake, n: usize| -> Vec<(u64, u64)> {
            (0..n)
                .filter_map(|_| intake.pop())
                .map(|m| (m.actor_id, m.sequence))
                .collect()
        };
        assert_eq!(take(&mut intake, 3), vec![(1, 1), (4, 1), (9, 1)]);
        assert!(intake.capacity(4) > 0, "actor 4's emptied queue is kept");
        // Actor 4 refills while actor 1 is in turn: 1 goes first, then 4, and the empty
        // queue of 9 neither stalls the turn nor takes one.
        intake.push(msg(4, 2));
        intake.push(msg(4, 3));
        let grown = intake.capacity(4);
        assert_eq!(take(&mut intake, 2), vec![(1, 2), (4, 2)]);
        // Past the largest id with data (9 is empty) the turn wraps around to 1.
        assert_eq!(take(&mut intake, 2), vec![(1, 3), (4, 3)]);
        assert!(intake.is_empty() && intake.pop().is_none());
        // Refilled after running dry, the turn goes on from where it was: 9 (after 4),
        // then 1, then 4; the queue of 4 was not made again.
        intake.push(msg(1, 4));
        intake.push(msg(4, 4));
        intake.push(msg(9, 2));
        assert_eq!(take(&mut intake, 4), vec![(9, 2), (1, 4), (4, 4)]);
        assert_eq!(intake.capacity(4), grown);
        assert_eq!(intake.len(), 0);
    }

    #[test]
    fn idle_queues_are_forgotten_once_many_ids_were_seen() {
        let mut intake = Intake::new();
        for id in 0..2 * MAX_ACTORS as u64 {
            intake.push(msg(id, 1));
            assert!(intake.pop().is_some());
        }
        intake.push(msg(0, 2));
        assert_eq!(intake.queues.len(), 2 * MAX_ACTORS);
        // A new id beyond the bound: the empty queues go, actor 0's waiting one stays.
        intake.push(msg(1000, 1));
        assert_eq!(intake.queues.len(), 2);
        let order: Vec<u64> = std::iter::from_fn(|| intake.pop())
            .map(|m| m.actor_id)
            .collect();
        assert_eq!(order, vec![1000, 0]);
    }
}
