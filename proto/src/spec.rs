//! The env spec and status in owned Rust form, and their conversion to and from the fixed
//! layouts. Encoding refuses anything that does not fit (a problem larger than [`MAX_DIM`],
//! a name too long); decoding refuses a message whose lengths exceed the capacities, so a
//! malformed peer cannot make a reader index out of bounds.

use std::fmt::Write as _;
use std::time::Duration;

use crate::ProtoError;
use crate::layout::{
    EnvSpecMsg, EnvStatusMsg, MAX_DIM, MAX_OBJECTIVES, MAX_OBSERVABLES, NAME_LEN, PROTOCOL_VERSION,
    STATUS_SLOTS, Status,
};

/// The energy (or kinetic-energy) band: `C(o) = 0` inside `[lower, upper]`, a penalty of
/// slope `weight` outside.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    pub observable: usize,
    pub lower: f64,
    pub upper: f64,
    pub weight: f64,
}

impl Band {
    /// Whether the band's observable in `observables` lies in the band (a missing or NaN
    /// one does not).
    pub fn holds(&self, observables: &[f64]) -> bool {
        observables
            .get(self.observable)
            .is_some_and(|&o| o >= self.lower && o <= self.upper)
    }
}

/// The machine-protection settings a server runs with, published so a client knows which
/// requests will be refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProtectionInfo {
    /// Actions within this distance outside a bound are clamped onto it; further, refused.
    pub action_tolerance: f64,
    /// Largest change of one action component from the machine's current setting.
    pub max_step_change: Option<f64>,
    /// Silence after which the watchdog restores the last safe settings.
    pub watchdog: Option<Duration>,
    /// Largest change of one action component per second, measured from the time the
    /// machine's current setting was applied.
    pub max_change_per_s: Option<f64>,
    /// Energy interlock: how far outside the band the constrained observable of a step may
    /// lie before the step is a fault and the last safe settings are restored.
    pub energy_interlock_margin: Option<f64>,
}

/// `Some(x)` for a finite field, `None` for the +∞ (or NaN) that marks a setting off.
fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// What an env-server serves: the decoded [`EnvSpecMsg`].
#[derive(Debug, Clone, PartialEq)]
pub struct SpecInfo {
    pub protocol_version: u32,
    pub problem: String,
    pub objective: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub observable_names: Vec<String>,
    pub objective_names: Vec<String>,
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    pub episode_len: usize,
    pub constraint: Band,
    pub table_hash: u64,
    pub server_instance: u64,
    pub protection: ProtectionInfo,
}

/// Encode a name into a fixed NUL-padded field; refuses one that does not fit with its NUL
/// or that contains a NUL (a reader would cut it there).
pub fn encode_name(what: &'static str, name: &str) -> Result<[u8; NAME_LEN], ProtoError> {
    if name.len() >= NAME_LEN || name.contains('\0') {
        return Err(ProtoError::BadName {
            what,
            name: name.to_string(),
            max: NAME_LEN - 1,
        });
    }
    let mut out = [0u8; NAME_LEN];
    out[..name.len()].copy_from_slice(name.as_bytes());
    Ok(out)
}

/// Decode a fixed name field (text before the first NUL), refusing invalid UTF-8.
pub fn decode_name(what: &'static str, field: &[u8; NAME_LEN]) -> Result<String, ProtoError> {
    let end = field.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
    std::str::from_utf8(&field[..end])
        .map(str::to_string)
        .map_err(|_| ProtoError::NotUtf8 { what })
}

fn check_len(what: &'static str, got: usize, max: usize) -> Result<usize, ProtoError> {
    if got > max {
        Err(ProtoError::TooLarge { what, got, max })
    } else {
        Ok(got)
    }
}

