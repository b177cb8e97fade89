//! Assembles the certificate (SPEC §2.3 output) from the walk: points, PL/Curv/Φ per segment and
//! prefix, the three drift bounds against the true drift, regular intervals, tubes, gap-safe
//! regions, the multi-parameter ellipsoid and the metadata.
//!
//! Conventions (documented in docs/certify-engine.md):
//! - an interval [τ_a, τ_b] counts the Curv point masses of knots strictly inside it and the Φ of
//!   kinks in the closed interval;
//! - points report one-sided (right) derivatives at interior knots, left at the last knot;
//! - a bound below the solved true drift is pushed to `findings`, never adjusted.

#![allow(non_snake_case)]
// index loops over (s, a) mirror the formulas
#![allow(clippy::needless_range_loop)]

use std::time::Instant;

use sha2::{Digest, Sha256};

use super::budget::{self, Estimate, Limits};
use super::dual_norm::DualNorm;
use super::ellipsoid::ellipsoid_and_cone;
use super::error::Result;
use super::geometry::{
    kink_penalties, ms_since, segment_data, walk, Kink, KnotJump, Node, NodeKind, SegmentData,
    BISECT_TOL,
};
use super::input::{Interpolation, PathInput, PathSpec, TransitionsInput};
use super::options;
use super::output::{
    Certificate, GapSafeReport, IntervalReport, KinkReport, Meta, Phases, PointReport, SolverMeta,
    Summary, Tolerances, TubeReport,
};
use super::path::{Model, ROW_SUM_TOL};
use super::solver::{Solver, SOLVE_TOL, TIE_TOL};
use super::tubes::{coverage, cumulative_upper, reach, true_extent, verified_safe, Order};
use super::{checkpoint, Progress, ENGINE_VERSION};

/// Sub-intervals of each Φ window (SPEC: ≥ 64 solves per window).
pub const PHI_SUBINTERVALS: usize = 64;

/// Version tag that opens the canonical encoding hashed by [`input_digest`].
pub const DIGEST_ENCODING: &str = "htsched-input/2";

