//! Reading a run's `checkpoint.safetensors` back into networks: every agent tensor by name
//! (`actor.layers.N.weight`/`bias`, `critic1…`, `surrogate…`, `surrogate.target_scale`,
//! `library.weights`), f32, as `train::checkpoint_bytes` writes them.
//!
//! A network's layer sizes are read off its weight shapes; its activations are the
//! learner's convention (`Layout::mlp`: ReLU after every hidden layer, and the output
//! activation the caller names: tanh for an actor, identity for a critic or surrogate).

/// A checkpoint's tensors and metadata ([`lcrl_nn::policy_file`] reads them).
pub type Checkpoint = lcrl_nn::TensorFile;

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_agents::AgentShape;
    use lcrl_agents::config::AgentKind;
    use lcrl_nn::{Activation, PolicyFile};
    use lcrl_physics::BandConstraint;
    use lcrl_training::config::TrainConfig;
    use lcrl_training::run::{PolicyIo, checkpoint_bytes};
    use std::path::Path;

    fn shape() -> AgentShape {
        AgentShape {
            state_dim: 3,
            action_dim: 2,
            reward_dim: 1,
            observable_dim: 3,
            constraint: BandConstraint {
                observable: 0,
                lower: -1.0,
                upper: 1.0,
                weight: 5.0,
            },
        }
    }

    #[test]
    fn networks_round_trip_through_the_checkpoint() {
        let mut cfg = TrainConfig::defaults("8d", AgentKind::LcTd3);
        cfg.td3.hidden = vec![7, 5];
        cfg.constraint.surrogate_hidden = vec![4];
        let mut agent = cfg.build_agent(&shape()).unwrap();
        let io = PolicyIo {
            inputs: vec!["s0".into(), "s1".into(), "s2".into()],
            outputs: vec!["c0".into(), "c1".into()],
            low: vec![3.0, 4.0],
            high: vec![10.0, 12.0],
            units: "MV/m",
        };
        let bytes = checkpoint_bytes(agent.as_ref(), &cfg, &io, 0xabc, 500).unwrap();
        let ckpt = Checkpoint::from_bytes(&bytes, Path::new("mem")).unwrap();
        let meta = |k: &str| ckpt.metadata.get(k).map(String::as_str);
        assert_eq!(meta("problem"), Some("8d"));
        assert_eq!(meta("agent"), Some("lc-td3"));
        assert_eq!(meta("objective"), Some("heat"));
        assert_eq!(meta("step"), Some("500"));
        assert_eq!(meta("table_hash"), Some("0000000000000abc"));
        assert_eq!(meta("lcrl.version"), Some(env!("CARGO_PKG_VERSION")));
        // The card describes the very policy the agent runs.
        let file = PolicyFile::from_tensors(&ckpt).unwrap();
        assert_eq!(file.card.sizes, vec![3, 7, 5, 2]);
        assert_eq!(file.card.inputs, io.inputs);
        assert_eq!(
            (
                file.card.action_low.clone(),
                file.card.action_units.as_str()
            ),
            (io.low.clone(), "MV/m")
        );
        assert_eq!(file.policy.params(), agent.policy().params());

        // The restored actor acts as the agent's own policy does.
        let actor = ckpt.mlp("actor", Activation::Tanh).unwrap();
        assert_eq!(actor.params(), agent.policy().params());
        let s = [0.3f32, -0.2, 0.9];
        let (mut a1, mut a2) = ([0.0f32; 2], [0.0f32; 2]);
        actor.act(&s, &mut a1).unwrap();
        agent.policy().act(&s, &mut a2).unwrap();
        assert_eq!(a1, a2);

        // The restored critic gives the agent's Q1 on [s, a].
        let critic = ckpt.mlp("critic1", Activation::Identity).unwrap();
        assert_eq!(critic.layout().sizes(), &[5, 7, 5, 1]);
        let mut q = [0.0f32];
        critic.act(&[0.3, -0.2, 0.9, 0.5, -0.5], &mut q).unwrap();
        let q_agent = agent.critic_value(&s, &[0.5, -0.5], 1).unwrap();
        assert!((q[0] - q_agent[0]).abs() < 1e-6, "{q:?} vs {q_agent:?}");

        assert!(ckpt.mlp("nothing", Activation::Identity).is_err());
        assert!(Checkpoint::from_bytes(b"not a checkpoint", Path::new("x")).is_err());
    }
}
