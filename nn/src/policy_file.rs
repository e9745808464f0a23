//! Networks in safetensors files, and the policy card that makes a checkpoint self-describing.
//!
//! A run's `checkpoint.safetensors` holds every network as f32 tensors named
//! `<net>.layers.<i>.weight` (shape `[outputs, inputs]`) and `<net>.layers.<i>.bias`. Its
//! string metadata carries a [`PolicyCard`] under `policy.*` and `action.*` keys: what a
//! program needs to run the policy without lcrl — the layer sizes and activations, the input
//! order, the output names and the scaling of an action to physical units. Other keys
//! (problem, agent, table hash, …) belong to whoever writes the file and are kept as they are.
//!
//! The keys' values are JSON where they are lists, so any language reads them with its JSON
//! parser:
//!
//! | key | value |
//! |---|---|
//! | `lcrl.format` | [`FORMAT`] |
//! | `policy.network` | tensor-name prefix of the policy, `actor` |
//! | `policy.sizes` | `[inputs, hidden…, outputs]` |
//! | `policy.activations` | one per layer: `"relu"`, `"tanh"` or `"identity"` |
//! | `policy.inputs` | the name of each input, in order |
//! | `policy.outputs` | the name of each output (a cavity, a torque) |
//! | `action.low`, `action.high` | physical range of each output |
//! | `action.units` | units of `action.low`/`action.high` |
//! | `action.scaling` | the formula below, as text |
//!
//! The policy's output `a` lies in `[-1, 1]`; the setting it asks for is
//! `low + (clip(a, -1, 1) + 1) / 2 · (high − low)` ([`PolicyCard::to_physical`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::{Activation, Layout, Mlp};

/// Value of the `lcrl.format` key of a self-describing checkpoint.
pub const FORMAT: &str = "lcrl-policy/1";

/// Why a safetensors file or its policy card cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PolicyFileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a safetensors file: {message}")]
    NotSafetensors { path: PathBuf, message: String },
    #[error("{path}: tensor {name}: {message}")]
    Tensor {
        path: PathBuf,
        name: String,
        message: String,
    },
    #[error(
        "{path}: no policy card (metadata key {key} missing): written by an lcrl older than \
         self-describing checkpoints; retrain, or evaluate it with `learner evaluate`, which \
         knows the run's configuration"
    )]
    NoCard { path: PathBuf, key: &'static str },
    #[error("{path}: policy card key {key}: {message}")]
    Card {
        path: PathBuf,
        key: &'static str,
        message: String,
    },
    #[error("cannot write safetensors: {0}")]
    Write(String),
}

/// The f32 tensors and the metadata of a safetensors file.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorFile {
    pub path: PathBuf,
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    pub metadata: BTreeMap<String, String>,
}

