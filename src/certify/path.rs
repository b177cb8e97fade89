//! The validated path model (SPEC §2.1): knots, interpolation weights and exact derivatives of
//! r_τ and P_τ, plus the input validation that names τ, state, action and field.
//!
//! Invariants once a [`Model`] exists: every knot has S×A finite rewards and S×A stochastic
//! rows (entries ≥ 0, sums within 1e-9 of 1, sparse indices in range and not repeated), τ is
//! strictly increasing with ≥ 2 knots, γ ∈ (0,1). The model borrows the input's rows instead of
//! copying them: a dense S = 1000, A = 4 knot is 32 MB and we never need a second copy.
//!
//! On segment k, with u = (τ−τ_k)/Δτ_k and weight w(u) (u or 3u²−2u³),
//! M(τ) = M_k + w(u)(M_{k+1} − M_k), dM/dτ = w'(u)/Δτ·ΔM, d²M/dτ² = w''(u)/Δτ²·ΔM.
//! Both weights are monotone from 0 to 1, so every P_τ stays stochastic.

#![allow(non_snake_case)]
// index loops over (s, a) mirror the formulas
#![allow(clippy::needless_range_loop)]

use super::error::{CertifyError, Result};
use super::input::{Interpolation, KnotInput, Metric, PathInput, PathSpec, TransitionsInput};

/// Tolerance on a transition row's sum (SPEC §2.1).
pub const ROW_SUM_TOL: f64 = 1e-9;

/// One row P(·|s,a) of a knot, as the input gave it.
#[derive(Clone, Copy)]
pub enum Row<'a> {
    Dense(&'a [f64]),
    Sparse(&'a [(usize, f64)]),
}

impl Row<'_> {
    /// Σ_s' P(s'|s,a) v(s').
    #[inline]
    pub fn dot(&self, v: &[f64]) -> f64 {
        match self {
            Row::Dense(p) => dot(p, v),
            Row::Sparse(e) => e.iter().map(|&(j, p)| p * v[j]).sum(),
        }
    }

    /// Adds `scale·P(·|s,a)` into a dense scratch row, recording touched indices.
    #[inline]
    pub fn scatter(
        &self,
        scale: f64,
        buf: &mut [f64],
        touched: &mut Vec<usize>,
        mark: &mut [bool],
    ) {
        match self {
            Row::Dense(p) => {
                for (j, &x) in p.iter().enumerate() {
                    if x != 0.0 {
                        if !mark[j] {
                            mark[j] = true;
                            touched.push(j);
                        }
                        buf[j] += scale * x;
                    }
                }
            }
            Row::Sparse(e) => {
                for &(j, x) in e.iter() {
                    if !mark[j] {
                        mark[j] = true;
                        touched.push(j);
                    }
                    buf[j] += scale * x;
                }
            }
        }
    }
}

/// Dense dot product with four accumulators (lets the compiler vectorise the reduction).
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        acc[0] += x[0] * y[0];
        acc[1] += x[1] * y[1];
        acc[2] += x[2] * y[2];
        acc[3] += x[3] * y[3];
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// Interpolation weight of a segment and its derivatives at u ∈ [0,1].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Weights {
    /// w(u)
    pub w: f64,
    /// dw/dτ = w'(u)/Δτ
    pub c1: f64,
    /// d²w/dτ² = w''(u)/Δτ²
    pub c2: f64,
}

/// A position on the path: its segment and weights.
#[derive(Clone, Copy, Debug)]
pub struct Locus {
    pub tau: f64,
    pub seg: usize,
    pub wt: Weights,
}

/// The validated path.
pub struct Model<'a> {
    pub gamma: f64,
    pub n_states: usize,
    pub n_actions: usize,
    pub taus: Vec<f64>,
    pub interpolation: Interpolation,
    pub knots: &'a [KnotInput],
    /// Per knot, the rewards flattened (s·A + a).
    pub rewards: Vec<Vec<f64>>,
    pub metric: &'a Metric,
    pub sparse: bool,
}

