//! Training configuration: TOML file, per-problem defaults, CLI overrides.
//!
//! Resolution order: built-in defaults for the problem → `--config FILE` → command-line flags.
//! The resolved configuration is written into the run directory as `config.toml`, so a run
//! can always be repeated from its own directory.

use serde::{Deserialize, Serialize};

use lcrl_physics::Objective;

use lcrl_agents::config::{AgentKind, ConstraintConfig, Td3Config};
use lcrl_agents::library::LibraryConfig;
use lcrl_agents::{Agent, AgentError, AgentShape};
use lcrl_proto::runtime::{MAX_EXPLORATION_DECADES, exploration_decades_valid};

/// The name of an objective in configs, run names and summaries. The environment's two-reward
/// `vector` objective is what the conditional multi-objective (`pareto`) agents train on, and
/// is named after them.
pub fn objective_name(objective: Objective) -> &'static str {
    match objective {
        Objective::Vector => "pareto",
        other => other.name(),
    }
}

/// Parses an objective name: `heat`, `trip`, `multi`, `pareto` (conditional multi-objective
/// agents on the reward vector (−Ĥ, −T̂); `vector` is accepted as its other name) or
/// `reward` (Pendulum's own).
pub fn parse_objective(name: &str) -> Result<Objective, String> {
    match name {
        "heat" => Ok(Objective::Heat),
        "trip" => Ok(Objective::Trip),
        "multi" => Ok(Objective::Multi),
        "pareto" | "vector" => Ok(Objective::Vector),
        "reward" => Ok(Objective::Reward),
        other => Err(format!(
            "unknown objective {other:?}: expected heat, trip, multi, pareto or reward"
        )),
    }
}

/// `objective = "pareto"` (and the other names of [`parse_objective`]) in TOML.
mod objective_key {
    use lcrl_physics::Objective;
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer>(objective: &Objective, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(super::objective_name(*objective))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Objective, D::Error> {
        let name = String::deserialize(d)?;
        super::parse_objective(&name).map_err(D::Error::custom)
    }
}

/// Independent random streams derived from the run's seed, one per role, so that adding a
/// draw in one role never shifts another's (and the distributed runtime can reproduce them).
pub mod seeds {
    pub const ENV: u64 = 1;
    pub const ACTOR: u64 = 2;
    pub const AGENT: u64 = 3;
    pub const REPLAY: u64 = 4;

    /// SplitMix64 of `seed` and a stream number.
    pub use lcrl_proto::seed::stream;
}

/// Evaluation schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Environment steps between evaluations.
    pub every: u64,
    /// Fixed, seeded start states of the deterministic-policy evaluation (32 in the spec).
    pub configurations: usize,
    /// Seed of those start states, independent of the training seed so that every trial is
    /// scored on the same states.
    pub seed: u64,
    /// Pendulum: evaluation episodes.
    pub episodes: usize,
    /// `pareto` runs: evaluation preferences `α = (u, 1 − u)`, `u` evenly spaced over [0, 1]
    /// (the paper's 500).
    pub preferences: usize,
    /// `pareto` runs: weighted sums the reference optimiser solves for its front.
    pub optimum_front_points: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every: 1000,
            configurations: 32,
            seed: 12345,
            episodes: 10,
            preferences: crate::pareto::DEFAULT_PREFERENCES,
            optimum_front_points: 500,
        }
    }
}

/// Our defaults for the CEBAF problems larger than 8D, where the toolkit's settings end far
/// from the optimum (docs/tuning.md has the runs that chose each value). 8D keeps the
/// toolkit's settings, which reach about 1 % of its optimum.
///
/// - **Constant exploration and learning rates.** The toolkit's decays (×0.95 per 1,000)
///   leave σ and the rates at a tenth of their start by 45,000 steps; the larger problems
///   are still improving long after that, and the critic needs the wider view that a
///   constant σ gives it.
/// - **The constraint's weight follows the problem's heat price.** At the optimum the heat
///   objective rises by λ per MeV of energy (the band edge's shadow price): λ = 1.63 per MeV
///   on 8D, 0.36 on 16D, 0.21 on 32D and 0.015 on the north linac, in the normalised units
///   of the reward. A penalty slope well above λ already holds the band; far above it, the
///   constraint's gradient swamps the heat's in the actor's Adam steps and the policy creeps
///   along the band edge. β (LC agents) and κ (TD3's penalty weight) are scaled down with λ.
/// - **The pre-activation penalty** keeps tanh outputs out of saturation: on 32D 12 of 32
///   cavities, and on the north linac 88 of 197, sit at their maximum in the optimum, and a
///   cavity driven to the wrong end early in training otherwise stays there.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LargeLinacTuning {
    exploration_noise: f32,
    /// `td3.exploration_decades` **(ours)**.
    exploration_decades: f32,
    preactivation_penalty: f32,
    /// β of LC-TD3 and Sparse-LC-TD3.
    beta: f32,
    /// κ of TD3.
    penalty_weight: f64,
    /// The training margin, MeV: an eighth of the band's half-width, as 0.05 is on 8D.
    margin: f64,
    /// `td3.state_input` **(ours)**: false where measured to help.
    state_input: bool,
    actor_lr: f32,
    critic_lr: f32,
    policy_delay: u64,
    updates_per_step: u32,
}

