//! Reading a run's `checkpoint.safetensors` back into networks: every agent tensor by name
//! (`actor.layers.N.weight`/`bias`, `critic1…`, `surrogate…`, `surrogate.target_scale`,
//! `library.weights`), f32, as `train::checkpoint_bytes` writes them.
//!
//! A network's layer sizes are read off its weight shapes; its activations are the
//! learner's convention (`Layout::mlp`: ReLU after every hidden layer, and the output
//! activation the caller names: tanh for an actor, identity for a critic or surrogate).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lcrl_nn::{Activation, Layout, Mlp};
use safetensors::{Dtype, SafeTensors};

use super::ReportError;

#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub path: PathBuf,
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    pub metadata: BTreeMap<String, String>,
}

impl Checkpoint {
    pub fn read(path: &Path) -> Result<Self, ReportError> {
        let bytes = std::fs::read(path).map_err(|error| ReportError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses safetensors bytes; `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, ReportError> {
        let err = |message: String| ReportError::Checkpoint {
            path: path.to_path_buf(),
            message,
        };
        let st = SafeTensors::deserialize(bytes).map_err(|e| err(e.to_string()))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != Dtype::F32 {
                return Err(err(format!("tensor {name} is {:?}, not F32", view.dtype())));
            }
            let values: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            tensors.insert(name, (view.shape().to_vec(), values));
        }
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| err(e.to_string()))?;
        let metadata = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
            metadata,
        })
    }

    /// A tensor's shape and values.
    pub fn tensor(&self, name: &str) -> Option<(&[usize], &[f32])> {
        self.tensors
            .get(name)
            .map(|(shape, v)| (shape.as_slice(), v.as_slice()))
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The network stored under `prefix.` (`prefix.layers.0.weight`, `prefix.layers.0.bias`,
    /// …), with ReLU hidden layers and `output` after the last.
    pub fn mlp(&self, prefix: &str, output: Activation) -> Result<Mlp, ReportError> {
        let err = |message: String| ReportError::Checkpoint {
            path: self.path.clone(),
            message: format!("network {prefix}: {message}"),
        };
        let mut sizes = Vec::new();
        let mut layer = 0;
        while let Some((shape, _)) = self.tensor(&format!("{prefix}.layers.{layer}.weight")) {
            let [outputs, inputs] = shape else {
                return Err(err(format!("layer {layer}'s weight has shape {shape:?}")));
            };
            match sizes.last() {
                None => sizes.push(*inputs),
                Some(&prev) if prev == *inputs => {}
                Some(&prev) => {
                    return Err(err(format!(
                        "layer {layer} reads {inputs} values, the layer before writes {prev}"
                    )));
                }
            }
            sizes.push(*outputs);
            layer += 1;
        }
        if layer == 0 {
            return Err(err("no such network in the checkpoint".into()));
        }
        let (inputs, outputs) = (sizes[0], sizes[sizes.len() - 1]);
        let layout = Layout::mlp(inputs, &sizes[1..sizes.len() - 1], outputs, output)
            .map_err(|e| err(e.to_string()))?;
        let mut params = vec![0.0f32; layout.param_count()];
        for t in layout.tensors() {
            let name = format!("{prefix}.{}", t.name);
            let (shape, values) = self
                .tensor(&name)
                .ok_or_else(|| err(format!("missing {name}")))?;
            if shape != t.shape.as_slice() || values.len() != t.len() {
                return Err(err(format!(
                    "{name} has shape {shape:?}, expected {:?}",
                    t.shape
                )));
            }
            params[t.range()].copy_from_slice(values);
        }
        Mlp::from_params(layout, &params).map_err(|e| err(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::{self, AgentShape};
    use crate::config::{AgentKind, TrainConfig};
    use crate::train::checkpoint_bytes;
    use lcrl_physics::BandConstraint;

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
        let mut agent = agents::build(&cfg, &shape()).unwrap();
        let bytes = checkpoint_bytes(agent.as_ref(), vec![("k".into(), "v".into())]).unwrap();
        let ckpt = Checkpoint::from_bytes(&bytes, Path::new("mem")).unwrap();
        assert_eq!(ckpt.metadata.get("k").map(String::as_str), Some("v"));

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
