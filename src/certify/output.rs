//! The certificate (SPEC §2.3). Field names are part of the contract: add fields freely, rename
//! none.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct Certificate {
    pub meta: Meta,
    pub summary: Summary,
    pub points: Vec<PointReport>,
    pub kinks: Vec<KinkReport>,
    pub regular_intervals: Vec<[f64; 2]>,
    pub segments: Vec<IntervalReport>,
    pub prefixes: Vec<IntervalReport>,
    pub tubes: Vec<TubeReport>,
    pub gap_safe: Vec<GapSafeReport>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ellipsoid: Option<EllipsoidReport>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cone: Option<ConeReport>,
    /// Q*_τ at every evaluation point (only with `include_q`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q: Option<Vec<Vec<Vec<f64>>>>,
    /// Intervals of the irregular region {g < ξ} that contain no switch of π*.
    #[serde(default)]
    pub irregular_without_switch: Vec<[f64; 2]>,
    /// Anything the engine found that a user must know: a bound below the true drift, a tube
    /// point beyond ε, a certified gap-safe set leaving the regular region. Never hidden.
    #[serde(default)]
    pub findings: Vec<String>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct Meta {
    pub input_sha256: String,
    pub engine_version: String,
    pub wall_ms: f64,
    pub max_bellman_residual: f64,
    /// `"exact"` or `"surrogate"`: how ‖·‖_{W1*} was computed.
    pub w1: String,
    pub lipschitz_scale: f64,
    pub gamma: f64,
    pub n_states: usize,
    pub n_actions: usize,
    /// `"derived"` (sup over solved points of max(Lip_d(V*), ½ osc V*)) or `"option"`.
    #[serde(default)]
    pub lipschitz_source: String,
    #[serde(default)]
    pub interpolation: String,
    #[serde(default)]
    pub grid: usize,
    /// Sub-cells per grid cell used for tubes, ∫v, ∫κ and kink detection.
    #[serde(default)]
    pub refine: usize,
    /// Why `refine` has this value (`"option"` or the default rule for this S).
    #[serde(default)]
    pub refine_source: String,
    /// The regular margin ξ and the gap floor δ of Φ the certificate used (`options` or the
    /// defaults).
    #[serde(default)]
    pub xi: Option<f64>,
    #[serde(default)]
    pub delta: Option<f64>,
    #[serde(default)]
    pub tolerances: Tolerances,
    #[serde(default)]
    pub solver: SolverMeta,
    /// Where `wall_ms` went.
    #[serde(default)]
    pub phases_ms: Phases,
}

/// Wall time of each phase of a certificate, in milliseconds.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
pub struct Phases {
    /// model, options and metric validation
    pub validate: f64,
    /// W1* and ℓ1 norms of the knot differences (PL, Curv, speed bounds)
    pub segment_norms: f64,
    /// every evaluation node: solves, derivatives, kink and crossing bisection
    pub nodes: f64,
    /// Φ windows
    pub phi: f64,
    /// bounds, tubes, gap-safe sets, ellipsoid and cone
    pub assemble: f64,
    /// SHA-256 of the canonical input
    pub digest: f64,
}

/// Tolerances the engine used.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
pub struct Tolerances {
    /// accepted relative residual ‖b − Ax‖∞/(‖b‖∞+‖x‖∞) of each linear solve
    pub linear_solve: f64,
    /// ties between actions (relative)
    pub tie: f64,
    /// bisection width on τ for kinks and ξ-crossings
    pub bisection: f64,
    /// row sums of the input kernels
    pub row_sum: f64,
}

