//! Training diagnostics, serial and distributed alike: `train.csv` in the run directory, one
//! row every `log.train_every` updates (losses, mean Q, learning rates, exploration σ, the
//! last finished training episode's return, updates/s, replay size), and the same scalars
//! with the evaluations' in TensorBoard event files under `tensorboard/`.
//!
//! Logging reads what the loop and the agent's update already computed
//! ([`UpdateStats`]): it draws no random number and changes no computation, so a run logs
//! the same numbers (but the wall-clock rate) whether resumed or not.
//!
//! The event files are written here rather than through a crate: the Rust TensorBoard
//! writers on crates.io either generate their protobuf code at build time (`prost-build`,
//! which needs `protoc`) or depend on the unmaintained `protobuf` 2 and an old `image`.
//! Scalars need only four small messages, encoded by hand below.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::config::LogConfig;
use crate::metrics::{Evaluation, FileError, keep_rows_up_to};
use lcrl_agents::{Agent, UpdateStats};

/// The training log's file name in a run directory.
pub const TRAIN_CSV: &str = "train.csv";
/// The directory of the TensorBoard event files in a run directory.
pub const TENSORBOARD_DIR: &str = "tensorboard";

/// One row of `train.csv`. Per-update quantities are means over the row's updates; `None`
/// (an empty field, no TensorBoard point) where the agent has no such quantity (TD3's
/// surrogate) or none is known yet (no episode finished).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainRow {
    /// Environment steps (transitions inserted).
    pub step: u64,
    pub updates: u64,
    pub critic1_loss: f64,
    pub critic2_loss: f64,
    /// Over the row's updates that stepped the actor (every `td3.policy_delay`-th).
    pub actor_loss: Option<f64>,
    /// Mean Q1(s, a) of the batches.
    pub q_mean: f64,
    pub surrogate_loss: Option<f64>,
    /// In the configuration's precision (f32), as the rates and σ are given.
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub surrogate_lr: Option<f32>,
    /// σ of the exploration noise the actor's next action gets.
    pub explore_sigma: f32,
    /// Return (sum of the reward components) of the last training episode that ended.
    pub episode_return: Option<f64>,
    /// Updates per second of wall time since the previous row.
    pub updates_per_s: f64,
    pub replay_size: u64,
}

impl TrainRow {
    /// `(TensorBoard tag, value)` of every column but `step` and `updates`, the present ones.
    pub fn scalars(&self) -> Vec<(&'static str, f64)> {
        let columns = [
            ("loss/critic1", Some(self.critic1_loss)),
            ("loss/critic2", Some(self.critic2_loss)),
            ("loss/actor", self.actor_loss),
            ("q/mean", Some(self.q_mean)),
            ("loss/surrogate", self.surrogate_loss),
            ("lr/actor", Some(f64::from(self.actor_lr))),
            ("lr/critic", Some(f64::from(self.critic_lr))),
            ("lr/surrogate", self.surrogate_lr.map(f64::from)),
            ("explore/sigma", Some(f64::from(self.explore_sigma))),
            ("episode/return", self.episode_return),
            ("perf/updates_per_s", Some(self.updates_per_s)),
            ("replay/size", Some(self.replay_size as f64)),
        ];
        columns
            .into_iter()
            .filter_map(|(tag, v)| v.map(|v| (tag, v)))
            .collect()
    }
}

/// `(TensorBoard tag, value)` of an evaluation's finite numbers (the columns of
/// `metrics.csv`).
pub fn evaluation_scalars(e: &Evaluation) -> Vec<(&'static str, f64)> {
    [
        ("eval/reward", e.reward),
        ("eval/heat", e.heat),
        ("eval/trip", e.trip),
        ("eval/energy", e.energy),
        ("eval/in_band", e.in_band),
        ("eval/surrogate_error", e.surrogate_error),
        ("eval/updates_per_s", e.updates_per_s),
        ("eval/nh", e.nh.unwrap_or(f64::NAN)),
    ]
    .into_iter()
    .filter(|(_, v)| v.is_finite())
    .collect()
}

