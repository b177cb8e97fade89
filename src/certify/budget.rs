//! What a certificate will cost, known before it runs, and the limits a server holds it to.
//!
//! [`estimate`] reads a validated input and its resolved options and predicts, without solving
//! anything, the walk's evaluation points, the MDP solves they need, the work (solves × S × A),
//! the peak memory of the job in bytes and a time figure. [`Limits::check`] refuses an estimate
//! over a limit with [`CertifyError::OverLimit`], naming the input option that drives the figure
//! (`options.grid`, `options.refine`, `options.tube_origins`, …) and the limit it broke.
//!
//! The estimate cannot know how many kinks a path has (each one costs ~30 bisection solves and
//! 65 Φ solves), so the solver also counts its solves as it goes and stops the job with the same
//! error once it passes `max_solves` ([`Limits::max_solves`] is enforced twice: on the plan at
//! submission and on the actual solves while running). Every node of the walk is one solve, so
//! bounding solves also bounds the nodes the job keeps in memory.
//!
//! What the byte figure counts (each term is a sum of allocation sizes, measured against peak
//! RSS in docs/certificates.md): the parsed input, the solver's dense kernels, policy kernels and
//! factorisations (sparse factorisations are counted at the kernels' size: their fill-in depends
//! on the pattern and is not predicted), the walk's nodes and their deviations from each tube
//! origin, the nodes' Q* while it is kept (at most `NODE_Q_BUDGET`), the working set of one
//! batch of solves (at most [`BATCH_BYTES`]), and the certificate with its JSON text.

#![allow(non_snake_case)]

use super::error::{CertifyError, Result};
use super::geometry::{Node, NODE_Q_BUDGET};
use super::input::{PathInput, PathSpec, TransitionsInput};
use super::options::Options;
use super::path::Model;

/// Most bytes one batch of solves on a segment may hold (its columns of Q, V, Q', Q'' and the
/// solver's multi-column products): a segment with more points is solved in several batches.
pub const BATCH_BYTES: usize = 64 << 20;
/// Fewest points of a batch, whatever their size (so a huge S still batches its BLAS-3 work).
pub const MIN_BATCH_POINTS: usize = 8;
/// The engine's default `grid` (SPEC §2.1).
pub const DEFAULT_GRID: usize = 8;

/// Bytes one point of a batch holds while it is solved and differentiated: its Solution (Q, V,
/// π, ΔPV), its Derivatives (Q', Q''), and its columns of the solver's right-hand sides, values
/// and kernel products (about six S·A-sized columns).
pub fn batch_bytes_per_point(n_states: usize, n_actions: usize) -> usize {
    let sa = n_states * n_actions;
    8 * (10 * sa + 6 * n_states) + 256
}

/// Points per batch on a segment of `per_segment` points, so that one batch holds at most
/// [`BATCH_BYTES`] (and at least [`MIN_BATCH_POINTS`] points).
pub fn batch_points(n_states: usize, n_actions: usize, per_segment: usize) -> usize {
    let cap = (BATCH_BYTES / batch_bytes_per_point(n_states, n_actions)).max(MIN_BATCH_POINTS);
    cap.min(per_segment.max(1))
}

/// The predicted size of one certificate job.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// Evaluation points the walk plans: per segment grid·refine + 1, plus tube origins inside.
    pub points: u64,
    /// MDP solves the plan needs (the points, plus the origins when they are solved first);
    /// kinks add more while the job runs.
    pub solves: u64,
    /// solves × S × A: the size of all the Q* the job computes.
    pub work: u64,
    /// Predicted peak memory of the job.
    pub bytes: u64,
    /// Predicted compute in units of ≈ 0.1 ns of one core (dense kernels; sparse ones are
    /// cheaper): P·S²·A + 80 000·P + 730·K·S²·A with P = (K − 1)·grid·refine.
    pub cost: f64,
    /// The input option that drives `points` (and `solves`, `work`): `options.grid`,
    /// `options.refine` or `path.knots`.
    pub points_field: &'static str,
    /// The input option behind the largest term of `bytes`.
    pub bytes_field: &'static str,
}

/// Limits a server holds certificate jobs to (the `[certify]` section of its config).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Solves per job, planned at submission and counted while it runs (`certify.max_solves`).
    pub max_solves: u64,
    /// Planned solves × S × A (`certify.max_work`).
    pub max_work: u64,
    /// Predicted peak memory of a job (`certify.max_job_bytes`).
    pub max_bytes: u64,
}

impl Limits {
    /// No limit at all (the command line, tests).
    pub const UNLIMITED: Limits = Limits {
        max_solves: u64::MAX,
        max_work: u64::MAX,
        max_bytes: u64::MAX,
    };