impl SpecInfo {
    /// The fixed-layout message; refuses a problem whose dimensions or names do not fit.
    pub fn encode(&self) -> Result<EnvSpecMsg, ProtoError> {
        for (what, got) in [
            ("obs_dim", self.obs_dim),
            ("action_dim", self.action_dim),
            ("state_dim", self.state_dim),
        ] {
            if got > MAX_DIM {
                return Err(ProtoError::ProblemTooLarge {
                    problem: self.problem.clone(),
                    what,
                    got,
                    max: MAX_DIM,
                });
            }
        }
        for (what, got) in [
            ("action_low", self.action_low.len()),
            ("action_high", self.action_high.len()),
        ] {
            if got != self.action_dim {
                return Err(ProtoError::Inconsistent {
                    reason: format!("{what} has {got} values, action_dim is {}", self.action_dim),
                });
            }
        }
        check_len(
            "observable names",
            self.observable_names.len(),
            MAX_OBSERVABLES,
        )?;
        check_len(
            "objective names",
            self.objective_names.len(),
            MAX_OBJECTIVES,
        )?;
        let mut msg = EnvSpecMsg {
            protocol_version: self.protocol_version,
            obs_dim: self.obs_dim as u32,
            action_dim: self.action_dim as u32,
            state_dim: self.state_dim as u32,
            observables_len: self.observable_names.len() as u32,
            objectives_len: self.objective_names.len() as u32,
            episode_len: u32::try_from(self.episode_len).map_err(|_| ProtoError::TooLarge {
                what: "episode_len",
                got: self.episode_len,
                max: u32::MAX as usize,
            })?,
            constraint_observable: self.constraint.observable as u32,
            constraint_lower: self.constraint.lower,
            constraint_upper: self.constraint.upper,
            constraint_weight: self.constraint.weight,
            table_hash: self.table_hash,
            server_instance: self.server_instance,
            action_tolerance: self.protection.action_tolerance,
            max_step_change: self.protection.max_step_change.unwrap_or(f64::INFINITY),
            watchdog_ms: self
                .protection
                .watchdog
                .map_or(0, |d| d.as_millis().max(1) as u64),
            problem: encode_name("problem", &self.problem)?,
            objective: encode_name("objective", &self.objective)?,
            observable_names: [[0; NAME_LEN]; MAX_OBSERVABLES],
            objective_names: [[0; NAME_LEN]; MAX_OBJECTIVES],
            action_low: [0.0; MAX_DIM],
            action_high: [0.0; MAX_DIM],
            max_change_per_s: self.protection.max_change_per_s.unwrap_or(f64::INFINITY),
            energy_interlock_margin: self
                .protection
                .energy_interlock_margin
                .unwrap_or(f64::INFINITY),
        };
        if self.constraint.observable >= self.observable_names.len() {
            return Err(ProtoError::Inconsistent {
                reason: format!(
                    "constraint on observable {} of {}",
                    self.constraint.observable,
                    self.observable_names.len()
                ),
            });
        }
        for (dst, name) in msg.observable_names.iter_mut().zip(&self.observable_names) {
            *dst = encode_name("observable name", name)?;
        }
        for (dst, name) in msg.objective_names.iter_mut().zip(&self.objective_names) {
            *dst = encode_name("objective name", name)?;
        }
        msg.action_low[..self.action_dim].copy_from_slice(&self.action_low);
        msg.action_high[..self.action_dim].copy_from_slice(&self.action_high);
        Ok(msg)
    }

