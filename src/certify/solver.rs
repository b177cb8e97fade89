//! Exact solves along the path: policy iteration warm-started from a neighbouring point, linear
//! solves with (I − γP_π(τ)), and the implicit-function derivatives of SPEC §2.3.
//!
//! Batches. Every entry point takes a batch of points on one segment (a single point is a batch
//! of one). On segment k all points share the two knot kernels, P(τ) = P_k + w(τ)(P_{k+1} − P_k),
//! so one pass over the kernels serves the whole batch. A segment's two kernels are copied once
//! into contiguous storage: dense S×SA matrices, whose products P(τ_j)X_j for all columns are
//! BLAS-3 (faer `matmul`), or compressed rows for sparse models.
//!
//! Linear solves. Every system is A x = b with A = I − γP_π(τ), P_π stochastic, hence
//! ‖A⁻¹‖∞ ≤ 1/(1−γ) and ‖x − x*‖∞ ≤ ‖b − Ax‖∞/(1−γ): a residual computed from the knot rows is a
//! *certified* error bound, whatever produced x. So how x is found only changes the work:
//! - *Guess.* With π fixed, A(w) = A_c − (w − w_c)γD_π and r_π(w) = r_c + (w − w_c)Δr_π are
//!   affine in the interpolation weight w, so V(w) is analytic on the segment and its Taylor
//!   series around a factorisation at w_c costs one solve and one product per term
//!   (`build_series`). V, V' = c1·dV/dw and V'' = c2·dV/dw + c1²·d²V/dw² at every point of the
//!   segment are then polynomial evaluations: on the dense benchmark path the guess already meets
//!   the tolerance, and no correction is needed.
//! - *Correct.* One factorisation F of A at (τ_c, π) — dense faer `partial_piv_lu`, or sparse faer
//!   LU with its `SymbolicLu` reused while the pattern repeats — preconditions the stationary
//!   iteration x ← x + F⁻¹(b − A x) for every column of a batch, in lockstep (one multi-column
//!   product and one multi-column triangular solve per sweep). The contraction per sweep grows
//!   like κ·|w − w_c|; κ is measured as the sweeps run, and columns beyond the radius where it
//!   reaches 0.1 (or that stall) get factorisations of their own, one per cluster of that width.
//!   A column whose own factorisation does not reach the tolerance is accepted as loose (≤ 1e-9)
//!   or refused.
//!
//! Each accepted solution has a residual ≤ 1e-13·(‖b‖∞ + ‖x‖∞), or is refused (or flagged, see
//! `loose_solves`).
//!
//! Ties in π: an action is kept while it is within `tie_tol` of the best; the converged policy is
//! then canonicalised to the lowest index within `tie_tol`, so π*(τ) does not depend on the warm
//! start.

#![allow(non_snake_case)]
// index loops over (s, a) mirror the formulas
#![allow(clippy::needless_range_loop)]

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::{PartialPivLu, Solve};
use faer::sparse::linalg::solvers::{Lu as SpLu, SymbolicLu};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Accum, Mat, MatMut};

use super::budget::Limits;
use super::error::{CertifyError, Result};
use super::path::{Locus, Model, Row};
use super::{checkpoint, Progress};

/// Relative residual at which a linear solve is accepted.
pub const SOLVE_TOL: f64 = 1e-13;
/// Relative residual above which a solve is a numerical failure (between the two: accepted and
/// counted in `loose_solves`).
pub const SOLVE_FAIL_TOL: f64 = 1e-9;
/// Relative tolerance for ties between actions.
pub const TIE_TOL: f64 = 1e-12;
const MAX_PI_ITERS: usize = 500;
/// Sweeps a column may take with one factorisation before it is handed to a new one.
const MAX_SWEEPS: usize = 20;
/// Most terms of a policy's series in w.
const SERIES_TERMS: usize = 40;
/// A series stops when its last term is this small against the largest.
const SERIES_TOL: f64 = 1e-16;
/// Contraction per sweep a factorisation is trusted for (≤ 13 sweeps to 1e-13).
const TARGET_CONTRACTION: f64 = 0.1;
/// Policies whose S×S kernels are kept for the current segment (dense models).
const POLICY_CACHE: usize = 4;
/// Factorisations kept for the current segment.
const FACTOR_CACHE: usize = 4;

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
    /// linear systems solved (one per column of a batch)
    pub linear_solves: usize,
    pub factorizations: usize,
    /// preconditioned corrections, counted per column
    pub sweeps: usize,
    pub pi_iterations: usize,
    pub max_residual: f64,
    pub max_linear_residual: f64,
    pub loose_solves: usize,
    /// linear solves started from a series guess
    pub predicted: usize,
    /// terms computed over all series
    pub series_terms: usize,
}

/// A factorisation of A = I − γP_π(τ_c).
enum Factor {
    /// LU of Aᵀ (built column by column from the policy kernels); solves use its transpose.
    DenseTransposed(PartialPivLu<f64>),
    Sparse(SpLu<usize, f64>),
}

impl Factor {
    /// B ← A⁻¹B for every column of B.
    fn solve_in_place(&self, b: MatMut<'_, f64>) {
        match self {
            Factor::DenseTransposed(lu) => lu.solve_transpose_in_place(b),
            Factor::Sparse(lu) => lu.solve_in_place(b),
        }
    }
}