impl<'a> Model<'a> {
    /// Validates `input` (everything but the options) and builds the model.
    pub fn new(input: &'a PathInput) -> Result<Model<'a>> {
        let (knots, interpolation) = match &input.path {
            PathSpec::Knots {
                knots,
                interpolation,
            } => (knots.as_slice(), *interpolation),
            PathSpec::Samples { knots } => (knots.as_slice(), Interpolation::Linear),
        };
        let g = input.gamma;
        if !(g.is_finite() && g > 0.0 && g < 1.0) {
            return Err(invalid("gamma", format!("γ must lie in (0,1), got {g}")));
        }
        let (S, A) = (input.n_states, input.n_actions);
        if S == 0 {
            return Err(invalid("n_states", "n_states must be ≥ 1".into()));
        }
        if A == 0 {
            return Err(invalid("n_actions", "n_actions must be ≥ 1".into()));
        }
        if knots.len() < 2 {
            return Err(invalid(
                "path.knots",
                format!("a path needs at least 2 knots, got {}", knots.len()),
            ));
        }
        validate_metric(&input.metric, S)?;
        let mut taus = Vec::with_capacity(knots.len());
        let mut rewards = Vec::with_capacity(knots.len());
        let mut sparse = None;
        for (k, knot) in knots.iter().enumerate() {
            let t = knot.tau;
            if !t.is_finite() {
                return Err(invalid(
                    &format!("path.knots[{k}].tau"),
                    format!("τ must be finite, got {t}"),
                ));
            }
            if k > 0 && t <= taus[k - 1] {
                return Err(invalid(
                    &format!("path.knots[{k}].tau"),
                    format!(
                        "τ must be strictly increasing: knot {k} has τ={t} after τ={}",
                        taus[k - 1]
                    ),
                ));
            }
            taus.push(t);
            rewards.push(validate_rewards(&knot.rewards, k, t, S, A)?);
            let is_sparse = validate_transitions(&knot.transitions, k, t, S, A)?;
            match sparse {
                None => sparse = Some(is_sparse),
                Some(p) if p != is_sparse => {
                    return Err(invalid(
                        &format!("path.knots[{k}].transitions"),
                        "all knots must use the same transition layout (dense or sparse)".into(),
                    ))
                }
                _ => {}
            }
        }
        Ok(Model {
            gamma: g,
            n_states: S,
            n_actions: A,
            taus,
            interpolation,
            knots,
            rewards,
            metric: &input.metric,
            sparse: sparse.unwrap_or(false),
        })
    }

    pub fn n_segments(&self) -> usize {
        self.taus.len() - 1
    }

    pub fn tau_min(&self) -> f64 {
        self.taus[0]
    }

    pub fn tau_max(&self) -> f64 {
        *self.taus.last().expect("≥ 2 knots")
    }

    /// The row P_k(·|s,a) of knot k.
    #[inline]
    pub fn row(&self, k: usize, s: usize, a: usize) -> Row<'a> {
        match &self.knots[k].transitions {
            TransitionsInput::Dense(p) => Row::Dense(&p[s][a]),
            TransitionsInput::Sparse(p) => Row::Sparse(&p[s][a]),
        }
    }

    /// Locates τ (clamped to the path) on its segment. A knot τ_k (k ≥ 1) belongs to segment k−1
    /// so that one-sided quantities at the right end of a segment use that segment; use
    /// [`Model::locus_right`] for the other side.
    pub fn locus(&self, tau: f64) -> Locus {
        let tau = tau.clamp(self.tau_min(), self.tau_max());
        let n = self.n_segments();
        // the first segment whose right end is ≥ τ
        let seg = self.taus[1..].partition_point(|&t| t < tau).min(n - 1);
        self.locus_on(tau, seg)
    }

    /// Like [`Model::locus`], but a knot belongs to the segment on its right.
    pub fn locus_right(&self, tau: f64) -> Locus {
        let tau = tau.clamp(self.tau_min(), self.tau_max());
        let n = self.n_segments();
        let seg = self.taus[1..].partition_point(|&t| t <= tau).min(n - 1);
        self.locus_on(tau, seg)
    }

