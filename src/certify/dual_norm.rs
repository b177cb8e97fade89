//! The dual norm ‖ξ‖_{W1*} of a signed measure on the state space, and the Lipschitz constant
//! Lip_d(v) of a value vector (SPEC §2.2, paper §2 and App. C.2).
//!
//! The test class is {f : ‖f‖∞ ≤ 1, Lip_d(f) ≤ 1}, and ‖ξ‖_{W1*} = sup_f Σ_i f_i ξ_i over it.
//! Written as a linear programme in f together with a "hub" variable h = 0 (the constraints
//! −1 ≤ f_i ≤ 1 become |f_i − h| ≤ 1), its dual is an uncapacitated min-cost flow on the states
//! plus the hub: arcs i→j of cost d_ij, arcs i↔hub of cost 1, supply ξ_i at i and −Σξ at the hub.
//! For a zero-mass ξ (every row of ∂P) the hub carries nothing through and the flow is the
//! optimal transport of ξ⁺ onto ξ⁻ with ground cost min(d, 2) (a path through the hub costs 2),
//! closed under shortest paths. Four evaluators, all computing that same number:
//!
//! * `discrete` (d = 1 off the diagonal): the closed form max(Σξ⁺, Σξ⁻), which is ½‖ξ‖₁ for zero
//!   mass. Exact.
//! * `line` and `ring`: d is the shortest-path metric of a path or cycle, so Lip_d(f) ≤ 1 is
//!   |f_i − f_{i+1}| ≤ 1 on neighbours only. That constraint matrix (with the hub) is a network
//!   matrix, hence totally unimodular, and the bounds are integers: the supremum is attained at
//!   f ∈ {−1, 0, 1}^S. A three-state dynamic programme along the path (three of them around the
//!   cycle, one per value of f_0) finds it in O(nnz(ξ)); states with ξ_i = 0 are projected out
//!   (two non-zeros g apart only need |f_a − f_b| ≤ g). Exact, for every S.
//! * `{matrix}` with S ≤ [`DEFAULT_EXACT_LIMIT`] (64): the cost min(d, 2) is closed under shortest
//!   paths once (Floyd–Warshall, O(S³), at construction) and each ξ is solved as a transportation
//!   problem between its positive and negative support by successive shortest paths with
//!   potentials (primal–dual; Dijkstra on the dense residual graph). Exact up to rounding.
//! * `{matrix}` above the limit: the surrogate c_max·min(Σξ⁺, Σξ⁻) + |Σξ| with
//!   c_max = min(d_max, 2), which is ½·min(d_max, 2)·‖ξ‖₁ for zero mass (App. C.2). It is a
//!   feasible flow's cost, hence never below the exact value.
//!
//! Non-zero-mass inputs are handled exactly too (the hub absorbs the imbalance), so callers need
//! not worry about ∂P rows whose sums are 1e-17 rather than 0.

use super::error::{CertifyError, Result};
use super::input::Metric;
use serde::{Deserialize, Serialize};

/// Largest S for which a `{matrix}` metric is solved exactly. Chosen by measurement (release
/// build, a loaded 2-core machine; `docs/certify-aux.md`): a fully supported row costs ≈ 0.26 ms
/// at S = 32, ≈ 1.5 ms at S = 64, ≈ 11 ms at S = 128 and ≈ 84 ms at S = 256 (the solver grows
/// like S³), so 64 keeps a path's S·A·(K − 1) distinct ∂P rows within seconds.
pub const DEFAULT_EXACT_LIMIT: usize = 64;

/// How ‖·‖_{W1*} was computed; reported in the certificate's `meta.w1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum W1Method {
    /// The supremum over the test class itself (closed form, DP or optimal transport).
    Exact,
    /// The valid upper bound ½·min(d_max, 2)·‖ξ‖₁ (App. C.2).
    Surrogate,
}

impl W1Method {
    pub fn as_str(&self) -> &'static str {
        match self {
            W1Method::Exact => "exact",
            W1Method::Surrogate => "surrogate",
        }
    }
}

