//! The walk along the path (SPEC §2.3): every evaluation node solved in τ order with warm starts,
//! exact derivatives at each node, kinks and ξ-crossings located by bisection, and the closed-form
//! PL / Curv per segment (Def. 4.1).
//!
//! Nodes. The evaluation nodes are the knots, `grid` points per segment and `refine` sub-cells
//! per grid cell, the tube origins, and the bracket ends of every kink and ξ-crossing (each
//! within 1e-9 of the event, each solved and differentiated with its own policy). An interior
//! knot is two nodes at the same τ, one per adjacent segment, so one-sided derivatives are exact
//! on both sides; the trapezoid over a zero-length pair adds nothing. Integrals of v and κ are
//! composite trapezoids over the nodes, so a kink or a knot never sits inside a quadrature cell.
//!
//! PL and Curv per segment are exact: ∂M = c1(τ)·ΔM with c1 = w'(u)/Δτ ≥ 0 and ∫c1 dτ = 1, so
//! PL_k = ‖Δr‖∞ + L_s·sup‖ΔP‖_{W1*}; under smoothstep ∫|w''(u)|du/Δτ = 3/Δτ gives
//! Curv_k = 3·PL_k/Δτ; under linear the interior is 0 and each interior knot adds the point mass
//! ‖Δr_k/Δτ_k − Δr_{k−1}/Δτ_{k−1}‖∞ + L_s·sup‖ΔP_k/Δτ_k − ΔP_{k−1}/Δτ_{k−1}‖_{W1*}.

#![allow(non_snake_case)]
// index loops over (s, a) mirror the formulas
#![allow(clippy::needless_range_loop)]

use std::time::Instant;

use super::budget::batch_points;
use super::dual_norm::{oscillation, DualNorm};
use super::error::Result;
use super::input::Interpolation;
use super::options::Options;
use super::path::{Locus, Model};
use super::solver::{Derivatives, Solution, Solver};
use super::{checkpoint, Progress};

/// Most memory the walk keeps for the nodes' Q* (see `walk`).
pub const NODE_Q_BUDGET: usize = 256 << 20;

/// Bisection tolerance on τ for kinks and ξ-crossings.
pub const BISECT_TOL: f64 = 1e-9;

/// Per-segment constants: ∂r = c1·Δr, ∂P = c1·ΔP.
#[derive(Clone, Debug)]
pub struct SegmentData {
    pub t0: f64,
    pub t1: f64,
    /// ‖Δr‖∞
    pub dr_inf: f64,
    /// sup_{s,a} ‖ΔP(·|s,a)‖_{W1*}
    pub dp_w1: f64,
    /// sup_{s,a} ‖ΔP(·|s,a)‖₁
    pub dp_l1: f64,
}

/// The point mass of Curv at an interior knot under linear interpolation.
#[derive(Clone, Debug)]
pub struct KnotJump {
    pub tau: f64,
    pub dr_inf: f64,
    pub dp_w1: f64,
}

/// What made a node.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeKind {
    Grid,
    Kink,
    Crossing,
}

/// One solved, differentiated evaluation node.
#[derive(Clone, Debug)]
pub struct Node {
    pub tau: f64,
    pub seg: usize,
    pub c1: f64,
    pub c2: f64,
    pub gap: f64,
    pub speed: f64,
    pub kappa: f64,
    pub v1_inf: f64,
    pub kind: NodeKind,
    /// Index into the coarse `points` when this node is reported there.
    pub coarse: Option<usize>,
    /// ‖Q*_τ − Q*_{origin}‖∞ per tube origin.
    pub dev: Vec<f64>,
}

/// A located switch of π*.
#[derive(Clone, Debug)]
pub struct Kink {
    pub tau: f64,
    /// (state, from, to)
    pub changes: Vec<[usize; 3]>,
    pub phi: f64,
    pub window: f64,
}