/// Sums over the updates since the last row.
#[derive(Debug, Default)]
struct Window {
    updates: u64,
    critic1: f64,
    critic2: f64,
    q: f64,
    actor: f64,
    actor_updates: u64,
    surrogate: f64,
    surrogate_updates: u64,
}

impl Window {
    fn add(&mut self, s: &UpdateStats) {
        self.updates += 1;
        self.critic1 += f64::from(s.critic1_loss);
        self.critic2 += f64::from(s.critic2_loss);
        self.q += f64::from(s.q_mean);
        if let Some(a) = s.actor_loss {
            self.actor += f64::from(a);
            self.actor_updates += 1;
        }
        if let Some(l) = s.surrogate_loss {
            self.surrogate += f64::from(l);
            self.surrogate_updates += 1;
        }
    }
}

fn mean(sum: f64, n: u64) -> Option<f64> {
    (n > 0).then(|| sum / n as f64)
}

/// What a training loop knows at an update besides the agent: for [`TrainLog::update`].
#[derive(Debug, Clone, Copy)]
pub struct LoopState {
    pub step: u64,
    pub explore_sigma: f32,
    pub replay_size: usize,
}

/// `train.csv` and the event files of a run.
pub struct TrainLog {
    every: u64,
    path: PathBuf,
    csv: csv::Writer<File>,
    events: Option<EventWriter>,
    window: Window,
    window_start: Instant,
    last_return: Option<f64>,
}

impl TrainLog {
    /// A new run's `train.csv` (header only) and, with `log.tensorboard`, its first event
    /// file.
    pub fn create(dir: &Path, cfg: &LogConfig) -> Result<Self, FileError> {
        let path = dir.join(TRAIN_CSV);
        let file = File::create(&path).map_err(FileError::at(&path))?;
        Self::open(dir, cfg, path, file, true, None)
    }

    /// A resumed run's: `train.csv` cut back to its rows up to `step` (later ones were
    /// written by the run after its checkpoint) and appended to (made afresh if the run
    /// has none), and a new event file that starts with a session start at `step + 1`, so
    /// that TensorBoard drops the old files' points beyond the checkpoint.
    pub fn reopen(dir: &Path, cfg: &LogConfig, step: u64) -> Result<Self, FileError> {
        let path = dir.join(TRAIN_CSV);
        if !path.exists() {
            return Self::create(dir, cfg);
        }
        keep_rows_up_to(&path, step)?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(FileError::at(&path))?;
        Self::open(dir, cfg, path, file, false, Some(step + 1))
    }

    fn open(
        dir: &Path,
        cfg: &LogConfig,
        path: PathBuf,
        file: File,
        header: bool,
        session_start: Option<u64>,
    ) -> Result<Self, FileError> {
        // Rows carry no header of their own: it is written here once, or is in the file.
        let csv = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        let events = match cfg.tensorboard {
            true => {
                let tb = dir.join(TENSORBOARD_DIR);
                let mut w = EventWriter::create(&tb).map_err(FileError::at(&tb))?;
                if let Some(step) = session_start {
                    w.session_start(step).map_err(FileError::at(&w.path))?;
                }
                Some(w)
            }
            false => None,
        };
        let mut log = Self {
            every: cfg.train_every.max(1),
            path,
            csv,
            events,
            window: Window::default(),
            window_start: Instant::now(),
            last_return: None,
        };
        if header {
            // At once, so a reader sees the columns before the first row.
            let path = log.path.clone();
            log.csv
                .write_record(TRAIN_COLUMNS)
                .map_err(FileError::csv(&path))?;
            log.csv.flush().map_err(FileError::at(&path))?;
        }
        Ok(log)
    }

    /// The return of a training episode that just ended.
    pub fn episode_return(&mut self, value: f64) {
        self.last_return = Some(value);
    }

