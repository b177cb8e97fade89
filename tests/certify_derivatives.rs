//! Exact IFT derivatives against central finite differences of re-solved Q*, on random dense and
//! sparse paths under both interpolations (relative error ≤ 1e-6). Richardson-extrapolated
//! differences (O(h⁴)) keep the truncation error far below the tolerance.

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

/// Checks Q' and Q'' at τ (interior of a segment) against finite differences.
fn check(p: &PathInput, tau: f64) {
    let model = Model::new(p).unwrap();
    let mut solver = Solver::new(&model);
    let l = model.locus(tau);
    let sol = solver.solve(&l, None).unwrap();
    let d = solver.derivatives(&sol).unwrap();
    let mut q_at = |t: f64| {
        let lt = model.locus_on(t, l.seg);
        let s = solver.solve(&lt, Some(&sol.pi)).unwrap();
        assert_eq!(
            s.pi, sol.pi,
            "π* changed within the difference stencil at τ={tau}"
        );
        s.q
    };
    // Q' with h = 1e-3, Q'' with h = 1e-2 (its round-off grows like ε/h²), both Richardson-
    // extrapolated from h and h/2
    let n = sol.q.len();
    let q0 = sol.q.clone();
    let mut fd = |h: f64, second: bool| -> Vec<f64> {
        let mut at = |h: f64| {
            let (p, m) = (q_at(tau + h), q_at(tau - h));
            (0..n)
                .map(|i| {
                    if second {
                        (p[i] - 2.0 * q0[i] + m[i]) / (h * h)
                    } else {
                        (p[i] - m[i]) / (2.0 * h)
                    }
                })
                .collect::<Vec<_>>()
        };
        let (a, b) = (at(h), at(h / 2.0));
        (0..n).map(|i| (4.0 * b[i] - a[i]) / 3.0).collect()
    };
    let fd1 = fd(1e-3, false);
    let fd2 = fd(1e-2, true);
    let e1 = rel_err(&d.q1, &fd1);
    let e2 = rel_err(&d.q2, &fd2);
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
    #![proptest_config(ProptestConfig::with_cases(16))]
    #[test]
    fn derivatives_match_finite_differences_on_random_dense_paths(
        seed in 0u64..10_000, s in 2usize..10, a in 2usize..4, u in 0.05f64..0.45, smooth: bool,
    ) {
        let interp = if smooth { Interpolation::Smoothstep } else { Interpolation::Linear };
        let p = with_interpolation(random_dense_path(seed, s, a, 3), interp);
        check(&p, u);
    }
}
