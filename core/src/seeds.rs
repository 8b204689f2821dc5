//! Seed derivation: every random stream is a pure function of a master seed
//! and the indices that name it, so shards and resumed runs reproduce it exactly.

/// SplitMix64 finalizer.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A seed for the stream named by `path` under `seed`.
pub fn derive(seed: u64, path: &[u64]) -> u64 {
    path.iter().fold(mix(seed ^ 0x9e37_79b9_7f4a_7c15), |acc, &p| {
        mix(acc ^ mix(p.wrapping_add(0x9e37_79b9_7f4a_7c15)))
    })
}

/// A uniform draw in [0, 1) for the stream named by `path` under `seed`.
pub fn unit(seed: u64, path: &[u64]) -> f64 {
    derive(seed, path) as f64 / u64::MAX as f64
}

#[cfg(test)]
mod tests {
    use super::derive;

    #[test]
    fn distinct_paths_distinct_seeds() {
        let mut seen = std::collections::HashSet::new();
        for a in 0..50 {
            for b in 0..50 {
                assert!(seen.insert(derive(1, &[a, b])));
            }
        }
        assert_eq!(derive(1, &[2, 3]), derive(1, &[2, 3]));
        assert_ne!(derive(1, &[2, 3]), derive(1, &[3, 2]));
    }
}