impl LargeLinacTuning {
    fn for_problem(problem: &str, agent: AgentKind) -> Option<Self> {
        // On 32 cavities TD3 explores less: its critic also fits the penalty's kink, and
        // wider noise puts more of its samples past the band edge (32d: 5.3 % above the
        // optimum with 0.05, 10.1 % and 31/32 in band with 0.1). North-linac TD3 explores at
        // 0.1 with the slow actor below (with the state and a faster actor it needed 0.01 to
        // hold the band, and its heat did not move).
        let exploration_noise = match (problem, agent) {
            ("32d", AgentKind::Td3) => 0.05,
            _ => 0.1,
        };
        // North-linac TD3 draws each action's σ over two decades below 0.1: its critic then
        // has samples near the policy's action, not only on the shell of radius σ√197 around
        // it. With the settings below, seeds 1-3: in band from 19,000-25,000 steps on (steps
        // to convergence 21,333 on average, 32,667 without), 8.35 % above the optimum (8.72 %
        // without); trip and multi in band from 20,000 steps on.
        let exploration_decades = match (problem, agent) {
            ("north-linac", AgentKind::Td3) => 2.0,
            _ => 0.0,
        };
        // Without the state input (the reward of these one-step problems does not depend on
        // it) the critics fit Q(a) instead of Q(s, a), and the policy is one action vector
        // tanh(b) of its output bias (the hidden layers see no input). 50,000 steps, seed 1:
        // 32d TD3 0.73 % above the optimum against 3.6 % (seeds 1-3 before); north linac
        // Sparse-LC-TD3 3.2 % against 4.1 %, and 1.4 % with the actor's learning rate
        // 1e-3 instead of 3e-4 (the vector moves about lr per Adam step).
        // North-linac TD3 without the state: at the LC agents' actor rate it overshoots the
        // band and settles above it, at slower rates it oscillates around it (a period of
        // 12,000-25,000 steps), because its critic learns the penalty's kink only from
        // samples past it. A critic ten times faster than the actor, the actor stepping every
        // fourth update, and a training band narrowed by 1.5 MeV on each side (the critic
        // places the kink about a MeV low): in band from 41,000 steps on, 2591 W, 8.0 % above
        // the optimum (seed 1; with the state, σ 0.01, margin 0.25: 23 %, in band in 1 trial
        // of 3). With one update per step one seed of three still swung around the band, and
        // the trip and multi runs ended out of it (0 of 32); two updates per step hold it in
        // every seed (from 29,000-37,000 steps on) and on trip and multi, for 0.7 points more
        // heat (8.7 % against 8.0 %) and twice the updates. (Pareto stays above the band
        // either way.)
        let toolkit = Td3Config::default();
        let (actor_lr, critic_lr, delay, updates) = (
            toolkit.actor_lr,
            toolkit.critic_lr,
            toolkit.policy_delay,
            toolkit.updates_per_step,
        );
        let (state_input, actor_lr, critic_lr, policy_delay, updates_per_step) =
            match (problem, agent) {
                ("32d", AgentKind::Td3) => (false, actor_lr, critic_lr, delay, updates),
                ("north-linac", AgentKind::Td3) => (false, 1.5e-4, 1e-3, 4, 2),
                ("north-linac", _) => (false, 1e-3, critic_lr, delay, updates),
                _ => (true, actor_lr, critic_lr, delay, updates),
            };
        let tuning = |beta, penalty_weight, margin| Self {
            exploration_noise,
            exploration_decades,
            preactivation_penalty: 1e-5,
            beta,
            penalty_weight,
            margin,
            state_input,
            actor_lr,
            critic_lr,
            policy_delay,
            updates_per_step,
        };
        // β on the north linac: 0.1 (5β/λ = 33) against 0.4 (133), 50,000 steps, seed 1:
        // LC-TD3 5.3 % against 18.0 % above the optimum, Sparse-LC-TD3 4.1 % against 5.2 %.
        match problem {
            "16d" => Some(tuning(5.0, 0.25, 0.075)),
            "32d" => Some(tuning(5.0, 0.15, 0.1)),
            "north-linac" if agent == AgentKind::Td3 => Some(tuning(0.1, 0.25, 1.5)),
            "north-linac" => Some(tuning(0.1, 0.25, 0.25)),
            _ => None,
        }
    }