/// Everything the walk produced.
pub struct Walk {
    pub nodes: Vec<Node>,
    pub kinks: Vec<Kink>,
    /// Q* at each knot (flattened), for the true drift of segments and prefixes.
    pub knot_q: Vec<Vec<f64>>,
    /// Q* at each coarse point when `include_q`.
    pub coarse_q: Vec<Vec<f64>>,
    /// sup over solved nodes of max(Lip_d(V*), ½ osc(V*)).
    pub lipschitz_estimate: f64,
    pub origin_gap: Vec<f64>,
    /// Milliseconds spent on the nodes.
    pub nodes_ms: f64,
}

fn inf_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
}

/// ‖Σ_j coef_j P_{k_j}(·|s,a)‖ in W1* and ℓ1, for combinations of knot rows (zero mass).
#[allow(clippy::too_many_arguments)]
fn combo_norms(
    model: &Model,
    dual: &DualNorm,
    s: usize,
    a: usize,
    terms: &[(usize, f64)],
    buf: &mut [f64],
    mark: &mut [bool],
    touched: &mut Vec<usize>,
) -> (f64, f64) {
    if !model.sparse {
        let rows: Vec<(&[f64], f64)> = terms
            .iter()
            .map(|&(k, c)| match model.row(k, s, a) {
                super::path::Row::Dense(p) => (p, c),
                super::path::Row::Sparse(_) => unreachable!("dense model"),
            })
            .collect();
        let (p0, c0) = rows[0];
        for (b, x) in buf.iter_mut().zip(p0) {
            *b = c0 * x;
        }
        for &(p, c) in &rows[1..] {
            for (b, x) in buf.iter_mut().zip(p) {
                *b += c * x;
            }
        }
        if dual.is_discrete() {
            // the norm is max(positive mass, negative mass): no second look at ξ
            let (pos, neg) = buf.iter().fold((0.0f64, 0.0f64), |(p, n), &x| {
                (p + x.max(0.0), n - x.min(0.0))
            });
            return (pos.max(neg), pos + neg);
        }
        let l1: f64 = buf.iter().map(|x| x.abs()).sum();
        let w1 = if l1 == 0.0 { 0.0 } else { dual.norm(buf) };
        return (w1, l1);
    }
    touched.clear();
    for &(k, c) in terms {
        model.row(k, s, a).scatter(c, buf, touched, mark);
    }
    touched.sort_unstable();
    let vals: Vec<f64> = touched.iter().map(|&j| buf[j]).collect();
    for &j in touched.iter() {
        buf[j] = 0.0;
        mark[j] = false;
    }
    let l1: f64 = vals.iter().map(|x| x.abs()).sum();
    let w1 = if l1 == 0.0 {
        0.0
    } else {
        dual.norm_sparse(touched, &vals)
    };
    (w1, l1)
}

/// Per-segment constants and, under linear interpolation, the knot point masses.
pub fn segment_data(model: &Model, dual: &DualNorm) -> (Vec<SegmentData>, Vec<KnotJump>) {
    let (S, A) = (model.n_states, model.n_actions);
    let mut buf = vec![0.0; S];
    let mut mark = vec![false; S];
    let mut touched = Vec::new();
    let n = model.n_segments();
    let mut segs = Vec::with_capacity(n);
    for k in 0..n {
        let dr = model.reward_delta(k);
        let dr_inf = dr.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let (mut w1, mut l1) = (0.0f64, 0.0f64);
        for s in 0..S {
            for a in 0..A {
                let (x, y) = combo_norms(
                    model,
                    dual,
                    s,
                    a,
                    &[(k + 1, 1.0), (k, -1.0)],
                    &mut buf,
                    &mut mark,
                    &mut touched,
                );
                w1 = w1.max(x);
                l1 = l1.max(y);
            }
        }
        segs.push(SegmentData {
            t0: model.taus[k],
            t1: model.taus[k + 1],
            dr_inf,
            dp_w1: w1,
            dp_l1: l1,
        });
    }
    let mut jumps = Vec::new();
    if model.interpolation == Interpolation::Linear {
        for k in 1..n {
            let h0 = model.taus[k] - model.taus[k - 1];
            let h1 = model.taus[k + 1] - model.taus[k];
            let (d0, d1) = (model.reward_delta(k - 1), model.reward_delta(k));
            let jr = d0
                .iter()
                .zip(&d1)
                .fold(0.0f64, |m, (x, y)| m.max((y / h1 - x / h0).abs()));
            let mut jp = 0.0f64;
            for s in 0..S {
                for a in 0..A {
                    let terms = [
                        (k + 1, 1.0 / h1),
                        (k, -1.0 / h1 - 1.0 / h0),
                        (k - 1, 1.0 / h0),
                    ];
                    let (x, _) =
                        combo_norms(model, dual, s, a, &terms, &mut buf, &mut mark, &mut touched);
                    jp = jp.max(x);
                }
            }
            jumps.push(KnotJump {
                tau: model.taus[k],
                dr_inf: jr,
                dp_w1: jp,
            });
        }
    }
    (segs, jumps)
}