    /// Takes an update's statistics; after every `log.train_every`-th update (by the
    /// agent's count) writes a row and its TensorBoard scalars.
    pub fn update(
        &mut self,
        stats: &UpdateStats,
        agent: &dyn Agent,
        at: LoopState,
    ) -> Result<(), FileError> {
        self.window.add(stats);
        let updates = agent.updates();
        if !updates.is_multiple_of(self.every) {
            return Ok(());
        }
        let w = std::mem::take(&mut self.window);
        let elapsed = self.window_start.elapsed().as_secs_f64().max(1e-9);
        self.window_start = Instant::now();
        let rates = agent.learning_rates();
        let n = w.updates;
        let row = TrainRow {
            step: at.step,
            updates,
            critic1_loss: w.critic1 / n as f64,
            critic2_loss: w.critic2 / n as f64,
            actor_loss: mean(w.actor, w.actor_updates),
            q_mean: w.q / n as f64,
            surrogate_loss: mean(w.surrogate, w.surrogate_updates),
            actor_lr: rates.actor as f32,
            critic_lr: rates.critic as f32,
            surrogate_lr: rates.surrogate.map(|r| r as f32),
            explore_sigma: at.explore_sigma,
            episode_return: self.last_return,
            updates_per_s: n as f64 / elapsed,
            replay_size: at.replay_size as u64,
        };
        self.write_row(&row)
    }

    fn write_row(&mut self, row: &TrainRow) -> Result<(), FileError> {
        self.csv
            .serialize(row)
            .map_err(FileError::csv(&self.path))?;
        self.csv.flush().map_err(FileError::at(&self.path))?;
        if let Some(events) = &mut self.events {
            events
                .scalars(row.step, &row.scalars())
                .map_err(FileError::at(&events.path))?;
        }
        Ok(())
    }

    /// An evaluation's scalars (`eval/...`) into the event file.
    pub fn evaluation(&mut self, eval: &Evaluation) -> Result<(), FileError> {
        match &mut self.events {
            Some(events) => events
                .scalars(eval.step, &evaluation_scalars(eval))
                .map_err(FileError::at(&events.path)),
            None => Ok(()),
        }
    }

    /// The run's configuration (`config.toml`), as TensorBoard's text panel shows it under
    /// the tag `config`, at `step` (0 for a new run, the checkpoint's for a resume).
    pub fn configuration(&mut self, step: u64, toml: &str) -> Result<(), FileError> {
        let Some(events) = &mut self.events else {
            return Ok(());
        };
        // Markdown: indented four spaces, a code block, so the TOML shows as written.
        let text: String = toml.lines().map(|l| format!("    {l}\n")).collect();
        events
            .write_event(step, Payload::Text("config", &text))
            .map_err(FileError::at(&events.path))
    }
}

/// The columns of `train.csv`, in [`TrainRow`]'s order.
pub const TRAIN_COLUMNS: &[&str] = &[
    "step",
    "updates",
    "critic1_loss",
    "critic2_loss",
    "actor_loss",
    "q_mean",
    "surrogate_loss",
    "actor_lr",
    "critic_lr",
    "surrogate_lr",
    "explore_sigma",
    "episode_return",
    "updates_per_s",
    "replay_size",
];

/// Training episodes' returns from a stream of transitions of several actors (distributed
/// mode; serial mode is its one actor): an episode ends at a terminal transition or after
/// `episode_len` of them (Pendulum's truncation, which transitions do not flag).
#[derive(Debug)]
pub struct EpisodeReturns {
    episode_len: usize,
    /// Per actor id: its incarnation, the return so far and the transitions of the episode.
    open: BTreeMap<u64, (u64, f64, usize)>,
}

impl EpisodeReturns {
    pub fn new(episode_len: usize) -> Self {
        Self {
            episode_len: episode_len.max(1),
            open: BTreeMap::new(),
        }
    }

    /// One transition of `actor` (a new incarnation starts a new episode); the episode's
    /// return when it ends with this transition.
    pub fn transition(
        &mut self,
        actor: u64,
        incarnation: u64,
        reward: &[f32],
        done: bool,
    ) -> Option<f64> {
        let entry = self.open.entry(actor).or_insert((incarnation, 0.0, 0));
        if entry.0 != incarnation {
            *entry = (incarnation, 0.0, 0);
        }
        entry.1 += reward.iter().map(|&r| f64::from(r)).sum::<f64>();
        entry.2 += 1;
        if done || entry.2 >= self.episode_len {
            let value = entry.1;
            (entry.1, entry.2) = (0.0, 0);
            return Some(value);
        }
        None
    }
}