struct CachedFactor {
    pi: Vec<usize>,
    w: f64,
    factor: Factor,
}

/// Which derivative of V(w) along the segment a linear solve is after (its starting guess).
#[derive(Clone, Copy)]
enum Want {
    /// V
    Value,
    /// V' = c1·dV/dw
    First,
    /// V'' = c2·dV/dw + c1²·d²V/dw²
    Second,
}

/// V(w) = Σ a_i (w − w_c)^i for one policy on the current segment (`build_series`).
struct Series {
    pi: Vec<usize>,
    wc: f64,
    /// |w − w_c| up to which the truncation is negligible
    reach: f64,
    terms: Vec<Vec<f64>>,
}

impl Series {
    /// The `order`-th derivative in w at w, if within reach.
    fn eval(&self, w: f64, order: usize) -> Option<Vec<f64>> {
        let d = w - self.wc;
        if d.abs() > self.reach {
            return None;
        }
        let n = self.terms[0].len();
        let mut out = vec![0.0; n];
        // Horner over i ≥ order of i!/(i−order)! · a_i · d^(i−order)
        for i in (order..self.terms.len()).rev() {
            let c = ((i - order + 1)..=i).map(|k| k as f64).product::<f64>();
            for (o, a) in out.iter_mut().zip(&self.terms[i]) {
                *o = *o * d + c * a;
            }
        }
        Some(out)
    }
}

/// The two knot kernels of one segment, stored for fast products.
struct SegmentKernels {
    seg: usize,
    k0: Kernel,
    k1: Kernel,
}

/// One knot's kernel (or a policy's rows of it): dense, one column per row P(·|s,a), or
/// compressed rows in one allocation each (the input's rows are separate small vectors, and
/// gathering through them was 4× slower than the sparse LU solves themselves).
enum Kernel {
    Dense(Mat<f64>),
    Sparse(Csr),
}

/// P_{k,π} and P_{k+1,π} of one policy on the current segment: the rows s·A + π(s) of the
/// segment's kernels (dense: S×S with column s = P(·|s,π(s)), that is Pᵀ).
struct PolicyKernels {
    pi: Vec<usize>,
    k0: Kernel,
    k1: Kernel,
}

/// Compressed sparse rows.
struct Csr {
    ptr: Vec<usize>,
    idx: Vec<usize>,
    val: Vec<f64>,
}

impl Csr {
    /// The rows `rows` of `self`, in that order.
    fn select(&self, rows: impl Iterator<Item = usize>) -> Csr {
        let mut c = Csr {
            ptr: vec![0],
            idx: Vec::new(),
            val: Vec::new(),
        };
        for r in rows {
            let span = self.ptr[r]..self.ptr[r + 1];
            c.idx.extend_from_slice(&self.idx[span.clone()]);
            c.val.extend_from_slice(&self.val[span]);
            c.ptr.push(c.idx.len());
        }
        c
    }

    fn from_rows<'r>(rows: impl Iterator<Item = Row<'r>>) -> Csr {
        let mut c = Csr {
            ptr: vec![0],
            idx: Vec::new(),
            val: Vec::new(),
        };
        for row in rows {
            match row {
                Row::Sparse(e) => {
                    for &(j, p) in e {
                        c.idx.push(j);
                        c.val.push(p);
                    }
                }
                Row::Dense(p) => {
                    for (j, &x) in p.iter().enumerate().filter(|(_, x)| **x != 0.0) {
                        c.idx.push(j);
                        c.val.push(x);
                    }
                }
            }
            c.ptr.push(c.idx.len());
        }
        c
    }

    fn apply(&self, x: &[f64], out: &mut [f64]) {
        for (s, o) in out.iter_mut().enumerate() {
            let r = self.ptr[s]..self.ptr[s + 1];
            *o = self.idx[r.clone()]
                .iter()
                .zip(&self.val[r])
                .map(|(&j, &p)| p * x[j])
                .sum();
        }
    }
}

/// Policy iteration and IFT derivatives over one model.
pub struct Solver<'m, 'a> {
    model: &'m Model<'a>,
    /// The segment the caches below belong to.
    cache_seg: Option<usize>,
    kernels: Option<SegmentKernels>,
    policies: Vec<PolicyKernels>,
    factors: Vec<CachedFactor>,
    series: Vec<Series>,
    /// Largest contraction per unit of |w − w_c| seen on this segment (0: none yet).
    kappa: f64,
    symbolic: Option<(Vec<usize>, Vec<usize>, SymbolicLu<usize>)>,
    pub stats: SolveStats,
    /// Asked at every policy-iteration step, correction sweep and series term whether to stop.
    guard: Option<&'m dyn Progress>,
    /// Solves allowed in all (`budget::Limits::max_solves`).
    max_solves: u64,
}

fn inf_norm(x: &[f64]) -> f64 {
    x.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// Columns `cols` of `m`, in that order.
fn gather(m: &Mat<f64>, cols: &[usize]) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(m.nrows(), cols.len());
    for (c, &j) in cols.iter().enumerate() {
        out.col_as_slice_mut(c).copy_from_slice(m.col_as_slice(j));
    }
    out
}

/// Groups of `cols` with equal policies, each in the order given.
fn group_by_policy(cols: &[usize], pis: &[&[usize]]) -> Vec<Vec<usize>> {
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for &j in cols {
        match groups.iter_mut().find(|g| pis[g[0]] == pis[j]) {
            Some(g) => g.push(j),
            None => groups.push(vec![j]),
        }
    }
    groups
}