/// The planned grid: (τ, segment, coarse point?, knot index?).
struct Planned {
    tau: f64,
    seg: usize,
    coarse: bool,
    knot: Option<usize>,
}

fn plan(model: &Model, opts: &Options) -> Vec<Planned> {
    let n = model.n_segments();
    let per = opts.grid * opts.refine;
    let mut out = Vec::new();
    for k in 0..n {
        let (t0, t1) = (model.taus[k], model.taus[k + 1]);
        let mut origins: Vec<f64> = opts
            .tube_origins
            .iter()
            .cloned()
            .filter(|&t| t > t0 && t < t1)
            .collect();
        origins.reverse();
        for i in 0..=per {
            let tau = if i == per {
                t1
            } else {
                t0 + (t1 - t0) * (i as f64) / (per as f64)
            };
            // user origins strictly inside the segment become nodes too
            while let Some(&o) = origins.last() {
                if o < tau {
                    out.push(Planned {
                        tau: o,
                        seg: k,
                        coarse: false,
                        knot: None,
                    });
                    origins.pop();
                } else {
                    break;
                }
            }
            if let Some(&o) = origins.last() {
                if o == tau {
                    origins.pop();
                }
            }
            let knot = if i == 0 {
                Some(k)
            } else if i == per {
                Some(k + 1)
            } else {
                None
            };
            // the right end of a segment is reported as a coarse point only at the last knot;
            // interior knots are reported from the segment on their right
            let coarse = i % opts.refine == 0 && (i < per || k == n - 1);
            out.push(Planned {
                tau,
                seg: k,
                coarse,
                knot,
            });
        }
    }
    out
}

struct Walker<'s, 'm, 'a> {
    solver: &'s mut Solver<'m, 'a>,
    progress: &'s dyn Progress,
    dual: &'s DualNorm,
    opts: &'s Options,
    /// Q* at the tube origins when solved before the walk (large walks); otherwise `None`
    /// and every node's Q* is kept in `node_q` until the walk has reached all the origins.
    origin_q: Option<Vec<Vec<f64>>>,
    node_q: Vec<Vec<f64>>,
    nodes: Vec<Node>,
    kinks: Vec<Kink>,
    lip: f64,
}

