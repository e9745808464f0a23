//! Adam (PyTorch's update) and Polyak averaging, both on flat parameter slices, so they
//! serve a network's `params()` and any other weight vector (a sparse library's `w`).

use crate::gemm::on_pool_of_two_or_more;
use crate::{NnError, check_len};

/// Adam's hyperparameters; the defaults are PyTorch's except `lr`, which is TD3's 3e-4.
/// Held in f64 like PyTorch's Python floats: coefficients such as `1 − β2` are formed in
/// f64 and rounded to f32 once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam with bias correction, as `torch.optim.Adam` (no weight decay, no amsgrad):
///
/// ```text
/// t ← t + 1
/// m ← m + (1 − β1)(g − m)            (= β1 m + (1 − β1) g; PyTorch's lerp)
/// v ← β2 v + (1 − β2) g²
/// p ← p − (lr / (1 − β1ᵗ)) · m / (√v / √(1 − β2ᵗ) + ε)
/// ```
///
/// Scalars (bias corrections, step size) are computed in f64, the elementwise work in
/// f32, in PyTorch's order of operations. The state `(t, m, v)` can be
/// read and restored for checkpoints.
#[derive(Clone, Debug)]
pub struct Adam {
    config: AdamConfig,
    t: u64,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    /// For `len` parameters, PyTorch's betas and ε, learning rate `lr`.
    pub fn new(len: usize, lr: f64) -> Self {
        Self::with_config(
            len,
            AdamConfig {
                lr,
                ..AdamConfig::default()
            },
        )
    }

    pub fn with_config(len: usize, config: AdamConfig) -> Self {
        Adam {
            config,
            t: 0,
            m: vec![0.0; len],
            v: vec![0.0; len],
        }
    }

    pub fn config(&self) -> AdamConfig {
        self.config
    }

    pub fn lr(&self) -> f64 {
        self.config.lr
    }

    /// For learning-rate decay; takes effect at the next step.
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Steps taken so far.
    pub fn t(&self) -> u64 {
        self.t
    }

    /// First-moment estimates (PyTorch's `exp_avg`).
    pub fn m(&self) -> &[f32] {
        &self.m
    }

    /// Second-moment estimates (PyTorch's `exp_avg_sq`).
    pub fn v(&self) -> &[f32] {
        &self.v
    }

    /// Restores a checkpointed state; `m` and `v` must match the parameter count.
    pub fn set_state(&mut self, t: u64, m: &[f32], v: &[f32]) -> Result<(), NnError> {
        check_len("Adam m", self.m.len(), m.len())?;
        check_len("Adam v", self.v.len(), v.len())?;
        self.t = t;
        self.m.copy_from_slice(m);
        self.v.copy_from_slice(v);
        Ok(())
    }

    /// One update of `params` from `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) -> Result<(), NnError> {
        check_len("parameters", self.m.len(), params.len())?;
        check_len("gradients", self.m.len(), grads.len())?;
        self.t += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.config;
        let t = self.t as f64;
        let step_size = (lr / (1.0 - beta1.powf(t))) as f32;
        let bc2_sqrt = (1.0 - beta2.powf(t)).sqrt() as f32;
        let (c1, b2, c2, eps) = (
            (1.0 - beta1) as f32,
            beta2 as f32,
            (1.0 - beta2) as f32,
            eps as f32,
        );
        let step = |params: &mut [f32], grads: &[f32], m: &mut [f32], v: &mut [f32]| {
            for (((p, &g), m), v) in params.iter_mut().zip(grads).zip(m).zip(v) {
                *m += c1 * (g - *m);
                *v = *v * b2 + c2 * g * g;
                *p -= step_size * (*m / (v.sqrt() / bc2_sqrt + eps));
            }
        };
        if params.len() >= SPLIT_MIN_LEN && on_pool_of_two_or_more() {
            // Elementwise: each half on a thread of its own gives the same bits.
            let mid = params.len() / 2;
            let (p0, p1) = params.split_at_mut(mid);
            let (g0, g1) = grads.split_at(mid);
            let (m0, m1) = self.m.split_at_mut(mid);
            let (v0, v1) = self.v.split_at_mut(mid);
            rayon::join(|| step(p0, g0, m0, v0), || step(p1, g1, m1, v1));
        } else {
            step(params, grads, &mut self.m, &mut self.v);
        }
        Ok(())
    }
}

/// Polyak (soft) update of a target network: `target ← (1 − τ) target + τ source`.
pub fn polyak(target: &mut [f32], source: &[f32], tau: f32) -> Result<(), NnError> {
    check_len("Polyak source", target.len(), source.len())?;
    let average = |target: &mut [f32], source: &[f32]| {
        for (t, &s) in target.iter_mut().zip(source) {
            *t += tau * (s - *t);
        }
    };
    if target.len() >= SPLIT_MIN_LEN && on_pool_of_two_or_more() {
        let mid = target.len() / 2;
        let (t0, t1) = target.split_at_mut(mid);
        let (s0, s1) = source.split_at(mid);
        rayon::join(|| average(t0, s0), || average(t1, s1));
    } else {
        average(target, source);
    }
    Ok(())
}