/// A TensorBoard event file: TFRecord records of `Event` protobufs (scalars only), each
/// written whole with one `write` on an unbuffered file, so a killed run keeps every event
/// it wrote.
pub struct EventWriter {
    pub path: PathBuf,
    file: File,
}

/// The host name, as event file names carry it ("localhost" where unknown).
fn host_name() -> String {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let name: String = name
        .trim()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .collect();
    if name.is_empty() {
        "localhost".to_string()
    } else {
        name
    }
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// `dir/events.out.tfevents.<unix time>.<host>` (appended to if it exists: a resume in
    /// the same second), starting with the file-version event.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let unix = wall_time() as u64;
        let path = dir.join(format!("events.out.tfevents.{unix}.{}", host_name()));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)?;
        let mut w = Self { path, file };
        w.write_event(0, Payload::FileVersion)?;
        Ok(w)
    }

    /// One event at `step` holding every `(tag, value)` (as f32, TensorBoard's
    /// `simple_value`).
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> std::io::Result<()> {
        if values.is_empty() {
            return Ok(());
        }
        self.write_event(step, Payload::Scalars(values))
    }

    /// A session start at `step`: TensorBoard discards the points of earlier files at and
    /// after it (a resumed run's predecessor's beyond its checkpoint).
    pub fn session_start(&mut self, step: u64) -> std::io::Result<()> {
        self.write_event(step, Payload::SessionStart)
    }

    fn write_event(&mut self, step: u64, payload: Payload<'_>) -> std::io::Result<()> {
        let data = encode_event(wall_time(), step, payload);
        self.file.write_all(&record(&data))
    }
}

/// What an event holds besides its time and step.
#[derive(Debug, Clone, Copy)]
pub enum Payload<'a> {
    FileVersion,
    Scalars(&'a [(&'a str, f64)]),
    SessionStart,
    /// A text summary: tag and markdown.
    Text(&'a str, &'a str),
}

/// The TFRecord framing: length (u64 LE), its masked CRC-32C, the data, the data's masked
/// CRC-32C (both u32 LE).
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// TFRecord's masked CRC-32C: rotated right by 15 bits plus a constant.
pub fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A field's key: its number and wire type (0 varint, 1 64-bit, 2 length-delimited,
/// 5 32-bit).
fn key(out: &mut Vec<u8>, field: u64, wire: u64) {
    varint(out, (field << 3) | wire);
}

fn bytes_field(out: &mut Vec<u8>, field: u64, data: &[u8]) {
    key(out, field, 2);
    varint(out, data.len() as u64);
    out.extend_from_slice(data);
}