/// `cols` (sorted by `w`) cut into runs no wider than 2·`radius`.
fn clusters(cols: &[usize], w: impl Fn(usize) -> f64, radius: f64) -> Vec<Vec<usize>> {
    let mut out: Vec<Vec<usize>> = Vec::new();
    for &j in cols {
        match out.last_mut() {
            Some(run) if w(j) - w(run[0]) <= 2.0 * radius => run.push(j),
            _ => out.push(vec![j]),
        }
    }
    out
}

fn same_segment(loci: &[Locus]) -> usize {
    let seg = loci[0].seg;
    debug_assert!(
        loci.iter().all(|l| l.seg == seg),
        "a batch spans one segment"
    );
    seg
}

impl<'m, 'a> Solver<'m, 'a> {
    pub fn new(model: &'m Model<'a>) -> Self {
        Solver {
            model,
            cache_seg: None,
            kernels: None,
            policies: Vec::new(),
            factors: Vec::new(),
            series: Vec::new(),
            kappa: 0.0,
            symbolic: None,
            stats: SolveStats::default(),
            guard: None,
            max_solves: u64::MAX,
        }
    }

    /// Stop with `Cancelled` as soon as `progress` asks (checked inside every loop of the
    /// solver), and with `OverLimit` before the solves made would pass `max_solves`.
    pub fn with_guard(mut self, progress: &'m dyn Progress, max_solves: u64) -> Self {
        self.guard = Some(progress);
        self.max_solves = max_solves;
        self
    }

    /// `Err(Cancelled)` once the guard asks to stop.
    fn check(&self) -> Result<()> {
        match self.guard {
            Some(progress) => checkpoint(progress),
            None => Ok(()),
        }
    }

    pub fn model(&self) -> &'m Model<'a> {
        self.model
    }

    /// Solves the MDP at one point by policy iteration from `warm` (or the greedy policy of r).
    pub fn solve(&mut self, l: &Locus, warm: Option<&[usize]>) -> Result<Solution> {
        let mut v = self.solve_many(std::slice::from_ref(l), warm)?;
        Ok(v.pop().expect("one point in, one out"))
    }

    /// Solves the MDP at every point of `loci` (all on one segment), each by policy iteration
    /// from `warm` (or the greedy policy of r), in lockstep: each iteration evaluates every
    /// unconverged policy and forms all their Q = r + γPV in one pass over the kernels.
    pub fn solve_many(&mut self, loci: &[Locus], warm: Option<&[usize]>) -> Result<Vec<Solution>> {
        if loci.is_empty() {
            return Ok(Vec::new());
        }
        let m = self.model;
        let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
        let n = loci.len();
        Limits {
            max_solves: self.max_solves,
            ..Limits::UNLIMITED
        }
        .check_solves(self.stats.solves as u64 + n as u64)?;
        let rewards: Vec<Vec<f64>> = loci
            .iter()
            .map(|l| {
                let mut r = vec![0.0; S * A];
                m.reward(l, &mut r);
                r
            })
            .collect();
        let mut pis: Vec<Vec<usize>> = rewards
            .iter()
            .map(|r| match warm {
                Some(p) => p.to_vec(),
                None => (0..S)
                    .map(|s| argmax_lowest(&r[s * A..(s + 1) * A]))
                    .collect(),
            })
            .collect();
        let mut out: Vec<Option<Solution>> = vec![None; n];
        let mut active: Vec<usize> = (0..n).collect();
        let mut iters = 0;
        while !active.is_empty() {
            self.check()?;
            iters += 1;
            if iters > MAX_PI_ITERS {
                return Err(CertifyError::Numerical {
                    message: format!(
                        "policy iteration did not converge at τ={} in {MAX_PI_ITERS} steps",
                        loci[active[0]].tau
                    ),
                });
            }
            self.stats.pi_iterations += active.len();
            let act_loci: Vec<Locus> = active.iter().map(|&j| loci[j]).collect();
            let act_pis: Vec<&[usize]> = active.iter().map(|&j| pis[j].as_slice()).collect();
            let b = Mat::<f64>::from_fn(S, active.len(), |s, c| {
                rewards[active[c]][s * A + act_pis[c][s]]
            });
            let v = self.solve_grouped(&act_loci, &act_pis, &b, Want::Value)?;
            let (pv, dpv) = self.kernel_apply(&act_loci, &v);
            let mut still = Vec::new();
            for (c, &j) in active.iter().enumerate() {
                let r = &rewards[j];
                let q: Vec<f64> = pv
                    .col_as_slice(c)
                    .iter()
                    .zip(r)
                    .map(|(p, r)| r + g * p)
                    .collect();
                let pi = &mut pis[j];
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
                if changed {
                    still.push(j);
                } else {
                    out[j] = Some(self.finish(
                        loci[j],
                        q,
                        v.col_as_slice(c).to_vec(),
                        dpv.col_as_slice(c).to_vec(),
                    )?);
                }
            }
            active = still;
        }
        self.stats.solves += n;
        Ok(out
            .into_iter()
            .map(|s| s.expect("every point converged"))
            .collect())
    }