    fn apply(self, cfg: &mut TrainConfig) {
        cfg.td3.exploration_noise = self.exploration_noise;
        cfg.td3.exploration_decades = self.exploration_decades;
        cfg.td3.exploration_decay = 1.0;
        cfg.td3.lr_decay = 1.0;
        cfg.td3.preactivation_penalty = self.preactivation_penalty;
        cfg.constraint.beta = self.beta;
        cfg.constraint.penalty_weight = self.penalty_weight;
        cfg.constraint.margin = self.margin;
        cfg.td3.state_input = self.state_input;
        cfg.td3.actor_lr = self.actor_lr;
        cfg.td3.critic_lr = self.critic_lr;
        cfg.td3.policy_delay = self.policy_delay;
        cfg.td3.updates_per_step = self.updates_per_step;
    }
}

/// How the learner process runs the training: options that change no result of a serial
/// run but that a resumed run must keep (`--checkpoint-every` especially: a resume that
/// forgot it would write no checkpoint, and a later kill would lose everything since).
/// Saved with the rest of the configuration, in `config.toml` and in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// `--checkpoint-every`: updates between checkpoints (`state.bin`); 0: none.
    pub checkpoint_every: u64,
    /// `--publish-every` (distributed mode): updates between policy publications.
    pub publish_every: u64,
    /// `--lockstep` (distributed mode).
    pub lockstep: bool,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            checkpoint_every: 0,
            publish_every: 1,
            lockstep: false,
        }
    }
}

/// Training diagnostics: `train.csv` and TensorBoard event files. They change no result,
/// so a resume may change them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Updates between rows of `train.csv` (and TensorBoard's training scalars).
    pub train_every: u64,
    /// Write TensorBoard event files under `tensorboard/` (`--no-tensorboard` turns it off).
    pub tensorboard: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            train_every: 100,
            tensorboard: true,
        }
    }
}

/// What the learner learns from, where it differs from the reward the environment sends.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// The trip objective's reward (`objective = "trip"` only).
    pub trip: TripReward,
}

/// The trip objective's reward, from the trip rate `T` the step measured.
///
/// - `linear` (the environment's): `−T̂ = −(T − T_ideal)/(T_ref − T_ideal)`, normalised by the
///   problem's hypervolume box.
/// - `log` **(ours, the default)**: `−ln(T / T_ideal) / ln(T_ref / T_ideal)`, over the same box. `T` grows
///   exponentially with each cavity's gradient, so on the linear scale the last tens of per
///   cent above the minimum are a sliver of the reward's range (on 32d, 0.011 against the
///   minimum 0.0078 /h is 0.008 of a range of 1) that the critic must resolve; on the log
///   scale that gap is 0.09. A one-step episode's reward is deterministic, so any increasing
///   function of `−T` has the same maximiser: the objective's optimum is unchanged.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TripReward {
    Linear,
    #[default]
    Log,
}

