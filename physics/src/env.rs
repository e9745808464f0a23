//! The environment interface every simulator implements, and that the env-server wraps.

use serde::{Deserialize, Serialize};

use crate::constraint::BandConstraint;

/// Why an environment refused a reset or a step.
///
/// Not `PartialEq`: [`EnvError::Remote`] carries another crate's error as a trait object.
/// Compare errors by variant (`matches!(e, EnvError::NotReset)`).
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("{what}: expected {expected} values, got {got}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{what}[{index}] is not finite ({value})")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    /// A step with no episode running: never reset, the episode is over, or the last
    /// reset failed.
    #[error("step before reset")]
    NotReset,
    #[error("objective {objective} is not defined for problem {problem}")]
    BadObjective { objective: String, problem: String },
    #[error("{what}[{index}] = {value} is outside [{low}, {high}]")]
    OutOfRange {
        what: &'static str,
        index: usize,
        value: f64,
        low: f64,
        high: f64,
    },
    #[error("problem {problem} has {expected} cavities, the table has {got}")]
    TableSize {
        problem: String,
        expected: usize,
        got: usize,
    },
    /// The environment lives in another process (an env-server) and the round trip failed;
    /// the error is that connection's own, as its client reported it.
    ///
    /// Boxed so that this crate depends on no transport: `physics` knows nothing of lcrl's
    /// protocol, and a kind enum mirrored here would lose what the client knows (the
    /// refusal's status, the server's message, the wait that timed out). An actor's
    /// `RemoteEnv` puts a `lcrl_proto::ClientError` here (a timeout, a server gone, a
    /// refusal with its status and message, a reply that broke the protocol);
    /// `lcrl_actor::remote::client_error` downcasts it back, so callers match on
    /// what went wrong. Display and `source` are the boxed error's own.
    #[error(transparent)]
    Remote(Box<dyn std::error::Error + Send + Sync + 'static>),
}

impl EnvError {
    /// [`EnvError::Remote`] for `error`.
    pub fn remote(error: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self::Remote(Box::new(error))
    }
}

/// What the agent optimises. `Vector` returns one reward per objective (heat, trip).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    Heat,
    Trip,
    Multi,
    Vector,
    /// The environment's own reward (Pendulum).
    Reward,
}

impl Objective {
    pub fn name(self) -> &'static str {
        match self {
            Objective::Heat => "heat",
            Objective::Trip => "trip",
            Objective::Multi => "multi",
            Objective::Vector => "vector",
            Objective::Reward => "reward",
        }
    }
}

/// Static description of an environment: what an env-server publishes in its handshake.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub problem: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Names of the observables returned with every step (`[E, H, T]` for CEBAF).
    pub observable_names: Vec<String>,
    /// One name per reward component (one for scalar objectives, two for `vector`).
    pub objective_names: Vec<String>,
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// Steps per episode (1 for CEBAF; 200 for Pendulum, ended by truncation).
    pub episode_len: usize,
    pub constraint: BandConstraint,
    /// Hash of the physics parameters (cavity table), so actor and learner can check they
    /// train against the same machine.
    pub table_hash: u64,
}

/// The outcome of one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub next_obs: Vec<f64>,
    /// Objective reward(s) without the constraint penalty; `len == objective_names.len()`.
    pub reward: Vec<f64>,
    /// `C(o)` of this step's observables (≤ 0). TD3 adds it to its reward; LC agents don't.
    pub constraint: f64,
    /// Terminal: the value of the next state is zero (every CEBAF step).
    pub terminated: bool,
    /// Episode cut by its time limit: not terminal for bootstrapping (Pendulum).
    pub truncated: bool,
    pub observables: Vec<f64>,
}

impl Step {
    /// A step with nothing in it, to [`Env::step_into`] into.
    pub fn empty() -> Self {
        Self {
            next_obs: Vec::new(),
            reward: Vec::new(),
            constraint: 0.0,
            terminated: false,
            truncated: false,
            observables: Vec::new(),
        }
    }

    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A simulator (or a machine) that can be reset and stepped.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;

