//! Multi-parameter embedding (SPEC §2.4, paper §4.3–4.4, App. C.1): the Jacobian J = ∂Q*/∂θ by
//! p linear solves with one factorisation, the pullback metric G = JᵀWJ (W = I) and its
//! eigendecomposition (faer), the ellipsoid E_ε = {Δθ : Δθᵀ G Δθ ≤ ε²}, a Hutchinson estimate of
//! tr G from Jacobian–vector products, and the projected feasible cone of the active gap
//! constraints.
//!
//! A zero eigenvalue means Q* does not move along that axis to first order: its radius is
//! unbounded. JSON has no ∞, so such radii are reported as the sentinel [`UNBOUNDED_RADIUS`] and
//! flagged in `unbounded`.

#![allow(non_snake_case)]
// index loops over (s, a) mirror the formulas
#![allow(clippy::needless_range_loop)]

use faer::{Mat, Side};
use rand::{Rng, SeedableRng};

use super::error::{CertifyError, Result};
use super::input::DirectionInput;
use super::output::{ActiveConstraint, ConeReport, DirectionFeasibility, EllipsoidReport};
use super::solver::Solver;

/// Radius reported for an axis with a (numerically) zero eigenvalue.
pub const UNBOUNDED_RADIUS: f64 = 1e300;
/// Hutchinson probes (Rademacher, seed 0).
pub const HUTCHINSON_PROBES: usize = 64;

/// J u for a direction u = Σ_j u_j θ_j: one solve (I−γP_π)V' = (∂r u)_π + γ(∂P u V)_π,
/// then Q' = ∂r u + γ(∂P u V + P V').
fn jvp(
    solver: &mut Solver,
    l: &super::path::Locus,
    pi: &[usize],
    v: &[f64],
    dirs: &[DirectionInput],
    u: &[f64],
) -> Result<Vec<f64>> {
    let m = solver.model();
    let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
    let mut dr = vec![0.0; S * A];
    let mut dpv = vec![0.0; S * A];
    for (d, &c) in dirs.iter().zip(u) {
        if c == 0.0 {
            continue;
        }
        for s in 0..S {
            for a in 0..A {
                dr[s * A + a] += c * d.d_rewards[s][a];
                let row = &d.d_transitions[s][a];
                dpv[s * A + a] += c * row.iter().zip(v).map(|(p, x)| p * x).sum::<f64>();
            }
        }
    }
    let b: Vec<f64> = (0..S)
        .map(|s| dr[s * A + pi[s]] + g * dpv[s * A + pi[s]])
        .collect();
    let v1 = solver.linear_solve(l, pi, &b)?;
    let mut pv1 = vec![0.0; S * A];
    m.apply_kernel(l, &v1, Some(&mut pv1), None);
    Ok((0..S * A).map(|i| dr[i] + g * (dpv[i] + pv1[i])).collect())
}

/// The ellipsoid and cone at the directions' base point.
pub fn ellipsoid_and_cone(
    solver: &mut Solver,
    dirs: &[DirectionInput],
    epsilon: f64,
    xi: f64,
    cone_tol: f64,
) -> Result<(EllipsoidReport, ConeReport)> {
    let m = solver.model();
    let (S, A) = (m.n_states, m.n_actions);
    let at = dirs[0].at_tau;
    let l = m.locus_right(at);
    let sol = solver.solve(&l, None)?;
    let p = dirs.len();
    let mut J: Vec<Vec<f64>> = Vec::with_capacity(p);
    for j in 0..p {
        let mut u = vec![0.0; p];
        u[j] = 1.0;
        J.push(jvp(solver, &l, &sol.pi, &sol.v, dirs, &u)?);
    }
    let G = Mat::<f64>::from_fn(p, p, |i, k| {
        J[i].iter().zip(&J[k]).map(|(x, y)| x * y).sum()
    });
    let eig = G
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| CertifyError::Numerical {
            message: format!("eigendecomposition of G failed: {e:?}"),
        })?;
    let lam: Vec<f64> = (0..p).map(|i| eig.S()[i]).collect();
    let lmax = lam.iter().cloned().fold(0.0f64, f64::max);
    let floor = lmax * 1e-12 * p as f64;
    let axes: Vec<Vec<f64>> = (0..p)
        .map(|i| (0..p).map(|k| eig.U()[(k, i)]).collect())
        .collect();
    let unbounded: Vec<bool> = lam.iter().map(|&x| x <= floor).collect();
    let radii: Vec<f64> = lam
        .iter()
        .zip(&unbounded)
        .map(|(&x, &u)| {
            if u {
                UNBOUNDED_RADIUS
            } else {
                epsilon / x.sqrt()
            }
        })
        .collect();
    // Hutchinson: tr G = E[zᵀGz] = E‖Jz‖², z Rademacher
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut acc = 0.0;
    for _ in 0..HUTCHINSON_PROBES {
        let z: Vec<f64> = (0..p)
            .map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 })
            .collect();
        let jz = jvp(solver, &l, &sol.pi, &sol.v, dirs, &z)?;
        acc += jz.iter().map(|x| x * x).sum::<f64>();
    }
    let trace_hutchinson = acc / HUTCHINSON_PROBES as f64;
    let trace_exact: f64 = (0..p).map(|i| G[(i, i)]).sum();
    let ellipsoid = EllipsoidReport {
        at_tau: at,
        names: dirs.iter().map(|d| d.name.clone()).collect(),
        g: (0..p)
            .map(|i| (0..p).map(|k| G[(i, k)]).collect())
            .collect(),
        eigenvalues: lam,
        axes,
        radii,
        trace_hutchinson,
        epsilon,
        unbounded,
        trace_exact,
        hutchinson_probes: HUTCHINSON_PROBES,
    };
    // cone: active h_s = Q(s,a*) − Q(s,a₂) − ξ with |h_s| ≤ tol
    let mut active = Vec::new();
    if A >= 2 {
        for s in 0..S {
            let best = sol.pi[s];
            let qs = &sol.q[s * A..(s + 1) * A];
            let second = (0..A)
                .filter(|&a| a != best)
                .fold(None, |acc: Option<usize>, a| match acc {
                    Some(b) if qs[b] >= qs[a] => Some(b),
                    _ => Some(a),
                })
                .expect("A ≥ 2");
            let h = qs[best] - qs[second] - xi;
            if h.abs() <= cone_tol {
                let normal = (0..p)
                    .map(|j| J[j][s * A + best] - J[j][s * A + second])
                    .collect();
                active.push(ActiveConstraint {
                    state: s,
                    best,
                    second,
                    normal,
                    slack: h,
                });
            }
        }
    }
    let feasible = (0..p)
        .map(|j| DirectionFeasibility {
            direction: dirs[j].name.clone(),
            ok: active.iter().all(|c| c.normal[j] >= -1e-12),
        })
        .collect();
    Ok((ellipsoid, ConeReport { active, feasible }))
}