/// Everything a training run needs; written to `config.toml` in the run directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// `8d`, `16d`, `32d`, `north-linac` or `pendulum`.
    pub problem: String,
    /// A cavity table to load instead of the shipped one (CEBAF problems only); `learner
    /// train` records it as an absolute path, so a resume from another directory finds it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table: Option<std::path::PathBuf>,
    /// [`lcrl_physics::table::table_hash`] of `table` when the run started (16 hex digits),
    /// so that a resume refuses a table edited since ([`TrainConfig::check_table`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table_hash: Option<String>,
    /// The run's identity: 16 hex digits drawn at random when `learner train` starts a run
    /// ([`new_run_id`]), in its `config.toml` and every `state.bin`, so that a resume
    /// refuses another run's `state.bin` even when every setting is the same.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_id: Option<String>,
    pub agent: AgentKind,
    /// `heat`, `trip`, `multi`, `pareto` (CEBAF) or `reward` (Pendulum); see
    /// [`parse_objective`].
    #[serde(with = "objective_key")]
    pub objective: lcrl_physics::Objective,
    /// Environment steps (transitions) of the run.
    pub steps: u64,
    pub seed: u64,
    #[serde(default)]
    pub td3: Td3Config,
    #[serde(default)]
    pub constraint: ConstraintConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    #[serde(default)]
    pub runtime: RuntimeConfig,
    #[serde(default)]
    pub log: LogConfig,
    #[serde(default)]
    pub reward: RewardConfig,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("invalid configuration: {0}")]
    Invalid(String),
    #[error(
        "cavity table {}: its content changed since the run started (hash {found}, the run's \
         {expected}); restore the table or start a new run",
        path.display()
    )]
    TableChanged {
        path: std::path::PathBuf,
        expected: String,
        found: String,
    },
    #[error(transparent)]
    Table(#[from] lcrl_physics::registry::RegistryError),
}

/// The problem of a run when neither the command line nor the config file names one.
pub const DEFAULT_PROBLEM: &str = "8d";
/// The agent of a run when neither the command line nor the config file names one.
pub const DEFAULT_AGENT: AgentKind = AgentKind::SparseLcTd3;

impl TrainConfig {
    /// The agent this configuration trains, built for `shape` and seeded from `seed`
    /// ([`lcrl_agents::build`]).
    pub fn build_agent(&self, shape: &AgentShape) -> Result<Box<dyn Agent>, AgentError> {
        lcrl_agents::build(self.agent, &self.td3, &self.constraint, shape, self.seed)
    }

    /// Built-in defaults for a problem and agent.
    pub fn defaults(problem: &str, agent: AgentKind) -> Self {
        let pendulum = problem == "pendulum";
        let mut cfg = Self {
            problem: problem.to_string(),
            table: None,
            table_hash: None,
            run_id: None,
            agent,
            objective: if pendulum {
                lcrl_physics::Objective::Reward
            } else {
                lcrl_physics::Objective::Heat
            },
            steps: if pendulum { 20_000 } else { 15_000 },
            seed: 0,
            td3: Td3Config::default(),
            constraint: ConstraintConfig::default(),
            eval: EvalConfig::default(),
            runtime: RuntimeConfig::default(),
            log: LogConfig::default(),
            reward: RewardConfig::default(),
        };
        if pendulum {
            // Pendulum is a 200-step control task, not a one-step configuration choice:
            // the usual TD3 settings (Fujimoto et al.; CleanRL) rather than the CEBAF toolkit's.
            cfg.td3.exploration_noise = 0.1;
            cfg.td3.exploration_decay = 1.0;
            cfg.td3.lr_decay = 1.0;
            cfg.td3.warmup = 1000;
            cfg.td3.actor_lr = 1e-3;
            cfg.td3.critic_lr = 1e-3;
            cfg.constraint.margin = 0.0;
            // The kinetic energy depends on the state: the library over (cos θ, sin θ, θ̇, a)
            // that can express its exact equation (`LibraryConfig::pendulum`).
            cfg.constraint.library = LibraryConfig::pendulum();
            // Its smallest exact coefficient (a0², 0.015 J) is below CEBAF's 0.05.
            cfg.constraint.stlsq_threshold = 0.005;
            cfg.eval.every = 2000;
        } else if let Some(tuning) = LargeLinacTuning::for_problem(problem, agent) {
            tuning.apply(&mut cfg);
        }
        cfg
    }

    /// Defaults for `problem`/`agent`, overlaid with the TOML text of a config file (any
    /// subset of the keys). Keys the file does not name keep their defaults.
    pub fn from_toml_over_defaults(
        text: &str,
        path: &str,
        problem: &str,
        agent: AgentKind,
    ) -> Result<Self, ConfigError> {
        let parse_err = |message: String| ConfigError::Parse {
            path: path.to_string(),
            message,
        };
        let file: toml::Table = toml::from_str(text).map_err(|e| parse_err(e.to_string()))?;
        let defaults = toml::Table::try_from(Self::defaults(problem, agent))
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        let merged = merge(defaults, file);
        merged
            .try_into()
            .map_err(|e: toml::de::Error| parse_err(e.to_string()))
    }

