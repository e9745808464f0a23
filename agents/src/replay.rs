//! Replay buffer of transitions `(s, a, r, s', d, o)` and, for conditional multi-objective
//! agents, the preference weights α of the episode.
//!
//! Storage is preallocated, one flat `f32` array per field (structure of arrays), so sampling
//! a batch is a row copy per field and inserting never allocates.

use rand::Rng;
use serde::{Deserialize, Serialize};

pub use lcrl_proto::runtime::TransitionView;

/// Field sizes of one transition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionShape {
    pub obs: usize,
    pub action: usize,
    /// One per objective (1, or 2 for the heat/trip vector).
    pub reward: usize,
    pub observables: usize,
    /// Length of α (0 for single-objective agents).
    pub alpha: usize,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ReplayError {
    #[error("transition field {field} has {got} values, the buffer stores {expected}")]
    Shape {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("cannot sample {batch} transitions from an empty buffer")]
    Empty { batch: usize },
}

/// A sampled batch, row-major `batch × field`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub done: Vec<f32>,
    pub observables: Vec<f32>,
    pub alpha: Vec<f32>,
}

impl Batch {
    /// True when every transition ends its episode: the critic target is then `y = r`
    /// and the target networks need not run.
    pub fn all_terminal(&self) -> bool {
        self.done.iter().all(|&d| d == 1.0)
    }
}

/// Ring buffer with uniform sampling.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReplayBuffer {
    shape: TransitionShape,
    capacity: usize,
    len: usize,
    /// Next slot to write.
    head: usize,
    /// Transitions ever inserted (counts past overwrites).
    inserted: u64,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    done: Vec<f32>,
    observables: Vec<f32>,
    alpha: Vec<f32>,
}

fn check(field: &'static str, v: &[f32], expected: usize) -> Result<(), ReplayError> {
    if v.len() == expected {
        Ok(())
    } else {
        Err(ReplayError::Shape {
            field,
            expected,
            got: v.len(),
        })
    }
}

fn put(dst: &mut [f32], slot: usize, row: &[f32]) {
    let w = row.len();
    dst[slot * w..(slot + 1) * w].copy_from_slice(row);
}

fn gather(src: &[f32], width: usize, rows: &[usize], dst: &mut Vec<f32>) {
    dst.clear();
    for &r in rows {
        dst.extend_from_slice(&src[r * width..(r + 1) * width]);
    }
}