#[derive(Clone, Debug)]
enum Kind {
    Discrete,
    Line,
    Ring,
    /// `d` is the validated metric (symmetrised by min, row-major S×S) used for Lip_d;
    /// `cost` is the shortest-path closure of min(d, 2).
    MatrixExact {
        d: Vec<f64>,
        cost: Vec<f64>,
    },
    /// `c_max` = min(max d, 2).
    MatrixSurrogate {
        d: Vec<f64>,
        c_max: f64,
    },
}

/// Evaluator of ‖·‖_{W1*} and Lip_d for one metric on S states. Build once per path and reuse:
/// construction validates the metric and, for an exact `{matrix}`, precomputes the closure.
#[derive(Clone, Debug)]
pub struct DualNorm {
    n: usize,
    kind: Kind,
}

impl DualNorm {
    /// Ground cost min(d, 2) from the metric; exact transport when S is small enough,
    /// closed form ½‖ξ‖₁ for `discrete` (counts as exact), surrogate ½·min(d_max,2)·‖ξ‖₁ otherwise.
    pub fn new(metric: &Metric, n_states: usize) -> Result<DualNorm> {
        Self::with_exact_limit(metric, n_states, DEFAULT_EXACT_LIMIT)
    }

    /// As [`DualNorm::new`], with the largest S solved exactly for a `{matrix}` metric given
    /// explicitly (`0` forces the surrogate). `discrete`, `line` and `ring` are always exact.
    pub fn with_exact_limit(
        metric: &Metric,
        n_states: usize,
        exact_limit: usize,
    ) -> Result<DualNorm> {
        if n_states == 0 {
            return Err(CertifyError::InvalidInput {
                field: "n_states".into(),
                message: "must be at least 1".into(),
            });
        }
        let kind = match metric {
            Metric::Discrete => Kind::Discrete,
            Metric::Line => Kind::Line,
            Metric::Ring => Kind::Ring,
            Metric::Matrix(rows) => {
                let d = validate_matrix(rows, n_states)?;
                if n_states <= exact_limit {
                    let cost = capped_closure(&d, n_states);
                    Kind::MatrixExact { d, cost }
                } else {
                    let d_max = d.iter().copied().fold(0.0_f64, f64::max);
                    Kind::MatrixSurrogate {
                        d,
                        c_max: d_max.min(2.0),
                    }
                }
            }
        };
        Ok(DualNorm { n: n_states, kind })
    }

    pub fn n_states(&self) -> usize {
        self.n
    }

    /// Whether this is the discrete metric, where ‖ξ‖_{W1*} = max(ξ⁺ mass, ξ⁻ mass) needs no
    /// vector (callers fold it into the pass that forms ξ).
    pub fn is_discrete(&self) -> bool {
        matches!(self.kind, Kind::Discrete)
    }

    pub fn method(&self) -> W1Method {
        match self.kind {
            Kind::MatrixSurrogate { .. } => W1Method::Surrogate,
            _ => W1Method::Exact,
        }
    }