    /// τ on a given segment.
    pub fn locus_on(&self, tau: f64, seg: usize) -> Locus {
        let (t0, t1) = (self.taus[seg], self.taus[seg + 1]);
        let h = t1 - t0;
        let u = ((tau - t0) / h).clamp(0.0, 1.0);
        let wt = match self.interpolation {
            Interpolation::Linear => Weights {
                w: u,
                c1: 1.0 / h,
                c2: 0.0,
            },
            Interpolation::Smoothstep => Weights {
                w: u * u * (3.0 - 2.0 * u),
                c1: 6.0 * u * (1.0 - u) / h,
                c2: (6.0 - 12.0 * u) / (h * h),
            },
        };
        Locus { tau, seg, wt }
    }

    /// r_τ(s,a), flattened.
    pub fn reward(&self, l: &Locus, out: &mut [f64]) {
        let (r0, r1) = (&self.rewards[l.seg], &self.rewards[l.seg + 1]);
        for i in 0..out.len() {
            out[i] = r0[i] + l.wt.w * (r1[i] - r0[i]);
        }
    }

    /// Δr = r_{k+1} − r_k of segment k (so r' = c1·Δr, r'' = c2·Δr).
    pub fn reward_delta(&self, seg: usize) -> Vec<f64> {
        let (r0, r1) = (&self.rewards[seg], &self.rewards[seg + 1]);
        r0.iter().zip(r1).map(|(a, b)| b - a).collect()
    }

    /// (P_τ v)(s,a) and (ΔP v)(s,a) for ΔP = P_{k+1} − P_k, flattened; either output may be
    /// skipped. One pass over the two knot kernels.
    pub fn apply_kernel(
        &self,
        l: &Locus,
        v: &[f64],
        pv: Option<&mut [f64]>,
        dpv: Option<&mut [f64]>,
    ) {
        let (S, A) = (self.n_states, self.n_actions);
        let w = l.wt.w;
        let mut pv = pv;
        let mut dpv = dpv;
        for s in 0..S {
            for a in 0..A {
                let x0 = self.row(l.seg, s, a).dot(v);
                let x1 = self.row(l.seg + 1, s, a).dot(v);
                let i = s * A + a;
                if let Some(pv) = pv.as_deref_mut() {
                    pv[i] = x0 + w * (x1 - x0);
                }
                if let Some(dpv) = dpv.as_deref_mut() {
                    dpv[i] = x1 - x0;
                }
            }
        }
    }
}

fn invalid(field: &str, message: String) -> CertifyError {
    CertifyError::InvalidInput {
        field: field.to_string(),
        message,
    }
}

