//! The memory a run will need (networks, their workspaces, the replay buffer and the
//! evaluation), checked against what the machine has before anything is written.

use lcrl_agents::config::AgentKind;
use lcrl_agents::preference_dim;
use lcrl_physics::EnvSpec;

use crate::config::{ConfigError, TrainConfig, agent_shape};

/// What a run allocates, in bytes, at the least: the replay buffer, the networks with their
/// target copies, gradients and Adam moments, and one batch workspace per network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryNeed {
    pub replay: f64,
    pub networks: f64,
    pub workspaces: f64,
    /// The evaluation's start states and the rows it records, per configuration (and per
    /// preference, for Pareto runs).
    pub evaluation: f64,
}

impl MemoryNeed {
    pub fn total(&self) -> f64 {
        self.replay + self.networks + self.workspaces + self.evaluation
    }
}

/// [`MemoryNeed`] of `cfg` on an environment of `spec`. In f64, so that absurd sizes give a
/// large number rather than an overflow.
pub fn memory_need(cfg: &TrainConfig, spec: &EnvSpec) -> MemoryNeed {
    const F32: f64 = 4.0;
    let shape = agent_shape(spec, cfg);
    let (sd, ad, rd, od) = (
        shape.state_dim as f64,
        shape.action_dim as f64,
        shape.reward_dim as f64,
        shape.observable_dim as f64,
    );
    let kd = preference_dim(shape.reward_dim) as f64;
    let layers = |inputs: f64, hidden: &[usize], outputs: f64| {
        let mut sizes = vec![inputs];
        sizes.extend(hidden.iter().map(|&h| h as f64));
        sizes.push(outputs);
        let params: f64 = sizes.windows(2).map(|w| (w[0] + 1.0) * w[1]).sum();
        let widest = sizes.iter().copied().fold(0.0, f64::max);
        // Activations of every layer, and the two widest-layer buffers of a Workspace.
        let workspace = cfg.td3.batch_size as f64 * (sizes.iter().sum::<f64>() + 2.0 * widest);
        (params, workspace)
    };
    let (actor, actor_ws) = layers(sd + kd, &cfg.td3.hidden, ad);
    let (critic, critic_ws) = layers(sd + ad + kd, &cfg.td3.hidden, rd);
    // Parameters, target copy, gradient, Adam's m and v.
    let mut networks = 5.0 * (actor + 2.0 * critic);
    let mut workspaces = actor_ws + 2.0 * critic_ws;
    if cfg.agent == AgentKind::LcTd3 {
        let (surrogate, surrogate_ws) = layers(sd + ad, &cfg.constraint.surrogate_hidden, od);
        networks += 4.0 * surrogate;
        workspaces += surrogate_ws;
    }
    let capacity = cfg.td3.replay_capacity.min(cfg.steps as usize).max(1) as f64;
    let row = 2.0 * sd + ad + rd + od + kd + 1.0;
    const F64: f64 = 8.0;
    let evaluated = cfg.eval.configurations as f64 * (cfg.eval.preferences.max(1) as f64);
    MemoryNeed {
        replay: F32 * capacity * row,
        networks: F32 * networks,
        workspaces: F32 * workspaces,
        evaluation: F64 * evaluated * (2.0 * sd + ad + rd + od),
    }
}

/// The memory this machine has available for a new process, in bytes: `MemAvailable` of
/// /proc/meminfo; `None` where it cannot be read (then no run is refused for its size).
pub fn available_memory() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}

/// Refuses a run whose [`memory_need`] exceeds `available` bytes, naming the sizes, before
/// anything is allocated (an allocation that fails aborts the process).
pub fn check_memory(
    cfg: &TrainConfig,
    spec: &EnvSpec,
    available: Option<f64>,
) -> Result<(), ConfigError> {
    let Some(available) = available else {
        return Ok(());
    };
    let need = memory_need(cfg, spec);
    if need.total() <= available {
        return Ok(());
    }
    let gib = |b: f64| format!("{:.3} GiB", b / f64::from(1u32 << 30));
    Err(ConfigError::Invalid(format!(
        "the run needs about {} of memory and this machine has {} available \
             (MemAvailable): td3.hidden {:?} and td3.batch_size {} take {} for the networks \
             and {} for their batch workspaces, td3.replay_capacity {} (of {} steps) {} for \
             the replay buffer, eval.configurations {} {} for the evaluations; choose \
             smaller sizes",
        gib(need.total()),
        gib(available),
        cfg.td3.hidden,
        cfg.td3.batch_size,
        gib(need.networks),
        gib(need.workspaces),
        cfg.td3.replay_capacity,
        cfg.steps,
        gib(need.replay),
        cfg.eval.configurations,
        gib(need.evaluation),
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::setup;
    use lcrl_agents::config::AgentKind;

    #[test]
    fn memory_need_counts_networks_workspaces_and_the_replay_buffer() {
        let cfg = TrainConfig::defaults("8d", AgentKind::Td3);
        let spec = setup(&cfg).expect("8d").spec;
        let need = memory_need(&cfg, &spec);
        // Actor 8 → 256 → 256 → 8 and two critics 16 → 256 → 256 → 1: 5 copies each.
        let (actor, critic) = (9 * 256 + 257 * 256 + 257 * 8, 17 * 256 + 257 * 256 + 257);
        assert_eq!(need.networks, 4.0 * 5.0 * f64::from(actor + 2 * critic));
        // 15,000 steps of rows s, a, r, s', done, three observables.
        assert_eq!(
            need.replay,
            4.0 * 15_000.0 * f64::from(8 + 8 + 1 + 8 + 1 + 3)
        );
        assert!(need.workspaces > 0.0);
        check_memory(&cfg, &spec, Some(need.total())).expect("fits exactly");
        check_memory(&cfg, &spec, None).expect("unknown: not refused");
        let e = check_memory(&cfg, &spec, Some(need.total() - 1.0))
            .expect_err("one byte short")
            .to_string();
        assert!(
            e.contains("td3.hidden [256, 256]") && e.contains("td3.batch_size 256"),
            "{e}"
        );
    }
}