    /// Start an episode. `Some(seed)` reseeds the environment's generator first, as
    /// Gymnasium's `reset(seed=...)` does. Returns the first observation. A simulator's
    /// reset cannot fail; a remote environment's can ([`EnvError::Remote`]), and then no
    /// episode runs: a step before the next successful reset is [`EnvError::NotReset`].
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError>;

    /// Start an episode from a given state (CEBAF: normalised gradients; Pendulum: `[θ, θ̇]`).
    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError>;

    /// Apply an action. Out-of-range components are clipped; non-finite ones are an error
    /// (machine protection refuses them before they get here).
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError>;

    /// [`Env::reset`] into `obs`. An environment that can fill a caller's buffer overrides
    /// it, so an actor's reset allocates nothing once `obs` has grown. On an error `obs`
    /// may hold anything.
    fn reset_into(&mut self, seed: Option<u64>, obs: &mut Vec<f64>) -> Result<(), EnvError> {
        *obs = self.reset(seed)?;
        Ok(())
    }

    /// [`Env::step`] into `out`, the same way: on an error `out` may hold anything.
    fn step_into(&mut self, action: &[f64], out: &mut Step) -> Result<(), EnvError> {
        *out = self.step(action)?;
        Ok(())
    }

    /// The action the last step really applied, when it is not the one asked for: a
    /// protected machine's ramp that the energy interlock stopped on the way reports the
    /// last setting it reached, and the step's outcome is that setting's. `None` (every
    /// simulator): the action asked for was applied.
    fn applied_action(&self) -> Option<&[f64]> {
        None
    }

    /// The settings the last step passed through on its way, each applied and measured, in
    /// order, with the step it made (a protected machine's ramp; the last setting, the
    /// step's own outcome, is not among them). Empty (every simulator): the step went
    /// straight there.
    fn ramp_steps(&self) -> &[(Vec<f64>, Step)] {
        &[]
    }
}

/// Check a vector's length and finiteness: shared by every `Env` implementation.
pub fn check_vector(what: &'static str, v: &[f64], expected: usize) -> Result<(), EnvError> {
    if v.len() != expected {
        return Err(EnvError::WrongLength {
            what,
            expected,
            got: v.len(),
        });
    }
    if let Some((index, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(EnvError::NonFinite { what, index, value });
    }
    Ok(())
}

/// Map a normalised action in `[−1, 1]` to the environment's bounds (`EnvSpec::action_low`
/// and `action_high`): what every policy's output goes through before a step.
pub fn to_env_units(action: &[f32], low: &[f64], high: &[f64], out: &mut Vec<f64>) {
    out.clear();
    out.extend(
        action
            .iter()
            .zip(low.iter().zip(high))
            .map(|(&a, (&lo, &hi))| lo + (f64::from(a) + 1.0) / 2.0 * (hi - lo)),
    );
}

/// The inverse of [`to_env_units`]: an action in the environment's units back in the
/// policy's [-1, 1] (a setting the machine reached, not one the policy chose).
pub fn from_env_units(action: &[f64], low: &[f64], high: &[f64], out: &mut Vec<f32>) {
    out.clear();
    out.extend(
        action
            .iter()
            .zip(low.iter().zip(high))
            .map(|(&x, (&lo, &hi))| (2.0 * (x - lo) / (hi - lo) - 1.0) as f32),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_env_units_inverts_to_env_units() {
        let (low, high) = ([-2.0, -1.0, 3.0], [2.0, 1.0, 19.5]);
        let action = [-1.0f32, 0.25, 0.8];
        let (mut env_units, mut back) = (Vec::new(), Vec::new());
        to_env_units(&action, &low, &high, &mut env_units);
        assert_eq!(env_units[0], -2.0);
        from_env_units(&env_units, &low, &high, &mut back);
        for (a, b) in action.iter().zip(&back) {
            assert!(
                (a - b).abs() < 1e-6,
                "{action:?} → {env_units:?} → {back:?}"
            );
        }
    }
}