    /// Decode a spec message, refusing lengths beyond the capacities and invalid names.
    pub fn decode(msg: &EnvSpecMsg) -> Result<Self, ProtoError> {
        let obs_dim = check_len("obs_dim", msg.obs_dim as usize, MAX_DIM)?;
        let action_dim = check_len("action_dim", msg.action_dim as usize, MAX_DIM)?;
        let state_dim = check_len("state_dim", msg.state_dim as usize, MAX_DIM)?;
        let n_observables = check_len(
            "observables_len",
            msg.observables_len as usize,
            MAX_OBSERVABLES,
        )?;
        let n_objectives = check_len(
            "objectives_len",
            msg.objectives_len as usize,
            MAX_OBJECTIVES,
        )?;
        let observable_names = msg.observable_names[..n_observables]
            .iter()
            .map(|n| decode_name("observable name", n))
            .collect::<Result<_, _>>()?;
        let objective_names = msg.objective_names[..n_objectives]
            .iter()
            .map(|n| decode_name("objective name", n))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            protocol_version: msg.protocol_version,
            problem: decode_name("problem", &msg.problem)?,
            objective: decode_name("objective", &msg.objective)?,
            obs_dim,
            action_dim,
            state_dim,
            observable_names,
            objective_names,
            action_low: msg.action_low[..action_dim].to_vec(),
            action_high: msg.action_high[..action_dim].to_vec(),
            episode_len: msg.episode_len as usize,
            constraint: Band {
                observable: msg.constraint_observable as usize,
                lower: msg.constraint_lower,
                upper: msg.constraint_upper,
                weight: msg.constraint_weight,
            },
            table_hash: msg.table_hash,
            server_instance: msg.server_instance,
            protection: ProtectionInfo {
                action_tolerance: msg.action_tolerance,
                max_step_change: finite(msg.max_step_change),
                watchdog: (msg.watchdog_ms > 0).then(|| Duration::from_millis(msg.watchdog_ms)),
                max_change_per_s: finite(msg.max_change_per_s),
                energy_interlock_margin: finite(msg.energy_interlock_margin),
            },
        })
    }

    /// The part of this spec a learner's own model of the problem also knows.
    pub fn model(&self) -> ModelSpec<'_> {
        ModelSpec {
            problem: &self.problem,
            objective: &self.objective,
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            observable_names: &self.observable_names,
            objective_names: &self.objective_names,
            table_hash: self.table_hash,
        }
    }

    /// Refuse `other` unless it describes the same machine: the handshake of actors (and
    /// of an actor whose env-server restarted). The error lists every difference with both
    /// sides' values, labelled with `self_side` and `other_side` (e.g. "env-server 8d" and
    /// "learner").
    pub fn check_matches(
        &self,
        self_side: &str,
        other: &SpecInfo,
        other_side: &str,
    ) -> Result<(), ProtoError> {
        let mut diff = Differences::new(self_side, other_side);
        diff.field(
            "protocol version",
            self.protocol_version.to_string(),
            other.protocol_version.to_string(),
        );
        diff.model(&self.model(), &other.model());
        diff.field(
            "state_dim",
            self.state_dim.to_string(),
            other.state_dim.to_string(),
        );
        diff.field(
            "episode_len",
            self.episode_len.to_string(),
            other.episode_len.to_string(),
        );
        diff.field("action bounds", bounds(self), bounds(other));
        diff.field(
            "constraint",
            format!("{:?}", self.constraint),
            format!("{:?}", other.constraint),
        );
        diff.finish()
    }

    /// Refuse this spec unless it is the machine `model` describes: the learner's
    /// handshake, against its own model of the problem (which has no state or bounds to
    /// compare). Differences are listed as in [`Self::check_matches`].
    pub fn check_model(
        &self,
        self_side: &str,
        model: &ModelSpec<'_>,
        model_side: &str,
    ) -> Result<(), ProtoError> {
        let mut diff = Differences::new(self_side, model_side);
        diff.model(&self.model(), model);
        diff.finish()
    }
}

/// What both an env-server's spec and a learner's local model of the problem say of a
/// machine: [`SpecInfo::check_model`] compares these.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelSpec<'a> {
    pub problem: &'a str,
    pub objective: &'a str,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub observable_names: &'a [String],
    pub objective_names: &'a [String],
    pub table_hash: u64,
}

/// The differences found by a handshake, one line each with both sides' values.
struct Differences<'a> {
    self_side: &'a str,
    other_side: &'a str,
    text: String,
}

impl<'a> Differences<'a> {
    fn new(self_side: &'a str, other_side: &'a str) -> Self {
        Self {
            self_side,
            other_side,
            text: String::new(),
        }
    }

    fn field(&mut self, name: &str, a: String, b: String) {
        if a != b {
            let _ = write!(
                self.text,
                "\n  {name}: {} has {a}, {} has {b}",
                self.self_side, self.other_side
            );
        }
    }

    fn model(&mut self, a: &ModelSpec<'_>, b: &ModelSpec<'_>) {
        self.field("problem", a.problem.to_string(), b.problem.to_string());
        self.field(
            "objective",
            a.objective.to_string(),
            b.objective.to_string(),
        );
        self.field("obs_dim", a.obs_dim.to_string(), b.obs_dim.to_string());
        self.field(
            "action_dim",
            a.action_dim.to_string(),
            b.action_dim.to_string(),
        );
        self.field(
            "observables",
            format!("{:?}", a.observable_names),
            format!("{:?}", b.observable_names),
        );
        self.field(
            "objectives",
            format!("{:?}", a.objective_names),
            format!("{:?}", b.objective_names),
        );
        self.field(
            "table hash",
            format!("{:016x}", a.table_hash),
            format!("{:016x}", b.table_hash),
        );
    }

    fn finish(self) -> Result<(), ProtoError> {
        if self.text.is_empty() {
            Ok(())
        } else {
            Err(ProtoError::SpecMismatch {
                self_side: self.self_side.to_string(),
                other_side: self.other_side.to_string(),
                differences: self.text,
            })
        }
    }
}

