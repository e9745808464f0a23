//! Network shapes: layer sizes and activations, the flat parameter layout, named tensors
//! for checkpoints, and a stable hash that actor and learner compare before exchanging
//! weights.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::NnError;

/// Hidden sizes used when a config gives none (the paper's and TD3's 256-256).
pub const DEFAULT_HIDDEN: [usize; 2] = [256, 256];

/// The nonlinearity applied after a linear layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Identity,
    Relu,
    Tanh,
}

impl Activation {
    fn name(self) -> &'static str {
        match self {
            Activation::Identity => "identity",
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
        }
    }
}

/// One linear layer `y = act(W x + b)`, `W` of shape `[outputs, inputs]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerShape {
    pub inputs: usize,
    pub outputs: usize,
    pub activation: Activation,
}

impl LayerShape {
    /// Number of parameters: `outputs · inputs` weights, then `outputs` biases.
    pub fn param_count(&self) -> usize {
        self.outputs * self.inputs + self.outputs
    }
}

/// Where one tensor lives in the flat parameter vector.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    /// PyTorch-style name: `layers.{i}.weight` or `layers.{i}.bias`.
    pub name: String,
    /// `[outputs, inputs]` for a weight, `[outputs]` for a bias (PyTorch `nn.Linear`'s).
    pub shape: Vec<usize>,
    /// First element in the flat vector; the tensor is `shape.iter().product()` elements
    /// from there, row-major.
    pub offset: usize,
}

impl TensorInfo {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The element range in the flat parameter vector.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// The shape of an MLP: `sizes[0]` inputs, then one linear layer per activation.
///
/// Parameters are laid out layer after layer, each as its weight `[outputs, inputs]`
/// row-major (PyTorch's `nn.Linear.weight`, no transpose) followed by its bias.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    sizes: Vec<usize>,
    activations: Vec<Activation>,
}

impl Layout {
    /// General form: `sizes` has one more entry than `activations` (at least one layer);
    /// every size is positive.
    pub fn new(sizes: Vec<usize>, activations: Vec<Activation>) -> Result<Self, NnError> {
        if activations.is_empty() || sizes.len() != activations.len() + 1 {
            return Err(NnError::Layout(format!(
                "{} sizes for {} layers (need layers + 1, at least one layer)",
                sizes.len(),
                activations.len()
            )));
        }
        if let Some(i) = sizes.iter().position(|&s| s == 0) {
            return Err(NnError::Layout(format!("size {i} is zero")));
        }
        // Sizes may come from another process (an actor reads them from the policy header):
        // a parameter count that overflows would wrap in a release build, so that a tiny
        // weight vector matched a network of billions of units.
        let count = sizes.windows(2).try_fold(0usize, |sum, w| {
            w[1].checked_mul(w[0])?.checked_add(w[1])?.checked_add(sum)
        });
        if count.is_none() {
            return Err(NnError::Layout(format!(
                "sizes {sizes:?} have more parameters than fit a usize"
            )));
        }
        Ok(Layout { sizes, activations })
    }

    /// The usual MLP: ReLU after every hidden layer, `output_activation` at the end
    /// (`Tanh` for an actor, `Identity` for a critic or surrogate).
    pub fn mlp(
        inputs: usize,
        hidden: &[usize],
        outputs: usize,
        output_activation: Activation,
    ) -> Result<Self, NnError> {
        let mut sizes = Vec::with_capacity(hidden.len() + 2);
        sizes.push(inputs);
        sizes.extend_from_slice(hidden);
        sizes.push(outputs);
        let mut activations = vec![Activation::Relu; hidden.len()];
        activations.push(output_activation);
        Self::new(sizes, activations)
    }

    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Layer widths, input first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    pub fn activations(&self) -> &[Activation] {
        &self.activations
    }

    pub fn num_layers(&self) -> usize {
        self.activations.len()
    }

    pub fn layer(&self, l: usize) -> LayerShape {
        LayerShape {
            inputs: self.sizes[l],
            outputs: self.sizes[l + 1],
            activation: self.activations[l],
        }
    }

