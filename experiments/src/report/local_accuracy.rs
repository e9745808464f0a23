//! The paper's local-accuracy study ("Learnable physics surrogate functions enhance
//! performance for high-dimensional action space"): how well a trained agent's critic and
//! surrogate know the landscape around the configuration the agent chose.
//!
//! For each of a fixed set of start states (the evaluation states `eval.seed + i`) the
//! trained policy picks `a* = π(s)`. For each distance δ (log-spaced in [0.05, 5], in
//! normalised action units) random actions `a = clip(a* + δ u, −1, 1)`, `u` uniform on the
//! unit sphere, are scored by the simulator and by the agent:
//!
//! - critic: `|Q1(s, a) − R(s, a)| / max(|R(s, a)|, 1)`, with `R` what the critic was trained
//!   to predict for this one-step episode: the objective reward, plus `κ C(E)` (with the
//!   training band) for TD3, which carries the constraint in its reward. Rewards are
//!   normalised by the hypervolume box (docs/physics.md), so near the optimum `|R|` goes to 0;
//!   the floor of 1 (the box's span) keeps the ratio finite there **(ours)**;
//! - surrogate (LC agents): `|Ô(s, a) − E(s, a)| / |E(s, a)|`, the measure `metrics.csv`'s
//!   `surrogate_error` uses.
//!
//! Means and standard deviations are over all states and samples of a δ. The clip keeps
//! critic and simulator on the same actions (the simulator clips too), so at large δ the
//! actual distance can be less than δ.

use std::path::Path;

use lcrl_nn::{Activation, Mlp};
use lcrl_physics::registry::{EnvOptions, build_env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::ReportError;
use super::checkpoint::Checkpoint;
use lcrl_agents::config::AgentKind;
use lcrl_agents::library::PolynomialLibrary;
use lcrl_training::config::TrainConfig;
use lcrl_training::config::agent_shape;

#[derive(Debug, Clone, PartialEq)]
pub struct LocalAccuracyOptions {
    pub deltas: Vec<f64>,
    /// Start states (evaluation states `eval.seed + i`).
    pub states: usize,
    /// Random actions per state and δ.
    pub samples: usize,
    pub seed: u64,
}

impl Default for LocalAccuracyOptions {
    fn default() -> Self {
        Self {
            deltas: log_spaced(0.05, 5.0, 12),
            states: 8,
            samples: 16,
            seed: 0,
        }
    }
}

/// `n` values from `lo` to `hi` (both included), evenly spaced in `log δ`.
pub fn log_spaced(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![lo],
        _ => (0..n)
            .map(|k| lo * (hi / lo).powf(k as f64 / (n - 1) as f64))
            .collect(),
    }
}

/// Mean and standard deviation of a sample (population std; 0 for fewer than two values).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// The study's result at one δ.
#[derive(Debug, Clone, PartialEq)]
pub struct AccuracyPoint {
    pub delta: f64,
    pub critic_mean: f64,
    pub critic_std: f64,
    /// NaN for TD3 (no surrogate).
    pub surrogate_mean: f64,
    pub surrogate_std: f64,
    /// Fraction of the sampled configurations inside the true energy band.
    pub in_band: f64,
    pub samples: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LocalAccuracy {
    pub agent: AgentKind,
    pub points: Vec<AccuracyPoint>,
}

impl LocalAccuracy {
    pub const CSV_HEADER: &'static str = "delta,critic_rel_error,critic_rel_error_std,surrogate_rel_error,surrogate_rel_error_std,in_band,samples";

    pub fn to_csv(&self) -> String {
        let header: Vec<&str> = Self::CSV_HEADER.split(',').collect();
        lcrl_training::metrics::csv_text(&header, self.records())
    }

    /// The study's rows, one per δ, in the columns of [`Self::CSV_HEADER`] (a value the
    /// agent does not have, as TD3's surrogate error, is an empty field).
    pub fn records(&self) -> impl Iterator<Item = [String; 7]> + '_ {
        let f = |x: f64| {
            if x.is_finite() {
                format!("{x:.6e}")
            } else {
                String::new()
            }
        };
        self.points.iter().map(move |p| {
            [
                f(p.delta),
                f(p.critic_mean),
                f(p.critic_std),
                f(p.surrogate_mean),
                f(p.surrogate_std),
                f(p.in_band),
                p.samples.to_string(),
            ]
        })
    }

