//! Exact IFT derivatives against central finite differences of re-solved Q* (for Q') and of the
//! exact Q' (for Q''), on random dense and sparse paths under both interpolations (relative
//! error ≤ 1e-6). Richardson-extrapolated differences (O(h⁴)) keep the truncation error far
//! below the tolerance.

use htsched::certify::input::{Interpolation, PathInput, PathSpec};
use htsched::certify::path::Model;
use htsched::certify::solver::Solver;
use htsched::certify::testing::{random_dense_path, random_sparse_ring_path};
use proptest::prelude::*;

fn with_interpolation(mut p: PathInput, interp: Interpolation) -> PathInput {
    if let PathSpec::Knots { interpolation, .. } = &mut p.path {
        *interpolation = interp;
    }
    p
}

fn rel_err(exact: &[f64], approx: &[f64]) -> f64 {
    let scale = exact.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-300);
    exact
        .iter()
        .zip(approx)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

/// Checks Q' at τ (interior of a segment) against central differences of Q*, and Q'' against
/// central differences of the exact Q'. Differencing Q' rather than taking a second difference
/// of Q keeps the solver's residual (SOLVE_TOL·‖Q‖ ≈ 1e-12) from being divided by h²: a second
/// difference at h = 1e-2 carried 1.7e-6 of a small |Q''| in noise alone (seed 3078, S = 2,
/// A = 3, τ = 0.05), and larger h let smoothstep's higher derivatives through.
fn check(p: &PathInput, tau: f64) {
    let model = Model::new(p).unwrap();
    let mut solver = Solver::new(&model);
    let l = model.locus(tau);
    let sol = solver.solve(&l, None).unwrap();
    let d = solver.derivatives(&sol).unwrap();
    // (Q*, Q') at τ + δ on the same segment, with π* required unchanged inside the stencil
    let mut at = |t: f64| {
        let lt = model.locus_on(t, l.seg);
        let s = solver.solve(&lt, Some(&sol.pi)).unwrap();
        assert_eq!(
            s.pi, sol.pi,
            "π* changed within the difference stencil at τ={tau}"
        );
        let q1 = solver.derivatives(&s).unwrap().q1;
        (s.q, q1)
    };
    // central differences Richardson-extrapolated from h and h/2 (O(h⁴)): h = 1e-3 for Q',
    // h = 3e-3 for Q'' (Q' carries its own solve residual, which the difference divides by h)
    let n = sol.q.len();
    let mut central = |h: f64| {
        let ((qp, q1p), (qm, q1m)) = (at(tau + h), at(tau - h));
        let diff = |p: &[f64], m: &[f64]| -> Vec<f64> {
            (0..n).map(|i| (p[i] - m[i]) / (2.0 * h)).collect()
        };
        (diff(&qp, &qm), diff(&q1p, &q1m))
    };
    let ((a1, _), (b1, _)) = (central(1e-3), central(5e-4));
    let ((_, a2), (_, b2)) = (central(3e-3), central(1.5e-3));
    let richardson =
        |a: &[f64], b: &[f64]| -> Vec<f64> { (0..n).map(|i| (4.0 * b[i] - a[i]) / 3.0).collect() };
    let e1 = rel_err(&d.q1, &richardson(&a1, &b1));
    let e2 = rel_err(&d.q2, &richardson(&a2, &b2));
    assert!(e1 <= 1e-6, "Q' relative error {e1:e} at τ={tau}");
    assert!(e2 <= 1e-6, "Q'' relative error {e2:e} at τ={tau}");
}

#[test]
fn dense_linear_derivatives_match_finite_differences() {
    let p = random_dense_path(1, 8, 3, 3);
    for &t in &[0.13, 0.31, 0.77] {
        check(&p, t);
    }
}

#[test]
fn dense_smoothstep_derivatives_match_finite_differences() {
    let p = with_interpolation(random_dense_path(2, 8, 3, 3), Interpolation::Smoothstep);
    for &t in &[0.13, 0.31, 0.77] {
        check(&p, t);
    }
}

#[test]
fn sparse_linear_derivatives_match_finite_differences() {
    let p = random_sparse_ring_path(3, 40, 5, 3);
    for &t in &[0.21, 0.64] {
        check(&p, t);
    }
}

#[test]
fn sparse_smoothstep_derivatives_match_finite_differences() {
    let p = with_interpolation(
        random_sparse_ring_path(4, 40, 5, 4),
        Interpolation::Smoothstep,
    );
    for &t in &[0.21, 0.52, 0.9] {
        check(&p, t);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn derivatives_match_finite_differences_on_random_dense_paths(
        seed in 0u64..10_000, s in 2usize..10, a in 2usize..4, u in 0.05f64..0.45, smooth: bool,
    ) {
        let interp = if smooth { Interpolation::Smoothstep } else { Interpolation::Linear };
        let p = with_interpolation(random_dense_path(seed, s, a, 3), interp);
        check(&p, u);
    }
}