impl Walker<'_, '_, '_> {
    fn lipschitz_of(&self, v: &[f64]) -> f64 {
        self.dual.lipschitz(v).max(0.5 * oscillation(v))
    }

    /// Records a solved, differentiated point as a node.
    fn record(&mut self, sol: &Solution, d: &Derivatives, kind: NodeKind, coarse: Option<usize>) {
        self.lip = self.lip.max(self.lipschitz_of(&sol.v));
        let dev = match &self.origin_q {
            Some(origins) => origins.iter().map(|o| inf_dist(o, &sol.q)).collect(),
            None => {
                self.node_q.push(sol.q.clone());
                Vec::new()
            }
        };
        self.nodes.push(Node {
            tau: sol.locus.tau,
            seg: sol.locus.seg,
            c1: sol.locus.wt.c1,
            c2: sol.locus.wt.c2,
            gap: sol.gap,
            speed: d.speed,
            kappa: d.kappa,
            v1_inf: d.v1_inf,
            kind,
            coarse,
            dev,
        });
    }

    /// One bisection step's solve (a cancellation checkpoint).
    fn solve_at(&mut self, tau: f64, seg: usize, warm: &[usize]) -> Result<Solution> {
        checkpoint(self.progress)?;
        let l = self.solver.model().locus_on(tau, seg);
        self.solver.solve(&l, Some(warm))
    }

    /// Between two solutions on one segment: locate every switch of π* (in order), then every
    /// crossing of g = ξ between the resulting policy-constant pieces, and return the bracket
    /// ends in τ order (not `a` or `b` themselves).
    fn between(&mut self, a: &Solution, b: &Solution) -> Result<Vec<(Solution, NodeKind)>> {
        let mut out = Vec::new();
        if b.locus.tau <= a.locus.tau {
            return Ok(out);
        }
        let seg = a.locus.seg;
        // chain of (left, right) bracket pairs
        let mut chain: Vec<Solution> = vec![a.clone()];
        let mut lo = a.clone();
        let mut guard = 64 + 4 * a.pi.len();
        while lo.pi != b.pi && guard > 0 {
            guard -= 1;
            let mut l = lo.clone();
            let mut h = b.clone();
            while h.locus.tau - l.locus.tau > BISECT_TOL {
                let mid = 0.5 * (l.locus.tau + h.locus.tau);
                let s = self.solve_at(mid, seg, &l.pi)?;
                if s.pi == lo.pi {
                    l = s;
                } else {
                    h = s;
                }
            }
            let changes: Vec<[usize; 3]> = (0..l.pi.len())
                .filter(|&s| l.pi[s] != h.pi[s])
                .map(|s| [s, l.pi[s], h.pi[s]])
                .collect();
            self.kinks.push(Kink {
                tau: 0.5 * (l.locus.tau + h.locus.tau),
                changes,
                phi: 0.0,
                window: 0.0,
            });
            chain.push(l);
            chain.push(h.clone());
            lo = h;
            if lo.locus.tau >= b.locus.tau {
                break;
            }
        }
        chain.push(b.clone());
        // nodes in order; crossings of ξ between consecutive chain elements
        let xi = self.opts.xi;
        let last = chain.len() - 1;
        for i in 0..last {
            let (x, y) = (&chain[i], &chain[i + 1]);
            if i > 0 {
                out.push((x.clone(), NodeKind::Kink));
            }
            let (rx, ry) = (x.gap >= xi, y.gap >= xi);
            if rx != ry && y.locus.tau > x.locus.tau {
                let mut l = x.clone();
                let mut h = y.clone();
                while h.locus.tau - l.locus.tau > BISECT_TOL {
                    let mid = 0.5 * (l.locus.tau + h.locus.tau);
                    let s = self.solve_at(mid, seg, &l.pi)?;
                    if (s.gap >= xi) == rx {
                        l = s;
                    } else {
                        h = s;
                    }
                }
                out.push((l, NodeKind::Crossing));
                out.push((h, NodeKind::Crossing));
            }
        }
        Ok(out)
    }
}

/// Solves the whole path and returns the nodes, kinks and segment data.
pub fn walk(
    solver: &mut Solver,
    dual: &DualNorm,
    opts: &Options,
    progress: &dyn Progress,
    progress_span: (f64, f64),
) -> Result<Walk> {
    walk_within(solver, dual, opts, progress, progress_span, NODE_Q_BUDGET)
}

