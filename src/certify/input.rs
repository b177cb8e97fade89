//! The uploaded path of tabular MDPs (SPEC §2.1) and its options. Field names are the wire
//! contract.
//!
//! CONTRACT (skeleton): the engine owner completes this.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PathInput {
    pub gamma: f64,
    pub n_states: usize,
    pub n_actions: usize,
    #[serde(default)]
    pub metric: Metric,
    pub path: PathSpec,
    #[serde(default)]
    pub options: CertifyOptions,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
pub enum Metric {
    #[default]
    #[serde(rename = "discrete")]
    Discrete,
    #[serde(rename = "line")]
    Line,
    #[serde(rename = "ring")]
    Ring,
    #[serde(rename = "matrix")]
    Matrix(Vec<Vec<f64>>),
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum PathSpec {
    Knots {
        knots: Vec<KnotInput>,
        #[serde(default)]
        interpolation: Interpolation,
    },
    Samples {
        knots: Vec<KnotInput>,
    },
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    #[default]
    Linear,
    Smoothstep,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct KnotInput {
    pub tau: f64,
    /// S×A
    pub rewards: Vec<Vec<f64>>,
    pub transitions: TransitionsInput,
}

/// Dense S×A×S, or per (s,a) a sparse row of `[s', p]` pairs.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(untagged)]
pub enum TransitionsInput {
    Dense(Vec<Vec<Vec<f64>>>),
    Sparse(Vec<Vec<Vec<(usize, f64)>>>),
}

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CertifyOptions {
    pub grid: Option<usize>,
    pub refine: Option<usize>,
    pub xi: Option<f64>,
    pub delta: Option<f64>,
    pub kink_window: Option<f64>,
    pub tube_epsilons: Option<Vec<f64>>,
    pub tube_origins: Option<Vec<f64>>,
    pub lipschitz_scale: Option<f64>,
    pub directions: Option<Vec<DirectionInput>>,
    #[serde(default)]
    pub include_q: bool,
    /// A gap constraint h_s = gap_s − ξ is active in the cone when |h_s| ≤ this (default ξ).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cone_tolerance: Option<f64>,
}

/// One direction of the multi-parameter embedding (SPEC §2.4).
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DirectionInput {
    pub name: String,
    pub at_tau: f64,
    pub d_rewards: Vec<Vec<f64>>,
    pub d_transitions: Vec<Vec<Vec<f64>>>,
}
