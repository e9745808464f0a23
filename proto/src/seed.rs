//! The one seed mixer of the workspace: SplitMix64 (Steele, Lea and Flood, 2014), used to
//! derive independent seeds from a run's seed (per role, per actor, per network).
//!
//! Written here rather than drawn from a generator crate: seeds must stay the same values
//! across versions (the committed results, the resume and lockstep tests, and the Python
//! env-server reproduce them), so the arithmetic is pinned in this file; a generator
//! crate's stream derivation (ChaCha's `set_stream`, say) would give other seeds.

/// SplitMix64's increment, 2^64 / φ.
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's finaliser: a bijective mix of 64 bits.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// SplitMix64's output for state `x`: the finaliser of `x + GOLDEN`.
pub fn splitmix64(x: u64) -> u64 {
    mix64(x.wrapping_add(GOLDEN))
}

/// Stream `k` of `seed`: the finaliser of `seed ^ k·GOLDEN`. Different `k` give
/// unrelated seeds.
pub fn stream(seed: u64, k: u64) -> u64 {
    mix64(seed ^ k.wrapping_mul(GOLDEN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // The reference generator's first outputs from state 0 (state += GOLDEN each call).
        let mut state = 0u64;
        let mut next = || {
            let out = splitmix64(state);
            state = state.wrapping_add(GOLDEN);
            out
        };
        assert_eq!(next(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(next(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(next(), 0x06C4_5D18_8009_454F);
    }

    #[test]
    fn streams_differ_and_stream_one_is_the_reference_step() {
        assert_eq!(stream(0, 1), 0xE220_A839_7B1D_CDAF);
        let seeds: std::collections::BTreeSet<u64> = (0..1000).map(|k| stream(7, k)).collect();
        assert_eq!(seeds.len(), 1000);
    }
}