    /// A config file over the defaults, with the problem and the agent taken, in this order,
    /// from the command line (`problem`, `agent`), from the file's own `problem` and `agent`
    /// keys, or from [`DEFAULT_PROBLEM`] and [`DEFAULT_AGENT`]; the per-problem defaults are
    /// those of the problem and agent so chosen.
    pub fn from_toml_file_text(
        text: &str,
        path: &str,
        problem: Option<&str>,
        agent: Option<AgentKind>,
    ) -> Result<Self, ConfigError> {
        let parse_err = |message: String| ConfigError::Parse {
            path: path.to_string(),
            message,
        };
        let file: toml::Table = toml::from_str(text).map_err(|e| parse_err(e.to_string()))?;
        let file_problem = match file.get("problem") {
            None => None,
            Some(toml::Value::String(p)) => Some(p.clone()),
            Some(other) => {
                return Err(parse_err(format!(
                    "key problem: expected a string, got {other}"
                )));
            }
        };
        let file_agent = match file.get("agent") {
            None => None,
            Some(v) => Some(
                AgentKind::deserialize(v.clone())
                    .map_err(|e| parse_err(format!("key agent: {e}")))?,
            ),
        };
        let problem = problem
            .map(str::to_string)
            .or(file_problem)
            .unwrap_or_else(|| DEFAULT_PROBLEM.to_string());
        let agent = agent.or(file_agent).unwrap_or(DEFAULT_AGENT);
        let mut cfg = Self::from_toml_over_defaults(text, path, &problem, agent)?;
        cfg.problem = problem;
        cfg.agent = agent;
        Ok(cfg)
    }

    /// [`lcrl_physics::table::table_hash`] of the run's cavity table, as recorded in
    /// `table_hash`; `None` for a shipped table (or Pendulum).
    pub fn current_table_hash(&self) -> Result<Option<String>, ConfigError> {
        let Some(path) = &self.table else {
            return Ok(None);
        };
        let problem = lcrl_physics::Problem::by_name(&self.problem)
            .map_err(|e| ConfigError::Invalid(format!("table {}: {e}", path.display())))?;
        let linac = lcrl_physics::registry::load_linac(problem, Some(path))?;
        Ok(Some(format!(
            "{:016x}",
            lcrl_physics::table::table_hash(&linac)
        )))
    }

    /// Refuses a cavity table whose content differs from the one the run started with (when
    /// the run recorded its hash), naming the table.
    pub fn check_table(&self) -> Result<(), ConfigError> {
        let (Some(path), Some(expected)) = (&self.table, &self.table_hash) else {
            return Ok(());
        };
        let found = self.current_table_hash()?.unwrap_or_default();
        if &found != expected {
            return Err(ConfigError::TableChanged {
                path: path.clone(),
                expected: expected.clone(),
                found,
            });
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise: {e}\n"))
    }

    /// Checks that cross fields and ranges make sense, naming the offending key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_networks()?;
        if self.steps == 0 {
            return invalid("steps must be at least 1".into());
        }
        if self.eval.configurations == 0 || self.eval.every == 0 {
            return invalid("eval.configurations and eval.every must be at least 1".into());
        }
        if self.objective == Objective::Vector
            && (self.eval.preferences < 2 || self.eval.optimum_front_points < 2)
        {
            return invalid(format!(
                "pareto runs need eval.preferences and eval.optimum_front_points ≥ 2, got {} \
                 and {}",
                self.eval.preferences, self.eval.optimum_front_points
            ));
        }
        self.validate_rates()?;
        if self.log.train_every == 0 {
            return invalid("log.train_every must be at least 1".into());
        }
        if self.runtime.publish_every == 0 {
            return invalid("runtime.publish_every must be at least 1".into());
        }
        let pendulum = self.problem == lcrl_physics::pendulum::PROBLEM_NAME;
        if pendulum != (self.objective == Objective::Reward) {
            return invalid(format!(
                "objective {} does not apply to problem {} (pendulum has only reward; the \
                 CEBAF problems heat, trip, multi and pareto)",
                objective_name(self.objective),
                self.problem
            ));
        }
        // Last, so that a bad value elsewhere is named first.
        if self.steps <= self.td3.warmup {
            return invalid(format!(
                "steps (--steps, {}) must exceed td3.warmup ({}): the warm-up's actions are \
                 random and no update runs before it ends, so such a run would train nothing; \
                 give more steps or a shorter td3.warmup",
                self.steps, self.td3.warmup
            ));
        }
        Ok(())
    }