/// Bounds compared bit for bit: a lab table and ours must agree exactly, not nearly.
fn bounds(spec: &SpecInfo) -> String {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    format!(
        "{:x?}/{:x?}",
        bits(&spec.action_low),
        bits(&spec.action_high)
    )
}

/// An env-server's counters: the decoded [`EnvStatusMsg`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StatusInfo {
    pub protocol_version: u32,
    pub actors: usize,
    pub server_instance: u64,
    pub uptime: Duration,
    pub resets_served: u64,
    pub steps_served: u64,
    pub watchdog_restores: u64,
    pub responses: [u64; STATUS_SLOTS],
}

impl StatusInfo {
    /// How many responses carried `status` (for any status but `Ok`: refusals of that kind).
    pub fn count(&self, status: Status) -> u64 {
        self.responses[status.code() as usize]
    }

    /// All refusals together.
    pub fn refusals(&self) -> u64 {
        self.responses.iter().skip(1).sum()
    }

    pub fn encode(&self) -> EnvStatusMsg {
        EnvStatusMsg {
            protocol_version: self.protocol_version,
            actors: self.actors.min(u32::MAX as usize) as u32,
            server_instance: self.server_instance,
            uptime_ms: self.uptime.as_millis().min(u64::MAX as u128) as u64,
            resets_served: self.resets_served,
            steps_served: self.steps_served,
            watchdog_restores: self.watchdog_restores,
            responses: self.responses,
        }
    }

    pub fn decode(msg: &EnvStatusMsg) -> Self {
        Self {
            protocol_version: msg.protocol_version,
            actors: msg.actors as usize,
            server_instance: msg.server_instance,
            uptime: Duration::from_millis(msg.uptime_ms),
            resets_served: msg.resets_served,
            steps_served: msg.steps_served,
            watchdog_restores: msg.watchdog_restores,
            responses: msg.responses,
        }
    }
}

impl Default for StatusInfo {
    fn default() -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            actors: 0,
            server_instance: 0,
            uptime: Duration::ZERO,
            resets_served: 0,
            steps_served: 0,
            watchdog_restores: 0,
            responses: [0; STATUS_SLOTS],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(n: usize) -> SpecInfo {
        SpecInfo {
            protocol_version: PROTOCOL_VERSION,
            problem: "north-linac".into(),
            objective: "heat".into(),
            obs_dim: n,
            action_dim: n,
            state_dim: n,
            observable_names: vec!["energy".into(), "heat".into(), "trip".into()],
            objective_names: vec!["heat".into()],
            action_low: (0..n).map(|i| -1.0 - i as f64).collect(),
            action_high: (0..n).map(|i| 1.0 + i as f64 * 0.5).collect(),
            episode_len: 1,
            constraint: Band {
                observable: 0,
                lower: 1048.0,
                upper: 1052.0,
                weight: 5.0,
            },
            table_hash: 0xdead_beef_1234_5678,
            server_instance: 42,
            protection: ProtectionInfo {
                action_tolerance: 1e-9,
                max_step_change: Some(0.25),
                watchdog: Some(Duration::from_millis(250)),
                max_change_per_s: Some(2.5),
                energy_interlock_margin: Some(0.5),
            },
        }
    }

    #[test]
    fn spec_round_trips_through_the_fixed_layout() {
        for n in [1, 8, 197, MAX_DIM] {
            let s = spec(n);
            assert_eq!(SpecInfo::decode(&s.encode().unwrap()).unwrap(), s);
        }
        let mut open = spec(3);
        open.constraint.lower = f64::NEG_INFINITY;
        open.protection = ProtectionInfo {
            action_tolerance: 0.0,
            max_step_change: None,
            watchdog: None,
            max_change_per_s: None,
            energy_interlock_margin: None,
        };
        assert_eq!(SpecInfo::decode(&open.encode().unwrap()).unwrap(), open);
    }