    /// The converged point: canonical tie-break, gap and Bellman residual.
    fn finish(
        &mut self,
        l: Locus,
        q: Vec<f64>,
        mut v: Vec<f64>,
        dpv: Vec<f64>,
    ) -> Result<Solution> {
        let m = self.model;
        let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
        // Bellman residual: with Q = r + γPV for the solver's V and m = max_a Q,
        // TQ − Q = γP(m − V), so ‖TQ − Q‖∞ ≤ γ‖m − V‖∞ (P stochastic): an exact bound in O(S)
        // that also measures the linear solve's accuracy, since m(s) − V(s) ≥ Q(s,π(s)) − V(s)
        // is the residual of (I − γP_π)V = r_π at s.
        let mut pi = vec![0; S];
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
            locus: l,
            q,
            v,
            pi,
            dpv,
            gap,
            residual: res,
        })
    }

    /// Exact derivatives of Q*_τ at a solved point with its policy held fixed.
    pub fn derivatives(&mut self, sol: &Solution) -> Result<Derivatives> {
        let mut d = self.derivatives_many(&[sol])?;
        Ok(d.pop().expect("one point in, one out"))
    }

    /// Exact derivatives at solved points of one segment, each with its own policy held fixed
    /// (SPEC §2.3): (I−γP_π)V' = r'_π + γ(P'V)_π, Q' = r' + γ(P'V + PV');
    /// (I−γP_π)V'' = r''_π + γ(P''V + 2P'V')_π, Q'' = r'' + γ(P''V + 2P'V' + PV'').
    pub fn derivatives_many(&mut self, sols: &[&Solution]) -> Result<Vec<Derivatives>> {
        if sols.is_empty() {
            return Ok(Vec::new());
        }
        let m = self.model;
        let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
        let loci: Vec<Locus> = sols.iter().map(|s| s.locus).collect();
        let pis: Vec<&[usize]> = sols.iter().map(|s| s.pi.as_slice()).collect();
        let dr = m.reward_delta(same_segment(&loci));
        let n = sols.len();
        let b1 = Mat::<f64>::from_fn(S, n, |s, j| {
            let (c1, i) = (loci[j].wt.c1, s * A + pis[j][s]);
            c1 * dr[i] + g * c1 * sols[j].dpv[i]
        });
        let v1 = self.solve_grouped(&loci, &pis, &b1, Want::First)?;
        let (pv1, dpv1) = self.kernel_apply(&loci, &v1);
        let b2 = Mat::<f64>::from_fn(S, n, |s, j| {
            let (c1, c2, i) = (loci[j].wt.c1, loci[j].wt.c2, s * A + pis[j][s]);
            c2 * dr[i] + g * (c2 * sols[j].dpv[i] + 2.0 * c1 * dpv1[(i, j)])
        });
        let v2 = self.solve_grouped(&loci, &pis, &b2, Want::Second)?;
        let (pv2, _) = self.kernel_apply(&loci, &v2);
        Ok((0..n)
            .map(|j| {
                let (c1, c2, dpv) = (loci[j].wt.c1, loci[j].wt.c2, &sols[j].dpv);
                let q1: Vec<f64> = (0..S * A)
                    .map(|i| c1 * dr[i] + g * (c1 * dpv[i] + pv1[(i, j)]))
                    .collect();
                let q2: Vec<f64> = (0..S * A)
                    .map(|i| c2 * dr[i] + g * (c2 * dpv[i] + 2.0 * c1 * dpv1[(i, j)] + pv2[(i, j)]))
                    .collect();
                Derivatives {
                    speed: inf_norm(&q1),
                    kappa: inf_norm(&q2),
                    v1_inf: inf_norm(v1.col_as_slice(j)),
                    q1,
                    q2,
                }
            })
            .collect())
    }

    /// Solves (I − γP_π(τ)) x = b at one point to a certified relative residual.
    pub fn linear_solve(&mut self, l: &Locus, pi: &[usize], b: &[f64]) -> Result<Vec<f64>> {
        let bm = Mat::<f64>::from_fn(b.len(), 1, |i, _| b[i]);
        let x = self.linear_solve_many(pi, std::slice::from_ref(l), &bm)?;
        Ok(x.col_as_slice(0).to_vec())
    }

    /// Column j of the answer solves (I − γP_{π_j}(τ_j)) x = b_j; columns are grouped by policy.
    fn solve_grouped(
        &mut self,
        loci: &[Locus],
        pis: &[&[usize]],
        b: &Mat<f64>,
        want: Want,
    ) -> Result<Mat<f64>> {
        let all: Vec<usize> = (0..loci.len()).collect();
        let mut x = Mat::<f64>::zeros(b.nrows(), b.ncols());
        for group in group_by_policy(&all, pis) {
            let gl: Vec<Locus> = group.iter().map(|&j| loci[j]).collect();
            let pi = pis[group[0]];
            let guess = self.predict(pi, &gl, want)?;
            let xg = self.linear_solve_guessed(pi, &gl, &gather(b, &group), &guess)?;
            for (c, &j) in group.iter().enumerate() {
                x.col_as_slice_mut(j).copy_from_slice(xg.col_as_slice(c));
            }
        }
        Ok(x)
    }

    /// Starting guesses for the columns `loci` (one policy, one segment) from the policy's
    /// series in w (module docs); `None` where the series does not reach. A series is built
    /// for a batch of at least two points and then serves every later solve on the segment.
    fn predict(
        &mut self,
        pi: &[usize],
        loci: &[Locus],
        want: Want,
    ) -> Result<Vec<Option<Vec<f64>>>> {
        self.load_segment(same_segment(loci));
        let si = match self.series.iter().position(|s| s.pi == pi) {
            Some(i) => i,
            None if loci.len() >= 2 => self.build_series(pi, loci)?,
            None => return Ok(Vec::new()),
        };
        let series = &self.series[si];
        Ok(loci
            .iter()
            .map(|l| {
                let (c1, c2) = (l.wt.c1, l.wt.c2);
                match want {
                    Want::Value => series.eval(l.wt.w, 0),
                    Want::First => series
                        .eval(l.wt.w, 1)
                        .map(|d| d.iter().map(|x| c1 * x).collect()),
                    Want::Second => {
                        let d1 = series.eval(l.wt.w, 1)?;
                        let d2 = series.eval(l.wt.w, 2)?;
                        Some(
                            d1.iter()
                                .zip(&d2)
                                .map(|(a, b)| c2 * a + c1 * c1 * b)
                                .collect(),
                        )
                    }
                }
            })
            .collect())
    }

    /// The series V(w) = Σ a_i (w − w_c)^i of the policy's values on this segment, around a
    /// factorisation F at w_c near the batch's median: A(w) = A_c − (w − w_c)γD_π and
    /// r_π(w) = r_c + (w − w_c)Δr_π give a_0 = F⁻¹r_c, a_1 = F⁻¹(Δr_π + γD_π a_0),
    /// a_i = F⁻¹γD_π a_{i−1}. Terms are added until the last is negligible over the batch.
    fn build_series(&mut self, pi: &[usize], loci: &[Locus]) -> Result<usize> {
        let m = self.model;
        let (S, A, g) = (m.n_states, m.n_actions, m.gamma);
        let seg = same_segment(loci);
        let mut ws: Vec<f64> = loci.iter().map(|l| l.wt.w).collect();
        ws.sort_by(f64::total_cmp);
        let median = ws[ws.len() / 2];
        let fi = match self.nearest_factor(pi, median, self.radius()) {
            Some(fi) => fi,
            None => {
                let l = loci
                    .iter()
                    .min_by(|a, b| (a.wt.w - median).abs().total_cmp(&(b.wt.w - median).abs()))
                    .expect("a batch");
                self.factorize(pi, l)?
            }
        };
        let pk = self.policy_index(pi);
        let wc = self.factors[fi].w;
        let reach = ws.iter().map(|w| (w - wc).abs()).fold(0.0f64, f64::max);
        let (r0, r1) = (&m.rewards[seg], &m.rewards[seg + 1]);
        let dr: Vec<f64> = (0..S)
            .map(|s| r1[s * A + pi[s]] - r0[s * A + pi[s]])
            .collect();
        let factor = &self.factors[fi].factor;
        let solve = |v: Vec<f64>| {
            let mut x = Mat::<f64>::from_fn(S, 1, |i, _| v[i]);
            factor.solve_in_place(x.as_mut());
            x.col_as_slice(0).to_vec()
        };
        let rc: Vec<f64> = (0..S).map(|s| r0[s * A + pi[s]] + wc * dr[s]).collect();
        let mut terms = vec![solve(rc)];
        let mut norms = vec![inf_norm(&terms[0])];
        let mut scale = norms[0];
        while terms.len() < SERIES_TERMS {
            self.check()?;
            let i = terms.len();
            let mut rhs = policy_difference(&self.policies[pk], &terms[i - 1]);
            for (s, x) in rhs.iter_mut().enumerate() {
                *x *= g;
                if i == 1 {
                    *x += dr[s];
                }
            }
            let a = solve(rhs);
            norms.push(inf_norm(&a));
            terms.push(a);
            scale = scale.max(norms[i] * reach.powi(i as i32));
            let tail = norms[i] * reach.powi(i as i32 - 2) * (i * i) as f64;
            if !tail.is_finite() || tail <= SERIES_TOL * scale {
                break;
            }
        }
        self.stats.series_terms += terms.len();
        // how far the last term stays negligible even for the second derivative
        let n = terms.len() - 1;
        let last = norms[n] * (n * n) as f64;
        let reach = if last > 0.0 && n > 2 {
            reach.min((SERIES_TOL * scale / last).powf(1.0 / (n - 2) as f64))
        } else {
            reach
        };
        if self.series.len() >= POLICY_CACHE {
            self.series.remove(0);
        }
        self.series.push(Series {
            pi: pi.to_vec(),
            wc,
            reach,
            terms,
        });
        Ok(self.series.len() - 1)
    }

    /// Column j of the answer solves (I − γP_π(τ_j)) x = b_j (one policy, one segment), each to
    /// a certified relative residual (module docs).
    pub fn linear_solve_many(
        &mut self,
        pi: &[usize],
        loci: &[Locus],
        b: &Mat<f64>,
    ) -> Result<Mat<f64>> {
        self.linear_solve_guessed(pi, loci, b, &[])
    }

    /// [`Solver::linear_solve_many`] where `guess[j]`, when present, replaces F⁻¹b_j as the
    /// starting point of column j (it changes the work, never the acceptance test).
    fn linear_solve_guessed(
        &mut self,
        pi: &[usize],
        loci: &[Locus],
        b: &Mat<f64>,
        guess: &[Option<Vec<f64>>],
    ) -> Result<Mat<f64>> {
        let seg = same_segment(loci);
        self.load_segment(seg);
        let m = loci.len();
        self.stats.linear_solves += m;
        let bn: Vec<f64> = (0..m).map(|j| inf_norm(b.col_as_slice(j))).collect();
        let mut x = Mat::<f64>::zeros(b.nrows(), m);
        let mut pending: Vec<usize> = (0..m).filter(|&j| bn[j] > 0.0).collect();
        let mut first_round = true;
        while !pending.is_empty() {
            self.check()?;
            pending.sort_by(|&i, &j| loci[i].wt.w.total_cmp(&loci[j].wt.w));
            let radius = self.radius();
            let guess = if first_round { guess } else { &[] };
            let mut stalled = Vec::new();
            // first, the columns a cached factorisation of this policy is near enough to serve
            let mut fresh_cols = Vec::new();
            if first_round {
                let mut served: Vec<(usize, Vec<usize>)> = Vec::new();
                for &j in &pending {
                    match self.nearest_factor(pi, loci[j].wt.w, radius) {
                        Some(fi) => match served.iter_mut().find(|(f, _)| *f == fi) {
                            Some((_, cols)) => cols.push(j),
                            None => served.push((fi, vec![j])),
                        },
                        None => fresh_cols.push(j),
                    }
                }
                for (fi, cols) in served {
                    stalled.extend(self.iterate(fi, pi, loci, &cols, b, &bn, guess, &mut x)?);
                }
            } else {
                fresh_cols = std::mem::take(&mut pending);
            }
            first_round = false;
            // the rest in clusters no wider than the radius, each with a factorisation at its
            // median; that column's own factorisation must reach the tolerance
            for cluster in clusters(&fresh_cols, |j| loci[j].wt.w, radius) {
                let centre = cluster[cluster.len() / 2];
                let fi = self.factorize(pi, &loci[centre])?;
                for (j, rel) in self.iterate(fi, pi, loci, &cluster, b, &bn, guess, &mut x)? {
                    if j != centre {
                        stalled.push((j, rel));
                    } else if rel.is_finite() && rel <= SOLVE_FAIL_TOL {
                        self.stats.loose_solves += 1;
                        self.stats.max_linear_residual = self.stats.max_linear_residual.max(rel);
                    } else {
                        return Err(CertifyError::Numerical {
                            message: format!(
                                "linear solve with I − γP_π at τ={} has relative residual {rel:e}",
                                loci[j].tau
                            ),
                        });
                    }
                }
            }
            pending = stalled.into_iter().map(|(j, _)| j).collect();
        }
        Ok(x)
    }

    /// How far in w a factorisation is trusted to precondition: where the contraction
    /// κ·|w − w_c| observed on this segment reaches [`TARGET_CONTRACTION`] (unbounded until a
    /// contraction has been observed).
    fn radius(&self) -> f64 {
        if self.kappa > 0.0 {
            TARGET_CONTRACTION / self.kappa
        } else {
            f64::INFINITY
        }
    }

    /// The cached factorisation of this policy nearest in w, if within `radius`.
    fn nearest_factor(&self, pi: &[usize], w: f64, radius: f64) -> Option<usize> {
        self.factors
            .iter()
            .enumerate()
            .filter(|(_, f)| f.pi == pi && (f.w - w).abs() <= radius)
            .min_by(|(_, a), (_, b)| (a.w - w).abs().total_cmp(&(b.w - w).abs()))
            .map(|(i, _)| i)
    }

    /// Preconditioned stationary iteration of columns `cols` in lockstep with factor `fi`.
    /// Converged columns are written to `x`; the rest (stalled, or out of sweeps) are written
    /// too, as they stand, and returned with their relative residual.
    #[allow(clippy::too_many_arguments)]
    fn iterate(
        &mut self,
        fi: usize,
        pi: &[usize],
        loci: &[Locus],
        cols: &[usize],
        b: &Mat<f64>,
        bn: &[f64],
        guess: &[Option<Vec<f64>>],
        x: &mut Mat<f64>,
    ) -> Result<Vec<(usize, f64)>> {
        let pk = self.policy_index(pi);
        let factor = &self.factors[fi].factor;
        let wf = self.factors[fi].w;
        let n = b.nrows();
        let mut act: Vec<usize> = cols.to_vec();
        let mut ba = gather(b, &act);
        let mut xa = ba.clone();
        let guessed = |j: usize| guess.get(j).and_then(|g| g.as_deref());
        let plain: Vec<usize> = (0..act.len())
            .filter(|&c| guessed(act[c]).is_none())
            .collect();
        if plain.len() == act.len() {
            factor.solve_in_place(xa.as_mut());
        } else {
            let mut xp = gather(&xa, &plain);
            factor.solve_in_place(xp.as_mut());
            for (i, &c) in plain.iter().enumerate() {
                xa.col_as_slice_mut(c).copy_from_slice(xp.col_as_slice(i));
            }
            for (c, &j) in act.iter().enumerate() {
                if let Some(g) = guessed(j) {
                    xa.col_as_slice_mut(c).copy_from_slice(g);
                    self.stats.predicted += 1;
                }
            }
        }
        let mut prev = vec![f64::INFINITY; act.len()];
        let mut stalled = Vec::new();
        for sweep in 0..=MAX_SWEEPS {
            self.check()?;
            let la: Vec<Locus> = act.iter().map(|&j| loci[j]).collect();
            let y = policy_apply(&self.policies[pk], &la, &xa);
            let mut r = Mat::<f64>::zeros(n, act.len());
            let mut keep = Vec::new();
            for c in 0..act.len() {
                let (xc, yc, bc) = (xa.col_as_slice(c), y.col_as_slice(c), ba.col_as_slice(c));
                let rc = r.col_as_slice_mut(c);
                let g = self.model.gamma;
                for i in 0..n {
                    rc[i] = bc[i] - (xc[i] - g * yc[i]);
                }
                let (rn, xn) = (inf_norm(rc), inf_norm(xc));
                let j = act[c];
                let rel = rn / (bn[j] + xn);
                let ratio = rn / prev[c];
                // the first correction shows the contraction best (later ones meet rounding)
                let dw = (loci[j].wt.w - wf).abs();
                if sweep == 1 && dw > 0.0 && ratio.is_finite() && rel > 1e-11 {
                    self.kappa = self.kappa.max(ratio / dw);
                }
                // sweeps still needed at this rate
                let needed = (SOLVE_TOL / rel).ln() / ratio.ln();
                if rn.is_finite() && xn.is_finite() && rel <= SOLVE_TOL {
                    self.stats.max_linear_residual = self.stats.max_linear_residual.max(rel);
                    x.col_as_slice_mut(j).copy_from_slice(xc);
                } else if !rn.is_finite()
                    || !xn.is_finite()
                    || ratio > 0.5
                    || sweep as f64 + needed > MAX_SWEEPS as f64
                {
                    x.col_as_slice_mut(j).copy_from_slice(xc);
                    stalled.push((j, if rel.is_finite() { rel } else { f64::INFINITY }));
                } else {
                    prev[c] = rn;
                    keep.push(c);
                }
            }
            if keep.is_empty() {
                break;
            }
            let mut ra = gather(&r, &keep);
            xa = gather(&xa, &keep);
            ba = gather(&ba, &keep);
            prev = keep.iter().map(|&c| prev[c]).collect();
            act = keep.iter().map(|&c| act[c]).collect();
            factor.solve_in_place(ra.as_mut());
            self.stats.sweeps += act.len();
            for c in 0..act.len() {
                for (xi, ri) in xa.col_as_slice_mut(c).iter_mut().zip(ra.col_as_slice(c)) {
                    *xi += ri;
                }
            }
        }
        Ok(stalled)
    }

    /// (P_τj X_j, ΔP X_j) for every column j (points of one segment), SA×n each.
    pub fn kernel_apply(&mut self, loci: &[Locus], x: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
        let seg = same_segment(loci);
        self.load_segment(seg);
        let k = self.kernels.as_ref().expect("segment loaded");
        // pv holds P_k x and dpv P_{k+1} x until combined
        let (mut pv, mut dpv) = pair_products(&k.k0, &k.k1, x);
        for (j, l) in loci.iter().enumerate() {
            let w = l.wt.w;
            for (p, d) in pv
                .col_as_slice_mut(j)
                .iter_mut()
                .zip(dpv.col_as_slice_mut(j))
            {
                *d -= *p;
                *p += w * *d;
            }
        }
        (pv, dpv)
    }

    /// Makes the caches belong to segment `seg`: its two knot kernels are copied into
    /// contiguous storage (reusing the right knot when moving to the next segment).
    fn load_segment(&mut self, seg: usize) {
        if self.cache_seg == Some(seg) {
            return;
        }
        self.cache_seg = Some(seg);
        self.policies.clear();
        self.factors.clear();
        self.series.clear();
        self.kappa = 0.0;
        let k0 = match self.kernels.take() {
            Some(k) if k.seg + 1 == seg => k.k1,
            _ => self.knot_kernel(seg),
        };
        let k1 = self.knot_kernel(seg + 1);
        self.kernels = Some(SegmentKernels { seg, k0, k1 });
    }

    fn knot_kernel(&self, k: usize) -> Kernel {
        let m = self.model;
        let (S, A) = (m.n_states, m.n_actions);
        if m.sparse {
            return Kernel::Sparse(Csr::from_rows((0..S * A).map(|i| m.row(k, i / A, i % A))));
        }
        let mut out = Mat::<f64>::zeros(S, S * A);
        for s in 0..S {
            for a in 0..A {
                if let Row::Dense(p) = m.row(k, s, a) {
                    out.col_as_slice_mut(s * A + a).copy_from_slice(p);
                }
            }
        }
        Kernel::Dense(out)
    }

    /// Index of this policy's kernels on the current segment.
    fn policy_index(&mut self, pi: &[usize]) -> usize {
        if let Some(i) = self.policies.iter().position(|p| p.pi == pi) {
            return i;
        }
        if self.policies.len() >= POLICY_CACHE {
            self.policies.remove(0);
        }
        let (S, A) = (self.model.n_states, self.model.n_actions);
        let k = self.kernels.as_ref().expect("segment loaded");
        let pick = |k: &Kernel| match k {
            Kernel::Dense(m) => {
                let mut out = Mat::<f64>::zeros(S, S);
                for s in 0..S {
                    out.col_as_slice_mut(s)
                        .copy_from_slice(m.col_as_slice(s * A + pi[s]));
                }
                Kernel::Dense(out)
            }
            Kernel::Sparse(c) => Kernel::Sparse(c.select((0..S).map(|s| s * A + pi[s]))),
        };
        let (k0, k1) = (pick(&k.k0), pick(&k.k1));
        self.policies.push(PolicyKernels {
            pi: pi.to_vec(),
            k0,
            k1,
        });
        self.policies.len() - 1
    }

    /// Factorises I − γP_π(τ) at `l` and caches it; returns its index.
    fn factorize(&mut self, pi: &[usize], l: &Locus) -> Result<usize> {
        self.stats.factorizations += 1;
        let factor = if self.model.sparse {
            self.factorize_sparse(pi, l)?
        } else {
            let i = self.policy_index(pi);
            let (Kernel::Dense(p0), Kernel::Dense(p1)) =
                (&self.policies[i].k0, &self.policies[i].k1)
            else {
                unreachable!("a dense model has dense policy kernels")
            };
            let (g, w) = (self.model.gamma, l.wt.w);
            // column s of p0/p1 is row s of P_π, so this is Aᵀ
            let at = Mat::<f64>::from_fn(p0.nrows(), p0.ncols(), |i, j| {
                let p = p0[(i, j)] + w * (p1[(i, j)] - p0[(i, j)]);
                (if i == j { 1.0 } else { 0.0 }) - g * p
            });
            Factor::DenseTransposed(at.partial_piv_lu())
        };
        if self.factors.len() >= FACTOR_CACHE {
            self.factors.remove(0);
        }
        self.factors.push(CachedFactor {
            pi: pi.to_vec(),
            w: l.wt.w,
            factor,
        });
        Ok(self.factors.len() - 1)
    }

    fn factorize_sparse(&mut self, pi: &[usize], l: &Locus) -> Result<Factor> {
        let m = self.model;
        let (S, g, w) = (m.n_states, m.gamma, l.wt.w);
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
        let a = SparseColMat::<usize, f64>::try_new_from_triplets(S, S, &trip).map_err(|e| {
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
            let sym = SymbolicLu::try_new(a.symbolic()).map_err(|e| CertifyError::Numerical {
                message: format!("symbolic LU at τ={}: {e:?}", l.tau),
            })?;
            self.symbolic = Some((cp.to_vec(), ri.to_vec(), sym));
        }
        let sym = self.symbolic.as_ref().expect("set above").2.clone();
        let lu =
            SpLu::try_new_with_symbolic(sym, a.as_ref()).map_err(|e| CertifyError::Numerical {
                message: format!("sparse LU at τ={}: {e:?}", l.tau),
            })?;
        Ok(Factor::Sparse(lu))
    }
}

