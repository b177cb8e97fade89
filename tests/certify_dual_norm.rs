//! Checks of ‖·‖_{W1*} and Lip_d (src/certify/dual_norm.rs) against independent computations:
//! the closed forms and the line/ring dynamic programme against the general transport solver,
//! and every solver against a brute-force vertex enumeration of the dual linear programme
//! sup{Σ f_i ξ_i : |f_i| ≤ 1, |f_i − f_j| ≤ d_ij} on tiny instances (no LP solver involved).

// Matrix code below reads more plainly with index loops.
#![allow(clippy::needless_range_loop)]

use htsched::certify::dual_norm::{oscillation, DualNorm, W1Method};
use htsched::certify::{CertifyError, Metric};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn line_matrix(n: usize) -> Vec<Vec<f64>> {
    (0..n)
        .map(|i| (0..n).map(|j| i.abs_diff(j) as f64).collect())
        .collect()
}

fn ring_matrix(n: usize) -> Vec<Vec<f64>> {
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    let k = i.abs_diff(j);
                    k.min(n - k) as f64
                })
                .collect()
        })
        .collect()
}

fn ones_matrix(n: usize) -> Vec<Vec<f64>> {
    (0..n)
        .map(|i| (0..n).map(|j| if i == j { 0.0 } else { 1.0 }).collect())
        .collect()
}

/// Euclidean distances of random points in the plane (a genuine metric), scaled so that some
/// pairs are beyond the cap 2 and some below it.
fn random_metric(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec<f64>> {
    let pts: Vec<(f64, f64)> = (0..n)
        .map(|_| (rng.random_range(0.0..3.0), rng.random_range(0.0..3.0)))
        .collect();
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    if i == j {
                        0.0
                    } else {
                        let (dx, dy) = (pts[i].0 - pts[j].0, pts[i].1 - pts[j].1);
                        (dx * dx + dy * dy).sqrt().max(1e-3)
                    }
                })
                .collect()
        })
        .collect()
}

/// A symmetric positive matrix that usually violates the triangle inequality.
fn random_dissimilarity(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec<f64>> {
    let mut d = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in (i + 1)..n {
            let v = rng.random_range(0.05..3.0);
            d[i][j] = v;
            d[j][i] = v;
        }
    }
    d
}

/// A ∂P-like zero-mass vector: the difference of two random probability vectors, with roughly
/// `zero_fraction` of the states outside the support of both.
fn random_zero_mass(rng: &mut ChaCha8Rng, n: usize, zero_fraction: f64) -> Vec<f64> {
    let mut p = vec![0.0; n];
    let mut q = vec![0.0; n];
    for i in 0..n {
        if rng.random::<f64>() >= zero_fraction || i == 0 {
            p[i] = rng.random::<f64>();
            q[i] = rng.random::<f64>();
        }
    }
    let (sp, sq): (f64, f64) = (p.iter().sum(), q.iter().sum());
    (0..n).map(|i| p[i] / sp - q[i] / sq).collect()
}

/// sup Σ f_i ξ_i over {|f_i| ≤ 1, f_i − f_j ≤ d_ij}, by enumerating every vertex: each choice of
/// S linearly independent constraints held with equality, solved by Gaussian elimination and
/// kept if feasible. Independent of the transport formulation and of the shortest-path closure.
fn brute_force_dual(d: &[Vec<f64>], xi: &[f64]) -> f64 {
    let n = xi.len();
    // Constraint rows a·f ≤ b.
    let mut cons: Vec<(Vec<f64>, f64)> = Vec::new();
    for i in 0..n {
        let mut a = vec![0.0; n];
        a[i] = 1.0;
        cons.push((a.clone(), 1.0));
        a[i] = -1.0;
        cons.push((a, 1.0));
        for j in 0..n {
            if i != j {
                let mut a = vec![0.0; n];
                a[i] = 1.0;
                a[j] = -1.0;
                cons.push((a, d[i][j]));
            }
        }
    }
    let m = cons.len();
    let mut best = f64::NEG_INFINITY;
    let mut idx: Vec<usize> = (0..n).collect();
    loop {
        if let Some(f) = solve_square(&idx.iter().map(|&k| cons[k].clone()).collect::<Vec<_>>()) {
            let feasible = cons.iter().all(|(a, b)| {
                let lhs: f64 = a.iter().zip(&f).map(|(x, y)| x * y).sum();
                lhs <= b + 1e-9
            });
            if feasible {
                let val: f64 = f.iter().zip(xi).map(|(x, y)| x * y).sum();
                best = best.max(val);
            }
        }
        // Next n-combination of 0..m.
        let mut k = n;
        loop {
            if k == 0 {
                return best;
            }
            k -= 1;
            if idx[k] < m - n + k {
                idx[k] += 1;
                for l in (k + 1)..n {
                    idx[l] = idx[l - 1] + 1;
                }
                break;
            }
        }
    }
}