    #[test]
    fn a_problem_larger_than_max_dim_is_refused_naming_it() {
        let err = spec(MAX_DIM + 1).encode().unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("north-linac") && text.contains(&(MAX_DIM + 1).to_string()),
            "{text}"
        );
        assert!(text.contains(&MAX_DIM.to_string()), "{text}");
    }

    #[test]
    fn names_that_do_not_fit_and_inconsistent_specs_are_refused() {
        let mut s = spec(4);
        s.problem = "x".repeat(NAME_LEN);
        assert!(matches!(s.encode(), Err(ProtoError::BadName { .. })));
        let mut s = spec(4);
        s.problem = "x".repeat(NAME_LEN - 1);
        assert!(s.encode().is_ok());
        let mut s = spec(4);
        s.action_low.pop();
        assert!(matches!(s.encode(), Err(ProtoError::Inconsistent { .. })));
        let mut s = spec(4);
        s.constraint.observable = 3;
        assert!(matches!(s.encode(), Err(ProtoError::Inconsistent { .. })));
        let mut s = spec(4);
        s.observable_names = vec!["o".into(); MAX_OBSERVABLES + 1];
        assert!(matches!(s.encode(), Err(ProtoError::TooLarge { .. })));
    }

    #[test]
    fn malformed_messages_are_refused_on_decode() {
        let good = spec(8).encode().unwrap();
        let mut m = good;
        m.action_dim = MAX_DIM as u32 + 1;
        assert!(matches!(
            SpecInfo::decode(&m),
            Err(ProtoError::TooLarge { .. })
        ));
        let mut m = good;
        m.observables_len = 99;
        assert!(SpecInfo::decode(&m).is_err());
        let mut m = good;
        m.problem[0] = 0xff;
        assert!(matches!(
            SpecInfo::decode(&m),
            Err(ProtoError::NotUtf8 { .. })
        ));
    }

    #[test]
    fn mismatch_names_both_sides_and_every_difference() {
        let a = spec(8);
        assert!(a.check_matches("env-server", &a.clone(), "learner").is_ok());
        let mut b = spec(16);
        b.table_hash = 7;
        let text = a
            .check_matches("env-server 8d", &b, "learner")
            .unwrap_err()
            .to_string();
        for needle in [
            "env-server 8d has 8",
            "learner has 16",
            "action_dim",
            "table hash",
            "action bounds",
        ] {
            assert!(text.contains(needle), "missing {needle:?} in {text}");
        }
        assert!(!text.contains("objectives"), "{text}");
    }

    #[test]
    fn another_objective_is_another_machine() {
        let a = spec(8);
        let mut b = a.clone();
        b.objective = "trip".into();
        let text = a
            .check_matches("before", &b, "after")
            .unwrap_err()
            .to_string();
        assert!(
            text.contains(&format!(
                "objective: before has {}, after has trip",
                a.objective
            )),
            "{text}"
        );
    }

    #[test]
    fn a_model_is_checked_on_what_it_knows_only() {
        let served = spec(8);
        let names = served.observable_names.clone();
        let objectives = served.objective_names.clone();
        let model = ModelSpec {
            problem: &served.problem,
            objective: &served.objective,
            obs_dim: served.obs_dim,
            action_dim: served.action_dim,
            observable_names: &names,
            objective_names: &objectives,
            table_hash: served.table_hash,
        };
        assert!(served.check_model("env-server", &model, "learner").is_ok());
        // State, bounds and episode length are not the model's to check.
        let mut other_state = served.clone();
        other_state.state_dim += 1;
        other_state.episode_len += 1;
        other_state.action_high[0] += 1.0;
        assert!(
            other_state
                .check_model("env-server", &model, "learner")
                .is_ok()
        );
        // What the model knows is compared, every difference named with both values.
        let other = ModelSpec {
            obs_dim: served.obs_dim + 1,
            table_hash: served.table_hash ^ 1,
            objective: "trip",
            ..model
        };
        let text = served
            .check_model("env-server 8d", &other, "learner 8d")
            .unwrap_err()
            .to_string();
        let obs = format!(
            "obs_dim: env-server 8d has {}, learner 8d has {}",
            served.obs_dim,
            served.obs_dim + 1
        );
        for needle in [obs.as_str(), "table hash", "objective: env-server 8d has"] {
            assert!(text.contains(needle), "missing {needle:?} in {text}");
        }
        assert!(!text.contains("action_dim"), "{text}");
    }

    #[test]
    fn status_round_trips_and_counts_refusals() {
        let mut s = StatusInfo {
            actors: 3,
            steps_served: 10,
            ..StatusInfo::default()
        };
        s.responses[Status::Ok.code() as usize] = 10;
        s.responses[Status::NonFiniteAction.code() as usize] = 2;
        s.responses[Status::WrongDimension.code() as usize] = 1;
        let back = StatusInfo::decode(&s.encode());
        assert_eq!(back, s);
        assert_eq!(back.refusals(), 3);
        assert_eq!(back.count(Status::NonFiniteAction), 2);
    }
}