/// [`walk`] keeping at most `budget` bytes of node Q*.
fn walk_within(
    solver: &mut Solver,
    dual: &DualNorm,
    opts: &Options,
    progress: &dyn Progress,
    progress_span: (f64, f64),
    budget: usize,
) -> Result<Walk> {
    let model = solver.model();
    let clock = Instant::now();
    let planned = plan(model, opts);
    // Every origin is a node (`plan`), so its Q* can come from the walk, at the price of keeping
    // every node's Q* until the end; past NODE_Q_BUDGET the origins are solved first instead.
    let (mut origin_q, mut origin_gap) = (None, Vec::new());
    let kept = planned.len() * model.n_states * model.n_actions * std::mem::size_of::<f64>();
    if kept > budget {
        let loci: Vec<Locus> = opts.tube_origins.iter().map(|&t| model.locus(t)).collect();
        let sols = solve_points(solver, &loci)?;
        origin_gap = sols.iter().map(|s| s.gap).collect();
        origin_q = Some(sols.into_iter().map(|s| s.q).collect());
    }
    let mut w = Walker {
        solver,
        progress,
        dual,
        opts,
        origin_q,
        node_q: Vec::new(),
        nodes: Vec::with_capacity(planned.len()),
        kinks: Vec::new(),
        lip: 0.0,
    };
    let mut knot_q = vec![Vec::new(); model.taus.len()];
    let mut coarse_q = Vec::new();
    let mut n_coarse = 0;
    let mut warm: Option<Vec<usize>> = None;
    let total = planned.len().max(1);
    // one segment at a time, its planned points solved and differentiated in batches of at most
    // `budget::BATCH_BYTES` (one batch per segment on every ordinary path); each batch is a
    // cancellation checkpoint, and the solver checks inside its own loops too
    for segment in planned.chunk_by(|a, b| a.seg == b.seg) {
        let per_batch = batch_points(model.n_states, model.n_actions, segment.len());
        // the segment's last planned point so far: events are located between it and the next
        let mut previous: Option<Solution> = None;
        for batch in segment.chunks(per_batch) {
            checkpoint(progress)?;
            let loci: Vec<Locus> = batch.iter().map(|p| model.locus_on(p.tau, p.seg)).collect();
            let sols = w.solver.solve_many(&loci, warm.as_deref())?;
            // the planned points in order, each preceded by the event brackets since the last one
            let mut entries: Vec<(Solution, NodeKind, Option<usize>)> = Vec::new();
            let mut last_planned: Option<usize> = None;
            for (p, sol) in batch.iter().zip(sols) {
                let before = match last_planned {
                    Some(a) => Some(&entries[a].0),
                    None => previous.as_ref(),
                };
                if let Some(a) = before {
                    let events = w.between(a, &sol)?;
                    entries.extend(events.into_iter().map(|(s, k)| (s, k, None)));
                }
                let coarse = if p.coarse {
                    n_coarse += 1;
                    if opts.include_q {
                        coarse_q.push(sol.q.clone());
                    }
                    Some(n_coarse - 1)
                } else {
                    None
                };
                if let Some(k) = p.knot {
                    if knot_q[k].is_empty() {
                        knot_q[k] = sol.q.clone();
                    }
                }
                entries.push((sol, NodeKind::Grid, coarse));
                last_planned = Some(entries.len() - 1);
            }
            previous = last_planned.map(|a| entries[a].0.clone());
            let refs: Vec<&Solution> = entries.iter().map(|e| &e.0).collect();
            let derivs = w.solver.derivatives_many(&refs)?;
            for ((sol, kind, coarse), d) in entries.iter().zip(&derivs) {
                w.record(sol, d, *kind, *coarse);
            }
            let f = w.nodes.len().min(total) as f64 / total as f64;
            progress.report(progress_span.0 + f * (progress_span.1 - progress_span.0));
        }
        // every batch of the next segment starts from the policy at this one's end
        warm = previous.map(|s| s.pi);
    }
    if w.origin_q.is_none() {
        // the origins' Q* anchors the deviations of all nodes
        let mut origin_q: Vec<&[f64]> = Vec::with_capacity(opts.tube_origins.len());
        for &t in &opts.tube_origins {
            let i = w
                .nodes
                .iter()
                .position(|n| n.tau == t)
                .expect("every tube origin is planned as a node");
            origin_gap.push(w.nodes[i].gap);
            origin_q.push(&w.node_q[i]);
        }
        for (node, q) in w.nodes.iter_mut().zip(&w.node_q) {
            node.dev = origin_q.iter().map(|o| inf_dist(o, q)).collect();
        }
    }
    Ok(Walk {
        lipschitz_estimate: w.lip,
        nodes: w.nodes,
        kinks: w.kinks,
        knot_q,
        coarse_q,
        origin_gap,
        nodes_ms: ms_since(clock),
    })
}