    /// ‖ξ‖_{W1*} for a dense zero-mass vector of length S.
    pub fn norm(&self, xi: &[f64]) -> f64 {
        assert_eq!(
            xi.len(),
            self.n,
            "dual norm: vector length must be n_states"
        );
        match &self.kind {
            Kind::Discrete => discrete_norm(xi.iter().copied()),
            Kind::Line | Kind::Ring => {
                let nz = xi
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| **v != 0.0)
                    .map(|(i, v)| (i, *v));
                self.chain_norm(nz)
            }
            Kind::MatrixExact { cost, .. } => {
                let nz: Vec<(usize, f64)> = xi
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| **v != 0.0)
                    .map(|(i, v)| (i, *v))
                    .collect();
                transport_norm(cost, self.n, &nz)
            }
            Kind::MatrixSurrogate { c_max, .. } => surrogate_norm(*c_max, xi.iter().copied()),
        }
    }

    /// The same for a sparse vector (indices ascending, no duplicates).
    pub fn norm_sparse(&self, indices: &[usize], values: &[f64]) -> f64 {
        assert_eq!(
            indices.len(),
            values.len(),
            "dual norm: indices/values lengths differ"
        );
        assert!(
            indices.iter().all(|&i| i < self.n),
            "dual norm: sparse index out of range"
        );
        let nz = indices
            .iter()
            .zip(values)
            .filter(|(_, v)| **v != 0.0)
            .map(|(i, v)| (*i, *v));
        match &self.kind {
            Kind::Discrete => discrete_norm(values.iter().copied()),
            Kind::Line | Kind::Ring => self.chain_norm(nz),
            Kind::MatrixExact { cost, .. } => {
                let nz: Vec<(usize, f64)> = nz.collect();
                transport_norm(cost, self.n, &nz)
            }
            Kind::MatrixSurrogate { c_max, .. } => surrogate_norm(*c_max, values.iter().copied()),
        }
    }

    /// Lip_d(v) = max_{i≠j} |v_i − v_j| / d(i,j) under the metric (not the capped cost).
    /// O(S) for `discrete`, `line`, `ring` (shortest-path metrics: neighbours suffice), O(S²)
    /// for a matrix. 0 when S = 1.
    pub fn lipschitz(&self, v: &[f64]) -> f64 {
        assert_eq!(v.len(), self.n, "lipschitz: vector length must be n_states");
        match &self.kind {
            Kind::Discrete => oscillation(v),
            Kind::Line => v
                .windows(2)
                .map(|w| (w[1] - w[0]).abs())
                .fold(0.0, f64::max),
            Kind::Ring => {
                let adjacent = v
                    .windows(2)
                    .map(|w| (w[1] - w[0]).abs())
                    .fold(0.0, f64::max);
                adjacent.max((v[0] - v[self.n - 1]).abs())
            }
            Kind::MatrixExact { d, .. } | Kind::MatrixSurrogate { d, .. } => {
                let n = self.n;
                let mut best = 0.0_f64;
                for i in 0..n {
                    let row = &d[i * n..(i + 1) * n];
                    for j in (i + 1)..n {
                        best = best.max((v[i] - v[j]).abs() / row[j]);
                    }
                }
                best
            }
        }
    }

    /// The three-value dynamic programme for `line` and `ring` over the non-zeros of ξ.
    fn chain_norm(&self, nz: impl Iterator<Item = (usize, f64)>) -> f64 {
        let mut nz: Vec<(usize, f64)> = nz.collect();
        // The DP walks the states in order; a caller that broke the ascending-indices contract
        // gets a sorted copy rather than a wrong gap.
        if nz.windows(2).any(|w| w[0].0 >= w[1].0) {
            nz.sort_by_key(|e| e.0);
            nz.dedup_by(|b, a| {
                if a.0 == b.0 {
                    a.1 += b.1;
                    true
                } else {
                    false
                }
            });
        }
        match self.kind {
            Kind::Line => line_dp(&nz),
            Kind::Ring => ring_dp(&nz, self.n),
            _ => unreachable!("chain_norm is only called for line and ring"),
        }
    }
}

/// max − min (0 for an empty vector).
pub fn oscillation(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        });
    hi - lo
}

/// Check a `{matrix}` metric and return it row-major, symmetrised by min (the LP only ever
/// sees min(d_ij, d_ji), and the two agree to 1e-12 relative after validation).
fn validate_matrix(rows: &[Vec<f64>], n: usize) -> Result<Vec<f64>> {
    let bad = |field: String, message: String| CertifyError::InvalidInput { field, message };
    if rows.len() != n {
        return Err(bad(
            "metric.matrix".into(),
            format!("has {} rows, expected n_states = {n}", rows.len()),
        ));
    }
    for (i, row) in rows.iter().enumerate() {
        if row.len() != n {
            return Err(bad(
                format!("metric.matrix[{i}]"),
                format!("has {} entries, expected n_states = {n}", row.len()),
            ));
        }
        for (j, &x) in row.iter().enumerate() {
            let field = format!("metric.matrix[{i}][{j}]");
            if !x.is_finite() {
                return Err(bad(field, format!("is not finite ({x})")));
            }
            if i == j && x != 0.0 {
                return Err(bad(field, format!("diagonal entry must be 0, got {x}")));
            }
            if i != j && x <= 0.0 {
                return Err(bad(
                    field,
                    format!("off-diagonal distance must be positive, got {x}"),
                ));
            }
        }
    }
    let mut d = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let (a, b) = (rows[i][j], rows[j][i]);
            if i < j && (a - b).abs() > 1e-12 * a.abs().max(b.abs()) {
                return Err(bad(
                    format!("metric.matrix[{i}][{j}]"),
                    format!("metric must be symmetric: [{i}][{j}] = {a} but [{j}][{i}] = {b}"),
                ));
            }
            d[i * n + j] = a.min(b);
        }
    }
    Ok(d)
}