fn validate_metric(metric: &Metric, S: usize) -> Result<()> {
    if let Metric::Matrix(m) = metric {
        if m.len() != S {
            return Err(invalid(
                "metric.matrix",
                format!("the metric must be S×S = {S}×{S}, got {} rows", m.len()),
            ));
        }
        for (i, row) in m.iter().enumerate() {
            if row.len() != S {
                return Err(invalid(
                    &format!("metric.matrix[{i}]"),
                    format!("row {i} has {} entries, expected {S}", row.len()),
                ));
            }
            for (j, &d) in row.iter().enumerate() {
                let f = format!("metric.matrix[{i}][{j}]");
                if !d.is_finite() {
                    return Err(invalid(&f, format!("d({i},{j}) must be finite, got {d}")));
                }
                if i == j && d != 0.0 {
                    return Err(invalid(
                        &f,
                        format!("the diagonal must be zero, d({i},{i}) = {d}"),
                    ));
                }
                if i != j && d <= 0.0 {
                    return Err(invalid(
                        &f,
                        format!("off-diagonal distances must be positive, d({i},{j}) = {d}"),
                    ));
                }
            }
        }
        for i in 0..S {
            for j in 0..i {
                if m[i][j] != m[j][i] {
                    return Err(invalid(
                        &format!("metric.matrix[{i}][{j}]"),
                        format!(
                            "the metric must be symmetric: d({i},{j}) = {} but d({j},{i}) = {}",
                            m[i][j], m[j][i]
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

fn validate_rewards(r: &[Vec<f64>], k: usize, tau: f64, S: usize, A: usize) -> Result<Vec<f64>> {
    if r.len() != S {
        return Err(invalid(
            &format!("path.knots[{k}].rewards"),
            format!(
                "knot {k} (τ={tau}): rewards must be S×A = {S}×{A}, got {} rows",
                r.len()
            ),
        ));
    }
    let mut out = Vec::with_capacity(S * A);
    for (s, row) in r.iter().enumerate() {
        if row.len() != A {
            return Err(invalid(
                &format!("path.knots[{k}].rewards[{s}]"),
                format!(
                    "knot {k} (τ={tau}), state {s}: expected {A} actions, got {}",
                    row.len()
                ),
            ));
        }
        for (a, &x) in row.iter().enumerate() {
            if !x.is_finite() {
                return Err(invalid(
                    &format!("path.knots[{k}].rewards[{s}][{a}]"),
                    format!(
                        "knot {k} (τ={tau}), state {s}, action {a}: reward must be finite, got {x}"
                    ),
                ));
            }
            out.push(x);
        }
    }
    Ok(out)
}

/// Returns whether the layout is sparse.
fn validate_transitions(
    t: &TransitionsInput,
    k: usize,
    tau: f64,
    S: usize,
    A: usize,
) -> Result<bool> {
    let base = format!("path.knots[{k}].transitions");
    let rows = match t {
        TransitionsInput::Dense(p) => p.len(),
        TransitionsInput::Sparse(p) => p.len(),
    };
    if rows != S {
        return Err(invalid(
            &base,
            format!("knot {k} (τ={tau}): transitions must have S = {S} states, got {rows}"),
        ));
    }
    let mut seen = vec![false; S];
    for s in 0..S {
        let na = match t {
            TransitionsInput::Dense(p) => p[s].len(),
            TransitionsInput::Sparse(p) => p[s].len(),
        };
        if na != A {
            return Err(invalid(
                &format!("{base}[{s}]"),
                format!("knot {k} (τ={tau}), state {s}: expected {A} actions, got {na}"),
            ));
        }
        for a in 0..A {
            let field = format!("{base}[{s}][{a}]");
            let at = format!("knot {k} (τ={tau}), state {s}, action {a}");
            let mut sum = 0.0;
            match t {
                TransitionsInput::Dense(p) => {
                    let row = &p[s][a];
                    if row.len() != S {
                        return Err(invalid(
                            &field,
                            format!("{at}: row must have S = {S} entries, got {}", row.len()),
                        ));
                    }
                    for (j, &x) in row.iter().enumerate() {
                        check_prob(x, &field, &at, j)?;
                        sum += x;
                    }
                }
                TransitionsInput::Sparse(p) => {
                    let row = &p[s][a];
                    for &(j, x) in row.iter() {
                        if j >= S {
                            return Err(invalid(
                                &field,
                                format!("{at}: next state {j} out of range 0..{S}"),
                            ));
                        }
                        if seen[j] {
                            for &(i, _) in row.iter() {
                                seen[i] = false;
                            }
                            return Err(invalid(
                                &field,
                                format!("{at}: next state {j} appears twice"),
                            ));
                        }
                        seen[j] = true;
                        check_prob(x, &field, &at, j)?;
                        sum += x;
                    }
                    for &(j, _) in row.iter() {
                        seen[j] = false;
                    }
                }
            }
            if (sum - 1.0).abs() > ROW_SUM_TOL {
                return Err(invalid(
                    &field,
                    format!(
                        "{at}: transition probabilities sum to {sum}, not 1 within {ROW_SUM_TOL:e}"
                    ),
                ));
            }
        }
    }
    Ok(matches!(t, TransitionsInput::Sparse(_)))
}

fn check_prob(x: f64, field: &str, at: &str, j: usize) -> Result<()> {
    if !x.is_finite() {
        return Err(invalid(
            field,
            format!("{at}: P(s'={j}) must be finite, got {x}"),
        ));
    }
    if x < 0.0 {
        return Err(invalid(field, format!("{at}: P(s'={j}) = {x} is negative")));
    }
    Ok(())
}