fn solve_square(rows: &[(Vec<f64>, f64)]) -> Option<Vec<f64>> {
    let n = rows.len();
    let mut a: Vec<Vec<f64>> = rows
        .iter()
        .map(|(r, b)| {
            let mut r = r.clone();
            r.push(*b);
            r
        })
        .collect();
    for col in 0..n {
        let piv = (col..n).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].abs() < 1e-9 {
            return None;
        }
        a.swap(col, piv);
        for r in 0..n {
            if r != col {
                let factor = a[r][col] / a[col][col];
                for c in col..=n {
                    a[r][c] -= factor * a[col][c];
                }
            }
        }
    }
    Some((0..n).map(|i| a[i][n] / a[i][i]).collect())
}

fn to_sparse(xi: &[f64]) -> (Vec<usize>, Vec<f64>) {
    xi.iter()
        .enumerate()
        .filter(|(_, v)| **v != 0.0)
        .map(|(i, v)| (i, *v))
        .unzip()
}

fn close(a: f64, b: f64, scale: f64) -> bool {
    (a - b).abs() <= 1e-12 * scale.max(1.0)
}

#[test]
fn the_zero_vector_has_norm_zero_under_every_metric() {
    for metric in [
        Metric::Discrete,
        Metric::Line,
        Metric::Ring,
        Metric::Matrix(line_matrix(5)),
    ] {
        let dn = DualNorm::new(&metric, 5).unwrap();
        assert_eq!(dn.norm(&[0.0; 5]), 0.0, "{metric:?}");
        assert_eq!(dn.norm_sparse(&[], &[]), 0.0, "{metric:?}");
        assert_eq!(dn.norm_sparse(&[1, 3], &[0.0, 0.0]), 0.0, "{metric:?}");
    }
}

#[test]
fn every_solver_matches_the_brute_force_dual_on_tiny_instances() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for case in 0..150 {
        let n = 2 + case % 3; // 2..=4
        let d = match case % 5 {
            0 => line_matrix(n),
            1 => ring_matrix(n),
            2 => ones_matrix(n),
            3 => random_metric(&mut rng, n),
            _ => random_dissimilarity(&mut rng, n),
        };
        // Zero-mass rows as the engine sees them, and some with a net mass: the definition is a
        // supremum for any signed measure, and the hub formulation must honour it.
        let mut xi = random_zero_mass(&mut rng, n, 0.3);
        if case % 4 == 3 {
            xi[rng.random_range(0..n)] += rng.random_range(-0.5..0.5);
        }
        let want = brute_force_dual(&d, &xi);
        let got = DualNorm::new(&Metric::Matrix(d.clone()), n)
            .unwrap()
            .norm(&xi);
        assert!(
            (got - want).abs() < 1e-9,
            "case {case}: matrix {d:?}, xi {xi:?}: transport {got} vs brute force {want}"
        );
        let named = match case % 5 {
            0 => Some(Metric::Line),
            1 => Some(Metric::Ring),
            2 => Some(Metric::Discrete),
            _ => None,
        };
        if let Some(metric) = named {
            let got = DualNorm::new(&metric, n).unwrap().norm(&xi);
            assert!(
                (got - want).abs() < 1e-9,
                "case {case}: {metric:?} closed form {got} vs brute force {want}"
            );
        }
    }
}