/// Shortest-path closure of min(d, 2) (Floyd–Warshall). The transport LP's dual constrains
/// |f_i − f_j| along every chain of pairs, so a matrix violating the triangle inequality is
/// measured by its closure; for a genuine metric the closure is min(d, 2) itself.
fn capped_closure(d: &[f64], n: usize) -> Vec<f64> {
    let mut c: Vec<f64> = d.iter().map(|&x| x.min(2.0)).collect();
    for k in 0..n {
        let row_k: Vec<f64> = c[k * n..(k + 1) * n].to_vec();
        for i in 0..n {
            let cik = c[i * n + k];
            if cik >= 2.0 {
                continue;
            }
            let row_i = &mut c[i * n..(i + 1) * n];
            for (cij, &ckj) in row_i.iter_mut().zip(&row_k) {
                let via = cik + ckj;
                if via < *cij {
                    *cij = via;
                }
            }
        }
    }
    c
}

/// Positive and negative mass (P, N) of ξ.
fn masses(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold(
        (0.0, 0.0),
        |(p, m), x| {
            if x > 0.0 {
                (p + x, m)
            } else {
                (p, m - x)
            }
        },
    )
}

/// Discrete metric: sup over f ∈ [a, a+1]^S, a ∈ [−1, 0], is max(P, N) (= ½‖ξ‖₁ at zero mass).
fn discrete_norm(values: impl Iterator<Item = f64>) -> f64 {
    let (p, m) = masses(values);
    p.max(m)
}

/// The cost of a feasible flow: move min(P, N) at ≤ c_max per unit, the imbalance via the hub.
fn surrogate_norm(c_max: f64, values: impl Iterator<Item = f64>) -> f64 {
    let (p, m) = masses(values);
    c_max * p.min(m) + (p - m).abs()
}

/// sup Σ f_i ξ_i over f ∈ {−1,0,1} with |f_a − f_b| ≤ gap between consecutive non-zeros
/// (the path metric).
fn line_dp(nz: &[(usize, f64)]) -> f64 {
    let Some(&(first, x0)) = nz.first() else {
        return 0.0;
    };
    let mut best = [-x0, 0.0, x0];
    let mut prev = first;
    for &(i, x) in &nz[1..] {
        best = step(best, i - prev, x);
        prev = i;
    }
    best[0].max(best[1]).max(best[2])
}

/// The cycle: one DP per value of f at the first non-zero, closed by the wrap-around gap.
fn ring_dp(nz: &[(usize, f64)], n: usize) -> f64 {
    let Some(&(first, x0)) = nz.first() else {
        return 0.0;
    };
    let last = nz[nz.len() - 1].0;
    let wrap = n - last + first; // ≥ 1; equals n when ξ has one non-zero
    let mut out = f64::NEG_INFINITY;
    for start in 0..3 {
        let mut best = [f64::NEG_INFINITY; 3];
        best[start] = (start as f64 - 1.0) * x0;
        let mut prev = first;
        for &(i, x) in &nz[1..] {
            best = step(best, i - prev, x);
            prev = i;
        }
        for (end, &b) in best.iter().enumerate() {
            if end.abs_diff(start) <= wrap {
                out = out.max(b);
            }
        }
    }
    out
}

/// One DP step: values f ∈ {−1, 0, 1} (index 0, 1, 2), neighbours `gap` apart may differ by
/// at most `gap`, then collect f·x.
#[inline]
fn step(b: [f64; 3], gap: usize, x: f64) -> [f64; 3] {
    if gap >= 2 {
        let m = b[0].max(b[1]).max(b[2]);
        [m - x, m, m + x]
    } else {
        [
            b[0].max(b[1]) - x,
            b[0].max(b[1]).max(b[2]),
            b[1].max(b[2]) + x,
        ]
    }
}