    /// The networks' shapes and the update loop's sizes: each bounded, so that no
    /// configuration asks for more memory or updates than a run can give.
    fn validate_networks(&self) -> Result<(), ConfigError> {
        let t = &self.td3;
        let c = &self.constraint;
        if t.batch_size == 0 {
            return invalid("td3.batch_size must be at least 1".into());
        }
        if t.hidden.is_empty() || t.hidden.contains(&0) {
            return invalid(format!(
                "td3.hidden must list positive layer sizes, got {:?}",
                t.hidden
            ));
        }
        if !(0.0..=1.0).contains(&t.tau) || !(0.0..=1.0).contains(&t.gamma) {
            return invalid(format!(
                "td3.tau ({}) and td3.gamma ({}) must lie in [0, 1]",
                t.tau, t.gamma
            ));
        }
        if !(1..=2).contains(&t.threads) {
            return invalid(format!("td3.threads must be 1 or 2, got {}", t.threads));
        }
        if t.policy_delay == 0 || t.updates_per_step == 0 {
            return invalid("td3.policy_delay and td3.updates_per_step must be at least 1".into());
        }
        if t.updates_per_step > MAX_UPDATES_PER_STEP {
            return invalid(format!(
                "td3.updates_per_step must be at most {MAX_UPDATES_PER_STEP}, got {}: each \
                 transition would wait for that many updates",
                t.updates_per_step
            ));
        }
        // The runtime's policy header carries at most MAX_LAYERS layers, the output's
        // included; the same limit in serial mode keeps one configuration valid in both.
        if t.hidden.len() >= lcrl_proto::runtime::MAX_LAYERS {
            return invalid(format!(
                "td3.hidden has {} layers; at most {} fit the policy's wire format",
                t.hidden.len(),
                lcrl_proto::runtime::MAX_LAYERS - 1
            ));
        }
        if c.surrogate_hidden.is_empty() || c.surrogate_hidden.contains(&0) {
            return invalid(format!(
                "constraint.surrogate_hidden must list positive layer sizes, got {:?}",
                c.surrogate_hidden
            ));
        }
        if c.stlsq_every == 0 {
            return invalid("constraint.stlsq_every must be at least 1".into());
        }
        if t.replay_capacity < t.batch_size {
            return invalid(format!(
                "td3.replay_capacity ({}) must be at least td3.batch_size ({})",
                t.replay_capacity, t.batch_size
            ));
        }
        Ok(())
    }