/// Parameter vectors at least this long are stepped and averaged in two halves at once when
/// the caller runs on a pool of two (a network of the update's 256-256 layers has 70,000 or
/// more; each half is tens of microseconds of work).
const SPLIT_MIN_LEN: usize = 1 << 14;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_and_polyak_split_over_two_threads_have_the_bits_of_one() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("a pool of two threads");
        // Longer than the split threshold, odd so that the halves differ in length.
        let n = 3 * SPLIT_MIN_LEN + 1;
        let wave = |f: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * f).sin()).collect() };
        let (grads, source) = (wave(0.31), wave(0.17));
        let run = |on_pool: bool| {
            let mut adam = Adam::new(n, 1e-3);
            let (mut params, mut target) = (wave(0.05), wave(0.07));
            let mut steps = || {
                for _ in 0..3 {
                    adam.step(&mut params, &grads).expect("lengths");
                    polyak(&mut target, &source, 0.005).expect("lengths");
                }
            };
            if on_pool {
                pool.install(&mut steps);
            } else {
                steps();
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            (bits(&params), bits(&target), bits(&adam.m), bits(&adam.v))
        };
        let (one, two) = (run(false), run(true));
        assert!(one == two, "the split step or average changed a bit");
        assert_ne!(
            one.0,
            wave(0.05).iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn two_steps_match_hand_arithmetic() {
        // lr 0.1, β1 0.9, β2 0.999, ε 1e-8; p0 = [1, −2], g1 = [0.5, −1], g2 = [0.1, 0.3].
        let mut adam = Adam::new(2, 0.1);
        let mut p = [1.0f32, -2.0];
        adam.step(&mut p, &[0.5, -1.0]).unwrap();
        // Step 1: m = 0.1 g1 = [0.05, −0.1]; v = 0.001 g1² = [0.00025, 0.001];
        // m̂ = m / 0.1 = [0.5, −1]; √v̂ = √(v / 0.001) = [0.5, 1];
        // p1 = p0 − 0.1 · m̂ / (√v̂ + ε) = [1 − 0.1·0.5/0.50000001, −2 + 0.1·1/1.00000001].
        let p1 = [
            1.0 - 0.1 * 0.5 / (0.5 + 1e-8),
            -2.0 + 0.1 * 1.0 / (1.0 + 1e-8),
        ];
        assert!((f64::from(p[0]) - p1[0]).abs() < 1e-6);
        assert!((f64::from(p[1]) - p1[1]).abs() < 1e-6);
        assert!((adam.m()[0] - 0.05).abs() < 1e-7 && (adam.v()[1] - 0.001).abs() < 1e-9);

        adam.step(&mut p, &[0.1, 0.3]).unwrap();
        // Step 2: m = 0.9 m + 0.1 g2 = [0.045 + 0.01, −0.09 + 0.03] = [0.055, −0.06];
        // v = 0.999 v + 0.001 g2² = [0.00024975 + 0.00001, 0.000999 + 0.00009]
        //   = [0.00025975, 0.001089];
        // bias corrections 1 − 0.9² = 0.19, 1 − 0.999² = 0.001999;
        // p2 = p1 − 0.1 · (m / 0.19) / (√(v / 0.001999) + ε).
        let p2_0 = p1[0] - 0.1 * (0.055 / 0.19) / ((0.00025975f64 / 0.001999).sqrt() + 1e-8);
        let p2_1 = p1[1] - 0.1 * (-0.06 / 0.19) / ((0.001089f64 / 0.001999).sqrt() + 1e-8);
        // ≈ [0.9 − 0.0803047, −1.9 + 0.0427829]
        assert!((f64::from(p[0]) - p2_0).abs() < 1e-6, "{} vs {p2_0}", p[0]);
        assert!((f64::from(p[1]) - p2_1).abs() < 1e-6, "{} vs {p2_1}", p[1]);
        assert_eq!(adam.t(), 2);
    }

    #[test]
    fn epsilon_is_added_after_the_bias_corrected_root() {
        // A large ε makes its placement visible. One step, g = 0.2, lr 1, ε 0.1: m̂ = 0.2 and
        // √v̂ = 0.2, so PyTorch's p = −0.2 / (0.2 + 0.1) = −2/3. Adding ε to √v before the
        // correction (√v = 0.2·√0.001 ≈ 0.00632) would give −0.2·√0.001 / (0.00632 + 0.1)
        // ≈ −0.0595.
        let mut adam = Adam::with_config(
            1,
            AdamConfig {
                lr: 1.0,
                eps: 0.1,
                ..AdamConfig::default()
            },
        );
        let mut p = [0.0f32];
        adam.step(&mut p, &[0.2]).unwrap();
        assert!((p[0] + 2.0 / 3.0).abs() < 1e-6, "{}", p[0]);
    }

    #[test]
    fn state_round_trips_and_lengths_are_checked() {
        let mut a = Adam::new(3, 1e-3);
        let mut p = [0.5f32, -0.5, 2.0];
        a.step(&mut p, &[1.0, 2.0, 3.0]).unwrap();
        let mut b = Adam::new(3, 1e-3);
        b.set_state(a.t(), a.m(), a.v()).unwrap();
        let mut q = p;
        a.step(&mut p, &[0.3, -0.1, 0.2]).unwrap();
        b.step(&mut q, &[0.3, -0.1, 0.2]).unwrap();
        assert_eq!(p, q);
        assert!(b.set_state(1, &[0.0; 2], &[0.0; 3]).is_err());
        assert!(matches!(
            a.step(&mut [0.0; 2], &[0.0; 2]),
            Err(NnError::Length {
                expected: 3,
                got: 2,
                ..
            })
        ));
    }

    #[test]
    fn polyak_moves_target_by_tau() {
        let mut target = [0.0f32, 1.0, 2.0];
        polyak(&mut target, &[10.0, 10.0, 10.0], 0.1).unwrap();
        // 0.9·t + 0.1·10
        let want = [1.0, 1.9, 2.8];
        for (t, w) in target.iter().zip(want) {
            assert!((t - w).abs() < 1e-6);
        }
        assert!(polyak(&mut target, &[1.0], 0.1).is_err());
    }
}