/// SHA-256 of the canonical input, hex. Two documents that parse to the same input (whatever
/// their whitespace, key order or spelling of numbers) have the same digest. The encoding:
/// `htsched-input/2` and a newline; the compact JSON of `{gamma, n_states, n_actions, metric,
/// options, path: {kind, interpolation, taus}}` (keys in that order) and a newline; then for each
/// knot its rewards row-major as f64 little-endian, and its transitions: `D` and every row
/// row-major as f64 LE, or `S` and for each (s, a) the entry count as u64 LE followed by its
/// (next state u64 LE, probability f64 LE) pairs. Hashing the numbers' bits instead of their
/// decimal text is 5× faster on a dense S = 1000 path (0.3 s against 1.5 s) and cannot depend on
/// float formatting; `tests/certify_closed_form.rs` rebuilds the bytes by hand.
pub fn input_digest(input: &PathInput) -> String {
    /// Feeds the hasher in 64 KiB blocks: one `update` per f64 would dominate.
    struct Blocks {
        hash: Sha256,
        buf: Vec<u8>,
    }
    impl Blocks {
        fn bytes(&mut self, b: &[u8]) {
            self.buf.extend_from_slice(b);
            if self.buf.len() >= 1 << 16 {
                self.hash.update(&self.buf);
                self.buf.clear();
            }
        }
        fn floats(&mut self, xs: &[f64]) {
            for x in xs {
                self.bytes(&x.to_le_bytes());
            }
        }
    }
    let (kind, interpolation, knots) = match &input.path {
        PathSpec::Knots {
            knots,
            interpolation,
        } => ("knots", *interpolation, knots),
        PathSpec::Samples { knots } => ("samples", Interpolation::Linear, knots),
    };
    let taus: Vec<f64> = knots.iter().map(|k| k.tau).collect();
    let head = format!(
        "{DIGEST_ENCODING}\n{{\"gamma\":{},\"n_states\":{},\"n_actions\":{},\"metric\":{},\"options\":{},\"path\":{{\"kind\":\"{kind}\",\"interpolation\":{},\"taus\":{}}}}}\n",
        json(&input.gamma),
        input.n_states,
        input.n_actions,
        json(&input.metric),
        json(&input.options),
        json(&interpolation),
        json(&taus),
    );
    let mut b = Blocks {
        hash: Sha256::new(),
        buf: Vec::with_capacity(1 << 17),
    };
    b.bytes(head.as_bytes());
    for k in knots {
        for row in &k.rewards {
            b.floats(row);
        }
        match &k.transitions {
            TransitionsInput::Dense(p) => {
                b.bytes(b"D");
                for row in p.iter().flatten() {
                    b.floats(row);
                }
            }
            TransitionsInput::Sparse(p) => {
                b.bytes(b"S");
                for row in p.iter().flatten() {
                    b.bytes(&(row.len() as u64).to_le_bytes());
                    for &(j, x) in row {
                        b.bytes(&(j as u64).to_le_bytes());
                        b.bytes(&x.to_le_bytes());
                    }
                }
            }
        }
    }
    let Blocks { mut hash, buf } = b;
    hash.update(&buf);
    hash.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn json<T: serde::Serialize + ?Sized>(x: &T) -> String {
    serde_json::to_string(x).expect("a parsed input serialises")
}

/// Validation, and the estimate of the job's size.
pub fn validate(input: &PathInput) -> Result<Estimate> {
    let model = Model::new(input)?;
    let opts = options::resolve(input, &model)?;
    DualNorm::new(&input.metric, model.n_states)?;
    Ok(budget::estimate(input, &model, &opts))
}

fn below(bound: f64, truth: f64) -> bool {
    bound < truth * (1.0 - 1e-9) - 1e-12
}

/// The whole certificate, held to `limits` (checked on the estimate first, then on the solves
/// as they are made).
pub fn run(input: &PathInput, progress: &dyn Progress, limits: &Limits) -> Result<Certificate> {
    let start = Instant::now();
    let model = Model::new(input)?;
    let opts = options::resolve(input, &model)?;
    let dual = DualNorm::new(&input.metric, model.n_states)?;
    limits.check(&budget::estimate(input, &model, &opts))?;
    let validate_ms = ms_since(start);
    progress.report(0.01);
    let validated = Validated {
        input,
        model: &model,
        opts: &opts,
        dual: &dual,
        limits,
        start,
        validate_ms,
    };
    // The knot-difference norms and the digest share nothing with the solves: when the job may
    // use more than one core (faer's parallelism), they run beside them.
    if faer::get_global_parallelism().degree() > 1 {
        std::thread::scope(|scope| {
            let side = scope.spawn(|| side_work(input, &model, &dual));
            validated.run(progress, || {
                side.join().expect("the side work does not panic")
            })
        })
    } else {
        validated.run(progress, || side_work(input, &model, &dual))
    }
}

/// What a certificate needs that does not depend on any solve.
struct SideWork {
    segments: Vec<SegmentData>,
    jumps: Vec<KnotJump>,
    segment_norms_ms: f64,
    input_sha256: String,
    digest_ms: f64,
}

fn side_work(input: &PathInput, model: &Model, dual: &DualNorm) -> SideWork {
    let clock = Instant::now();
    let (segments, jumps) = segment_data(model, dual);
    let segment_norms_ms = ms_since(clock);
    let clock = Instant::now();
    let input_sha256 = input_digest(input);
    SideWork {
        segments,
        jumps,
        segment_norms_ms,
        input_sha256,
        digest_ms: ms_since(clock),
    }
}

/// A validated input on its way to a certificate.
struct Validated<'j, 'a> {
    input: &'j PathInput,
    model: &'j Model<'a>,
    opts: &'j options::Options,
    dual: &'j DualNorm,
    limits: &'j Limits,
    start: Instant,
    validate_ms: f64,
}

impl Validated<'_, '_> {
    /// The walk, Φ, then everything assembled; `side` delivers the [`SideWork`] once the
    /// solves are done.
    fn run(&self, progress: &dyn Progress, side: impl FnOnce() -> SideWork) -> Result<Certificate> {
        let Validated {
            input,
            model,
            opts,
            dual,
            limits,
            start,
            validate_ms,
        } = *self;
        let (S, A, g) = (model.n_states, model.n_actions, model.gamma);
        let mut solver = Solver::new(model).with_guard(progress, limits.max_solves);
        let w = walk(&mut solver, dual, opts, progress, (0.02, 0.85))?;
        let mut kinks: Vec<Kink> = w.kinks;
        let clock = Instant::now();
        kink_penalties(&mut solver, &mut kinks, opts, PHI_SUBINTERVALS, progress)?;
        let phi_ms = ms_since(clock);
        let side = side();
        let clock = Instant::now();
        progress.report(0.92);
        let mut findings = Vec::new();

        let (Ls, lipschitz_source) = match opts.lipschitz_scale {
            Some(l) => (l, "option"),
            None => (w.lipschitz_estimate, "derived"),
        };
        let segs = &side.segments;
        let nodes: &[Node] = &w.nodes;
        let tau: Vec<f64> = nodes.iter().map(|n| n.tau).collect();
        let speed: Vec<f64> = nodes.iter().map(|n| n.speed).collect();
        let kappa: Vec<f64> = nodes.iter().map(|n| n.kappa).collect();
        let gap: Vec<f64> = nodes.iter().map(|n| n.gap).collect();
        let om = 1.0 - g;
        let res_bound = |n: &Node| {
            let sd = &segs[n.seg];
            n.c1.abs() * (sd.dr_inf + g * Ls * sd.dp_w1) / om
        };
        let lemma_bound = |n: &Node| {
            let sd = &segs[n.seg];
            n.c1.abs() * (sd.dr_inf / om + g * Ls * sd.dp_w1 / (om * om))
        };
        let kappa_bound = |n: &Node| {
            let sd = &segs[n.seg];
            (n.c2.abs() * (sd.dr_inf + g * Ls * sd.dp_w1)
                + 2.0 * g * n.c1.abs() * sd.dp_l1 * res_bound(n))
                / om
        };
        let lemma: Vec<f64> = nodes.iter().map(lemma_bound).collect();
        // cell j (between nodes j−1 and j) is a kink bracket when both ends are kink nodes
        let jump: Vec<bool> = (0..nodes.len())
            .map(|j| {
                j > 0 && nodes[j].kind == NodeKind::Kink && nodes[j - 1].kind == NodeKind::Kink
            })
            .collect();
        let cum_v = cumulative_upper(&tau, &speed, &kappa, &jump);

        // points
        let points: Vec<PointReport> = nodes
            .iter()
            .filter(|n| n.coarse.is_some())
            .map(|n| PointReport {
                tau: n.tau,
                gap: finite(n.gap),
                speed: n.speed,
                speed_bound_resolvent: res_bound(n),
                speed_bound_lemma: lemma_bound(n),
                curvature: n.kappa,
                regular: n.gap >= opts.xi,
                curvature_bound: kappa_bound(n),
            })
            .collect();

        // regular region
        let mut regular_intervals: Vec<[f64; 2]> = Vec::new();
        let mut open: Option<f64> = None;
        for (j, n) in nodes.iter().enumerate() {
            let reg = n.gap >= opts.xi;
            match (reg, open) {
                (true, None) => open = Some(n.tau),
                (false, Some(a)) => {
                    regular_intervals.push([a, tau[j - 1]]);
                    open = None;
                }
                _ => {}
            }
        }
        if let Some(a) = open {
            regular_intervals.push([a, model.tau_max()]);
        }
        let span = model.tau_max() - model.tau_min();
        let regular_len: f64 = regular_intervals.iter().map(|[a, b]| b - a).sum();
        let regular_fraction = regular_len / span;
        let mut irregular = Vec::new();
        let mut cursor = model.tau_min();
        for &[a, b] in &regular_intervals {
            if a > cursor {
                irregular.push([cursor, a]);
            }
            cursor = b;
        }
        if cursor < model.tau_max() {
            irregular.push([cursor, model.tau_max()]);
        }
        let irregular_without_switch: Vec<[f64; 2]> = irregular
            .into_iter()
            .filter(|[a, b]| !kinks.iter().any(|k| k.tau >= *a && k.tau <= *b))
            .collect();

        // intervals between knots
        let node_at = |t: f64| tau.partition_point(|&x| x < t).min(tau.len() - 1);
        let seg_pl: Vec<f64> = segs.iter().map(|s| s.dr_inf + Ls * s.dp_w1).collect();
        let seg_res: Vec<f64> = segs
            .iter()
            .map(|s| (s.dr_inf + g * Ls * s.dp_w1) / om)
            .collect();
        let seg_curv: Vec<f64> = segs
            .iter()
            .zip(&seg_pl)
            .map(|(s, pl)| match model.interpolation {
                Interpolation::Linear => 0.0,
                Interpolation::Smoothstep => 3.0 * pl / (s.t1 - s.t0),
            })
            .collect();
        let masses: Vec<f64> = side.jumps.iter().map(|j| j.dr_inf + Ls * j.dp_w1).collect();
        let interval = |a: usize, b: usize, findings: &mut Vec<String>| -> IntervalReport {
            let (t0, t1) = (model.taus[a], model.taus[b]);
            let pl: f64 = seg_pl[a..b].iter().sum();
            let mut curv: f64 = seg_curv[a..b].iter().sum();
            if model.interpolation == Interpolation::Linear {
                // masses[j] sits at knot j+1
                curv += (a + 1..b).map(|k| masses[k - 1]).sum::<f64>();
            }
            let phi: f64 = kinks
                .iter()
                .filter(|k| k.tau >= t0 && k.tau <= t1)
                .map(|k| k.phi)
                .sum();
            let theorem_bound = pl / (om * om) + curv / (om * om * om) + phi;
            let resolvent_bound: f64 = seg_res[a..b].iter().sum();
            let speed_integral = cum_v[node_at(t1)] - cum_v[node_at(t0)];
            let true_drift = inf(&w.knot_q[a], &w.knot_q[b]);
            for (name, bound) in [
                ("Theorem 4.4 bound", theorem_bound),
                ("resolvent bound", resolvent_bound),
                (
                    "∫v (trapezoid + Lipschitz remainder over the refined nodes)",
                    speed_integral,
                ),
            ] {
                if below(bound, true_drift) {
                    findings.push(format!(
                        "{name} on [{t0}, {t1}] is {bound:e}, below the true drift {true_drift:e}"
                    ));
                }
            }
            IntervalReport {
                tau0: t0,
                tau1: t1,
                pl,
                curv,
                phi,
                theorem_bound,
                resolvent_bound,
                speed_integral,
                true_drift,
            }
        };
        let K = model.taus.len();
        let segments: Vec<IntervalReport> = (0..K - 1)
            .map(|k| interval(k, k + 1, &mut findings))
            .collect();
        let prefixes: Vec<IntervalReport> = (1..K).map(|k| interval(0, k, &mut findings)).collect();
        let whole = prefixes.last().expect("≥ 2 knots").clone();

        // tubes and gap-safe regions
        let mut tubes = Vec::new();
        let mut gap_safe = Vec::new();
        for (oi, &t_o) in opts.tube_origins.iter().enumerate() {
            checkpoint(progress)?;
            let o_lo = tau.partition_point(|&x| x < t_o).min(tau.len() - 1);
            let o_hi = tau
                .partition_point(|&x| x <= t_o)
                .saturating_sub(1)
                .max(o_lo);
            let dev: Vec<f64> = nodes.iter().map(|n| n.dev[oi]).collect();
            let comp = regular_intervals
                .iter()
                .find(|[a, b]| t_o >= *a && t_o <= *b)
                .copied();
            let g0 = w.origin_gap[oi];
            for &eps in &opts.tube_epsilons {
                let (t_lo, t_hi) = true_extent(&tau, &dev, o_lo, eps);
                for order in [Order::First, Order::FirstBound, Order::Second] {
                    let (lower, upper, regular_origin) = match comp {
                        Some([ca, cb]) => {
                            let (f, k) = match order {
                                Order::First => (&speed, None),
                                Order::FirstBound => (&lemma, None),
                                Order::Second => (&speed, Some(kappa.as_slice())),
                            };
                            let up = reach(&tau, f, k, o_hi, 1, eps, cb);
                            let lo = reach(&tau, f, k, o_lo, -1, eps, ca);
                            (lo, up, true)
                        }
                        None => (t_o, t_o, false),
                    };
                    let cov = coverage(&tau, &dev, lower, upper, eps);
                    if cov < 1.0 {
                        findings.push(format!(
                        "tube ({}) at τ0={t_o}, ε={eps}: only {:.4} of its points have deviation ≤ ε",
                        order.as_str(),
                        cov
                    ));
                    }
                    let denom = t_hi - t_lo;
                    let efficiency = if denom > 0.0 {
                        (upper - lower) / denom
                    } else {
                        0.0
                    };
                    tubes.push(TubeReport {
                        origin: t_o,
                        epsilon: eps,
                        order: order.as_str().to_string(),
                        lower,
                        upper,
                        coverage: cov,
                        efficiency,
                        regular_origin,
                    });
                }
                let verified = verified_safe(&tau, &dev, &gap, o_lo, eps, opts.xi).map(|[a, _]| {
                    let [_, b] =
                        verified_safe(&tau, &dev, &gap, o_hi, eps, opts.xi).expect("same point");
                    [a, b]
                });
                let certified = if g0 > opts.xi {
                    let e_star = eps.min(0.5 * (g0 - opts.xi));
                    let mut lo = reach(&tau, &speed, None, o_lo, -1, e_star, model.tau_min());
                    let mut up = reach(&tau, &speed, None, o_hi, 1, e_star, model.tau_max());
                    let [ca, cb] = comp.unwrap_or([t_o, t_o]);
                    if lo < ca - BISECT_TOL || up > cb + BISECT_TOL {
                        findings.push(format!(
                        "certified gap-safe set at τ0={t_o}, ε={eps} ([{lo}, {up}]) leaves the regular component [{ca}, {cb}]; clipped"
                    ));
                        lo = lo.max(ca);
                        up = up.min(cb);
                    }
                    Some([lo, up])
                } else {
                    None
                };
                gap_safe.push(GapSafeReport {
                    origin: t_o,
                    epsilon: eps,
                    certified,
                    verified,
                });
            }
        }

        // multi-parameter embedding
        let (ellipsoid, cone) = match &input.options.directions {
            Some(dirs) => {
                let (e, c) = ellipsoid_and_cone(
                    &mut solver,
                    dirs,
                    opts.tube_epsilons[0],
                    opts.xi,
                    opts.cone_tolerance,
                )?;
                (Some(e), Some(c))
            }
            None => (None, None),
        };

        let q = if opts.include_q {
            Some(
                w.coarse_q
                    .iter()
                    .map(|q| (0..S).map(|s| q[s * A..(s + 1) * A].to_vec()).collect())
                    .collect(),
            )
        } else {
            None
        };
        let kink_reports: Vec<KinkReport> = kinks
            .iter()
            .map(|k| KinkReport {
                tau: k.tau,
                states: k.changes.iter().map(|c| c[0]).collect(),
                from_action: k.changes.first().map_or(0, |c| c[1]),
                to_action: k.changes.first().map_or(0, |c| c[2]),
                phi: k.phi,
                changes: k.changes.clone(),
                window: k.window,
            })
            .collect();
        let st = &solver.stats;
        let assemble_ms = ms_since(clock);
        let (input_sha256, digest_ms) = (side.input_sha256, side.digest_ms);
        let meta = Meta {
            input_sha256,
            engine_version: ENGINE_VERSION.to_string(),
            wall_ms: start.elapsed().as_secs_f64() * 1e3,
            max_bellman_residual: st.max_residual,
            w1: dual.method().as_str().to_string(),
            lipschitz_scale: Ls,
            gamma: g,
            n_states: S,
            n_actions: A,
            lipschitz_source: lipschitz_source.to_string(),
            interpolation: match model.interpolation {
                Interpolation::Linear => "linear".into(),
                Interpolation::Smoothstep => "smoothstep".into(),
            },
            grid: opts.grid,
            refine: opts.refine,
            refine_source: opts.refine_source.clone(),
            xi: Some(opts.xi),
            delta: Some(opts.delta),
            tolerances: Tolerances {
                linear_solve: SOLVE_TOL,
                tie: TIE_TOL,
                bisection: BISECT_TOL,
                row_sum: ROW_SUM_TOL,
            },
            solver: SolverMeta {
                solves: st.solves,
                policy_iterations: st.pi_iterations,
                linear_solves: st.linear_solves,
                factorizations: st.factorizations,
                sweeps: st.sweeps,
                max_linear_residual: st.max_linear_residual,
                loose_solves: st.loose_solves,
                predicted_solves: st.predicted,
                series_terms: st.series_terms,
                nodes: nodes.len(),
                method: if model.sparse {
                    "series guesses in w, sparse LU (faer, SymbolicLu reused) as preconditioner, certified residuals"
                    .into()
                } else {
                    "series guesses in w, dense LU (faer partial_piv_lu) as preconditioner, certified residuals"
                    .into()
                },
            },
            phases_ms: Phases {
                validate: validate_ms,
                segment_norms: side.segment_norms_ms,
                nodes: w.nodes_ms,
                phi: phi_ms,
                assemble: assemble_ms,
                digest: digest_ms,
            },
        };
        let summary = Summary {
            pl: whole.pl,
            curv: whole.curv,
            phi: kinks.iter().map(|k| k.phi).sum(),
            theorem_bound: whole.theorem_bound,
            resolvent_bound: whole.resolvent_bound,
            speed_integral: whole.speed_integral,
            true_drift: whole.true_drift,
            n_kinks: kinks.len(),
            regular_fraction,
        };
        progress.report(1.0);
        Ok(Certificate {
            meta,
            summary,
            points,
            kinks: kink_reports,
            regular_intervals,
            segments,
            prefixes,
            tubes,
            gap_safe,
            ellipsoid,
            cone,
            q,
            irregular_without_switch,
            findings,
        })
    }
}

fn inf(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
}

/// JSON has no ∞ (a single action has no gap): report the largest finite number instead.
fn finite(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        f64::MAX
    }
}