    /// Every rate, weight, noise scale and decay: a NaN or an infinity here would train NaN
    /// weights, and a negative one the wrong way.
    fn validate_rates(&self) -> Result<(), ConfigError> {
        let t = &self.td3;
        if !(t.preactivation_penalty.is_finite() && t.preactivation_penalty >= 0.0) {
            return invalid(format!(
                "td3.preactivation_penalty must be ≥ 0, got {}",
                t.preactivation_penalty
            ));
        }
        if !(self.constraint.penalty_weight.is_finite() && self.constraint.penalty_weight > 0.0) {
            return invalid(format!(
                "constraint.penalty_weight must be a positive number, got {}",
                self.constraint.penalty_weight
            ));
        }
        let c = &self.constraint;
        let positive = [
            ("td3.actor_lr", f64::from(t.actor_lr)),
            ("td3.critic_lr", f64::from(t.critic_lr)),
            ("constraint.surrogate_lr", f64::from(c.surrogate_lr)),
            ("constraint.library_lr", f64::from(c.library_lr)),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return invalid(format!("{key} must be a positive number, got {value}"));
            }
        }
        // T_max = inf is the unconstrained pendulum (the paper's TD3 "with no energy
        // penalty"); NaN, 0 and below leave no allowed kinetic energy.
        if c.tmax.is_nan() || c.tmax <= 0.0 {
            return invalid(format!(
                "constraint.tmax must be positive (inf: no bound), got {}",
                c.tmax
            ));
        }
        let non_negative = [
            ("td3.exploration_noise", f64::from(t.exploration_noise)),
            ("td3.target_noise", f64::from(t.target_noise)),
            ("td3.target_noise_clip", f64::from(t.target_noise_clip)),
            ("constraint.beta", f64::from(c.beta)),
            ("constraint.margin", c.margin),
            ("constraint.stlsq_threshold", f64::from(c.stlsq_threshold)),
        ];
        for (key, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return invalid(format!("{key} must be a number ≥ 0, got {value}"));
            }
        }
        let decades = t.exploration_decades;
        if !exploration_decades_valid(decades) {
            return invalid(format!(
                "td3.exploration_decades must lie in [0, {MAX_EXPLORATION_DECADES}], got {decades}"
            ));
        }
        // Decays multiply a rate: above 1 it grows without bound, at 0 learning stops.
        for (key, value) in [
            ("td3.lr_decay", t.lr_decay),
            ("td3.exploration_decay", t.exploration_decay),
        ] {
            if !(value > 0.0 && value <= 1.0) {
                return invalid(format!("{key} must lie in (0, 1], got {value}"));
            }
        }
        Ok(())
    }

    /// Checks the settings that depend on the problem's environment: the training margin
    /// must leave a non-empty band (`spec`'s constraint narrowed by it on each side).
    pub fn validate_for(&self, spec: &lcrl_physics::EnvSpec) -> Result<(), ConfigError> {
        // The library Sparse-LC-TD3 would build: its degree, its variables and its term
        // budget, refused here as bad input rather than when the agent is built.
        if self.agent == AgentKind::SparseLcTd3 {
            lcrl_agents::library::PolynomialLibrary::new(
                self.constraint.library.clone(),
                spec.obs_dim,
                spec.action_dim,
            )
            .map_err(|e| ConfigError::Invalid(format!("constraint.library: {e}")))?;
        }
        let band = spec.constraint;
        let narrowed = band.tightened(self.constraint.margin);
        // NaN bounds compare as no band too.
        if narrowed.lower.partial_cmp(&narrowed.upper) != Some(std::cmp::Ordering::Less) {
            return Err(ConfigError::Invalid(format!(
                "constraint.margin {} leaves no band: the band is [{}, {}] and the margin \
                 narrows it on each side; it must be below half the band's width",
                self.constraint.margin, band.lower, band.upper
            )));
        }
        Ok(())
    }
}

/// A fresh run identity ([`TrainConfig::run_id`]), from the operating system's generator.
pub fn new_run_id() -> String {
    format!("{:016x}", rand::random::<u64>())
}

/// Most updates per transition (`td3.updates_per_step`). The shipped problems use 1–4;
/// past this a transition waits minutes on the larger networks.
pub const MAX_UPDATES_PER_STEP: u32 = 1000;