/// Exact ‖ξ‖_{W1*} for a `{matrix}` metric: transport between the positive and the negative
/// support of ξ under the closed cost `cost` (S×S), with the hub (cost 1 to every state) taking
/// any mass imbalance.
fn transport_norm(cost: &[f64], n: usize, nz: &[(usize, f64)]) -> f64 {
    let mut src: Vec<usize> = Vec::new();
    let mut supply: Vec<f64> = Vec::new();
    let mut dst: Vec<usize> = Vec::new();
    let mut demand: Vec<f64> = Vec::new();
    let (mut p, mut m) = (0.0, 0.0);
    for &(i, x) in nz {
        if x > 0.0 {
            src.push(i);
            supply.push(x);
            p += x;
        } else {
            dst.push(i);
            demand.push(-x);
            m -= x;
        }
    }
    if p == 0.0 || m == 0.0 {
        // One-signed ξ: everything goes through the hub at cost 1.
        return p + m;
    }
    // Rounding of a zero-mass row leaves an imbalance of a few ulps: treat it as zero (its
    // contribution is at most |P − N| either way, added back below).
    let tol = 1e-13 * (p + m);
    let imbalance = p - m;
    const HUB: usize = usize::MAX;
    if imbalance > tol {
        dst.push(HUB);
        demand.push(imbalance);
    } else if imbalance < -tol {
        src.push(HUB);
        supply.push(-imbalance);
    }
    let c = |a: usize, b: usize| -> f64 {
        if a == HUB || b == HUB {
            1.0
        } else {
            cost[a * n + b]
        }
    };
    let rows = src.len();
    let cols = dst.len();
    let mut cm = vec![0.0; rows * cols];
    for (r, &a) in src.iter().enumerate() {
        for (k, &b) in dst.iter().enumerate() {
            cm[r * cols + k] = c(a, b);
        }
    }
    let (value, left) = transportation(&cm, rows, cols, &mut supply, &mut demand, tol);
    // Any mass the solver left unmatched (balanced-case rounding, or the iteration cap) is
    // shipped at the largest unit cost, so the figure stays an upper bound.
    value + left * 2.0
}

