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
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct KinkReport {
    pub tau: f64,
    pub states: Vec<usize>,
    pub from_action: usize,
    pub to_action: usize,
    pub phi: f64,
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
}

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct DirectionFeasibility {
    pub direction: String,
    pub ok: bool,
}