    /// `Err(OverLimit)` naming the first limit `estimate` exceeds and the option to lower.
    pub fn check(&self, estimate: &Estimate) -> Result<()> {
        let lower = |field: &str| match field {
            "options.grid" | "options.refine" => {
                "lower options.grid or options.refine (or use fewer knots)"
            }
            "path.knots" => "use fewer knots or lower options.grid / options.refine",
            "options.tube_origins" => "give fewer options.tube_origins",
            "options.include_q" => "leave options.include_q off",
            _ => "use a smaller path, or run `htsched certify` locally",
        };
        if estimate.solves > self.max_solves {
            return Err(over(
                estimate.points_field,
                "certify.max_solves",
                format!(
                    "the certificate would need {} MDP solves ({} evaluation points), above this \
                     server's certify.max_solves = {}; {}",
                    estimate.solves,
                    estimate.points,
                    self.max_solves,
                    lower(estimate.points_field)
                ),
            ));
        }
        if estimate.work > self.max_work {
            return Err(over(
                estimate.points_field,
                "certify.max_work",
                format!(
                    "the certificate would compute {} Q* entries (solves × S × A), above this \
                     server's certify.max_work = {}; {}",
                    estimate.work,
                    self.max_work,
                    lower(estimate.points_field)
                ),
            ));
        }
        if estimate.bytes > self.max_bytes {
            return Err(over(
                estimate.bytes_field,
                "certify.max_job_bytes",
                format!(
                    "the certificate would need about {} MiB of memory, above this server's \
                     certify.max_job_bytes = {} MiB; {}",
                    estimate.bytes.div_ceil(1 << 20),
                    self.max_bytes >> 20,
                    lower(estimate.bytes_field)
                ),
            ));
        }
        Ok(())
    }

    /// `Err(OverLimit)` once a running job has made more than `max_solves` solves.
    pub fn check_solves(&self, solves: u64) -> Result<()> {
        if solves > self.max_solves {
            Err(over(
                "path",
                "certify.max_solves",
                format!(
                    "the certificate needed more than this server's certify.max_solves = {} MDP \
                     solves (kinks and ξ-crossings are located by bisection and each kink's Φ \
                     takes 65 solves); lower options.grid or options.refine, or use a shorter path",
                    self.max_solves
                ),
            ))
        } else {
            Ok(())
        }
    }
}

fn over(field: &str, limit: &'static str, message: String) -> CertifyError {
    CertifyError::OverLimit {
        field: field.to_owned(),
        limit,
        message,
    }
}