    pub fn layers(&self) -> impl Iterator<Item = LayerShape> + '_ {
        (0..self.num_layers()).map(|l| self.layer(l))
    }

    /// The widest layer (input included): sizes the workspace's scratch rows.
    pub fn max_width(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }

    pub fn param_count(&self) -> usize {
        self.layers().map(|s| s.param_count()).sum()
    }

    /// Offset of layer `l`'s weight in the flat vector; its bias follows at
    /// `offset + outputs · inputs`.
    pub fn layer_offset(&self, l: usize) -> usize {
        self.layers().take(l).map(|s| s.param_count()).sum()
    }

    /// Every tensor, in flat order: `layers.0.weight`, `layers.0.bias`, `layers.1.weight`, …
    ///
    /// These are the `state_dict` names of a PyTorch module holding an
    /// `nn.ModuleList` called `layers` of `nn.Linear`s (activations carry no parameters).
    /// For an `nn.Sequential(Linear, ReLU, Linear, …)` the indices would be 0, 2, 4, …;
    /// a loader renames them. A learner saving several networks prefixes the names
    /// (`actor.layers.0.weight`).
    pub fn tensors(&self) -> Vec<TensorInfo> {
        let mut out = Vec::with_capacity(2 * self.num_layers());
        let mut offset = 0;
        for (l, s) in self.layers().enumerate() {
            out.push(TensorInfo {
                name: format!("layers.{l}.weight"),
                shape: vec![s.outputs, s.inputs],
                offset,
            });
            offset += s.outputs * s.inputs;
            out.push(TensorInfo {
                name: format!("layers.{l}.bias"),
                shape: vec![s.outputs],
                offset,
            });
            offset += s.outputs;
        }
        out
    }

    /// FNV-1a (64-bit) of the `Display` text, e.g.
    /// `mlp v1: 8 -> 256 relu -> 256 relu -> 8 tanh`. Stable across platforms and builds:
    /// it depends only on that text, whose format is fixed by a test.
    pub fn hash(&self) -> u64 {
        fnv1a64(self.to_string().as_bytes())
    }
}

impl fmt::Display for Layout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "mlp v1: {}", self.sizes[0])?;
        for s in self.layers() {
            write!(f, " -> {} {}", s.outputs, s.activation.name())?;
        }
        Ok(())
    }
}

/// FNV-1a, 64-bit: offset basis 0xcbf29ce484222325, prime 0x100000001b3.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_published_vectors() {
        // Test vectors from the FNV reference (Fowler/Noll/Vo).
        assert_eq!(fnv1a64(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn description_format_is_fixed() {
        let l = Layout::mlp(8, &DEFAULT_HIDDEN, 8, Activation::Tanh).unwrap();
        assert_eq!(l.to_string(), "mlp v1: 8 -> 256 relu -> 256 relu -> 8 tanh");
        assert_eq!(
            l.hash(),
            fnv1a64(b"mlp v1: 8 -> 256 relu -> 256 relu -> 8 tanh")
        );
    }

    #[test]
    fn hash_separates_layouts() {
        let a = Layout::mlp(16, &[256, 256], 1, Activation::Identity).unwrap();
        let b = Layout::mlp(16, &[256, 256], 1, Activation::Tanh).unwrap();
        let c = Layout::mlp(16, &[256, 128], 1, Activation::Identity).unwrap();
        let d = Layout::mlp(16, &[256, 256], 1, Activation::Identity).unwrap();
        assert_ne!(a.hash(), b.hash());
        assert_ne!(a.hash(), c.hash());
        assert_eq!(a.hash(), d.hash());
    }

    #[test]
    fn tensors_tile_the_flat_vector() {
        let l = Layout::mlp(3, &[5, 4], 2, Activation::Tanh).unwrap();
        let t = l.tensors();
        let names: Vec<&str> = t.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "layers.0.weight",
                "layers.0.bias",
                "layers.1.weight",
                "layers.1.bias",
                "layers.2.weight",
                "layers.2.bias"
            ]
        );
        assert_eq!(t[0].shape, [5, 3]);
        assert_eq!(t[3].shape, [4]);
        let mut next = 0;
        for ti in &t {
            assert_eq!(ti.offset, next);
            next += ti.len();
        }
        // 5·3 + 5 + 4·5 + 4 + 2·4 + 2
        assert_eq!(next, 54);
        assert_eq!(l.param_count(), 54);
        assert_eq!(l.layer_offset(2), 44);
    }

    #[test]
    fn bad_layouts_are_errors() {
        assert!(Layout::new(vec![3], vec![]).is_err());
        assert!(Layout::new(vec![3, 4], vec![Activation::Relu, Activation::Tanh]).is_err());
        assert!(Layout::mlp(3, &[0], 2, Activation::Tanh).is_err());
        assert!(Layout::mlp(0, &[4], 2, Activation::Tanh).is_err());
    }
}