#[test]
fn the_discrete_closed_form_is_half_the_l1_norm_and_equals_transport_with_unit_costs() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for case in 0..200 {
        let n = 1 + case % 40;
        let xi = random_zero_mass(&mut rng, n, 0.5);
        let closed = DualNorm::new(&Metric::Discrete, n).unwrap().norm(&xi);
        let half_l1 = 0.5 * xi.iter().map(|x| x.abs()).sum::<f64>();
        let general = DualNorm::new(&Metric::Matrix(ones_matrix(n)), n)
            .unwrap()
            .norm(&xi);
        assert!(
            close(closed, half_l1, 1.0),
            "case {case}: {closed} vs ½‖ξ‖₁ {half_l1}"
        );
        assert!(
            close(closed, general, 1.0),
            "case {case}: {closed} vs transport {general}"
        );
    }
}

#[test]
fn the_line_and_ring_programmes_equal_the_general_transport_solver() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for case in 0..400 {
        let n = 1 + case % 60;
        let zero_fraction = [0.0, 0.5, 0.9][case % 3];
        let xi = random_zero_mass(&mut rng, n, zero_fraction);
        let (idx, val) = to_sparse(&xi);
        for (metric, matrix) in [
            (Metric::Line, line_matrix(n)),
            (Metric::Ring, ring_matrix(n)),
        ] {
            let fast = DualNorm::new(&metric, n).unwrap();
            let general = DualNorm::new(&Metric::Matrix(matrix), n).unwrap();
            assert_eq!(fast.method(), W1Method::Exact);
            assert_eq!(general.method(), W1Method::Exact);
            let (a, b) = (fast.norm(&xi), general.norm(&xi));
            assert!(
                close(a, b, 1.0),
                "case {case} {metric:?} n={n}: DP {a} vs transport {b}"
            );
            let s = fast.norm_sparse(&idx, &val);
            assert!(
                close(a, s, 1.0),
                "case {case} {metric:?}: dense {a} vs sparse {s}"
            );
        }
    }
}

#[test]
fn the_surrogate_is_never_below_the_exact_value_and_meets_the_contract_formula() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for case in 0..200 {
        let n = 2 + case % 30;
        let d = if case % 2 == 0 {
            random_metric(&mut rng, n)
        } else {
            random_dissimilarity(&mut rng, n)
        };
        let d_max = d.iter().flatten().copied().fold(0.0, f64::max);
        let metric = Metric::Matrix(d);
        let exact = DualNorm::new(&metric, n).unwrap();
        let surrogate = DualNorm::with_exact_limit(&metric, n, 0).unwrap();
        assert_eq!(surrogate.method(), W1Method::Surrogate);
        let xi = random_zero_mass(&mut rng, n, 0.3);
        let (e, s) = (exact.norm(&xi), surrogate.norm(&xi));
        assert!(e <= s + 1e-12, "case {case}: exact {e} above surrogate {s}");
        let formula = 0.5 * d_max.min(2.0) * xi.iter().map(|x| x.abs()).sum::<f64>();
        assert!(
            close(s, formula, 1.0),
            "case {case}: {s} vs ½·min(d_max,2)·‖ξ‖₁ {formula}"
        );
        // And never above the cap-2 bound ‖ξ‖₁ that holds for every metric.
        assert!(e <= xi.iter().map(|x| x.abs()).sum::<f64>() + 1e-12);
    }
}

#[test]
fn the_value_lipschitz_scale_bounds_every_expectation_difference() {
    // |Σ V_i ξ_i| ≤ max(Lip_d(V), ½·osc(V)) · ‖ξ‖_{W1*} for zero-mass ξ: the default L_s of
    // SPEC §2.2 relies on it. Tight for some ξ, so it can fail if either side is off.
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    for case in 0..300 {
        let n = 2 + case % 25;
        let metric = match case % 4 {
            0 => Metric::Discrete,
            1 => Metric::Line,
            2 => Metric::Ring,
            _ => Metric::Matrix(random_metric(&mut rng, n)),
        };
        let dn = DualNorm::new(&metric, n).unwrap();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(-5.0..5.0)).collect();
        let ls = dn.lipschitz(&v).max(0.5 * oscillation(&v));
        let xi = random_zero_mass(&mut rng, n, 0.2);
        let lhs: f64 = v.iter().zip(&xi).map(|(a, b)| a * b).sum::<f64>().abs();
        let rhs = ls * dn.norm(&xi);
        assert!(
            lhs <= rhs * (1.0 + 1e-12) + 1e-12,
            "case {case} {metric:?}: {lhs} > {rhs}"
        );
    }
}