/// (k0·X, k1·X): two BLAS-3 products (dense), or two compressed-row products per column.
fn pair_products(k0: &Kernel, k1: &Kernel, x: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
    let n = x.ncols();
    match (k0, k1) {
        (Kernel::Dense(k0), Kernel::Dense(k1)) => {
            let par = faer::get_global_parallelism();
            let mut y0 = Mat::<f64>::zeros(k0.ncols(), n);
            let mut y1 = Mat::<f64>::zeros(k1.ncols(), n);
            matmul(
                y0.as_mut(),
                Accum::Replace,
                k0.transpose(),
                x.as_ref(),
                1.0,
                par,
            );
            matmul(
                y1.as_mut(),
                Accum::Replace,
                k1.transpose(),
                x.as_ref(),
                1.0,
                par,
            );
            (y0, y1)
        }
        (Kernel::Sparse(k0), Kernel::Sparse(k1)) => {
            let rows = k0.ptr.len() - 1;
            let mut y0 = Mat::<f64>::zeros(rows, n);
            let mut y1 = Mat::<f64>::zeros(rows, n);
            for j in 0..n {
                k0.apply(x.col_as_slice(j), y0.col_as_slice_mut(j));
                k1.apply(x.col_as_slice(j), y1.col_as_slice_mut(j));
            }
            (y0, y1)
        }
        _ => unreachable!("both knots share the model's layout"),
    }
}

/// Y_j = P_π(τ_j) X_j = P_{k,π}X_j + w_j(P_{k+1,π} − P_{k,π})X_j for every column.
fn policy_apply(kernels: &PolicyKernels, loci: &[Locus], x: &Mat<f64>) -> Mat<f64> {
    let (mut y, y1) = pair_products(&kernels.k0, &kernels.k1, x);
    for (j, l) in loci.iter().enumerate() {
        let w = l.wt.w;
        for (a, b) in y.col_as_slice_mut(j).iter_mut().zip(y1.col_as_slice(j)) {
            *a += w * (b - *a);
        }
    }
    y
}

/// (P_{k+1,π} − P_{k,π}) x.
fn policy_difference(kernels: &PolicyKernels, x: &[f64]) -> Vec<f64> {
    let xm = Mat::<f64>::from_fn(x.len(), 1, |i, _| x[i]);
    let (y0, y1) = pair_products(&kernels.k0, &kernels.k1, &xm);
    y1.col_as_slice(0)
        .iter()
        .zip(y0.col_as_slice(0))
        .map(|(a, b)| a - b)
        .collect()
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