/// Min-cost transportation by successive shortest paths with node potentials (primal–dual).
/// `c` is rows×cols, `supply`/`demand` are consumed. Returns (cost of the flow, unmatched
/// supply). Each augmentation exhausts a source, a sink, or a reversed arc; reduced costs stay
/// ≥ 0 (clamped against rounding), so Dijkstra applies. O(#augmentations · rows · cols).
fn transportation(
    c: &[f64],
    rows: usize,
    cols: usize,
    supply: &mut [f64],
    demand: &mut [f64],
    tol: f64,
) -> (f64, f64) {
    const NONE: usize = usize::MAX;
    let inf = f64::INFINITY;
    let mut x = vec![0.0_f64; rows * cols];
    // Potentials: forward arc i→j has reduced cost c_ij + pu_i − pv_j ≥ 0.
    let mut pu = vec![0.0_f64; rows];
    let mut pv = vec![0.0_f64; cols];
    for (j, p) in pv.iter_mut().enumerate() {
        *p = (0..rows).map(|i| c[i * cols + j]).fold(inf, f64::min);
    }
    let mut du = vec![inf; rows];
    let mut dv = vec![inf; cols];
    let mut done_u = vec![false; rows];
    let mut done_v = vec![false; cols];
    let mut pred_u = vec![NONE; rows]; // sink from which a source was reached (reversed arc)
    let mut pred_v = vec![NONE; cols]; // source from which a sink was reached
    let max_iter = 4 * (rows + cols) * (rows + cols) + 16;
    for _ in 0..max_iter {
        if supply.iter().all(|&s| s <= tol) || demand.iter().all(|&d| d <= tol) {
            break;
        }
        for i in 0..rows {
            du[i] = if supply[i] > tol { 0.0 } else { inf };
            done_u[i] = false;
            pred_u[i] = NONE;
        }
        dv.fill(inf);
        done_v.fill(false);
        pred_v.fill(NONE);
        // Dense Dijkstra: pop the closest unfinished node by a linear scan.
        let target = loop {
            let mut best = inf;
            let mut pick = NONE;
            let mut is_sink = false;
            for i in 0..rows {
                if !done_u[i] && du[i] < best {
                    best = du[i];
                    pick = i;
                    is_sink = false;
                }
            }
            for j in 0..cols {
                if !done_v[j] && dv[j] < best {
                    best = dv[j];
                    pick = j;
                    is_sink = true;
                }
            }
            if pick == NONE {
                break NONE;
            }
            if is_sink {
                let j = pick;
                done_v[j] = true;
                if demand[j] > tol {
                    break j;
                }
                for i in 0..rows {
                    if !done_u[i] && x[i * cols + j] > 0.0 {
                        let r = (pv[j] - pu[i] - c[i * cols + j]).max(0.0);
                        let nd = best + r;
                        if nd < du[i] {
                            du[i] = nd;
                            pred_u[i] = j;
                        }
                    }
                }
            } else {
                let i = pick;
                done_u[i] = true;
                let row = &c[i * cols..(i + 1) * cols];
                for j in 0..cols {
                    if !done_v[j] {
                        let r = (row[j] + pu[i] - pv[j]).max(0.0);
                        let nd = best + r;
                        if nd < dv[j] {
                            dv[j] = nd;
                            pred_v[j] = i;
                        }
                    }
                }
            }
        };
        if target == NONE {
            break; // cannot happen on a complete bipartite graph with supply left
        }
        let dt = dv[target];
        for i in 0..rows {
            pu[i] += du[i].min(dt);
        }
        for j in 0..cols {
            pv[j] += dv[j].min(dt);
        }
        // Bottleneck along the path target ← source ← sink ← … ← source with supply.
        let mut theta = demand[target];
        let mut j = target;
        let start = loop {
            let i = pred_v[j];
            match pred_u[i] {
                NONE => break i,
                jj => {
                    theta = theta.min(x[i * cols + jj]);
                    j = jj;
                }
            }
        };
        theta = theta.min(supply[start]);
        let mut j = target;
        loop {
            let i = pred_v[j];
            x[i * cols + j] += theta;
            match pred_u[i] {
                NONE => break,
                jj => {
                    let f = &mut x[i * cols + jj];
                    *f = if *f <= theta { 0.0 } else { *f - theta };
                    j = jj;
                }
            }
        }
        supply[start] = if supply[start] <= theta {
            0.0
        } else {
            supply[start] - theta
        };
        demand[target] = if demand[target] <= theta {
            0.0
        } else {
            demand[target] - theta
        };
    }
    let value: f64 = x.iter().zip(c).map(|(f, k)| f * k).sum();
    let left_supply: f64 = supply.iter().sum();
    let left_demand: f64 = demand.iter().sum();
    (value, left_supply.max(left_demand))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_unit_move_costs_the_capped_distance() {
        let line = DualNorm::new(&Metric::Line, 6).unwrap();
        let mut xi = vec![0.0; 6];
        xi[1] = 1.0;
        xi[2] = -1.0;
        assert_eq!(line.norm(&xi), 1.0);
        xi[2] = 0.0;
        xi[5] = -1.0;
        assert_eq!(line.norm(&xi), 2.0); // |1 − 5| = 4, capped at 2
    }

    #[test]
    fn the_ring_wraps_around() {
        let ring = DualNorm::new(&Metric::Ring, 6).unwrap();
        let mut xi = vec![0.0; 6];
        xi[0] = 0.5;
        xi[5] = -0.5;
        assert_eq!(ring.norm(&xi), 0.5);
        assert_eq!(ring.norm_sparse(&[0, 5], &[0.5, -0.5]), 0.5);
    }

    #[test]
    fn the_transportation_solver_finds_the_crossing_assignment() {
        // Sources at 0 and 1, sinks at 2 and 3; the cheap assignment is 0→3, 1→2.
        let rows = vec![
            vec![0.0, 1.0, 1.5, 0.2],
            vec![1.0, 0.0, 0.3, 1.5],
            vec![1.5, 0.3, 0.0, 1.0],
            vec![0.2, 1.5, 1.0, 0.0],
        ];
        let dn = DualNorm::new(&Metric::Matrix(rows), 4).unwrap();
        let v = dn.norm(&[1.0, 1.0, -1.0, -1.0]);
        assert!((v - 0.5).abs() < 1e-15, "{v}");
    }
}