    /// The studies in a report's `local-accuracy-*.csv` (columns `agent,trial,` then
    /// [`Self::CSV_HEADER`]), per (agent, trial) in the file's order: a report can be redrawn
    /// from it where the checkpoints that made it are gone.
    pub fn read_report_csv(path: &Path) -> Result<Vec<(String, usize, Self)>, ReportError> {
        let bad = |line: usize, message: String| ReportError::Csv {
            path: path.to_path_buf(),
            line: line as u64,
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|error| ReportError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let mut lines = text.lines().enumerate();
        let expected = format!("agent,trial,{}", Self::CSV_HEADER);
        match lines.next() {
            Some((_, h)) if h.trim() == expected => {}
            _ => return Err(bad(1, format!("the header is not {expected:?}"))),
        }
        let mut out: Vec<(String, usize, Self)> = Vec::new();
        for (k, line) in lines {
            if line.trim().is_empty() {
                continue;
            }
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            if cells.len() != 9 {
                return Err(bad(k + 1, format!("{} cells, expected 9", cells.len())));
            }
            let agent = [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3]
                .into_iter()
                .find(|a| a.name() == cells[0])
                .ok_or_else(|| bad(k + 1, format!("unknown agent {:?}", cells[0])))?;
            let trial: usize = cells[1]
                .parse()
                .map_err(|_| bad(k + 1, format!("trial {:?} is not a number", cells[1])))?;
            // Empty cells are values the agent does not have (TD3's surrogate).
            let num = |c: &str| -> Result<f64, ReportError> {
                if c.is_empty() {
                    Ok(f64::NAN)
                } else {
                    c.parse()
                        .map_err(|_| bad(k + 1, format!("{c:?} is not a number")))
                }
            };
            let point = AccuracyPoint {
                delta: num(cells[2])?,
                critic_mean: num(cells[3])?,
                critic_std: num(cells[4])?,
                surrogate_mean: num(cells[5])?,
                surrogate_std: num(cells[6])?,
                in_band: num(cells[7])?,
                samples: cells[8]
                    .parse()
                    .map_err(|_| bad(k + 1, format!("samples {:?} is not a number", cells[8])))?,
            };
            match out
                .iter_mut()
                .find(|(a, t, _)| a == cells[0] && *t == trial)
            {
                Some((_, _, study)) => study.points.push(point),
                None => out.push((
                    cells[0].to_string(),
                    trial,
                    Self {
                        agent,
                        points: vec![point],
                    },
                )),
            }
        }
        Ok(out)
    }
}

/// The agent's surrogate of the constrained observable, restored from the checkpoint.
enum RestoredSurrogate {
    /// LC-TD3: `Ô = mean + std · net(s, a)`.
    Neural { net: Mlp, mean: f32, std: f32 },
    /// Sparse-LC-TD3: `Ô = L(s, a) w`.
    Library {
        library: PolynomialLibrary,
        w: Vec<f32>,
    },
}

impl RestoredSurrogate {
    fn predict(&self, s: &[f32], a: &[f32], input: &mut Vec<f32>) -> Result<f64, ReportError> {
        let nn = |e: lcrl_nn::NnError| ReportError::Study(e.to_string());
        match self {
            Self::Neural { net, mean, std } => {
                input.clear();
                input.extend_from_slice(s);
                input.extend_from_slice(a);
                let mut z = [0.0f32];
                net.act(input, &mut z).map_err(nn)?;
                Ok(f64::from(*mean) + f64::from(*std) * f64::from(z[0]))
            }
            Self::Library { library, w } => {
                let mut o = [0.0f32];
                library
                    .predict(w, s, a, 1, &mut o)
                    .map_err(|e| ReportError::Study(e.to_string()))?;
                Ok(f64::from(o[0]))
            }
        }
    }
}

/// Runs the study for a trained agent: its configuration (the run's `config.toml`) and its
/// checkpoint. Only for one-step (CEBAF) problems and single-objective agents, whose
/// critic's target is the step's reward; anything else is [`ReportError::NotApplicable`].
pub fn local_accuracy(
    cfg: &TrainConfig,
    checkpoint: &Checkpoint,
    opts: &LocalAccuracyOptions,
) -> Result<LocalAccuracy, ReportError> {
    let (mut env, _) = build_env(&EnvOptions {
        problem: &cfg.problem,
        table: cfg.table.as_deref(),
        objective: Some(cfg.objective),
        seed: cfg.eval.seed,
        t_max: None,
    })
    .map_err(|e| ReportError::NotApplicable(e.to_string()))?;
    let spec = env.spec().clone();
    if spec.episode_len != 1 {
        return Err(ReportError::NotApplicable(format!(
            "{}: the study needs one-step episodes (the critic's target is then the reward)",
            cfg.problem
        )));
    }
    if spec.objective_names.len() != 1 {
        return Err(ReportError::NotApplicable(
            "the study is for single-objective agents".into(),
        ));
    }
    let (sd, ad) = (spec.obs_dim, spec.action_dim);
    let actor = checkpoint.mlp("actor", Activation::Tanh)?;
    let critic = checkpoint.mlp("critic1", Activation::Identity)?;
    if actor.layout().input_dim() != sd
        || actor.layout().output_dim() != ad
        || critic.layout().input_dim() != sd + ad
        || critic.layout().output_dim() != 1
    {
        return Err(ReportError::NotApplicable(format!(
            "the checkpoint's actor ({} → {}) and critic ({} → {}) do not fit {sd} states and \
             {ad} actions (a conditional multi-objective agent?)",
            actor.layout().input_dim(),
            actor.layout().output_dim(),
            critic.layout().input_dim(),
            critic.layout().output_dim()
        )));
    }
    let surrogate = match cfg.agent {
        AgentKind::Td3 => None,
        AgentKind::LcTd3 => {
            let net = checkpoint.mlp("surrogate", Activation::Identity)?;
            let (mean, std) = match checkpoint.tensor("surrogate.target_scale") {
                Some((_, &[mean, std])) => (mean, std),
                // Never fitted: the identity map, as the agent itself would use.
                _ => (0.0, 1.0),
            };
            Some(RestoredSurrogate::Neural { net, mean, std })
        }
        AgentKind::SparseLcTd3 => {
            let library = PolynomialLibrary::new(cfg.constraint.library.clone(), sd, ad)
                .map_err(|e| ReportError::Study(e.to_string()))?;
            let (_, w) = checkpoint.tensor("library.weights").ok_or_else(|| {
                ReportError::Study("the checkpoint has no library.weights".into())
            })?;
            if w.len() != library.len() {
                return Err(ReportError::Study(format!(
                    "library.weights has {} values, the library {} terms",
                    w.len(),
                    library.len()
                )));
            }
            Some(RestoredSurrogate::Library {
                library,
                w: w.to_vec(),
            })
        }
    };
    // What the critic learned to predict: TD3's reward carries κ C with the training band.
    let td3_penalty = lcrl_agents::td3::penalty(
        &agent_shape(&spec, cfg).constraint,
        cfg.constraint.penalty_weight,
    );
    let true_band = spec.constraint;
    let k = true_band.observable;

    let study = |e: &dyn std::fmt::Display| ReportError::Study(e.to_string());
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let starts: Vec<Vec<f64>> = (0..opts.states)
        .map(|i| env.reset(Some(cfg.eval.seed + i as u64)))
        .collect::<Result<_, _>>()
        .map_err(|e| study(&e))?;
    let mut points = Vec::with_capacity(opts.deltas.len());
    let (mut a_star, mut a, mut u) = (vec![0.0f32; ad], vec![0.0f32; ad], vec![0.0f64; ad]);
    let (mut env_action, mut input, mut q) = (Vec::new(), Vec::new(), [0.0f32]);
    for &delta in &opts.deltas {
        let (mut critic_err, mut surrogate_err, mut inside) = (Vec::new(), Vec::new(), 0usize);
        for start in &starts {
            let s: Vec<f32> = start.iter().map(|&x| x as f32).collect();
            actor.act(&s, &mut a_star).map_err(|e| study(&e))?;
            for _ in 0..opts.samples {
                // A direction uniform on the sphere: a normalised Gaussian vector.
                for x in &mut u {
                    *x = StandardNormal.sample(&mut rng);
                }
                let norm = u.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
                for ((ai, &a0), &ui) in a.iter_mut().zip(&a_star).zip(&u) {
                    *ai = (f64::from(a0) + delta * ui / norm).clamp(-1.0, 1.0) as f32;
                }
                env.reset_to(start).map_err(|e| study(&e))?;
                lcrl_physics::to_env_units(
                    &a,
                    &spec.action_low,
                    &spec.action_high,
                    &mut env_action,
                );
                let step = env.step(&env_action).map_err(|e| study(&e))?;
                let o = step.observables[k];
                let mut target = step.reward[0];
                if cfg.agent == AgentKind::Td3 {
                    target += td3_penalty.value(o);
                }
                input.clear();
                input.extend_from_slice(&s);
                input.extend_from_slice(&a);
                critic.act(&input, &mut q).map_err(|e| study(&e))?;
                critic_err.push((f64::from(q[0]) - target).abs() / target.abs().max(1.0));
                if let Some(sur) = &surrogate {
                    let pred = sur.predict(&s, &a, &mut input)?;
                    surrogate_err.push((pred - o).abs() / o.abs().max(1e-6));
                }
                inside += usize::from(true_band.contains(o));
            }
        }
        let (critic_mean, critic_std) = mean_std(&critic_err);
        let (surrogate_mean, surrogate_std) = mean_std(&surrogate_err);
        points.push(AccuracyPoint {
            delta,
            critic_mean,
            critic_std,
            surrogate_mean,
            surrogate_std,
            in_band: inside as f64 / critic_err.len().max(1) as f64,
            samples: critic_err.len(),
        });
    }
    Ok(LocalAccuracy {
        agent: cfg.agent,
        points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_agents::library::{CONSTANT_NAME, action_variable_name};
    use lcrl_physics::Problem;
    use std::path::Path;

    /// A freshly built agent's checkpoint with some tensors replaced.
    fn checkpoint_with(cfg: &TrainConfig, replace: &dyn Fn(&str, &mut Vec<f32>)) -> Checkpoint {
        let (env, _) = build_env(&EnvOptions {
            problem: &cfg.problem,
            objective: Some(cfg.objective),
            ..EnvOptions::default()
        })
        .unwrap();
        let agent = cfg.build_agent(&agent_shape(env.spec(), cfg)).unwrap();
        let mut tensors = agent.tensors();
        for (name, _, values) in &mut tensors {
            replace(name, values);
        }
        let data = lcrl_nn::policy_file::write_tensors(&tensors, Vec::new()).unwrap();
        Checkpoint::from_bytes(&data, Path::new("test")).unwrap()
    }

    fn quick() -> LocalAccuracyOptions {
        LocalAccuracyOptions {
            deltas: log_spaced(0.05, 5.0, 4),
            states: 3,
            samples: 6,
            seed: 1,
        }
    }

    #[test]
    fn the_exact_energy_model_as_library_weights_has_no_surrogate_error() {
        let cfg = TrainConfig::defaults("8d", AgentKind::SparseLcTd3);
        let problem = Problem::by_name("8d").unwrap();
        let (intercept, coefs) = problem.shipped_table().unwrap().energy_equation();
        let library = PolynomialLibrary::new(cfg.constraint.library.clone(), 8, 8).unwrap();
        let names = library.term_names();
        let exact_weights = |shift: f64| -> Vec<f32> {
            names
                .iter()
                .map(|n| {
                    if n == CONSTANT_NAME {
                        (intercept + shift) as f32
                    } else {
                        (0..8)
                            .find(|&i| *n == action_variable_name(i))
                            .map_or(0.0, |i| coefs[i] as f32)
                    }
                })
                .collect()
        };
        let with = |shift: f64| {
            let w = exact_weights(shift);
            checkpoint_with(&cfg, &move |name, values| {
                if name == "library.weights" {
                    *values = w.clone();
                }
            })
        };
        let exact = local_accuracy(&cfg, &with(0.0), &quick()).unwrap();
        assert_eq!(exact.points.len(), 4);
        for p in &exact.points {
            assert_eq!(p.samples, 18);
            assert!(p.surrogate_mean < 1e-5, "{p:?}");
        }
        // Intercept off by 0.5 MeV: the error is 0.5 / E, and E lies within the linac's range
        // intercept ± Σ|coef| (12.0 to 28.1 MeV on 8d).
        let span: f64 = coefs.iter().map(|c| c.abs()).sum();
        let shifted = local_accuracy(&cfg, &with(0.5), &quick()).unwrap();
        for p in &shifted.points {
            let (lo, hi) = (0.5 / (intercept + span), 0.5 / (intercept - span));
            assert!(p.surrogate_mean >= lo && p.surrogate_mean <= hi, "{p:?}");
        }
        // Farther from the chosen configuration, fewer configurations stay in the band.
        assert!(exact.points[0].in_band >= exact.points[3].in_band);
    }

    #[test]
    fn a_zero_critic_is_wrong_by_the_whole_penalised_reward() {
        // Q1 ≡ 0: the error is |R| / max(|R|, 1), at most 1, and 1 wherever TD3's penalty
        // makes |R| ≥ 1 — almost everywhere at δ = 5, far outside the energy band.
        let cfg = TrainConfig::defaults("8d", AgentKind::Td3);
        let ckpt = checkpoint_with(&cfg, &|name, values| {
            if name.starts_with("critic1.") {
                values.iter_mut().for_each(|v| *v = 0.0);
            }
        });
        let study = local_accuracy(&cfg, &ckpt, &quick()).unwrap();
        for p in &study.points {
            assert!(p.critic_mean <= 1.0 + 1e-12, "{p:?}");
            assert!(p.surrogate_mean.is_nan(), "TD3 has no surrogate");
        }
        let far = study.points.last().unwrap();
        assert!(far.critic_mean > 0.8, "{far:?}");
        // A critic from another layout is refused, not misread.
        let cfg_pendulum = TrainConfig::defaults("pendulum", AgentKind::Td3);
        assert!(matches!(
            local_accuracy(&cfg_pendulum, &ckpt, &quick()),
            Err(ReportError::NotApplicable(_))
        ));
    }

    #[test]
    fn td3s_critic_is_scored_against_its_penalty_weight() {
        // Q1 ≡ 0 again: the error is |r + κ C| / max(|r + κ C|, 1), so a study that left κ
        // out would give the same numbers for every κ.
        let mut cfg = TrainConfig::defaults("8d", AgentKind::Td3);
        let ckpt = checkpoint_with(&cfg, &|name, values| {
            if name.starts_with("critic1.") {
                values.iter_mut().for_each(|v| *v = 0.0);
            }
        });
        let means = |cfg: &TrainConfig| -> Vec<f64> {
            let study = local_accuracy(cfg, &ckpt, &quick()).unwrap();
            study.points.iter().map(|p| p.critic_mean).collect()
        };
        cfg.constraint.penalty_weight = 1.0;
        let paper = means(&cfg);
        cfg.constraint.penalty_weight = 1e-3;
        let weak = means(&cfg);
        assert!(
            paper.iter().zip(&weak).any(|(p, w)| (p - w).abs() > 0.05),
            "κ = 1: {paper:?}, κ = 0.001: {weak:?}"
        );
    }

    #[test]
    fn deltas_are_log_spaced_between_the_ends() {
        let d = log_spaced(0.05, 5.0, 5);
        assert!((d[0] - 0.05).abs() < 1e-12 && (d[4] - 5.0).abs() < 1e-12);
        // Constant ratio: (5 / 0.05)^(1/4) = √10.
        for w in d.windows(2) {
            assert!((w[1] / w[0] - 10f64.sqrt()).abs() < 1e-12);
        }
        assert_eq!(log_spaced(1.0, 2.0, 1), [1.0]);
    }

    #[test]
    fn mean_std_of_a_known_sample() {
        let (m, s) = mean_std(&[1.0, 3.0]);
        assert_eq!((m, s), (2.0, 1.0));
        assert!(mean_std(&[]).0.is_nan());
    }
}
