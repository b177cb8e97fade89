//! Exact solves along the path: policy iteration warm-started from a neighbouring point, linear
//! solves with (I − γP_π(τ)), and the implicit-function derivatives of SPEC §2.3.
//!
//! Linear solves. Every system is A x = b with A = I − γP_π(τ), P_π stochastic, hence
//! ‖A⁻¹‖∞ ≤ 1/(1−γ) and ‖x − x*‖∞ ≤ ‖b − Ax‖∞/(1−γ): a residual computed matrix-free from the
//! knot rows is a *certified* error bound, whatever produced x. So the solver keeps one
//! factorisation (dense faer `partial_piv_lu`, or sparse faer LU with its `SymbolicLu` reused
//! while the pattern repeats) and uses it as a preconditioner for the stationary iteration
//! x ← x + F⁻¹(b − A x) at nearby τ (and nearby π). When the iteration stalls it refactors at the
//! current (τ, π). Along a policy-constant run where P does not move, one factorisation serves
//! the whole run exactly (one step, zero correction); where P moves slowly, a few O(S²) (dense)
//! or O(nnz) (sparse) sweeps replace an O(S³) factorisation. Each accepted solution has a
//! residual ≤ 1e-13·(‖b‖∞ + ‖x‖∞), or is refused (or flagged, see `loose_solves`).
//!
//! Ties in π: an action is kept while it is within `tie_tol` of the best; the converged policy is
//! then canonicalised to the lowest index within `tie_tol`, so π*(τ) does not depend on the warm
//! start.

#![allow(non_snake_case)]
// index loops over (s, a) mirror the formulas
#![allow(clippy::needless_range_loop)]

use faer::linalg::solvers::{PartialPivLu, Solve};
use faer::sparse::linalg::solvers::{Lu as SpLu, SymbolicLu};
use faer::sparse::{SparseColMat, Triplet};
use faer::Mat;

use super::error::{CertifyError, Result};
use super::path::{Locus, Model};

/// Relative residual at which a linear solve is accepted.
pub const SOLVE_TOL: f64 = 1e-13;
/// Relative residual above which a solve is a numerical failure (between the two: accepted and
/// counted in `loose_solves`).
pub const SOLVE_FAIL_TOL: f64 = 1e-9;
/// Relative tolerance for ties between actions.
pub const TIE_TOL: f64 = 1e-12;
const MAX_PI_ITERS: usize = 500;
const MAX_SWEEPS: usize = 20;

/// One solved point of the path.
#[derive(Clone, Debug)]
pub struct Solution {
    pub locus: Locus,
    /// Q*_τ flattened (s·A + a).
    pub q: Vec<f64>,
    /// V*_τ = Q*_τ(·, π*(·)).
    pub v: Vec<f64>,
    pub pi: Vec<usize>,
    /// (ΔP V*)(s,a) of the segment: P' V = c1·dpv.
    pub dpv: Vec<f64>,
    /// Global action gap g_τ (Def. 4.2); +∞ with a single action.
    pub gap: f64,
    /// ‖TQ − Q‖∞.
    pub residual: f64,
}

/// Exact first and second derivatives of Q*_τ with π fixed.
#[derive(Clone, Debug)]
pub struct Derivatives {
    pub q1: Vec<f64>,
    pub q2: Vec<f64>,
    /// v_τ = ‖Q'‖∞
    pub speed: f64,
    /// κ_τ = ‖Q''‖∞
    pub kappa: f64,
    /// ‖V'‖∞ (used by the curvature bound's cross term)
    pub v1_inf: f64,
}

/// Counters recorded in the certificate.
#[derive(Clone, Debug, Default)]
pub struct SolveStats {
    pub solves: usize,
    pub linear_solves: usize,
    pub factorizations: usize,
    pub sweeps: usize,
    pub pi_iterations: usize,
    pub max_residual: f64,
    pub max_linear_residual: f64,
    pub loose_solves: usize,
}

enum FactorKind {
    Dense(PartialPivLu<f64>),
    Sparse(SpLu<usize, f64>),
}

struct Factor {
    kind: FactorKind,
}

impl Factor {
    fn solve_in_place(&self, b: &mut [f64]) {
        let n = b.len();
        let mut m = Mat::<f64>::from_fn(n, 1, |i, _| b[i]);
        match &self.kind {
            FactorKind::Dense(lu) => lu.solve_in_place(m.as_mut()),
            FactorKind::Sparse(lu) => lu.solve_in_place(m.as_mut()),
        }
        for (i, x) in b.iter_mut().enumerate() {
            *x = m[(i, 0)];
        }
    }
}

