//! The policy header is another process's bytes: an actor builds its network from the
//! sizes and activation codes in it. Any header is refused or gives a network whose
//! parameter count is the weights' length; none panics.

use lcrl_actor::remote::PolicyUpdate;
use lcrl_nn::fnv1a64;
use lcrl_proto::runtime::{MAX_LAYERS, PolicyHeader};
use proptest::prelude::*;

/// Cases: well under a second in CI.
const CASES: u32 = 4096;

fn update(layers: u32, sizes: &[u32], activations: &[u32], params: usize) -> PolicyUpdate {
    let mut header = PolicyHeader {
        layers,
        ..PolicyHeader::default()
    };
    header.sizes[..sizes.len()].copy_from_slice(sizes);
    header.activations[..activations.len()].copy_from_slice(activations);
    PolicyUpdate {
        header,
        params: vec![0.0; params],
    }
}

/// Sizes around the edges: zero, small, and the largest a `u32` holds.
fn size() -> impl Strategy<Value = u32> {
    prop_oneof![
        proptest::sample::select(vec![0, 1, 2, 3, 8, u32::MAX, u32::MAX - 1, 1 << 16]),
        any::<u32>()
    ]
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: CASES,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn any_header_is_refused_or_gives_a_consistent_network(
        layers in 0u32..=MAX_LAYERS as u32 + 2,
        sizes in proptest::collection::vec(size(), MAX_LAYERS + 1),
        activations in proptest::collection::vec(
            prop_oneof![4 => 0u32..3, 1 => any::<u32>()], MAX_LAYERS),
        params in 0usize..64,
        hash_matches in any::<bool>(),
    ) {
        let mut u = update(layers, &sizes, &activations, params);
        if hash_matches {
            // Let the header through the hash check to reach the weights' length.
            if let Ok(layout) = u.layout() {
                u.header.layout_hash = layout.hash();
            }
        }
        if let Ok(policy) = u.policy() {
            prop_assert_eq!(policy.layout().param_count(), params);
        }
    }
}

/// A header whose parameter count wraps around `usize`: before `Layout::new` checked the
/// count, a release build wrapped it to 2 (a debug build panics on the overflow), and two
/// weights were accepted for a network 4 294 967 295 units wide. Now the layout is refused.
#[test]
fn a_header_whose_parameter_count_overflows_is_refused() {
    let max = u32::MAX;
    let mut u = update(3, &[max, max, 1, 1], &[1, 1, 0], 2);
    u.header.layout_hash =
        fnv1a64(format!("mlp v1: {max} -> {max} relu -> 1 relu -> 1 identity").as_bytes());
    let err = u.policy().expect_err("an overflowing layout is refused");
    assert!(err.to_string().contains("fit a usize"), "{err}");
}