#[test]
fn the_lipschitz_shortcuts_equal_the_pairwise_maximum() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    for n in 1..30 {
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
        for (metric, matrix) in [
            (Metric::Line, line_matrix(n)),
            (Metric::Ring, ring_matrix(n)),
            (Metric::Discrete, ones_matrix(n)),
        ] {
            let fast = DualNorm::new(&metric, n).unwrap().lipschitz(&v);
            let pairwise = DualNorm::new(&Metric::Matrix(matrix), n)
                .unwrap()
                .lipschitz(&v);
            assert!(
                close(fast, pairwise, 1.0),
                "n={n} {metric:?}: {fast} vs {pairwise}"
            );
        }
    }
    // A hand-computed case: on the line, v = (0, 1, 3) has steps 1 and 2.
    let dn = DualNorm::new(&Metric::Line, 3).unwrap();
    assert_eq!(dn.lipschitz(&[0.0, 1.0, 3.0]), 2.0);
    assert_eq!(oscillation(&[0.0, 1.0, 3.0]), 3.0);
}

#[test]
fn hand_computed_norms_on_the_ring() {
    // S = 8 ring. A unit of mass moved 1 step costs 1, 3 steps costs min(3, 2) = 2, and moving
    // 0 → 7 costs 1 around the wrap.
    let dn = DualNorm::new(&Metric::Ring, 8).unwrap();
    assert_eq!(dn.norm_sparse(&[2, 3], &[1.0, -1.0]), 1.0);
    assert_eq!(dn.norm_sparse(&[2, 5], &[1.0, -1.0]), 2.0);
    assert_eq!(dn.norm_sparse(&[0, 7], &[1.0, -1.0]), 1.0);
    // Half a unit from 0 to 1 and half from 4 to 6: 0.5·1 + 0.5·2.
    assert_eq!(dn.norm_sparse(&[0, 1, 4, 6], &[0.5, -0.5, 0.5, -0.5]), 1.5);
    // The same on the line: 0 → 7 is now 7 apart, capped at 2.
    let line = DualNorm::new(&Metric::Line, 8).unwrap();
    assert_eq!(line.norm_sparse(&[0, 7], &[1.0, -1.0]), 2.0);
}

#[test]
fn unsorted_sparse_indices_give_the_same_norm_as_sorted_ones() {
    let ring = DualNorm::new(&Metric::Ring, 10).unwrap();
    let sorted = ring.norm_sparse(&[1, 4, 9], &[0.5, -0.2, -0.3]);
    let shuffled = ring.norm_sparse(&[9, 1, 4], &[-0.3, 0.5, -0.2]);
    assert_eq!(sorted, shuffled);
    // 1 → 9 is 2 steps around the wrap, 1 → 4 is 3 steps (capped at 2): 0.3·2 + 0.2·2.
    assert!((sorted - 1.0).abs() < 1e-15, "{sorted}");
}

#[test]
fn a_matrix_violating_the_triangle_inequality_is_measured_by_its_shortest_paths() {
    // d(0,2) = 1.9 but 0 → 1 → 2 costs 0.2: every f with |f_i − f_j| ≤ d_ij has
    // |f_0 − f_2| ≤ 0.2, so moving a unit 0 → 2 is worth 0.2, not 1.9.
    let d = vec![
        vec![0.0, 0.1, 1.9],
        vec![0.1, 0.0, 0.1],
        vec![1.9, 0.1, 0.0],
    ];
    let dn = DualNorm::new(&Metric::Matrix(d.clone()), 3).unwrap();
    let xi = [1.0, 0.0, -1.0];
    assert!((dn.norm(&xi) - 0.2).abs() < 1e-15);
    assert!((brute_force_dual(&d, &xi) - 0.2).abs() < 1e-12);
}