/// Policy iteration and IFT derivatives over one model.
pub struct Solver<'m, 'a> {
    model: &'m Model<'a>,
    factor: Option<Factor>,
    symbolic: Option<(Vec<usize>, Vec<usize>, SymbolicLu<usize>)>,
    pub stats: SolveStats,
    /// Seconds the last factorisation took, and seconds spent in correction sweeps since: once
    /// the sweeps have cost as much as a factorisation, the next solve refactors at its own
    /// (τ, π). This picks between "one factorisation, many sweeps" and "factor every point" by
    /// measurement, for dense and sparse alike.
    factor_secs: f64,
    sweep_secs: f64,
    /// Running sup of V*'s Lipschitz data is kept by the caller; this is scratch.
    buf: Vec<f64>,
}

fn inf_norm(x: &[f64]) -> f64 {
    x.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

impl<'m, 'a> Solver<'m, 'a> {
    pub fn new(model: &'m Model<'a>) -> Self {
        Solver {
            model,
            factor: None,
            symbolic: None,
            factor_secs: 0.0,
            sweep_secs: 0.0,
            stats: SolveStats::default(),
            buf: vec![0.0; model.n_states],
        }
    }

    pub fn model(&self) -> &'m Model<'a> {
        self.model
    }

    /// Solves the MDP at τ = `l.tau` by policy iteration from `warm` (or the greedy policy of r).
    pub fn solve(&mut self, l: &Locus, warm: Option<&[usize]>) -> Result<Solution> {
        let m = self.model;
        let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
        let mut r = vec![0.0; S * A];
        m.reward(l, &mut r);
        let mut pi: Vec<usize> = match warm {
            Some(p) => p.to_vec(),
            None => (0..S)
                .map(|s| argmax_lowest(&r[s * A..(s + 1) * A]))
                .collect(),
        };
        let mut q = vec![0.0; S * A];
        let mut dpv = vec![0.0; S * A];
        let mut v;
        let mut iters = 0;
        loop {
            let rpi: Vec<f64> = (0..S).map(|s| r[s * A + pi[s]]).collect();
            v = self.linear_solve(l, &pi, &rpi)?;
            m.apply_kernel(l, &v, Some(&mut q), Some(&mut dpv));
            for i in 0..S * A {
                q[i] = r[i] + g * q[i];
            }
            iters += 1;
            let mut changed = false;
            for s in 0..S {
                let qs = &q[s * A..(s + 1) * A];
                let best = qs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let tol = TIE_TOL * (1.0 + best.abs());
                if qs[pi[s]] < best - tol {
                    pi[s] = (0..A).find(|&a| qs[a] >= best - tol).unwrap_or(0);
                    changed = true;
                }
            }
            if !changed {
                break;
            }
            if iters >= MAX_PI_ITERS {
                return Err(CertifyError::Numerical {
                    message: format!(
                        "policy iteration did not converge at τ={} in {MAX_PI_ITERS} steps",
                        l.tau
                    ),
                });
            }
        }
        self.stats.pi_iterations += iters;
        self.stats.solves += 1;
        // canonical tie-break: lowest action index within the tie tolerance.
        // Bellman residual: with Q = r + γPV for the solver's V and m = max_a Q,
        // TQ − Q = γP(m − V), so ‖TQ − Q‖∞ ≤ γ‖m − V‖∞ (P stochastic): an exact bound in O(S)
        // that also measures the linear solve's accuracy, since m(s) − V(s) ≥ Q(s,π(s)) − V(s)
        // is the residual of (I − γP_π)V = r_π at s.
        let mut gap = f64::INFINITY;
        let mut res = 0.0f64;
        for s in 0..S {
            let qs = &q[s * A..(s + 1) * A];
            let best = qs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let tol = TIE_TOL * (1.0 + best.abs());
            res = res.max(g * (best - v[s]).abs());
            pi[s] = (0..A).find(|&a| qs[a] >= best - tol).unwrap_or(0);
            let second = (0..A)
                .filter(|&a| a != pi[s])
                .map(|a| qs[a])
                .fold(f64::NEG_INFINITY, f64::max);
            gap = gap.min(best - second);
            v[s] = qs[pi[s]];
        }
        let scale = 1.0 + inf_norm(&q);
        if !res.is_finite() || res > 1e-8 * scale {
            return Err(CertifyError::Numerical {
                message: format!(
                    "Bellman residual {res:e} at τ={} exceeds 1e-8·(1+‖Q‖∞)",
                    l.tau
                ),
            });
        }
        self.stats.max_residual = self.stats.max_residual.max(res);
        Ok(Solution {
            locus: *l,
            q,
            v,
            pi,
            dpv,
            gap,
            residual: res,
        })
    }

    /// Exact derivatives of Q*_τ at a solved point, with the policy `pi` held fixed
    /// (SPEC §2.3): (I−γP_π)V' = r'_π + γ(P'V)_π, Q' = r' + γ(P'V + PV');
    /// (I−γP_π)V'' = r''_π + γ(P''V + 2P'V')_π, Q'' = r'' + γ(P''V + 2P'V' + PV'').
    pub fn derivatives(&mut self, sol: &Solution, pi: &[usize]) -> Result<Derivatives> {
        let m = self.model;
        let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
        let l = &sol.locus;
        let (c1, c2) = (l.wt.c1, l.wt.c2);
        let dr = m.reward_delta(l.seg);
        let b1: Vec<f64> = (0..S)
            .map(|s| {
                let i = s * A + pi[s];
                c1 * dr[i] + g * c1 * sol.dpv[i]
            })
            .collect();
        let v1 = self.linear_solve(l, pi, &b1)?;
        let mut pv1 = vec![0.0; S * A];
        let mut dpv1 = vec![0.0; S * A];
        m.apply_kernel(l, &v1, Some(&mut pv1), Some(&mut dpv1));
        let q1: Vec<f64> = (0..S * A)
            .map(|i| c1 * dr[i] + g * (c1 * sol.dpv[i] + pv1[i]))
            .collect();
        let b2: Vec<f64> = (0..S)
            .map(|s| {
                let i = s * A + pi[s];
                c2 * dr[i] + g * (c2 * sol.dpv[i] + 2.0 * c1 * dpv1[i])
            })
            .collect();
        let v2 = self.linear_solve(l, pi, &b2)?;
        let mut pv2 = vec![0.0; S * A];
        m.apply_kernel(l, &v2, Some(&mut pv2), None);
        let q2: Vec<f64> = (0..S * A)
            .map(|i| c2 * dr[i] + g * (c2 * sol.dpv[i] + 2.0 * c1 * dpv1[i] + pv2[i]))
            .collect();
        Ok(Derivatives {
            speed: inf_norm(&q1),
            kappa: inf_norm(&q2),
            v1_inf: inf_norm(&v1),
            q1,
            q2,
        })
    }

    /// r − A x for A = I − γP_π(τ), matrix-free.
    fn residual(&mut self, l: &Locus, pi: &[usize], x: &[f64], b: &[f64], out: &mut [f64]) {
        let g = self.model.gamma;
        self.model.apply_policy_kernel(l, pi, x, &mut self.buf);
        for i in 0..x.len() {
            out[i] = b[i] - (x[i] - g * self.buf[i]);
        }
    }

    /// Solves (I − γP_π(τ)) x = b to a certified relative residual (module docs).
    pub fn linear_solve(&mut self, l: &Locus, pi: &[usize], b: &[f64]) -> Result<Vec<f64>> {
        self.stats.linear_solves += 1;
        let n = b.len();
        let bn = inf_norm(b);
        let mut res = vec![0.0; n];
        if bn == 0.0 {
            return Ok(vec![0.0; n]);
        }
        // 1) iterate with the factorisation we have, unless its sweeps have cost a factorisation
        if self.factor.is_some() && self.sweep_secs <= self.factor_secs {
            let t = std::time::Instant::now();
            let x = self.iterate(l, pi, b, bn, &mut res, MAX_SWEEPS)?;
            self.sweep_secs += t.elapsed().as_secs_f64();
            if let Some(x) = x {
                return Ok(x);
            }
        }
        // 2) refactor at (τ, π) and refine
        self.factorize(l, pi)?;
        if let Some(x) = self.iterate(l, pi, b, bn, &mut res, 4)? {
            return Ok(x);
        }
        // 3) accept a loose solve, or refuse
        let f = self.factor.as_ref().expect("just factorised");
        let mut x = b.to_vec();
        f.solve_in_place(&mut x);
        self.residual(l, pi, &x, b, &mut res);
        let rel = inf_norm(&res) / (bn + inf_norm(&x));
        if rel.is_finite() && rel <= SOLVE_FAIL_TOL {
            self.stats.loose_solves += 1;
            self.stats.max_linear_residual = self.stats.max_linear_residual.max(rel);
            return Ok(x);
        }
        Err(CertifyError::Numerical {
            message: format!(
                "linear solve with I − γP_π at τ={} has relative residual {rel:e}",
                l.tau
            ),
        })
    }

    /// Preconditioned stationary iteration; `None` when it stalls or runs out of sweeps.
    fn iterate(
        &mut self,
        l: &Locus,
        pi: &[usize],
        b: &[f64],
        bn: f64,
        res: &mut [f64],
        max_sweeps: usize,
    ) -> Result<Option<Vec<f64>>> {
        let mut x = b.to_vec();
        self.factor.as_ref().expect("factor").solve_in_place(&mut x);
        let mut prev = f64::INFINITY;
        for _ in 0..max_sweeps {
            self.residual(l, pi, &x, b, res);
            let rn = inf_norm(res);
            let xn = inf_norm(&x);
            if !rn.is_finite() || !xn.is_finite() {
                return Ok(None);
            }
            let rel = rn / (bn + xn);
            if rel <= SOLVE_TOL {
                self.stats.max_linear_residual = self.stats.max_linear_residual.max(rel);
                return Ok(Some(x));
            }
            // stalled: contraction worse than 1/2 per sweep
            if rn > 0.5 * prev {
                return Ok(None);
            }
            prev = rn;
            self.factor.as_ref().expect("factor").solve_in_place(res);
            self.stats.sweeps += 1;
            for i in 0..x.len() {
                x[i] += res[i];
            }
        }
        Ok(None)
    }

    fn factorize(&mut self, l: &Locus, pi: &[usize]) -> Result<()> {
        let t = std::time::Instant::now();
        self.factorize_inner(l, pi)?;
        self.factor_secs = t.elapsed().as_secs_f64();
        self.sweep_secs = 0.0;
        Ok(())
    }

    fn factorize_inner(&mut self, l: &Locus, pi: &[usize]) -> Result<()> {
        let m = self.model;
        let (S, g, w) = (m.n_states, m.gamma, l.wt.w);
        self.stats.factorizations += 1;
        let kind = if !m.sparse {
            let rows: Vec<(&[f64], &[f64])> = (0..S)
                .map(|s| {
                    let r0 = match m.row(l.seg, s, pi[s]) {
                        super::path::Row::Dense(p) => p,
                        super::path::Row::Sparse(_) => unreachable!("dense model"),
                    };
                    let r1 = match m.row(l.seg + 1, s, pi[s]) {
                        super::path::Row::Dense(p) => p,
                        super::path::Row::Sparse(_) => unreachable!("dense model"),
                    };
                    (r0, r1)
                })
                .collect();
            let a = Mat::<f64>::from_fn(S, S, |i, j| {
                let (r0, r1) = rows[i];
                let p = r0[j] + w * (r1[j] - r0[j]);
                (if i == j { 1.0 } else { 0.0 }) - g * p
            });
            FactorKind::Dense(a.partial_piv_lu())
        } else {
            let mut buf = vec![0.0; S];
            let mut mark = vec![false; S];
            let mut touched = Vec::new();
            let mut trip = Vec::new();
            for s in 0..S {
                touched.clear();
                mark[s] = true;
                touched.push(s);
                buf[s] = 0.0;
                m.row(l.seg, s, pi[s])
                    .scatter(1.0 - w, &mut buf, &mut touched, &mut mark);
                m.row(l.seg + 1, s, pi[s])
                    .scatter(w, &mut buf, &mut touched, &mut mark);
                for &j in touched.iter() {
                    let val = (if j == s { 1.0 } else { 0.0 }) - g * buf[j];
                    trip.push(Triplet::new(s, j, val));
                    buf[j] = 0.0;
                    mark[j] = false;
                }
            }
            let a =
                SparseColMat::<usize, f64>::try_new_from_triplets(S, S, &trip).map_err(|e| {
                    CertifyError::Numerical {
                        message: format!("building the sparse system at τ={}: {e:?}", l.tau),
                    }
                })?;
            let cp = a.symbolic().col_ptr();
            let ri = a.symbolic().row_idx();
            let reuse = match &self.symbolic {
                Some((c, r, _)) => c.as_slice() == cp && r.as_slice() == ri,
                None => false,
            };
            if !reuse {
                let sym =
                    SymbolicLu::try_new(a.symbolic()).map_err(|e| CertifyError::Numerical {
                        message: format!("symbolic LU at τ={}: {e:?}", l.tau),
                    })?;
                self.symbolic = Some((cp.to_vec(), ri.to_vec(), sym));
            }
            let sym = self.symbolic.as_ref().expect("set above").2.clone();
            let lu = SpLu::try_new_with_symbolic(sym, a.as_ref()).map_err(|e| {
                CertifyError::Numerical {
                    message: format!("sparse LU at τ={}: {e:?}", l.tau),
                }
            })?;
            FactorKind::Sparse(lu)
        };
        self.factor = Some(Factor { kind });
        Ok(())
    }
}

fn argmax_lowest(x: &[f64]) -> usize {
    let mut best = 0;
    for (i, &v) in x.iter().enumerate() {
        if v > x[best] {
            best = i;
        }
    }
    best
}