/// `tensorflow.Event`: wall_time (1, double), step (2, int64), and one of file_version
/// (3, string), summary (5, `Summary`: repeated value (1) of `Summary.Value` with tag (1,
/// string) and simple_value (2, float)) or session_log (7, `SessionLog` with status (1,
/// enum; START = 1)).
pub fn encode_event(wall_time: f64, step: u64, payload: Payload<'_>) -> Vec<u8> {
    let mut out = Vec::new();
    key(&mut out, 1, 1);
    out.extend_from_slice(&wall_time.to_le_bytes());
    key(&mut out, 2, 0);
    varint(&mut out, step);
    match payload {
        Payload::FileVersion => bytes_field(&mut out, 3, b"brain.Event:2"),
        Payload::Scalars(values) => {
            let mut summary = Vec::new();
            for (tag, v) in values {
                let mut value = Vec::new();
                bytes_field(&mut value, 1, tag.as_bytes());
                key(&mut value, 2, 5);
                value.extend_from_slice(&(*v as f32).to_le_bytes());
                bytes_field(&mut summary, 1, &value);
            }
            bytes_field(&mut out, 5, &summary);
        }
        Payload::SessionStart => {
            let mut log = Vec::new();
            key(&mut log, 1, 0);
            varint(&mut log, 1);
            bytes_field(&mut out, 7, &log);
        }
        Payload::Text(tag, text) => {
            // Summary.Value: tag (1), metadata (9) naming the text plugin (SummaryMetadata
            // plugin_data (1), PluginData plugin_name (1)), tensor (8): a scalar string
            // TensorProto, dtype (1) DT_STRING = 7, an empty tensor_shape (2), string_val (8).
            let mut plugin = Vec::new();
            bytes_field(&mut plugin, 1, b"text");
            let mut metadata = Vec::new();
            bytes_field(&mut metadata, 1, &plugin);
            let mut tensor = Vec::new();
            key(&mut tensor, 1, 0);
            varint(&mut tensor, 7);
            bytes_field(&mut tensor, 2, &[]);
            bytes_field(&mut tensor, 8, text.as_bytes());
            let mut value = Vec::new();
            bytes_field(&mut value, 1, tag.as_bytes());
            bytes_field(&mut value, 9, &metadata);
            bytes_field(&mut value, 8, &tensor);
            let mut summary = Vec::new();
            bytes_field(&mut summary, 1, &value);
            bytes_field(&mut out, 5, &summary);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_columns_are_the_rows_fields_in_order() {
        let row = TrainRow {
            step: 1,
            updates: 2,
            critic1_loss: 0.5,
            critic2_loss: 0.25,
            actor_loss: None,
            q_mean: -1.0,
            surrogate_loss: Some(1e-3),
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            surrogate_lr: None,
            explore_sigma: 0.1,
            episode_return: None,
            updates_per_s: 10.0,
            replay_size: 3,
        };
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(&row).unwrap();
        let text = String::from_utf8(w.into_inner().unwrap()).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TRAIN_COLUMNS.join(",").as_str()));
        assert_eq!(
            lines.next(),
            Some("1,2,0.5,0.25,,-1.0,0.001,0.0003,0.0003,,0.1,,10.0,3")
        );
        // Absent values are no scalars either: 12 columns after step and updates, 3 absent.
        assert_eq!(row.scalars().len(), 9);
    }

    #[test]
    fn crc32c_is_castagnolis_and_records_frame_their_data() {
        // The CRC-32C check value (RFC 3720's polynomial on "123456789").
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        let r = record(b"abc");
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
        assert_eq!(u64::from_le_bytes(r[..8].try_into().unwrap()), 3);
        assert_eq!(&r[12..15], b"abc");
    }

    #[test]
    fn varints_and_a_scalar_event_encode_as_protobuf_does() {
        let mut v = Vec::new();
        varint(&mut v, 300);
        assert_eq!(v, [0xac, 0x02]);
        let e = encode_event(0.0, 1, Payload::Scalars(&[("a", 1.0)]));
        // wall_time, step 1, summary { value { tag "a", simple_value 1.0 } }.
        let mut expected = vec![0x09, 0, 0, 0, 0, 0, 0, 0, 0, 0x10, 0x01];
        expected.extend_from_slice(&[0x2a, 0x0a, 0x0a, 0x08, 0x0a, 0x01, b'a', 0x15]);
        expected.extend_from_slice(&1.0f32.to_le_bytes());
        assert_eq!(e, expected);
    }

    #[test]
    fn episodes_end_at_a_terminal_transition_or_their_length_and_restarts_start_afresh() {
        let mut e = EpisodeReturns::new(3);
        assert_eq!(e.transition(0, 1, &[1.0], false), None);
        assert_eq!(e.transition(1, 1, &[5.0], true), Some(5.0));
        assert_eq!(e.transition(0, 1, &[2.0], false), None);
        assert_eq!(e.transition(0, 1, &[3.0], false), Some(6.0));
        assert_eq!(e.transition(0, 1, &[1.0, 1.0], true), Some(2.0));
        assert_eq!(e.transition(0, 1, &[4.0], false), None);
        // Actor 0 restarted: its open episode is gone.
        assert_eq!(e.transition(0, 2, &[1.0], true), Some(1.0));
    }
}