#[test]
fn metric_matrices_are_validated_entry_by_entry() {
    let field_of = |m: Vec<Vec<f64>>, n: usize| match DualNorm::new(&Metric::Matrix(m), n) {
        Err(CertifyError::InvalidInput { field, .. }) => field,
        other => panic!("expected InvalidInput, got {other:?}"),
    };
    assert_eq!(field_of(line_matrix(3), 4), "metric.matrix");
    let mut m = line_matrix(3);
    m[1].pop();
    assert_eq!(field_of(m, 3), "metric.matrix[1]");
    let mut m = line_matrix(3);
    m[2][2] = 0.5;
    assert_eq!(field_of(m, 3), "metric.matrix[2][2]");
    let mut m = line_matrix(3);
    m[0][2] = 0.0;
    m[2][0] = 0.0;
    assert_eq!(field_of(m, 3), "metric.matrix[0][2]");
    let mut m = line_matrix(3);
    m[1][2] = f64::NAN;
    assert_eq!(field_of(m, 3), "metric.matrix[1][2]");
    let mut m = line_matrix(3);
    m[2][1] = 1.5;
    assert_eq!(field_of(m, 3), "metric.matrix[1][2]");
    let mut m = line_matrix(3);
    m[0][1] = -1.0;
    m[1][0] = -1.0;
    assert_eq!(field_of(m, 3), "metric.matrix[0][1]");
    assert!(matches!(
        DualNorm::new(&Metric::Line, 0),
        Err(CertifyError::InvalidInput { .. })
    ));
}

#[test]
fn the_surrogate_is_used_only_for_large_matrices() {
    let n = 300;
    assert_eq!(
        DualNorm::new(&Metric::Ring, 20_000).unwrap().method(),
        W1Method::Exact
    );
    assert_eq!(
        DualNorm::new(&Metric::Discrete, 20_000).unwrap().method(),
        W1Method::Exact
    );
    let big = DualNorm::new(&Metric::Matrix(line_matrix(n)), n).unwrap();
    assert_eq!(big.method(), W1Method::Surrogate);
    assert_eq!(big.method().as_str(), "surrogate");
    assert_eq!(W1Method::Exact.as_str(), "exact");
}

proptest! {
    #[test]
    fn the_norm_is_absolutely_homogeneous_and_subadditive(
        seed in any::<u64>(),
        n in 1usize..24,
        scale in -50.0f64..50.0,
        kind in 0usize..4,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let metric = match kind {
            0 => Metric::Discrete,
            1 => Metric::Line,
            2 => Metric::Ring,
            _ => Metric::Matrix(random_metric(&mut rng, n)),
        };
        let dn = DualNorm::new(&metric, n).unwrap();
        let a = random_zero_mass(&mut rng, n, 0.4);
        let b = random_zero_mass(&mut rng, n, 0.4);
        let na = dn.norm(&a);
        let scaled: Vec<f64> = a.iter().map(|x| x * scale).collect();
        let tol = 1e-12 * (1.0 + scale.abs());
        prop_assert!((dn.norm(&scaled) - scale.abs() * na).abs() <= tol * 10.0);
        let sum: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
        prop_assert!(dn.norm(&sum) <= na + dn.norm(&b) + 1e-12);
        // Between the two elementary bounds ½‖ξ‖₁·min(d_min, 2) ≤ ‖ξ‖ ≤ ‖ξ‖₁ (every unit of
        // mass moves at a cost in [d_min, 2]); d_min = 1 for the three named metrics.
        let l1: f64 = a.iter().map(|x| x.abs()).sum();
        prop_assert!(na <= l1 + 1e-12);
        if kind < 3 {
            prop_assert!(na >= 0.5 * l1 - 1e-12);
        }
    }

    #[test]
    fn sparse_and_dense_inputs_give_the_same_norm(
        seed in any::<u64>(),
        n in 1usize..40,
        kind in 0usize..4,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let metric = match kind {
            0 => Metric::Discrete,
            1 => Metric::Line,
            2 => Metric::Ring,
            _ => Metric::Matrix(random_dissimilarity(&mut rng, n)),
        };
        let dn = DualNorm::new(&metric, n).unwrap();
        let xi = random_zero_mass(&mut rng, n, 0.7);
        let (idx, val) = to_sparse(&xi);
        prop_assert!((dn.norm(&xi) - dn.norm_sparse(&idx, &val)).abs() <= 1e-12);
    }
}