impl ReplayBuffer {
    pub fn new(shape: TransitionShape, capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            shape,
            capacity,
            len: 0,
            head: 0,
            inserted: 0,
            obs: vec![0.0; capacity * shape.obs],
            action: vec![0.0; capacity * shape.action],
            reward: vec![0.0; capacity * shape.reward],
            next_obs: vec![0.0; capacity * shape.obs],
            done: vec![0.0; capacity],
            observables: vec![0.0; capacity * shape.observables],
            alpha: vec![0.0; capacity * shape.alpha],
        }
    }

    pub fn shape(&self) -> TransitionShape {
        self.shape
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions inserted since creation, including overwritten ones.
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// Store a transition, overwriting the oldest when full.
    pub fn push(&mut self, t: &TransitionView<'_>) -> Result<(), ReplayError> {
        self.check_shape(t)?;
        let slot = self.head;
        put(&mut self.obs, slot, t.obs);
        put(&mut self.action, slot, t.action);
        put(&mut self.reward, slot, t.reward);
        put(&mut self.next_obs, slot, t.next_obs);
        self.done[slot] = t.done;
        put(&mut self.observables, slot, t.observables);
        put(&mut self.alpha, slot, t.alpha);
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.inserted += 1;
        Ok(())
    }

    /// Refuse a transition whose fields do not have this buffer's dimensions.
    pub fn check_shape(&self, t: &TransitionView<'_>) -> Result<(), ReplayError> {
        let s = self.shape;
        check("obs", t.obs, s.obs)?;
        check("action", t.action, s.action)?;
        check("reward", t.reward, s.reward)?;
        check("next_obs", t.next_obs, s.obs)?;
        check("observables", t.observables, s.observables)?;
        check("alpha", t.alpha, s.alpha)
    }

    /// Draw `size` transitions uniformly with replacement into `batch` (reusing its storage).
    pub fn sample_into<R: Rng + ?Sized>(
        &self,
        size: usize,
        rng: &mut R,
        rows: &mut Vec<usize>,
        batch: &mut Batch,
    ) -> Result<(), ReplayError> {
        if self.len == 0 {
            return Err(ReplayError::Empty { batch: size });
        }
        rows.clear();
        rows.extend((0..size).map(|_| rng.random_range(0..self.len)));
        let s = self.shape;
        batch.size = size;
        gather(&self.obs, s.obs, rows, &mut batch.obs);
        gather(&self.action, s.action, rows, &mut batch.action);
        gather(&self.reward, s.reward, rows, &mut batch.reward);
        gather(&self.next_obs, s.obs, rows, &mut batch.next_obs);
        gather(&self.done, 1, rows, &mut batch.done);
        gather(
            &self.observables,
            s.observables,
            rows,
            &mut batch.observables,
        );
        gather(&self.alpha, s.alpha, rows, &mut batch.alpha);
        Ok(())
    }

    /// Enlarges the buffer to `capacity` rows (nothing if it is not larger), keeping every
    /// stored transition, oldest first; for a resumed run given more steps than its
    /// checkpoint's, whose buffer was sized by the old step count.
    pub fn grow(&mut self, capacity: usize) {
        if capacity <= self.capacity {
            return;
        }
        let s = self.shape;
        // A full ring's oldest row is at `head`; an unfilled one is in insertion order.
        let oldest = if self.len == self.capacity {
            self.head
        } else {
            0
        };
        let len = self.len;
        for (v, w) in [
            (&mut self.obs, s.obs),
            (&mut self.action, s.action),
            (&mut self.reward, s.reward),
            (&mut self.next_obs, s.obs),
            (&mut self.done, 1),
            (&mut self.observables, s.observables),
            (&mut self.alpha, s.alpha),
        ] {
            v[..len * w].rotate_left(oldest * w);
            v.resize(capacity * w, 0.0);
        }
        self.head = len;
        self.capacity = capacity;
    }

    /// Every stored `(state, action, observables)` row in storage order: what a least-squares
    /// fit of the surrogate (STLSQ) uses.
    pub fn stored(&self) -> (&[f32], &[f32], &[f32]) {
        let s = self.shape;
        (
            &self.obs[..self.len * s.obs],
            &self.action[..self.len * s.action],
            &self.observables[..self.len * s.observables],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const SHAPE: TransitionShape = TransitionShape {
        obs: 2,
        action: 1,
        reward: 1,
        observables: 3,
        alpha: 0,
    };

    fn push_marked(buf: &mut ReplayBuffer, k: f32) {
        let obs = [k, k + 0.5];
        let next = [k + 1.0, k + 1.5];
        let t = TransitionView {
            obs: &obs,
            action: &[-k],
            reward: &[10.0 * k],
            next_obs: &next,
            done: if k as i64 % 2 == 0 { 1.0 } else { 0.0 },
            observables: &[k, 2.0 * k, 3.0 * k],
            alpha: &[],
        };
        buf.push(&t).expect("shape matches");
    }

    #[test]
    fn samples_are_whole_stored_transitions() {
        let mut buf = ReplayBuffer::new(SHAPE, 100);
        for k in 0..50 {
            push_marked(&mut buf, k as f32);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (mut rows, mut batch) = (Vec::new(), Batch::default());
        buf.sample_into(64, &mut rng, &mut rows, &mut batch)
            .expect("non-empty");
        assert_eq!(batch.obs.len(), 128);
        for i in 0..64 {
            let k = batch.obs[2 * i];
            assert!((0.0..50.0).contains(&k));
            assert_eq!(batch.obs[2 * i + 1], k + 0.5);
            assert_eq!(batch.action[i], -k);
            assert_eq!(batch.reward[i], 10.0 * k);
            assert_eq!(batch.next_obs[2 * i], k + 1.0);
            assert_eq!(batch.done[i], if k as i64 % 2 == 0 { 1.0 } else { 0.0 });
            assert_eq!(&batch.observables[3 * i..3 * i + 3], &[k, 2.0 * k, 3.0 * k]);
        }
    }

    #[test]
    fn ring_overwrites_oldest_and_sampling_is_uniform_and_seeded() {
        let mut buf = ReplayBuffer::new(SHAPE, 10);
        for k in 0..25 {
            push_marked(&mut buf, k as f32);
        }
        assert_eq!(buf.len(), 10);
        assert_eq!(buf.inserted(), 25);
        let mut counts = [0usize; 25];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (mut rows, mut batch) = (Vec::new(), Batch::default());
        for _ in 0..1000 {
            buf.sample_into(10, &mut rng, &mut rows, &mut batch)
                .expect("non-empty");
            for i in 0..10 {
                counts[batch.obs[2 * i] as usize] += 1;
            }
        }
        // Only the last 10 transitions survive, each drawn about 1000 times of 10,000.
        assert!(counts[..15].iter().all(|&c| c == 0));
        assert!(
            counts[15..].iter().all(|&c| (850..1150).contains(&c)),
            "{counts:?}"
        );
        let mut again = Batch::default();
        let mut rng2 = ChaCha8Rng::seed_from_u64(7);
        buf.sample_into(10, &mut rng2, &mut rows, &mut again)
            .expect("non-empty");
        let mut rng3 = ChaCha8Rng::seed_from_u64(7);
        buf.sample_into(10, &mut rng3, &mut rows, &mut batch)
            .expect("non-empty");
        assert_eq!(again, batch);
    }

    #[test]
    fn wrong_shapes_and_empty_buffer_are_refused() {
        let mut buf = ReplayBuffer::new(SHAPE, 4);
        let t = TransitionView {
            obs: &[0.0; 3],
            action: &[0.0],
            reward: &[0.0],
            next_obs: &[0.0; 2],
            done: 1.0,
            observables: &[0.0; 3],
            alpha: &[],
        };
        assert_eq!(
            buf.push(&t),
            Err(ReplayError::Shape {
                field: "obs",
                expected: 2,
                got: 3
            })
        );
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let err = buf.sample_into(8, &mut rng, &mut Vec::new(), &mut Batch::default());
        assert_eq!(err, Err(ReplayError::Empty { batch: 8 }));
    }
}
