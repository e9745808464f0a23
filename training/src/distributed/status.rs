//! The learner's status line: the training thread's counters, which the supervision reads
//! and prints every `--status-every`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, PoisonError};

/// The training thread's counters, read by the status line.
#[derive(Debug, Default)]
pub(super) struct LearnerStatus {
    pub(super) inserted: AtomicU64,
    pub(super) updates: AtomicU64,
    /// Registered actors whose process is alive.
    pub(super) actors: AtomicU64,
    /// Since when no actor has been alive (ms since the Unix epoch, +1; 0 while one is).
    pub(super) alone_since: AtomicU64,
    /// The registered actors whose process is gone ("0, 1"), for the status line.
    pub(super) gone: Mutex<String>,
    /// Step of the last checkpoint on disk, +1 (0: none yet).
    pub(super) checkpoint: AtomicU64,
}

impl LearnerStatus {
    /// The status line: steps of `steps`, `updates` at `rate` per second, the actors, and
    /// the last checkpoint on disk.
    pub(super) fn line(&self, steps: u64, updates: u64, rate: f64) -> String {
        let checkpoint = match self.checkpoint.load(Ordering::Relaxed) {
            0 => "none".to_string(),
            k => format!("step {}", k - 1),
        };
        format!(
            "learner: step {}/{steps}  {updates} updates ({rate:.0}/s)  {}  last checkpoint \
             {checkpoint}",
            self.inserted.load(Ordering::Relaxed),
            self.actors_line(),
        )
    }

    /// "2 actors alive", or, with none, since when the learner has waited and who is gone.
    pub(super) fn actors_line(&self) -> String {
        let alive = self.actors.load(Ordering::Relaxed);
        let since = self.alone_since.load(Ordering::Relaxed);
        if alive > 0 || since == 0 {
            let s = if alive == 1 { "" } else { "s" };
            return format!("{alive} actor{s} alive");
        }
        let since_ms = since - 1;
        let now_ms = unix_ms();
        let gone = self.gone.lock().unwrap_or_else(PoisonError::into_inner);
        let who = match gone.as_str() {
            "" => "no actor registered yet".to_string(),
            ids => format!("gone: actor {ids}"),
        };
        format!(
            "0 actors alive, waiting since {} UTC ({:.0} s; {who})",
            utc_clock(since_ms),
            now_ms.saturating_sub(since_ms) as f64 / 1000.0
        )
    }
}

/// Milliseconds since the Unix epoch.
pub(super) fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// The time of day (UTC, HH:MM:SS) of `ms` since the Unix epoch.
pub(super) fn utc_clock(ms: u64) -> String {
    let s = ms / 1000 % 86_400;
    format!("{:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}