/// The estimate of a validated input (see the module header for what it counts).
pub fn estimate(input: &PathInput, model: &Model, opts: &Options) -> Estimate {
    let (S, A) = (model.n_states as u64, model.n_actions as u64);
    let K = model.taus.len() as u64;
    let segments = K.saturating_sub(1);
    let (grid, refine) = (opts.grid as u64, opts.refine as u64);
    let per_segment = grid.saturating_mul(refine);
    let origins = opts.tube_origins.len() as u64;
    let interior_origins = opts
        .tube_origins
        .iter()
        .filter(|t| !model.taus.contains(t))
        .count() as u64;
    let points = segments
        .saturating_mul(per_segment.saturating_add(1))
        .saturating_add(interior_origins);
    let sa = S.saturating_mul(A);
    let q_bytes = sa.saturating_mul(8);
    // Q* of every node is kept while it fits NODE_Q_BUDGET; past it the origins are solved
    // first (the walk's rule) and only their Q* is kept.
    let keeps_node_q = points.saturating_mul(q_bytes) <= NODE_Q_BUDGET as u64;
    let solves = if keeps_node_q {
        points
    } else {
        points.saturating_add(origins)
    };
    let work = solves.saturating_mul(sa);
    let points_field = if segments > 1 && grid <= DEFAULT_GRID as u64 && refine <= 16 {
        "path.knots"
    } else if grid as f64 / DEFAULT_GRID as f64 >= refine as f64 / 16.0 {
        "options.grid"
    } else {
        "options.refine"
    };

    // memory, term by term, each with the option that drives it
    let knots = match &input.path {
        PathSpec::Knots { knots, .. } | PathSpec::Samples { knots } => knots.as_slice(),
    };
    let vec_overhead = 40u64; // a Vec's header plus the allocator's
    let mut input_bytes = 0u64;
    let mut max_row_nnz = 0u64;
    for knot in knots {
        input_bytes = input_bytes.saturating_add(S.saturating_mul(A * 8 + vec_overhead));
        input_bytes = input_bytes.saturating_add(match &knot.transitions {
            TransitionsInput::Dense(_) => {
                max_row_nnz = S;
                sa.saturating_mul(S * 8 + vec_overhead)
            }
            TransitionsInput::Sparse(p) => {
                let nnz: u64 = p.iter().flatten().map(|row| row.len() as u64).sum();
                max_row_nnz = max_row_nnz.max(nnz.div_ceil(sa.max(1)));
                nnz.saturating_mul(16)
                    .saturating_add(sa.saturating_mul(vec_overhead))
            }
        });
    }
    if let Some(dirs) = &input.options.directions {
        let per = sa.saturating_mul(S * 8 + vec_overhead);
        input_bytes = input_bytes.saturating_add(per.saturating_mul(dirs.len() as u64));
    }
    // the model's flattened rewards
    input_bytes = input_bytes.saturating_add(K.saturating_mul(q_bytes));
    // two knot kernels of the current segment, 4 cached policies (two kernels each) and 4
    // cached factorisations
    let solver_bytes = if model.sparse {
        let kernel = sa.saturating_mul(max_row_nnz).saturating_mul(16);
        let policy = S.saturating_mul(max_row_nnz).saturating_mul(16);
        2 * kernel + 8 * policy + 4 * policy
    } else {
        let s2 = S.saturating_mul(S).saturating_mul(8);
        2u64.saturating_mul(s2).saturating_mul(A) + 12u64.saturating_mul(s2)
    };
    // a node, its share of the plan, the per-node arrays the assembly builds (τ, v, κ, g, the
    // lemma bound, ∫v, one origin's deviations), and 128 B of allocator slack per node measured
    // on a 2-state path of 512,001 points (docs/certificates.md)
    let node_bytes = std::mem::size_of::<Node>() as u64 + vec_overhead + 40 + 7 * 8 + 128;
    let nodes_bytes = points.saturating_mul(node_bytes);
    // every node's deviation from every tube origin
    let dev_bytes = points.saturating_mul(origins.saturating_mul(8));
    let node_q_bytes = if keeps_node_q {
        points.saturating_mul(q_bytes + vec_overhead)
    } else {
        origins.saturating_mul(q_bytes + vec_overhead)
    };
    let batch = batch_points(model.n_states, model.n_actions, per_segment as usize) as u64;
    let batch_bytes =
        batch.saturating_mul(batch_bytes_per_point(model.n_states, model.n_actions) as u64);
    // the certificate: its points (≈ 72 B, ≈ 250 B of JSON each), tubes, and Q* if asked
    let coarse = segments.saturating_mul(grid).saturating_add(1);
    let eps = opts.tube_epsilons.len() as u64;
    let mut output_bytes = coarse
        .saturating_mul(72 + 250)
        .saturating_add(origins.saturating_mul(eps).saturating_mul(4 * 400));
    let q_output = if opts.include_q {
        // kept per coarse point, copied into the certificate, then ~24 B of JSON per number
        coarse.saturating_mul(
            q_bytes
                .saturating_mul(2)
                .saturating_add(sa.saturating_mul(24))
                .saturating_add(S * vec_overhead),
        )
    } else {
        0
    };
    output_bytes = output_bytes.saturating_add(q_output);

    let terms: [(&'static str, u64); 7] = [
        ("path.knots", input_bytes),
        ("n_states", solver_bytes),
        (points_field, nodes_bytes.saturating_add(node_q_bytes)),
        ("options.tube_origins", dev_bytes),
        (points_field, batch_bytes),
        ("options.include_q", q_output),
        (points_field, output_bytes - q_output),
    ];
    let bytes = terms
        .iter()
        .fold(0u64, |total, (_, b)| total.saturating_add(*b));
    let bytes_field = terms
        .iter()
        .max_by_key(|(_, b)| *b)
        .map_or(points_field, |(f, _)| *f);

    let entries = (S * S * A) as f64;
    let planned = segments.max(1) as f64 * per_segment as f64;
    let cost = planned * entries + 80_000.0 * planned + 730.0 * K as f64 * entries;
    Estimate {
        points,
        solves,
        work,
        bytes,
        cost,
        points_field,
        bytes_field,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(k: usize, s: usize, options: serde_json::Value) -> PathInput {
        let knots: Vec<serde_json::Value> = (0..k)
            .map(|i| {
                serde_json::json!({
                    "tau": i as f64,
                    "rewards": vec![vec![0.0; 2]; s],
                    "transitions": vec![vec![vec![1.0 / s as f64; s]; 2]; s],
                })
            })
            .collect();
        serde_json::from_value(serde_json::json!({
            "gamma": 0.9, "n_states": s, "n_actions": 2,
            "path": {"kind": "knots", "knots": knots},
            "options": options,
        }))
        .unwrap()
    }

    fn estimate_of(input: &PathInput) -> Estimate {
        crate::certify::assess(input).expect("valid input")
    }

    #[test]
    fn points_solves_and_work_follow_the_plan() {
        // 2 segments × (8·16 + 1) points, S·A = 6
        let e = estimate_of(&input(3, 3, serde_json::json!({})));
        assert_eq!(e.points, 2 * 129);
        assert_eq!(e.solves, e.points);
        assert_eq!(e.work, e.points * 6);
        // an origin inside a segment is one more point
        let e = estimate_of(&input(
            2,
            3,
            serde_json::json!({"tube_origins": [0.3, 1.0]}),
        ));
        assert_eq!(e.points, 129 + 1);
    }

    #[test]
    fn the_cost_figure_grows_with_points_and_kernel_entries() {
        // P·S²A + 80000·P + 730·K·S²A with P = (K−1)·grid·16 (the default refine)
        let cost = |k: f64, s: f64, grid: f64| {
            let (p, e) = ((k - 1.0) * grid * 16.0, s * s * 2.0);
            p * e + 8e4 * p + 730.0 * k * e
        };
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b;
        for (k, s, grid) in [(2, 2, 8), (3, 2, 8), (2, 2, 4), (2, 24, 8)] {
            let e = estimate_of(&input(k, s, serde_json::json!({"grid": grid})));
            assert!(close(e.cost, cost(k as f64, s as f64, grid as f64)));
        }
    }

    #[test]
    fn the_heavy_request_of_issue_9_is_over_the_default_limits_and_names_the_grid() {
        let e = estimate_of(&input(
            2,
            2,
            serde_json::json!({"grid": 10000, "refine": 1024}),
        ));
        assert_eq!(e.points, 10_240_001);
        assert_eq!(e.points_field, "options.grid");
        let limits = Limits {
            max_solves: 1_000_000,
            max_work: u64::MAX,
            max_bytes: u64::MAX,
        };
        match limits.check(&e) {
            Err(CertifyError::OverLimit { field, limit, .. }) => {
                assert_eq!(field, "options.grid");
                assert_eq!(limit, "certify.max_solves");
            }
            other => panic!("{other:?}"),
        }
        assert!(Limits::UNLIMITED.check(&e).is_ok());
        // its memory alone is gigabytes: nodes and their Q*
        assert!(e.bytes > 1 << 30, "{}", e.bytes);
    }

    #[test]
    fn each_limit_is_named_when_it_is_the_one_exceeded() {
        let e = estimate_of(&input(2, 4, serde_json::json!({"refine": 512})));
        assert_eq!(e.points_field, "options.refine");
        let within = Limits {
            max_solves: e.solves,
            max_work: e.work,
            max_bytes: e.bytes,
        };
        assert!(within.check(&e).is_ok());
        let named = |limits: Limits| match limits.check(&e) {
            Err(CertifyError::OverLimit { limit, field, .. }) => (limit, field),
            other => panic!("{other:?}"),
        };
        let (limit, field) = named(Limits {
            max_work: e.work - 1,
            ..within
        });
        assert_eq!(
            (limit, field.as_str()),
            ("certify.max_work", "options.refine")
        );
        let (limit, _) = named(Limits {
            max_bytes: e.bytes - 1,
            ..within
        });
        assert_eq!(limit, "certify.max_job_bytes");
        assert!(within.check_solves(e.solves).is_ok());
        assert!(within.check_solves(e.solves + 1).is_err());
    }

    #[test]
    fn many_tube_origins_are_named_when_their_deviations_dominate_memory() {
        let origins: Vec<f64> = (0..2000).map(|i| i as f64 / 2000.0).collect();
        let e = estimate_of(&input(
            2,
            2,
            serde_json::json!({"tube_origins": origins, "refine": 64}),
        ));
        assert_eq!(e.bytes_field, "options.tube_origins");
    }

    #[test]
    fn a_running_job_stops_once_its_solves_pass_the_limit() {
        use crate::certify::{certify, certify_within, ring_example, NoProgress, RingRegime};
        let path = ring_example(RingRegime::Kink, 12, 11).unwrap();
        let e = estimate_of(&path);
        let limits = Limits {
            max_solves: e.solves,
            ..Limits::UNLIMITED
        };
        assert!(limits.check(&e).is_ok(), "the plan fits");
        // the kinks' bisections and Φ windows need more solves than the plan
        match certify_within(&path, &NoProgress, &limits) {
            Err(CertifyError::OverLimit { field, limit, .. }) => {
                assert_eq!((field.as_str(), limit), ("path", "certify.max_solves"));
            }
            other => panic!("{other:?}"),
        }
        let whole = certify(&path, &NoProgress).unwrap();
        assert!(whole.meta.solver.solves as u64 > e.solves);
        assert!(whole.summary.n_kinks > 0);
    }

    #[test]
    fn a_batch_holds_at_most_its_byte_budget_and_never_fewer_than_eight_points() {
        assert_eq!(batch_points(20, 3, 128), 128);
        assert!(batch_points(2, 2, 10_000_000) * batch_bytes_per_point(2, 2) <= BATCH_BYTES);
        assert_eq!(batch_points(100_000, 8, 128), MIN_BATCH_POINTS);
    }
}