/// Recursive overlay of TOML tables: `top` wins, sub-tables merge key by key.
fn merge(mut base: toml::Table, top: toml::Table) -> toml::Table {
    for (key, value) in top {
        match (base.remove(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => {
                base.insert(key, toml::Value::Table(merge(b, t)));
            }
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
    base
}

/// A refusal naming the offending key, as [`TrainConfig::validate`] gives it.
fn invalid(message: String) -> Result<(), ConfigError> {
    Err(ConfigError::Invalid(message))
}

/// The agent's shape and constraint for an environment.
pub fn agent_shape(spec: &lcrl_physics::EnvSpec, cfg: &TrainConfig) -> lcrl_agents::AgentShape {
    lcrl_agents::AgentShape {
        state_dim: spec.obs_dim,
        action_dim: spec.action_dim,
        reward_dim: spec.objective_names.len(),
        observable_dim: spec.observable_names.len(),
        constraint: spec.constraint.tightened(cfg.constraint.margin),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objective_names_round_trip_and_pareto_is_the_vector_objective() {
        for o in [
            Objective::Heat,
            Objective::Trip,
            Objective::Multi,
            Objective::Vector,
            Objective::Reward,
        ] {
            assert_eq!(parse_objective(objective_name(o)), Ok(o));
        }
        assert_eq!(parse_objective("pareto"), Ok(Objective::Vector));
        assert_eq!(parse_objective("vector"), Ok(Objective::Vector));
        assert!(parse_objective("hypervolume").is_err());

        let mut cfg = TrainConfig::defaults("8d", AgentKind::Td3);
        cfg.objective = Objective::Vector;
        let text = cfg.to_toml();
        assert!(text.contains("objective = \"pareto\""), "{text}");
        let back = TrainConfig::from_toml_over_defaults(&text, "config.toml", "8d", AgentKind::Td3)
            .expect("parses");
        assert_eq!(back, cfg);
        let bad = TrainConfig::from_toml_over_defaults(
            "objective = \"pareto-ish\"",
            "x.toml",
            "8d",
            AgentKind::Td3,
        );
        assert!(bad.is_err());
        cfg.eval.preferences = 1;
        assert!(cfg.validate().is_err());
    }

    #[test]
    fn pendulum_defaults_use_the_pendulum_library_and_round_trip() {
        for agent in [AgentKind::Td3, AgentKind::SparseLcTd3] {
            let cfg = TrainConfig::defaults("pendulum", agent);
            assert_eq!(cfg.constraint.library, LibraryConfig::pendulum());
            let text = cfg.to_toml();
            let back =
                TrainConfig::from_toml_over_defaults(&text, "config.toml", "pendulum", agent)
                    .expect("parses");
            assert_eq!(back, cfg, "{text}");
        }
        assert_eq!(
            TrainConfig::defaults("8d", AgentKind::SparseLcTd3)
                .constraint
                .library,
            LibraryConfig::cebaf()
        );
        // A file can turn the unit-circle reduction off.
        let cfg = TrainConfig::from_toml_over_defaults(
            "[constraint.library]\nunit_circle = []\n",
            "x.toml",
            "pendulum",
            AgentKind::SparseLcTd3,
        )
        .expect("parses");
        assert!(cfg.constraint.library.unit_circle.is_empty());
    }

    #[test]
    fn per_problem_defaults_are_valid_and_leave_8d_at_the_toolkit_settings() {
        let agents = [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3];
        for problem in ["8d", "16d", "32d", "north-linac", "pendulum"] {
            for agent in agents {
                let cfg = TrainConfig::defaults(problem, agent);
                cfg.validate()
                    .unwrap_or_else(|e| panic!("{problem} {agent:?}: {e}"));
                // A config file naming no key gives the same defaults.
                let from_file = TrainConfig::from_toml_over_defaults("", "x", problem, agent);
                assert_eq!(from_file.expect("empty file"), cfg);
            }
        }
        let toolkit = TrainConfig::defaults("8d", AgentKind::Td3);
        assert_eq!(toolkit.td3, Td3Config::default());
        assert_eq!(toolkit.constraint, ConstraintConfig::default());
        let large = TrainConfig::defaults("32d", AgentKind::LcTd3);
        assert_eq!(large.td3.lr_decay, 1.0);
        assert!(large.constraint.beta < toolkit.constraint.beta);
        assert!(large.td3.preactivation_penalty > 0.0);
        // TD3 explores less than the LC agents on the same problem.
        let td3 = TrainConfig::defaults("32d", AgentKind::Td3);
        assert!(td3.td3.exploration_noise < large.td3.exploration_noise);
        assert!(td3.constraint.penalty_weight < toolkit.constraint.penalty_weight);
    }

    #[test]
    fn invalid_penalty_weights_are_refused_naming_the_key() {
        let mut cfg = TrainConfig::defaults("32d", AgentKind::Td3);
        cfg.constraint.penalty_weight = 0.0;
        let e = cfg.validate().expect_err("κ = 0").to_string();
        assert!(e.contains("constraint.penalty_weight"), "{e}");
        let mut cfg = TrainConfig::defaults("32d", AgentKind::Td3);
        cfg.td3.preactivation_penalty = -1e-3;
        let e = cfg.validate().expect_err("c < 0").to_string();
        assert!(e.contains("td3.preactivation_penalty"), "{e}");
    }

    #[test]
    fn a_thread_count_other_than_one_or_two_is_refused_naming_it() {
        for threads in [0, 3] {
            let mut cfg = TrainConfig::defaults("8d", AgentKind::Td3);
            cfg.td3.threads = threads;
            let e = cfg.validate().expect_err("outside 1..=2").to_string();
            assert!(
                e.contains("td3.threads") && e.contains(&threads.to_string()),
                "{e}"
            );
        }
    }
}