/// Milliseconds since `clock`.
pub fn ms_since(clock: Instant) -> f64 {
    clock.elapsed().as_secs_f64() * 1e3
}

/// Solves points in the order given, batching runs of consecutive points on one segment; each
/// run is warm-started from the policy of the point before it.
fn solve_points(solver: &mut Solver, loci: &[Locus]) -> Result<Vec<Solution>> {
    let mut out: Vec<Solution> = Vec::with_capacity(loci.len());
    for run in loci.chunk_by(|a, b| a.seg == b.seg) {
        let warm = out.last().map(|s| s.pi.clone());
        out.extend(solver.solve_many(run, warm.as_deref())?);
    }
    Ok(out)
}

/// Φ (Def. 4.3): for each kink, ∫ 1/max(g,δ) over [τ_i − ε_i, τ_i + ε_i] by the trapezoid rule on
/// `n_sub` (≥ 64, even) re-solved sub-intervals with τ_i a node; ε_i = kink_window shrunk so the
/// windows are disjoint (half the distance to the neighbouring kinks) and inside the path.
pub fn kink_penalties(
    solver: &mut Solver,
    kinks: &mut [Kink],
    opts: &Options,
    n_sub: usize,
    progress: &dyn Progress,
) -> Result<()> {
    let model = solver.model();
    let n_sub = n_sub.max(64) + n_sub % 2;
    let (lo, hi) = (model.tau_min(), model.tau_max());
    let taus: Vec<f64> = kinks.iter().map(|k| k.tau).collect();
    for i in 0..kinks.len() {
        let t = taus[i];
        let mut eps = opts.kink_window.min(t - lo).min(hi - t);
        if i > 0 {
            eps = eps.min(0.5 * (t - taus[i - 1]));
        }
        if i + 1 < taus.len() {
            eps = eps.min(0.5 * (taus[i + 1] - t));
        }
        kinks[i].window = eps;
        if eps <= 0.0 {
            kinks[i].phi = 0.0;
            continue;
        }
        checkpoint(progress)?;
        let h = 2.0 * eps / n_sub as f64;
        let loci: Vec<Locus> = (0..=n_sub)
            .map(|j| {
                let tau = if j == n_sub / 2 {
                    t
                } else {
                    t - eps + h * j as f64
                };
                model.locus(tau)
            })
            .collect();
        let sols = solve_points(solver, &loci)?;
        let mut sum = 0.0;
        for (j, s) in sols.iter().enumerate() {
            let f = 1.0 / s.gap.max(opts.delta);
            let wgt = if j == 0 || j == n_sub { 0.5 } else { 1.0 };
            sum += wgt * f * h;
        }
        kinks[i].phi = sum;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certify::{options, ring_example, NoProgress, RingRegime};

    #[test]
    fn origins_solved_first_or_taken_from_the_walk_give_the_same_deviations() {
        let input = ring_example(RingRegime::Kink, 12, 11).unwrap();
        let model = Model::new(&input).unwrap();
        let opts = options::resolve(&input, &model).unwrap();
        let dual = DualNorm::new(&input.metric, model.n_states).unwrap();
        let run = |budget| {
            let mut solver = Solver::new(&model);
            walk_within(&mut solver, &dual, &opts, &NoProgress, (0.0, 1.0), budget).unwrap()
        };
        let (kept, first) = (run(usize::MAX), run(0));
        assert_eq!(kept.nodes.len(), first.nodes.len());
        assert!(!kept.origin_gap.is_empty());
        for (a, b) in kept.origin_gap.iter().zip(&first.origin_gap) {
            assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "gap {a} vs {b}");
        }
        for (a, b) in kept.nodes.iter().zip(&first.nodes) {
            assert_eq!(a.tau, b.tau);
            assert_eq!(a.dev.len(), opts.tube_origins.len());
            for (x, y) in a.dev.iter().zip(&b.dev) {
                assert!(
                    (x - y).abs() <= 1e-11 * (1.0 + y.abs()),
                    "τ={}: {x} vs {y}",
                    a.tau
                );
            }
        }
    }
}