/// Solver work counters.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
pub struct SolverMeta {
    /// MDP solves (policy iteration runs)
    pub solves: usize,
    pub policy_iterations: usize,
    pub linear_solves: usize,
    pub factorizations: usize,
    /// preconditioned correction sweeps (module `solver`)
    pub sweeps: usize,
    /// worst accepted relative linear residual
    pub max_linear_residual: f64,
    /// solves accepted above the tight tolerance (but ≤ 1e-9)
    pub loose_solves: usize,
    /// linear solves started from a series guess instead of F⁻¹b (module `solver`)
    #[serde(default)]
    pub predicted_solves: usize,
    /// terms computed over all the series
    #[serde(default)]
    pub series_terms: usize,
    /// evaluation nodes (grid, refinement, kink and crossing brackets, origins)
    pub nodes: usize,
    /// "dense LU (faer partial_piv_lu)" or "sparse LU (faer, SymbolicLu reused)", each as a
    /// preconditioner with certified residuals
    pub method: String,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct Summary {
    pub pl: f64,
    pub curv: f64,
    pub phi: f64,
    pub theorem_bound: f64,
    pub resolvent_bound: f64,
    pub speed_integral: f64,
    pub true_drift: f64,
    pub n_kinks: usize,
    pub regular_fraction: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct PointReport {
    pub tau: f64,
    pub gap: f64,
    pub speed: f64,
    pub speed_bound_resolvent: f64,
    pub speed_bound_lemma: f64,
    pub curvature: f64,
    pub regular: bool,
    /// A valid bound on κ_τ: (‖r''‖∞ + γL_s sup‖P''‖_{W1*} + 2γ sup‖P'‖₁·v̄_res)/(1−γ).
    #[serde(default)]
    pub curvature_bound: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct KinkReport {
    pub tau: f64,
    pub states: Vec<usize>,
    pub from_action: usize,
    pub to_action: usize,
    pub phi: f64,
    /// Every (state, from, to) that switches at this τ.
    #[serde(default)]
    pub changes: Vec<[usize; 3]>,
    /// The half-width ε_i of its Φ window.
    #[serde(default)]
    pub window: f64,
}

/// One interval of the path: a segment between knots, or a prefix from the first knot.
#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct IntervalReport {
    pub tau0: f64,
    pub tau1: f64,
    pub pl: f64,
    pub curv: f64,
    pub phi: f64,
    pub theorem_bound: f64,
    pub resolvent_bound: f64,
    pub speed_integral: f64,
    pub true_drift: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct TubeReport {
    pub origin: f64,
    pub epsilon: f64,
    /// `"first"`, `"first_bound"` or `"second"`.
    pub order: String,
    pub lower: f64,
    pub upper: f64,
    pub coverage: f64,
    pub efficiency: f64,
    /// False when the origin is not in the regular region (then lower = upper = origin).
    #[serde(default)]
    pub regular_origin: bool,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct GapSafeReport {
    pub origin: f64,
    pub epsilon: f64,
    pub certified: Option<[f64; 2]>,
    pub verified: Option<[f64; 2]>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct EllipsoidReport {
    pub at_tau: f64,
    pub names: Vec<String>,
    #[serde(rename = "G")]
    pub g: Vec<Vec<f64>>,
    pub eigenvalues: Vec<f64>,
    pub axes: Vec<Vec<f64>>,
    pub radii: Vec<f64>,
    pub trace_hutchinson: f64,
    /// ε of the radii (the first tube ε).
    #[serde(default)]
    pub epsilon: f64,
    /// Axes with a zero eigenvalue: their radius is the sentinel 1e300.
    #[serde(default)]
    pub unbounded: Vec<bool>,
    #[serde(default)]
    pub trace_exact: f64,
    #[serde(default)]
    pub hutchinson_probes: usize,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct ConeReport {
    pub active: Vec<ActiveConstraint>,
    pub feasible: Vec<DirectionFeasibility>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct ActiveConstraint {
    pub state: usize,
    pub best: usize,
    pub second: usize,
    pub normal: Vec<f64>,
    /// h_s = Q(s,a*) − Q(s,a₂) − ξ
    #[serde(default)]
    pub slack: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct DirectionFeasibility {
    pub direction: String,
    pub ok: bool,
}
