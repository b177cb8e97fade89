//! Deterministic random paths shared by the tests, the benchmarks and the numpy/scipy reference
//! script (which reads them as JSON: `cargo run --release --example make_path -- dense 1 1000 4 11`).
//!
//! Both generators use ChaCha8 seeded by `seed`, γ = 0.9, knots at τ = k/(K−1), linear
//! interpolation and the discrete metric. Rewards are r_k(s,a) = 0.5·U(0,1) + 1{a = a⁺(s)} with a
//! preferred action a⁺(s) fixed along the path, so action gaps stay well above ξ and the path has
//! few or no kinks: these are solver workloads. Kinks are exercised by the ring paths.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::input::{
    CertifyOptions, Interpolation, KnotInput, Metric, PathInput, PathSpec, TransitionsInput,
};

/// Actions of [`random_sparse_ring_path`].
pub const SPARSE_ACTIONS: usize = 4;

fn rewards(rng: &mut ChaCha8Rng, pref: &[usize], a: usize) -> Vec<Vec<f64>> {
    pref.iter()
        .map(|&p| {
            (0..a)
                .map(|j| 0.5 * rng.random::<f64>() + if j == p { 1.0 } else { 0.0 })
                .collect()
        })
        .collect()
}

fn normalise(row: &mut [f64]) {
    let s: f64 = row.iter().sum();
    for x in row.iter_mut() {
        *x /= s;
    }
}

fn path(n_states: usize, n_actions: usize, knots: Vec<KnotInput>) -> PathInput {
    PathInput {
        gamma: 0.9,
        n_states,
        n_actions,
        metric: Metric::Discrete,
        path: PathSpec::Knots {
            knots,
            interpolation: Interpolation::Linear,
        },
        options: CertifyOptions::default(),
    }
}

/// Dense S×A×S kernels with i.i.d. U(0,1) rows, normalised.
pub fn random_dense_path(seed: u64, n_states: usize, n_actions: usize, knots: usize) -> PathInput {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pref: Vec<usize> = (0..n_states)
        .map(|_| rng.random_range(0..n_actions))
        .collect();
    let knots = (0..knots)
        .map(|k| {
            let r = rewards(&mut rng, &pref, n_actions);
            let p = (0..n_states)
                .map(|_| {
                    (0..n_actions)
                        .map(|_| {
                            let mut row: Vec<f64> =
                                (0..n_states).map(|_| rng.random::<f64>()).collect();
                            normalise(&mut row);
                            row
                        })
                        .collect()
                })
                .collect();
            KnotInput {
                tau: k as f64 / (knots - 1) as f64,
                rewards: r,
                transitions: TransitionsInput::Dense(p),
            }
        })
        .collect();
    path(n_states, n_actions, knots)
}

/// Sparse ring-structured kernels: row (s,a) is supported on the `nnz` states
/// s + 2a − 3 + j − ⌊nnz/2⌋ (mod S), j < nnz, the same at every knot (so the sparsity pattern
/// repeats), with U(0.1,1) weights normalised. A = [`SPARSE_ACTIONS`].
pub fn random_sparse_ring_path(seed: u64, n_states: usize, nnz: usize, knots: usize) -> PathInput {
    let a_n = SPARSE_ACTIONS;
    let nnz = nnz.clamp(1, n_states);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pref: Vec<usize> = (0..n_states).map(|_| rng.random_range(0..a_n)).collect();
    let support = |s: usize, a: usize| -> Vec<usize> {
        let n = n_states as i64;
        let mut v: Vec<usize> = (0..nnz as i64)
            .map(|j| (s as i64 + 2 * a as i64 - 3 + j - (nnz as i64) / 2).rem_euclid(n) as usize)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    let knots = (0..knots)
        .map(|k| {
            let r = rewards(&mut rng, &pref, a_n);
            let p = (0..n_states)
                .map(|s| {
                    (0..a_n)
                        .map(|a| {
                            let idx = support(s, a);
                            let mut w: Vec<f64> = idx
                                .iter()
                                .map(|_| 0.1 + 0.9 * rng.random::<f64>())
                                .collect();
                            normalise(&mut w);
                            idx.into_iter().zip(w).collect()
                        })
                        .collect()
                })
                .collect();
            KnotInput {
                tau: k as f64 / (knots - 1) as f64,
                rewards: r,
                transitions: TransitionsInput::Sparse(p),
            }
        })
        .collect();
    path(n_states, a_n, knots)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_generators_are_deterministic_and_stochastic() {
        let a = serde_json::to_string(&random_dense_path(3, 5, 2, 3)).unwrap();
        let b = serde_json::to_string(&random_dense_path(3, 5, 2, 3)).unwrap();
        assert_eq!(a, b);
        assert!(crate::certify::validate(&random_dense_path(3, 5, 2, 3)).is_ok());
        assert!(crate::certify::validate(&random_sparse_ring_path(3, 50, 10, 3)).is_ok());
    }
}
