//! The threads an update runs on (`td3.threads`), kept out of the algorithms.
//!
//! With `td3.threads = 2` an agent's whole update runs on a pool of two threads
//! ([`UpdatePool::run`]). Inside it, [`Sections::join`] runs two independent halves of the
//! update at once (the twin critics' steps, the two target critics, the critic's and the
//! constraint's parts of the actor gradient), and `lcrl_nn` splits the large products, Adam
//! steps and Polyak averages by rows or halves. Each half keeps its own buffers, so the
//! results are the same bits as with one thread; only the time differs.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::AgentError;

/// The pool an update runs on: none with one thread. Clones share the pool, so that an
/// agent can hold it while its update borrows the agent.
#[derive(Clone)]
pub struct UpdatePool(Option<Arc<rayon::ThreadPool>>);

impl UpdatePool {
    /// `threads` (`td3.threads`): 1, or 2 for a pool of two.
    pub fn new(threads: usize) -> Result<Self, AgentError> {
        if !(1..=2).contains(&threads) {
            return Err(AgentError::Config(format!(
                "td3.threads must be 1 or 2, got {threads}"
            )));
        }
        if threads == 1 {
            return Ok(Self(None));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("learner-update-{i}"))
            .build()
            .map_err(|e| {
                AgentError::Config(format!(
                    "td3.threads = {threads}: could not start the update's threads: {e}"
                ))
            })?;
        Ok(Self(Some(Arc::new(pool))))
    }

    /// Threads an update runs on (1 or 2).
    pub fn threads(&self) -> usize {
        self.0.as_ref().map_or(1, |pool| pool.current_num_threads())
    }

    /// Runs `f` (an agent's whole update) on the pool, or here with one thread (where every
    /// [`Sections::join`] then runs its halves one after the other).
    pub fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        let Some(pool) = &self.0 else {
            return f();
        };
        pool.install(|| {
            // The other thread stays on call for the whole update: it takes every half the
            // update offers (`rayon::yield_now` steals) instead of falling asleep between
            // products and waking tens of microseconds late for the next. It is the first job
            // this thread pushes, so it is the first the other takes (rayon's thieves take
            // the oldest); this thread only pops jobs it pushed after it.
            let done = AtomicBool::new(false);
            let (r, ()) = rayon::join(
                || {
                    // Set on the way out, a panic included: join waits for the other half.
                    let _done = SetOnDrop(&done);
                    f()
                },
                || {
                    while !done.load(Ordering::Acquire) {
                        if let Some(rayon::Yield::Idle) = rayon::yield_now() {
                            std::hint::spin_loop();
                        }
                    }
                },
            );
            r
        })
    }
}

/// Sets its flag when dropped.
struct SetOnDrop<'a>(&'a AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// Runs the halves of an update's sections, and counts those that went through the pool's
/// `join` (tests check that the two-thread path ran).
#[derive(Debug, Default)]
pub struct Sections {
    joined: u64,
}

impl Sections {
    /// Runs `a` and `b`: at once with rayon's `join` when this thread is a worker of an
    /// [`UpdatePool`] of two (where the pool's other thread takes `b` if it is free, which the
    /// scheduler decides), else `a` then `b` here.
    pub fn join<A: Send, B: Send>(
        &mut self,
        a: impl FnOnce() -> A + Send,
        b: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        self.join_if(true, a, b)
    }

    /// [`Sections::join`] where `parallel`, else `a` then `b` here (for a `b` with nothing to
    /// do, not worth a `join`).
    pub fn join_if<A: Send, B: Send>(
        &mut self,
        parallel: bool,
        a: impl FnOnce() -> A + Send,
        b: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        if parallel && lcrl_nn::on_pool_of_two_or_more() {
            self.joined += 1;
            rayon::join(a, b)
        } else {
            let ra = a();
            (ra, b())
        }
    }

    /// Sections so far whose halves went through the pool's `join`.
    pub fn joined(&self) -> u64 {
        self.joined
    }
}
