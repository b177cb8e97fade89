//! The batched solver (one segment's points in lockstep, series guesses, clustered
//! factorisations) against an independent solve at every point: P(τ) and r(τ) built here from the
//! knots, policy iteration with a fresh faer LU per policy evaluation.

use faer::linalg::solvers::Solve;
use faer::Mat;
use htsched::certify::input::{Interpolation, PathInput, PathSpec, TransitionsInput};
use htsched::certify::path::Model;
use htsched::certify::solver::Solver;
use htsched::certify::testing::random_dense_path;

fn with(mut p: PathInput, gamma: f64, interp: Interpolation) -> PathInput {
    p.gamma = gamma;
    if let PathSpec::Knots { interpolation, .. } = &mut p.path {
        *interpolation = interp;
    }
    p
}

/// Q*_τ by plain policy iteration on the interpolated MDP, nothing shared with the engine.
fn reference_q(p: &PathInput, tau: f64) -> Vec<f64> {
    let PathSpec::Knots {
        knots,
        interpolation,
    } = &p.path
    else {
        unreachable!("knots")
    };
    let (s_n, a_n, g) = (p.n_states, p.n_actions, p.gamma);
    let k = (0..knots.len() - 1)
        .find(|&k| tau <= knots[k + 1].tau)
        .unwrap_or(knots.len() - 2);
    let u = (tau - knots[k].tau) / (knots[k + 1].tau - knots[k].tau);
    let w = match interpolation {
        Interpolation::Linear => u,
        Interpolation::Smoothstep => u * u * (3.0 - 2.0 * u),
    };
    let dense = |t: &TransitionsInput| match t {
        TransitionsInput::Dense(p) => p.clone(),
        TransitionsInput::Sparse(_) => unreachable!("dense"),
    };
    let (p0, p1) = (
        dense(&knots[k].transitions),
        dense(&knots[k + 1].transitions),
    );
    let r = |s: usize, a: usize| {
        let (x, y) = (knots[k].rewards[s][a], knots[k + 1].rewards[s][a]);
        x + w * (y - x)
    };
    let pr = |s: usize, a: usize, j: usize| p0[s][a][j] + w * (p1[s][a][j] - p0[s][a][j]);
    let mut pi = vec![0usize; s_n];
    loop {
        let m = Mat::<f64>::from_fn(s_n, s_n, |i, j| {
            (if i == j { 1.0 } else { 0.0 }) - g * pr(i, pi[i], j)
        });
        let mut v = Mat::<f64>::from_fn(s_n, 1, |i, _| r(i, pi[i]));
        m.partial_piv_lu().solve_in_place(v.as_mut());
        let q: Vec<f64> = (0..s_n * a_n)
            .map(|i| {
                let (s, a) = (i / a_n, i % a_n);
                r(s, a) + g * (0..s_n).map(|j| pr(s, a, j) * v[(j, 0)]).sum::<f64>()
            })
            .collect();
        let mut changed = false;
        for s in 0..s_n {
            let row = &q[s * a_n..(s + 1) * a_n];
            let best = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            if row[pi[s]] < best - 1e-12 * (1.0 + best.abs()) {
                pi[s] = row.iter().position(|&x| x == best).unwrap();
                changed = true;
            }
        }
        if !changed {
            return q;
        }
    }
}

fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    let scale = b.iter().fold(1e-300f64, |m, x| m.max(x.abs()));
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

/// Solves 17 points per segment as one batch; returns the solver's factorisation count.
fn check_batches(p: &PathInput) -> usize {
    let model = Model::new(p).unwrap();
    let mut solver = Solver::new(&model);
    let mut warm: Option<Vec<usize>> = None;
    for k in 0..model.n_segments() {
        let (t0, t1) = (model.taus[k], model.taus[k + 1]);
        let loci: Vec<_> = (0..=16)
            .map(|i| model.locus_on(t0 + (t1 - t0) * i as f64 / 16.0, k))
            .collect();
        let sols = solver.solve_many(&loci, warm.as_deref()).unwrap();
        for (l, s) in loci.iter().zip(&sols) {
            let e = rel_diff(&s.q, &reference_q(p, l.tau));
            assert!(e <= 1e-11, "Q* at τ={} differs by {e:e} (relative)", l.tau);
        }
        // derivatives of the batch against one point at a time on a solver with no series
        let refs: Vec<_> = sols.iter().collect();
        let batch = solver.derivatives_many(&refs).unwrap();
        let mut single = Solver::new(&model);
        for (s, d) in sols.iter().zip(&batch) {
            let one = single.derivatives(s).unwrap();
            let (e1, e2) = (rel_diff(&d.q1, &one.q1), rel_diff(&d.q2, &one.q2));
            assert!(
                e1 <= 1e-10 && e2 <= 1e-10,
                "τ={}: Q' {e1:e}, Q'' {e2:e}",
                s.locus.tau
            );
        }
        warm = sols.last().map(|s| s.pi.clone());
    }
    assert!(solver.stats.max_linear_residual <= 1e-13);
    solver.stats.factorizations
}

#[test]
fn batches_on_slowly_moving_kernels_match_independent_solves() {
    // knots of i.i.d. rows: P moves little in operator terms, one factorisation per segment
    let p = with(random_dense_path(3, 12, 3, 3), 0.9, Interpolation::Linear);
    let factorizations = check_batches(&p);
    assert!(factorizations <= 4, "{factorizations} factorisations");
}

/// Knots whose kernels are different permutations (stay put, then move 1 + a states on): the
/// operator I − γP_π(τ) changes by O(1) along each segment, so one factorisation cannot
/// precondition a whole segment at γ = 0.99.
fn permutation_path(n: usize, gamma: f64, interp: Interpolation) -> PathInput {
    let mut p = random_dense_path(7, n, 2, 3);
    p.gamma = gamma;
    if let PathSpec::Knots {
        knots,
        interpolation,
    } = &mut p.path
    {
        *interpolation = interp;
        for (k, knot) in knots.iter_mut().enumerate() {
            let rows: Vec<Vec<Vec<f64>>> = (0..n)
                .map(|s| {
                    (0..2)
                        .map(|a| {
                            let to = (s + k * (1 + a)) % n;
                            (0..n).map(|j| if j == to { 1.0 } else { 0.0 }).collect()
                        })
                        .collect()
                })
                .collect();
            knot.transitions = TransitionsInput::Dense(rows);
        }
    }
    p
}

#[test]
fn batches_on_fast_moving_kernels_refactor_and_still_match() {
    for interp in [Interpolation::Linear, Interpolation::Smoothstep] {
        let p = permutation_path(9, 0.99, interp);
        let factorizations = check_batches(&p);
        // more than one per segment: stalled columns got factorisations of their own
        assert!(factorizations > 2, "{factorizations} factorisations");
    }
}