impl TensorFile {
    pub fn read(path: &Path) -> Result<Self, PolicyFileError> {
        let bytes = std::fs::read(path).map_err(|source| PolicyFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses safetensors bytes (every tensor f32); `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, PolicyFileError> {
        let not_st = |message: String| PolicyFileError::NotSafetensors {
            path: path.to_path_buf(),
            message,
        };
        let st = SafeTensors::deserialize(bytes).map_err(|e| not_st(e.to_string()))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != Dtype::F32 {
                return Err(PolicyFileError::Tensor {
                    path: path.to_path_buf(),
                    message: format!("{:?}, not F32", view.dtype()),
                    name,
                });
            }
            let values: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            tensors.insert(name, (view.shape().to_vec(), values));
        }
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| not_st(e.to_string()))?;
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

    /// The network stored under `prefix.` with ReLU hidden layers and `output` after the
    /// last; its sizes are read off the weights' shapes.
    pub fn mlp(&self, prefix: &str, output: Activation) -> Result<Mlp, PolicyFileError> {
        let mut sizes = Vec::new();
        let mut layer = 0;
        while let Some((shape, _)) = self.tensor(&format!("{prefix}.layers.{layer}.weight")) {
            let name = format!("{prefix}.layers.{layer}.weight");
            let [outputs, inputs] = shape else {
                return Err(self.tensor_error(name, format!("shape {shape:?}, not 2-d")));
            };
            match sizes.last() {
                None => sizes.push(*inputs),
                Some(&prev) if prev == *inputs => {}
                Some(&prev) => {
                    return Err(self.tensor_error(
                        name,
                        format!("reads {inputs} values, the layer before writes {prev}"),
                    ));
                }
            }
            sizes.push(*outputs);
            layer += 1;
        }
        if layer == 0 {
            return Err(self.tensor_error(
                format!("{prefix}.layers.0.weight"),
                "no such network in the file".into(),
            ));
        }
        let mut activations = vec![Activation::Relu; layer - 1];
        activations.push(output);
        let layout = Layout::new(sizes, activations)
            .map_err(|e| self.tensor_error(prefix.to_string(), e.to_string()))?;
        self.mlp_with_layout(prefix, layout)
    }

    /// The network stored under `prefix.` with a given layout; every tensor must match it.
    pub fn mlp_with_layout(&self, prefix: &str, layout: Layout) -> Result<Mlp, PolicyFileError> {
        let mut params = vec![0.0f32; layout.param_count()];
        for t in layout.tensors() {
            let name = format!("{prefix}.{}", t.name);
            let Some((shape, values)) = self.tensor(&name) else {
                return Err(self.tensor_error(name, "missing".into()));
            };
            if shape != t.shape.as_slice() || values.len() != t.len() {
                let message = format!("shape {shape:?}, expected {:?}", t.shape);
                return Err(self.tensor_error(name, message));
            }
            params[t.range()].copy_from_slice(values);
        }
        let extra = format!("{prefix}.layers.{}.weight", layout.num_layers());
        if self.tensor(&extra).is_some() {
            return Err(self.tensor_error(extra, "a layer the layout does not have".into()));
        }
        Mlp::from_params(layout, &params)
            .map_err(|e| self.tensor_error(prefix.to_string(), e.to_string()))
    }

    fn tensor_error(&self, name: String, message: String) -> PolicyFileError {
        PolicyFileError::Tensor {
            path: self.path.clone(),
            name,
            message,
        }
    }
}

/// Safetensors bytes of named f32 tensors `(name, shape, values)` with string metadata.
pub fn write_tensors(
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: Vec<(String, String)>,
) -> Result<Vec<u8>, PolicyFileError> {
    use safetensors::tensor::TensorView;
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, data)| data.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|v| (name.clone(), v))
                .map_err(|e| PolicyFileError::Write(format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta = metadata.into_iter().collect();
    let bytes = safetensors::serialize(views, Some(meta))
        .map_err(|e| PolicyFileError::Write(e.to_string()))?;
    Ok(with_sorted_header(bytes))
}

/// The same safetensors file with its JSON header's keys in sorted order. The crate writes
/// the metadata from a `HashMap`, whose order changes from one process to the next, so that
/// the same weights would give other bytes each time; sorted, a checkpoint's bytes (and its
/// hash) depend on its content alone. The offsets are explicit, so reordering is safe; the
/// header keeps its length (compact JSON both ways, its padding kept).
fn with_sorted_header(mut bytes: Vec<u8>) -> Vec<u8> {
    let Some(n) = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .map(|b| u64::from_le_bytes(b) as usize)
    else {
        return bytes;
    };
    let Some(header) = bytes.get(8..8 + n) else {
        return bytes;
    };
    // serde_json's map is a BTreeMap (no preserve_order feature): parsing sorts the keys.
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(header) else {
        return bytes;
    };
    let Ok(mut sorted) = serde_json::to_vec(&value) else {
        return bytes;
    };
    if sorted.len() > n {
        return bytes;
    }
    sorted.resize(n, b' ');
    bytes[8..8 + n].copy_from_slice(&sorted);
    bytes
}

/// What running a policy needs beyond its weights (the module docs list the keys).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyCard {
    /// Tensor-name prefix of the policy network.
    pub network: String,
    pub sizes: Vec<usize>,
    pub activations: Vec<Activation>,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    pub action_units: String,
}

const SCALING: &str = "setting = low + (clip(a, -1, 1) + 1) / 2 * (high - low)";

impl PolicyCard {
    /// The card of `policy`, stored under `network`; the names and ranges must match its
    /// input and output sizes.
    pub fn new(
        network: &str,
        policy: &Mlp,
        inputs: Vec<String>,
        outputs: Vec<String>,
        action_low: Vec<f64>,
        action_high: Vec<f64>,
        action_units: &str,
    ) -> Result<Self, PolicyFileError> {
        let layout = policy.layout();
        let card = Self {
            network: network.to_string(),
            sizes: layout.sizes().to_vec(),
            activations: layout.activations().to_vec(),
            inputs,
            outputs,
            action_low,
            action_high,
            action_units: action_units.to_string(),
        };
        card.check(Path::new("policy card"))?;
        Ok(card)
    }

    /// The card's metadata entries, to store beside the weights.
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let json = |v: serde_json::Result<String>| v.unwrap_or_default();
        vec![
            ("lcrl.format".into(), FORMAT.into()),
            ("policy.network".into(), self.network.clone()),
            (
                "policy.sizes".into(),
                json(serde_json::to_string(&self.sizes)),
            ),
            (
                "policy.activations".into(),
                json(serde_json::to_string(&self.activations)),
            ),
            (
                "policy.inputs".into(),
                json(serde_json::to_string(&self.inputs)),
            ),
            (
                "policy.outputs".into(),
                json(serde_json::to_string(&self.outputs)),
            ),
            (
                "action.low".into(),
                json(serde_json::to_string(&self.action_low)),
            ),
            (
                "action.high".into(),
                json(serde_json::to_string(&self.action_high)),
            ),
            ("action.units".into(), self.action_units.clone()),
            ("action.scaling".into(), SCALING.into()),
        ]
    }

    /// Reads the card from a file's metadata; `path` names the file in errors.
    pub fn from_metadata(
        metadata: &BTreeMap<String, String>,
        path: &Path,
    ) -> Result<Self, PolicyFileError> {
        let get = |key: &'static str| {
            metadata.get(key).ok_or_else(|| PolicyFileError::NoCard {
                path: path.to_path_buf(),
                key,
            })
        };
        fn parse<T: serde::de::DeserializeOwned>(
            path: &Path,
            key: &'static str,
            text: &str,
        ) -> Result<T, PolicyFileError> {
            serde_json::from_str(text).map_err(|e| PolicyFileError::Card {
                path: path.to_path_buf(),
                key,
                message: e.to_string(),
            })
        }
        let format = get("lcrl.format")?;
        if format != FORMAT {
            return Err(PolicyFileError::Card {
                path: path.to_path_buf(),
                key: "lcrl.format",
                message: format!("{format:?}; this build reads {FORMAT:?}"),
            });
        }
        let card = Self {
            network: get("policy.network")?.clone(),
            sizes: parse(path, "policy.sizes", get("policy.sizes")?)?,
            activations: parse(path, "policy.activations", get("policy.activations")?)?,
            inputs: parse(path, "policy.inputs", get("policy.inputs")?)?,
            outputs: parse(path, "policy.outputs", get("policy.outputs")?)?,
            action_low: parse(path, "action.low", get("action.low")?)?,
            action_high: parse(path, "action.high", get("action.high")?)?,
            action_units: get("action.units")?.clone(),
        };
        card.check(path)?;
        Ok(card)
    }

    /// The network's layout as the card gives it.
    pub fn layout(&self, path: &Path) -> Result<Layout, PolicyFileError> {
        Layout::new(self.sizes.clone(), self.activations.clone()).map_err(|e| {
            PolicyFileError::Card {
                path: path.to_path_buf(),
                key: "policy.sizes",
                message: e.to_string(),
            }
        })
    }

    /// The physical setting of each output for a policy output `action` in `[-1, 1]`.
    pub fn to_physical(&self, action: &[f32], out: &mut Vec<f64>) {
        out.clear();
        out.extend(
            action
                .iter()
                .zip(self.action_low.iter().zip(&self.action_high))
                .map(|(&a, (&lo, &hi))| {
                    lo + (f64::from(a).clamp(-1.0, 1.0) + 1.0) / 2.0 * (hi - lo)
                }),
        );
    }

    fn check(&self, path: &Path) -> Result<(), PolicyFileError> {
        let layout = self.layout(path)?;
        let card = |key: &'static str, message: String| PolicyFileError::Card {
            path: path.to_path_buf(),
            key,
            message,
        };
        let (n_in, n_out) = (layout.input_dim(), layout.output_dim());
        if self.inputs.len() != n_in {
            let message = format!("{} names for {n_in} inputs", self.inputs.len());
            return Err(card("policy.inputs", message));
        }
        for (key, len) in [
            ("policy.outputs", self.outputs.len()),
            ("action.low", self.action_low.len()),
            ("action.high", self.action_high.len()),
        ] {
            if len != n_out {
                return Err(card(key, format!("{len} entries for {n_out} outputs")));
            }
        }
        let bad = self
            .action_low
            .iter()
            .zip(&self.action_high)
            .position(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo <= hi));
        if let Some(i) = bad {
            let message = format!(
                "output {i} ({}): range [{}, {}] is not a finite interval",
                self.outputs[i], self.action_low[i], self.action_high[i]
            );
            return Err(card("action.high", message));
        }
        Ok(())
    }
}

/// A deployable policy: the network and its card from a self-describing checkpoint.
#[derive(Debug, Clone)]
pub struct PolicyFile {
    pub card: PolicyCard,
    pub policy: Mlp,
    /// Every metadata entry of the file, the card's included.
    pub metadata: BTreeMap<String, String>,
}

impl PolicyFile {
    pub fn read(path: &Path) -> Result<Self, PolicyFileError> {
        Self::from_tensors(&TensorFile::read(path)?)
    }

    pub fn from_tensors(file: &TensorFile) -> Result<Self, PolicyFileError> {
        let card = PolicyCard::from_metadata(&file.metadata, &file.path)?;
        let policy = file.mlp_with_layout(&card.network, card.layout(&file.path)?)?;
        Ok(Self {
            card,
            policy,
            metadata: file.metadata.clone(),
        })
    }

    /// The deterministic action for one input, as the policy gives it (`[-1, 1]`) and in
    /// physical units.
    pub fn act(
        &self,
        input: &[f32],
        action: &mut [f32],
        physical: &mut Vec<f64>,
    ) -> Result<(), crate::NnError> {
        self.policy.act(input, action)?;
        self.card.to_physical(action, physical);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy() -> Mlp {
        Mlp::new(Layout::mlp(3, &[5, 4], 2, Activation::Tanh).unwrap(), 7)
    }

    fn card(p: &Mlp) -> PolicyCard {
        PolicyCard::new(
            "actor",
            p,
            vec!["g1".into(), "g2".into(), "g3".into()],
            vec!["c1".into(), "c2".into()],
            vec![5.0, 0.0],
            vec![15.0, 2.0],
            "MV/m",
        )
        .unwrap()
    }

    fn bytes(p: &Mlp, meta: Vec<(String, String)>) -> Vec<u8> {
        let tensors: Vec<_> = p
            .tensors()
            .into_iter()
            .map(|t| {
                let values = p.params()[t.range()].to_vec();
                (format!("actor.{}", t.name), t.shape, values)
            })
            .collect();
        write_tensors(&tensors, meta).unwrap()
    }

    #[test]
    fn the_same_content_gives_the_same_bytes() {
        let p = policy();
        let meta: Vec<(String, String)> = card(&p)
            .to_metadata()
            .into_iter()
            .chain((0..12).map(|i| (format!("key{i}"), format!("value {i}"))))
            .collect();
        let reversed: Vec<_> = meta.iter().rev().cloned().collect();
        // Each write builds its metadata map anew: with the crate's order, the header's keys
        // would come out in another order almost every time.
        let first = bytes(&p, meta.clone());
        for other in [bytes(&p, meta), bytes(&p, reversed)] {
            assert!(first == other, "the same checkpoint written twice differs");
        }
        let file = TensorFile::from_bytes(&first, Path::new("mem")).unwrap();
        let loaded = PolicyFile::from_tensors(&file).unwrap();
        assert_eq!(loaded.policy.params(), p.params());
        assert_eq!(
            loaded.metadata.get("key7").map(String::as_str),
            Some("value 7")
        );
    }

    #[test]
    fn a_policy_round_trips_with_its_card() {
        let p = policy();
        let c = card(&p);
        let mut meta = c.to_metadata();
        meta.push(("problem".into(), "8d".into()));
        let file = TensorFile::from_bytes(&bytes(&p, meta), Path::new("mem")).unwrap();
        let loaded = PolicyFile::from_tensors(&file).unwrap();
        assert_eq!(loaded.card, c);
        assert_eq!(loaded.policy.params(), p.params());
        assert_eq!(
            loaded.metadata.get("problem").map(String::as_str),
            Some("8d")
        );

        let (mut a, mut phys) = ([0.0f32; 2], Vec::new());
        loaded.act(&[0.1, -0.4, 0.8], &mut a, &mut phys).unwrap();
        for (i, (lo, hi)) in [(5.0, 15.0), (0.0, 2.0)].into_iter().enumerate() {
            let expected = lo + (f64::from(a[i]) + 1.0) / 2.0 * (hi - lo);
            assert!((phys[i] - expected).abs() < 1e-12);
        }
        // The sizes read off the weights agree with the card's.
        let inferred = file.mlp("actor", Activation::Tanh).unwrap();
        assert_eq!(inferred.params(), p.params());
    }

    #[test]
    fn the_scaling_clips_to_the_range() {
        let c = card(&policy());
        let mut out = Vec::new();
        c.to_physical(&[-3.0, 1.5], &mut out);
        assert_eq!(out, vec![5.0, 2.0]);
        c.to_physical(&[0.0, 0.0], &mut out);
        assert_eq!(out, vec![10.0, 1.0]);
    }

    #[test]
    fn a_file_without_a_card_or_with_a_wrong_one_is_refused_by_name() {
        let p = policy();
        let file = TensorFile::from_bytes(&bytes(&p, vec![]), Path::new("old.st")).unwrap();
        let err = PolicyFile::from_tensors(&file).unwrap_err();
        assert!(
            matches!(
                err,
                PolicyFileError::NoCard {
                    key: "lcrl.format",
                    ..
                }
            ),
            "{err}"
        );

        let edit = |key: &str, value: &str| {
            let mut meta = card(&p).to_metadata();
            for (k, v) in &mut meta {
                if k == key {
                    *v = value.to_string();
                }
            }
            let file = TensorFile::from_bytes(&bytes(&p, meta), Path::new("bad.st")).unwrap();
            PolicyFile::from_tensors(&file).unwrap_err().to_string()
        };
        assert!(edit("lcrl.format", "lcrl-policy/9").contains("lcrl.format"));
        assert!(edit("policy.inputs", r#"["a","b"]"#).contains("2 names for 3 inputs"));
        assert!(edit("action.low", "[5.0]").contains("action.low"));
        assert!(edit("action.high", "[1.0, 2.0]").contains("not a finite interval"));
        assert!(edit("policy.sizes", "[3,6,4,2]").contains("actor.layers.0.weight"));
        assert!(edit("policy.sizes", "[3,5,2]").contains("policy.sizes"));
        assert!(
            edit("policy.activations", r#"["relu","relu","sigmoid"]"#)
                .contains("policy.activations")
        );
        assert!(TensorFile::from_bytes(b"not a file", Path::new("x")).is_err());
    }
}
