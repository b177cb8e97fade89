//! Session configuration (SPEC §1.1): the optional input a trainer sends, the preset that fills
//! it, and the resolved, validated config a session runs with.
//!
//! Resolution order: built-in defaults (the paper's choices) → the preset (`paper` changes
//! nothing, `robust` switches the five estimator choices) → every field given explicitly.
//! Validation names the offending field. Invariants a resolved config guarantees, relied on by
//! the rest of the core: `w2` is a positive multiple of `h`, every rate, sensitivity and cap is
//! finite and non-negative, `delta > 0` and `clip_max > 0` (so every schedule field is finite and
//! bounded whatever the stream), and the windows fit the documented size caps.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::online::error::{OnlineError, Result};
use crate::online::session::Session;
use crate::online::tracking::Tracker;
use crate::online::window::Windows;

/// Largest `w1` accepted: keeps step arithmetic and the window caps far from overflow.
pub const MAX_W1: u64 = 100_000_000;
/// Largest feature dimension (sent φ, state, action, or random-feature output).
pub const MAX_DIM: usize = 65_536;

/// Which choices the unspecified fields take (SPEC §1.1 `preset`).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Every choice as the paper writes it.
    #[default]
    Paper,
    /// Debiased per-key drifts, visit-weighted mean over keys, quantile gap, relative kink
    /// threshold and warm-up normalisation: a drift *signal* that reads ≈ 0 when stationary.
    Robust,
    /// The drift-response policy of docs/tracking.md: the `robust` estimator choices over every
    /// eligible key (`minibatch = 0`, no normalisation), and `policy = tracking`.
    Tracking,
}

/// How the schedule is computed from the proxies (SPEC §1.4, docs/tracking.md).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// The paper's formulas (SPEC §1.4 step 3) with EMA and hysteresis on PL̃, Curṽ, Kink̃.
    #[default]
    Paper,
    /// Base values inside a noise-calibrated dead band, a tracking step size outside it.
    Tracking,
}

/// `tracking`, tabular sessions: where the tracking law's magnitude ρ is read
/// (docs/tracking.md).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Magnitude {
    /// The drift of the action values against the TD target's noise, from each window's
    /// empirical model solved with `gamma`: η moves both ways in [η0/eta_range, eta_range·η0].
    #[default]
    Bellman,
    /// The rewards' and next states' drift in the windows (the law before the Bellman
    /// magnitude, and the one vector sessions use): drift never lowers η. No model is solved.
    Windows,
}

impl Magnitude {
    /// What a resolved config stored without the field (a session image or log record of an
    /// earlier version) means: those sessions ran the windows law, so replay stays exact.
    fn stored_before_the_field() -> Magnitude {
        Magnitude::Windows
    }
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HysteresisReference {
    /// Compare with the smoothed proxies at the last applied update: a true dead band.
    #[default]
    LastApplied,
    /// Compare with the previous tick (the paper's literal variant): a slow creep never fires.
    PreviousTick,
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Normalize {
    #[default]
    None,
    Zscore,
    Scale,
    Warmup,
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DriftEstimator {
    #[default]
    Plain,
    Debiased,
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum KeyAggregate {
    #[default]
    Max,
    Mean,
    Quantile,
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum GapAggregate {
    #[default]
    Min,
    Quantile,
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum GapScale {
    #[default]
    Absolute,
    Relative,
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum EtaDirection {
    #[default]
    Down,
    Up,
}

/// Tabular features: integer ids. Optional bounds tighten validation (ids must be below them);
/// without them ids must be below 2^32.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TabularFeatures {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_states: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_actions: Option<u64>,
}

/// How a vector session turns a `state` vector (and an action vector) into a discrete key.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Keying {
    /// `{"grid": cell_width}`: the key is the cell ⌊x / cell_width⌋ of the vector.
    Grid(f64),
    /// `{"simhash": bits}`: the sign pattern of `bits` seeded Gaussian projections.
    Simhash(u32),
}

/// An optional fixed map applied to every sent next-state vector.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum PhiMap {
    /// `{"random_features": m}`: φ = tanh(W x + b), W (m × dim) and b seeded from `seed`.
    RandomFeatures(usize),
}

/// Vector features (SPEC §1.2). `dim` is the length of each sent `phi_next` row.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct VectorFeatures {
    pub dim: usize,
    /// Without keying the batch must carry an explicit `key` column.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keying: Option<Keying>,
    /// Length of each `state` row; defaults to `dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_dim: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phi_map: Option<PhiMap>,
    /// Continuous actions: each `a` entry is a vector of this length, keyed by the same
    /// quantiser as the state. Without it actions are non-negative integers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_dim: Option<usize>,
}

impl VectorFeatures {
    /// The dimension of φ after the optional map: the length of the stored feature rows.
    pub fn phi_dim(&self) -> usize {
        match self.phi_map {
            Some(PhiMap::RandomFeatures(m)) => m,
            None => self.dim,
        }
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim.unwrap_or(self.dim)
    }
}

/// `features` (SPEC §1.2). On the wire: `"tabular"`, `{"tabular": {"n_states", "n_actions"}}`
/// or `{"vector": {"dim", "keying"?, "state_dim"?, "phi_map"?, "action_dim"?}}`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
#[serde(rename_all = "snake_case", try_from = "serde_json::Value")]
pub enum Features {
    Tabular(TabularFeatures),
    Vector(VectorFeatures),
}

impl Default for Features {
    fn default() -> Self {
        Features::Tabular(TabularFeatures::default())
    }
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
enum FeaturesTagged {
    Tabular(TabularFeatures),
    Vector(VectorFeatures),
}

/// The accepted spellings of `features`: the bare name `"tabular"` or the tagged object. Going
/// through a JSON value (rather than an untagged enum) keeps serde's precise message, e.g.
/// "missing field `dim`", instead of "data did not match any variant".
impl TryFrom<serde_json::Value> for Features {
    type Error = String;
    fn try_from(value: serde_json::Value) -> std::result::Result<Self, String> {
        match value {
            serde_json::Value::String(name) if name == "tabular" => Ok(Features::default()),
            serde_json::Value::String(name) => Err(format!(
                "unknown features `{name}`: expected \"tabular\", {{\"tabular\": {{..}}}} or {{\"vector\": {{\"dim\": m, ..}}}}"
            )),
            // Strict like the rest of the body: objects where objects are expected.
            other => match crate::json::from_value::<FeaturesTagged>(other) {
                Ok(FeaturesTagged::Tabular(t)) => Ok(Features::Tabular(t)),
                Ok(FeaturesTagged::Vector(v)) => Ok(Features::Vector(v)),
                Err(e) => Err(format!("invalid features: {e}")),
            },
        }
    }
}

macro_rules! config_fields {
    ($( $(#[$doc:meta])* $name:ident : $ty:ty = $default:expr ),* $(,)?) => {
        /// What a trainer sends at session creation: every field optional (SPEC §1.1).
        #[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq, ToSchema)]
        #[serde(deny_unknown_fields)]
        pub struct SessionConfigInput {
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub preset: Option<Preset>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub features: Option<Features>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub drift_estimator: Option<DriftEstimator>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub key_aggregate: Option<KeyAggregate>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub gap_aggregate: Option<GapAggregate>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub gap_scale: Option<GapScale>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub normalize: Option<Normalize>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub policy: Option<Policy>,
            /// `tracking`, tabular sessions: `bellman` (the action values' drift, solved per
            /// tick; the default) or `windows` (the rewards' drift; cheaper, and drift never
            /// lowers η).
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub magnitude: Option<Magnitude>,
            /// M: transitions sampled (with replacement, seeded) from the recent window; 0 = all
            /// eligible keys. Default 256, and 0 under the `tracking` preset.
            #[serde(default, skip_serializing_if = "Option::is_none")]
            #[schema(minimum = 0, maximum = 1_000_000)]
            pub minibatch: Option<u64>,
            /// Bounds on η, ν and λ. Omitted, they are derived from the base (see `derive_bounds`).
            #[serde(default, skip_serializing_if = "Option::is_none")]
            #[schema(minimum = 0.0)]
            pub eta_min: Option<f64>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            #[schema(minimum = 0.0)]
            pub eta_max: Option<f64>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            #[schema(minimum = 0.0)]
            pub nu_min: Option<f64>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            #[schema(minimum = 0.0)]
            pub nu_max: Option<f64>,
            #[serde(default, skip_serializing_if = "Option::is_none")]
            #[schema(minimum = 0.0)]
            pub lambda_max: Option<f64>,
            $( $(#[$doc])* #[serde(default, skip_serializing_if = "Option::is_none")] pub $name: Option<$ty>, )*
        }

        /// The resolved config: defaults and preset applied, validated.
        #[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
        #[serde(deny_unknown_fields)]
        pub struct SessionConfig {
            pub preset: Preset,
            pub features: Features,
            pub drift_estimator: DriftEstimator,
            pub key_aggregate: KeyAggregate,
            pub gap_aggregate: GapAggregate,
            pub gap_scale: GapScale,
            pub normalize: Normalize,
            pub policy: Policy,
            /// A session stored before this field existed was created under the windows law.
            #[serde(default = "Magnitude::stored_before_the_field")]
            pub magnitude: Magnitude,
            pub minibatch: u64,
            pub eta_min: f64,
            pub eta_max: f64,
            pub nu_min: f64,
            pub nu_max: f64,
            pub lambda_max: f64,
            $( $(#[$doc])* pub $name: $ty, )*
        }

        impl SessionConfig {
            fn fill(input: &SessionConfigInput) -> SessionConfig {
                let preset = input.preset.unwrap_or_default();
                let tracking = preset == Preset::Tracking;
                let robust = preset == Preset::Robust || tracking;
                let mut config = SessionConfig {
                    preset,
                    features: input.features.clone().unwrap_or_default(),
                    drift_estimator: input.drift_estimator.unwrap_or(if robust { DriftEstimator::Debiased } else { DriftEstimator::Plain }),
                    key_aggregate: input.key_aggregate.unwrap_or(if robust { KeyAggregate::Mean } else { KeyAggregate::Max }),
                    gap_aggregate: input.gap_aggregate.unwrap_or(if robust { GapAggregate::Quantile } else { GapAggregate::Min }),
                    gap_scale: input.gap_scale.unwrap_or(if robust { GapScale::Relative } else { GapScale::Absolute }),
                    normalize: input.normalize.unwrap_or(if robust && !tracking { Normalize::Warmup } else { Normalize::None }),
                    policy: input.policy.unwrap_or(if tracking { Policy::Tracking } else { Policy::Paper }),
                    magnitude: input.magnitude.unwrap_or_default(),
                    minibatch: input.minibatch.unwrap_or(if tracking { 0 } else { 256 }),
                    // Placeholders: `derive_bounds` fills every bound that was not sent.
                    eta_min: 0.0,
                    eta_max: 0.0,
                    nu_min: 0.0,
                    nu_max: 0.0,
                    lambda_max: 0.0,
                    $( $name: input.$name.unwrap_or($default), )*
                };
                if config.policy == Policy::Tracking
                    && matches!(config.features, Features::Vector(_))
                {
                    // A vector session's keys are coarse cells, whose rewards change with the
                    // learner's own visits inside them (docs/tracking.md): its noise response
                    // is off unless the trainer asks for one.
                    config.eta_range_down = input.eta_range_down.unwrap_or(1.0);
                    // Nor does detected drift raise its step unless asked: on fifteen tuning
                    // seeds of the deep tasks the rise gained nothing beyond its standard error
                    // and moved the stationary controls (round 13 of the policy tuning). The
                    // signal is still computed and reported.
                    config.eta_range = input.eta_range.unwrap_or(1.0);
                }
                config.derive_bounds(input);
                config
            }
        }
    };
}

config_fields! {
    /// Reward/transition window length in steps.
    #[schema(minimum = 1, maximum = 100_000_000)]
    w1: u64 = 5000,
    /// Curvature lag in steps (a positive multiple of `h`).
    #[schema(minimum = 1, maximum = 1e10)]
    w2: u64 = 15000,
    /// Scheduler period: a tick at every positive multiple of `h`.
    #[schema(minimum = 1, maximum = 100_000_000)]
    h: u64 = 1000,
    /// EMA coefficient β ∈ [0, 1).
    #[schema(minimum = 0.0, exclusive_maximum = 1.0)]
    ema_beta: f64 = 0.9,
    /// Δ_hys > 0 in units of the smoothed (normalised, clipped) proxies.
    #[schema(exclusive_minimum = 0.0)]
    hysteresis: f64 = 0.05,
    hysteresis_reference: HysteresisReference = HysteresisReference::LastApplied,
    /// Defined ticks whose raw mean is the `warmup` normaliser.
    #[schema(minimum = 1, maximum = 1_000_000)]
    warmup_ticks: u64 = 20,
    /// Floor on every normaliser (warm-up mean, running mean, running std).
    #[schema(exclusive_minimum = 0.0)]
    warmup_floor: f64 = 1e-3,
    /// Smoothed proxies are clipped to [0, clip_max] after normalisation.
    #[schema(exclusive_minimum = 0.0)]
    clip_max: f64 = 10.0,
    /// N: a key is eligible only with ≥ N samples in both windows.
    #[schema(minimum = 1)]
    min_samples: u64 = 8,
    seed: u64 = 0,
    #[schema(minimum = 0.0)]
    lipschitz_scale: f64 = 1.0,
    #[schema(minimum = 0.0)]
    gap_epsilon: f64 = 0.01,
    #[schema(exclusive_minimum = 0.0)]
    delta: f64 = 1e-3,
    /// Quantile level for `key_aggregate = quantile`.
    #[schema(minimum = 0.0, maximum = 1.0)]
    key_quantile: f64 = 0.9,
    /// Quantile level for `gap_aggregate = quantile`.
    #[schema(minimum = 0.0, maximum = 1.0)]
    gap_quantile: f64 = 0.1,
    eta_direction: EtaDirection = EtaDirection::Down,
    #[schema(exclusive_minimum = 0.0)]
    eta0: f64 = 3e-4,
    #[schema(exclusive_minimum = 0.0)]
    nu0: f64 = 5e-3,
    #[schema(minimum = 0.0)]
    lambda0: f64 = 1e-4,
    #[schema(minimum = 0.0)]
    alpha1: f64 = 1.0,
    #[schema(minimum = 0.0)]
    alpha2: f64 = 1.0,
    #[schema(minimum = 0.0)]
    beta1: f64 = 1.0,
    #[schema(minimum = 0.0)]
    beta2: f64 = 0.01,
    #[schema(minimum = 0.0)]
    c1: f64 = 1.0,
    #[schema(minimum = 0.0)]
    c2: f64 = 1.0,
    depth0: u32 = 8,
    depth_max: u32 = 32,
    budget0: u32 = 64,
    budget_max: u32 = 1024,
    #[schema(minimum = 0.0)]
    g1: f64 = 1.0,
    #[schema(minimum = 0.0)]
    g2: f64 = 1.0,
    #[schema(minimum = 0.0)]
    g3: f64 = 0.05,
    /// The trainer's discount: the geometric load, and under `tracking` the horizon of a
    /// tabular session's Bellman magnitude.
    #[schema(minimum = 0.0, exclusive_maximum = 1.0)]
    gamma: f64 = 0.99,
    /// Regime label thresholds on the smoothed proxies (App. B rule of thumb).
    #[schema(minimum = 0.0)]
    regime_pl: f64 = 0.1,
    #[schema(minimum = 0.0)]
    regime_curv: f64 = 0.1,
    #[schema(minimum = 0.0)]
    regime_kink: f64 = 0.5,
    /// Most transitions that may share one step (parallel environments); bounds the windows.
    #[schema(minimum = 1, maximum = 1_000_000)]
    transitions_per_step: u64 = 1,
    /// `tracking`: the dead band on the smoothed drift evidence z̃ (in null standard
    /// deviations): the schedule leaves base when z̃ ≥ `drift_z_on` and returns when z̃ <
    /// `drift_z_off`.
    drift_z_on: f64 = 3.0,
    drift_z_off: f64 = 2.0,
    /// `tracking`: EMA coefficient of z and ρ over ticks.
    #[schema(minimum = 0.0, exclusive_maximum = 1.0)]
    drift_beta: f64 = 0.7,
    /// `tracking`: η = κ·(4ρ̃)^{1/3} inside [eta_min, eta_max].
    kappa: f64 = 2.0,
    /// `tracking`: the default eta_max is `eta_range`·eta0 (the largest multiplier of η and B;
    /// 1, no rise, is the default of vector sessions).
    #[schema(minimum = 1.0, maximum = 1000.0)]
    eta_range: f64 = 4.0,
    /// `tracking`: the default eta_min is eta0/`eta_range_down`, the floor of the noise response
    /// (1: never below base, the default of vector sessions).
    #[schema(minimum = 1.0, maximum = 1000.0)]
    eta_range_down: f64 = 2.0,
    /// `tracking`: the dead band on the smoothed noise ratio k̃ (reward variance against each
    /// key's first-seen variance): above it η is multiplied by (noise_ratio_on/k̃)^{1/3}.
    #[schema(minimum = 1.0)]
    noise_ratio_on: f64 = 2.0,
    /// `tracking`: η changes only when it moves by at least this relative amount.
    eta_hysteresis: f64 = 0.2,
    /// `tracking`, vector sessions: a key's transitions within one block of this many steps
    /// form one cluster of the signal's variance (a trajectory crossing one cell of a continuous
    /// state is autocorrelated; 1 treats every transition as independent). A window holds
    /// w1/block_steps blocks, so keep it well below w1.
    #[schema(minimum = 1, maximum = 1099511627776.0)]
    block_steps: u64 = 100,
    /// `tracking`: the schedule stays at base before this step — the trainer's own exploration
    /// phase (e.g. DQN's ε decay), when its changing policy moves every key's data. The signal
    /// is still computed and reported.
    #[schema(minimum = 0, maximum = 4611686018427387904.0)]
    hold_steps: u64 = 0,
}

/// A bound the service derived from a base value the trainer sent (reported at creation, so a
/// base is never clipped silently).
#[derive(Clone, Debug, Serialize, PartialEq, ToSchema)]
pub struct DerivedBound {
    pub field: &'static str,
    pub value: f64,
    pub rule: &'static str,
}

/// Whether the trainer sent a value that a bound is derived from.
fn base_sent(input: &SessionConfigInput, bound: &str) -> bool {
    match bound {
        "eta_min" | "eta_max" => {
            input.eta0.is_some()
                || input.eta_range.is_some()
                || input.eta_range_down.is_some()
                || input.eta_direction.is_some()
        }
        "nu_min" | "nu_max" => input.nu0.is_some(),
        _ => input.lambda0.is_some(),
    }
}

fn invalid(field: &str, message: impl Into<String>) -> OnlineError {
    OnlineError::InvalidConfig {
        field: field.to_string(),
        message: message.into(),
    }
}

fn finite_nonneg(field: &str, x: f64) -> Result<()> {
    if !x.is_finite() || x < 0.0 {
        return Err(invalid(field, format!("must be finite and ≥ 0, got {x}")));
    }
    Ok(())
}

fn finite_pos(field: &str, x: f64) -> Result<()> {
    if !x.is_finite() || x <= 0.0 {
        return Err(invalid(field, format!("must be finite and > 0, got {x}")));
    }
    Ok(())
}

/// A base outside bounds the trainer sent explicitly is refused (never clipped silently).
fn outside(field: &str, base: f64, name: &str, lo: f64, hi: f64) -> Result<()> {
    if base < lo || base > hi {
        return Err(invalid(
            field,
            format!(
                "{field} {base} is outside [{name}_min, {name}_max] = [{lo}, {hi}]; send bounds \
                 around it, or omit them to have them derived from {field}"
            ),
        ));
    }
    Ok(())
}

fn unit_interval(field: &str, x: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&x) {
        return Err(invalid(field, format!("must be in [0, 1], got {x}")));
    }
    Ok(())
}

fn dim_ok(field: &str, d: usize) -> Result<()> {
    if d == 0 || d > MAX_DIM {
        return Err(invalid(field, format!("must be in 1..={MAX_DIM}, got {d}")));
    }
    Ok(())
}

impl SessionConfig {
    /// Apply the preset, then explicit fields, then validate (naming the field on failure).
    pub fn resolve(input: &SessionConfigInput) -> crate::online::Result<Self> {
        let config = SessionConfig::fill(input);
        config.validate()?;
        Ok(config)
    }

    /// The bounds on η, ν and λ that were not sent, derived from the base values so that a base
    /// is never clipped. With the default bases they are the paper's defaults (3e-5, 3e-4,
    /// 2.5e-4, 5e-3, 1e-2):
    /// - `paper` policy, η falling (`eta_direction = down`): [η0/10, η0]; rising: [η0, 10·η0];
    ///   ν ∈ [ν0/20, ν0]; λ ≤ 100·λ0 (1e-2 when λ0 = 0);
    /// - `tracking` policy: η ∈ [η0/eta_range_down, eta_range·η0], ν and λ at their base.
    fn derive_bounds(&mut self, input: &SessionConfigInput) {
        // Under the paper's policy a bound whose base was not sent keeps the SPEC's literal
        // default (η0/10 is not exactly 3e-5 in floating point).
        let paper_default = self.policy == Policy::Paper;
        for (field, (value, _)) in self.bound_rules() {
            let (given, default) = match field {
                "eta_min" => (input.eta_min, 3e-5),
                "eta_max" => (input.eta_max, 3e-4),
                "nu_min" => (input.nu_min, 2.5e-4),
                "nu_max" => (input.nu_max, 5e-3),
                _ => (input.lambda_max, 1e-2),
            };
            let derived = if paper_default && !base_sent(input, field) {
                default
            } else {
                value
            };
            let v = given.unwrap_or(derived);
            match field {
                "eta_min" => self.eta_min = v,
                "eta_max" => self.eta_max = v,
                "nu_min" => self.nu_min = v,
                "nu_max" => self.nu_max = v,
                _ => self.lambda_max = v,
            }
        }
    }

    /// (field, (derived value, the rule that gave it)) for each of the five bounds.
    fn bound_rules(&self) -> [(&'static str, (f64, &'static str)); 5] {
        let tracking = self.policy == Policy::Tracking;
        let up = self.eta_direction == EtaDirection::Up;
        let bellman =
            matches!(self.features, Features::Tabular(_)) && self.magnitude == Magnitude::Bellman;
        let (eta_min, eta_max) = if tracking && bellman {
            // The Bellman law moves η both ways within [η0/eta_range, eta_range·η0]; the noise
            // response keeps its own floor η0/eta_range_down.
            let down = self.eta_range.max(self.eta_range_down);
            (
                (self.eta0 / down, "eta0/max(eta_range, eta_range_down)"),
                (self.eta_range * self.eta0, "eta_range·eta0"),
            )
        } else if tracking {
            (
                (self.eta0 / self.eta_range_down, "eta0/eta_range_down"),
                (self.eta_range * self.eta0, "eta_range·eta0"),
            )
        } else if up {
            ((self.eta0, "eta0"), (10.0 * self.eta0, "10·eta0"))
        } else {
            ((self.eta0 / 10.0, "eta0/10"), (self.eta0, "eta0"))
        };
        let (nu_min, nu_max) = if tracking {
            ((self.nu0, "nu0 (tracking keeps ν)"), (self.nu0, "nu0"))
        } else {
            ((self.nu0 / 20.0, "nu0/20"), (self.nu0, "nu0"))
        };
        let lambda_max = if tracking {
            (self.lambda0, "lambda0 (tracking keeps λ)")
        } else if self.lambda0 > 0.0 {
            (100.0 * self.lambda0, "100·lambda0")
        } else {
            (1e-2, "1e-2 (lambda0 = 0)")
        };
        [
            ("eta_min", eta_min),
            ("eta_max", eta_max),
            ("nu_min", nu_min),
            ("nu_max", nu_max),
            ("lambda_max", lambda_max),
        ]
    }

    /// The bounds derived from a base value the trainer sent (for the creation answer): every
    /// bound not sent whose base was sent, or whose policy derives it.
    pub fn derived_bounds(&self, input: &SessionConfigInput) -> Vec<DerivedBound> {
        let sent = |field: &str| match field {
            "eta_min" => input.eta_min.is_some(),
            "eta_max" => input.eta_max.is_some(),
            "nu_min" => input.nu_min.is_some(),
            "nu_max" => input.nu_max.is_some(),
            _ => input.lambda_max.is_some(),
        };
        let policy_derives = self.policy == Policy::Tracking;
        self.bound_rules()
            .into_iter()
            .filter(|(field, _)| !sent(field) && (base_sent(input, field) || policy_derives))
            .map(|(field, (value, rule))| DerivedBound { field, value, rule })
            .collect()
    }

    /// Check every invariant listed in the module header.
    pub fn validate(&self) -> Result<()> {
        let c = self;
        if c.w1 == 0 || c.w1 > MAX_W1 {
            return Err(invalid(
                "w1",
                format!("must be in 1..={MAX_W1}, got {}", c.w1),
            ));
        }
        if c.h == 0 || c.h > MAX_W1 {
            return Err(invalid(
                "h",
                format!("must be in 1..={MAX_W1}, got {}", c.h),
            ));
        }
        if c.w2 == 0 || c.w2 % c.h != 0 {
            return Err(invalid(
                "w2",
                format!(
                    "must be a positive multiple of h (w2 % h != 0: {} % {} = {})",
                    c.w2,
                    c.h,
                    c.w2 % c.h
                ),
            ));
        }
        if c.w2 > 100 * MAX_W1 {
            return Err(invalid("w2", format!("must be ≤ {}", 100 * MAX_W1)));
        }
        if !(0.0..1.0).contains(&c.ema_beta) {
            return Err(invalid(
                "ema_beta",
                format!("β must be in [0, 1), got {}", c.ema_beta),
            ));
        }
        finite_pos("hysteresis", c.hysteresis)?;
        if c.warmup_ticks == 0 || c.warmup_ticks > 1_000_000 {
            return Err(invalid("warmup_ticks", "must be in 1..=1000000"));
        }
        finite_pos("warmup_floor", c.warmup_floor)?;
        for (name, x) in [("drift_z_on", c.drift_z_on), ("drift_z_off", c.drift_z_off)] {
            if !x.is_finite() {
                return Err(invalid(name, format!("must be finite, got {x}")));
            }
        }
        if c.drift_z_off > c.drift_z_on {
            return Err(invalid(
                "drift_z_off",
                format!(
                    "drift_z_off {} > drift_z_on {} (the band would never close)",
                    c.drift_z_off, c.drift_z_on
                ),
            ));
        }
        if !(0.0..1.0).contains(&c.drift_beta) {
            return Err(invalid(
                "drift_beta",
                format!("must be in [0, 1), got {}", c.drift_beta),
            ));
        }
        finite_pos("kappa", c.kappa)?;
        finite_nonneg("eta_hysteresis", c.eta_hysteresis)?;
        if c.hold_steps > crate::online::batch::MAX_STEP {
            return Err(invalid(
                "hold_steps",
                format!("must be ≤ 2^62, got {}", c.hold_steps),
            ));
        }
        if c.block_steps == 0 || c.block_steps > 1 << 40 {
            return Err(invalid(
                "block_steps",
                format!("must be in 1..=2^40, got {}", c.block_steps),
            ));
        }
        if !(c.noise_ratio_on.is_finite() && c.noise_ratio_on >= 1.0) {
            return Err(invalid(
                "noise_ratio_on",
                format!(
                    "must be finite and ≥ 1 (a ratio of variances), got {}",
                    c.noise_ratio_on
                ),
            ));
        }
        finite_pos("clip_max", c.clip_max)?;
        if c.min_samples == 0 {
            return Err(invalid("min_samples", "must be ≥ 1"));
        }
        if c.minibatch > 1_000_000 {
            return Err(invalid(
                "minibatch",
                "must be ≤ 1000000 (0 = all eligible keys)",
            ));
        }
        finite_nonneg("lipschitz_scale", c.lipschitz_scale)?;
        finite_nonneg("gap_epsilon", c.gap_epsilon)?;
        finite_pos("delta", c.delta)?;
        unit_interval("key_quantile", c.key_quantile)?;
        unit_interval("gap_quantile", c.gap_quantile)?;
        finite_pos("eta0", c.eta0)?;
        for (name, x) in [
            ("eta_range", c.eta_range),
            ("eta_range_down", c.eta_range_down),
        ] {
            if !(x.is_finite() && (1.0..=1e3).contains(&x)) {
                return Err(invalid(name, format!("must be in [1, 1000], got {x}")));
            }
        }
        finite_nonneg("eta_min", c.eta_min)?;
        finite_nonneg("eta_max", c.eta_max)?;
        // min > max with the base below the max: the min is at fault; otherwise the base is
        // outside a bound that was sent (the other one was derived from the base).
        if c.eta_min > c.eta_max && c.eta0 <= c.eta_max {
            return Err(invalid(
                "eta_min",
                format!("eta_min {} > eta_max {}", c.eta_min, c.eta_max),
            ));
        }
        outside("eta0", c.eta0, "eta", c.eta_min, c.eta_max)?;
        finite_pos("nu0", c.nu0)?;
        finite_nonneg("nu_min", c.nu_min)?;
        finite_nonneg("nu_max", c.nu_max)?;
        if c.nu_min > c.nu_max && c.nu0 <= c.nu_max {
            return Err(invalid(
                "nu_min",
                format!("nu_min {} > nu_max {}", c.nu_min, c.nu_max),
            ));
        }
        outside("nu0", c.nu0, "nu", c.nu_min, c.nu_max)?;
        finite_nonneg("lambda0", c.lambda0)?;
        finite_nonneg("lambda_max", c.lambda_max)?;
        if c.lambda0 > c.lambda_max {
            return Err(invalid(
                "lambda0",
                format!("lambda0 {} > lambda_max {}", c.lambda0, c.lambda_max),
            ));
        }
        for (name, x) in [
            ("alpha1", c.alpha1),
            ("alpha2", c.alpha2),
            ("beta1", c.beta1),
            ("beta2", c.beta2),
            ("c1", c.c1),
            ("c2", c.c2),
            ("g1", c.g1),
            ("g2", c.g2),
            ("g3", c.g3),
            ("regime_pl", c.regime_pl),
            ("regime_curv", c.regime_curv),
            ("regime_kink", c.regime_kink),
        ] {
            finite_nonneg(name, x)?;
        }
        if c.depth0 > c.depth_max {
            return Err(invalid(
                "depth0",
                format!("depth0 {} > depth_max {}", c.depth0, c.depth_max),
            ));
        }
        if c.budget0 > c.budget_max {
            return Err(invalid(
                "budget0",
                format!("budget0 {} > budget_max {}", c.budget0, c.budget_max),
            ));
        }
        if !(0.0..1.0).contains(&c.gamma) {
            return Err(invalid(
                "gamma",
                format!("must be in [0, 1), got {}", c.gamma),
            ));
        }
        if c.transitions_per_step == 0 || c.transitions_per_step > 1_000_000 {
            return Err(invalid("transitions_per_step", "must be in 1..=1000000"));
        }
        match &c.features {
            Features::Tabular(t) => {
                for (name, n) in [
                    ("features.tabular.n_states", t.n_states),
                    ("features.tabular.n_actions", t.n_actions),
                ] {
                    if let Some(n) = n {
                        if n == 0 || n > 1 << 32 {
                            return Err(invalid(name, format!("must be in 1..=2^32, got {n}")));
                        }
                    }
                }
            }
            Features::Vector(v) => {
                dim_ok("features.vector.dim", v.dim)?;
                if let Some(d) = v.state_dim {
                    dim_ok("features.vector.state_dim", d)?;
                }
                if let Some(d) = v.action_dim {
                    dim_ok("features.vector.action_dim", d)?;
                }
                match v.keying {
                    Some(Keying::Grid(w)) => finite_pos("features.vector.keying.grid", w)?,
                    Some(Keying::Simhash(bits)) if bits == 0 || bits > 64 => {
                        return Err(invalid(
                            "features.vector.keying.simhash",
                            format!("bits must be in 1..=64, got {bits}"),
                        ));
                    }
                    Some(Keying::Simhash(_)) | None => {}
                }
                if v.action_dim.is_some() && v.keying.is_none() {
                    return Err(invalid(
                        "features.vector.action_dim",
                        "continuous actions need a `keying` quantiser to be keyed",
                    ));
                }
                if let Some(PhiMap::RandomFeatures(m)) = v.phi_map {
                    dim_ok("features.vector.phi_map.random_features", m)?;
                }
            }
        }
        Ok(())
    }

    /// The most transitions the windows can hold at once: 2·w1 + h steps (the windows plus the
    /// steps pending until the next tick) at `transitions_per_step` each.
    pub fn window_capacity(&self) -> u64 {
        (2 * self.w1 + self.h) * self.transitions_per_step
    }

    /// An upper bound of the bytes this session's state can grow to (`memory_bytes` in its
    /// detail), reserved at creation: full windows in which every stored transition has its
    /// own key and (tabular) its own next state, unless the declared `n_states` and
    /// `n_actions` allow fewer, and the tracking signal's reference variances for every key it
    /// may remember. History is counted by the store.
    pub fn memory_estimate_bytes(&self) -> u64 {
        let rows = self.window_capacity();
        // Fixed matrices: the random-feature map and the simhash projections.
        let fixed = match &self.features {
            Features::Vector(v) => {
                let map = match v.phi_map {
                    Some(PhiMap::RandomFeatures(m)) => (m * (v.dim + 1) * 8) as u64,
                    None => 0,
                };
                let proj = match v.keying {
                    Some(Keying::Simhash(bits)) => {
                        bits as u64 * (v.state_dim() + v.action_dim.unwrap_or(0)) as u64 * 8
                    }
                    _ => 0,
                };
                map + proj
            }
            Features::Tabular(_) => 0,
        };
        // How many keys and (key, next state) pairs can be live at once, and how many keys the
        // tracking signal may ever see eligible.
        let (tabular, width, key_space, pair_space) = match &self.features {
            Features::Tabular(t) => match (t.n_states, t.n_actions) {
                (Some(s), Some(a)) => {
                    let keys = s.saturating_mul(a);
                    (true, 0, keys, keys.saturating_mul(s))
                }
                _ => (true, 0, u64::MAX, u64::MAX),
            },
            Features::Vector(v) => (false, v.phi_dim(), u64::MAX, u64::MAX),
        };
        let windows = Windows::memory_bound(
            tabular,
            width,
            rows,
            rows.min(key_space),
            rows.min(pair_space),
        );
        let tracker = Tracker::heap_bytes_bound(key_space);
        let curvature_lag = (self.w2 / self.h + 2) * 16;
        let session = std::mem::size_of::<Session>() as u64;
        windows + tracker + fixed + curvature_lag + session + 4096
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(json: &str) -> SessionConfigInput {
        serde_json::from_str(json).expect("valid config JSON")
    }

    #[test]
    fn an_empty_input_resolves_to_the_paper_defaults() {
        let c = SessionConfig::resolve(&SessionConfigInput::default()).unwrap();
        assert_eq!((c.w1, c.w2, c.h), (5000, 15000, 1000));
        assert_eq!(c.preset, Preset::Paper);
        assert_eq!(c.drift_estimator, DriftEstimator::Plain);
        assert_eq!(c.key_aggregate, KeyAggregate::Max);
        assert_eq!(c.gap_aggregate, GapAggregate::Min);
        assert_eq!(c.gap_scale, GapScale::Absolute);
        assert_eq!(c.normalize, Normalize::None);
        assert_eq!(c.features, Features::Tabular(TabularFeatures::default()));
        assert_eq!(c.eta0, 3e-4);
        assert_eq!(c.beta2, 0.01);
        assert_eq!(c.g3, 0.05);
    }

    #[test]
    fn the_robust_preset_switches_five_choices_and_explicit_fields_override_it() {
        let c = SessionConfig::resolve(&input(r#"{"preset":"robust"}"#)).unwrap();
        assert_eq!(c.drift_estimator, DriftEstimator::Debiased);
        assert_eq!(c.key_aggregate, KeyAggregate::Mean);
        assert_eq!(c.gap_aggregate, GapAggregate::Quantile);
        assert_eq!(c.gap_scale, GapScale::Relative);
        assert_eq!(c.normalize, Normalize::Warmup);
        let c = SessionConfig::resolve(&input(
            r#"{"preset":"robust","key_aggregate":"max","normalize":"zscore"}"#,
        ))
        .unwrap();
        assert_eq!(c.key_aggregate, KeyAggregate::Max);
        assert_eq!(c.normalize, Normalize::Zscore);
        assert_eq!(c.drift_estimator, DriftEstimator::Debiased);
    }

    #[test]
    fn features_accept_the_bare_name_and_the_tagged_objects() {
        let c = input(r#"{"features":"tabular"}"#);
        assert_eq!(c.features, Some(Features::default()));
        let c = input(r#"{"features":{"tabular":{"n_states":10}}}"#);
        assert_eq!(
            c.features,
            Some(Features::Tabular(TabularFeatures {
                n_states: Some(10),
                n_actions: None
            }))
        );
        let c = input(
            r#"{"features":{"vector":{"dim":4,"keying":{"grid":0.5},"phi_map":{"random_features":16},"action_dim":2}}}"#,
        );
        let Some(Features::Vector(v)) = c.features else {
            panic!("vector features")
        };
        assert_eq!(v.keying, Some(Keying::Grid(0.5)));
        assert_eq!(v.phi_dim(), 16);
        assert_eq!(v.action_dim, Some(2));
        assert!(serde_json::from_str::<SessionConfigInput>(r#"{"features":"vectorish"}"#).is_err());
        let err =
            serde_json::from_str::<SessionConfigInput>(r#"{"features":{"vector":{"dims":3}}}"#)
                .unwrap_err()
                .to_string();
        assert!(err.contains("dims"), "{err}");
    }

    #[test]
    fn a_resolved_config_round_trips_through_json() {
        let c = SessionConfig::resolve(&input(
            r#"{"features":{"vector":{"dim":3,"keying":{"simhash":8}}}}"#,
        ))
        .unwrap();
        let back: SessionConfig =
            serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }

    fn refused_field(json: &str) -> String {
        match SessionConfig::resolve(&input(json)) {
            Err(OnlineError::InvalidConfig { field, .. }) => field,
            other => panic!("expected InvalidConfig for {json}, got {other:?}"),
        }
    }

    #[test]
    fn inconsistent_configs_are_refused_naming_the_field() {
        assert_eq!(refused_field(r#"{"w2":1500}"#), "w2");
        assert_eq!(refused_field(r#"{"ema_beta":1.0}"#), "ema_beta");
        assert_eq!(refused_field(r#"{"ema_beta":-0.1}"#), "ema_beta");
        assert_eq!(refused_field(r#"{"eta_min":1.0}"#), "eta_min");
        assert_eq!(refused_field(r#"{"nu_min":1.0}"#), "nu_min");
        assert_eq!(refused_field(r#"{"hysteresis":0}"#), "hysteresis");
        assert_eq!(refused_field(r#"{"hysteresis":-1}"#), "hysteresis");
        assert_eq!(refused_field(r#"{"h":0}"#), "h");
        assert_eq!(refused_field(r#"{"w1":0}"#), "w1");
        assert_eq!(refused_field(r#"{"delta":0}"#), "delta");
        assert_eq!(refused_field(r#"{"depth0":40}"#), "depth0");
        assert_eq!(refused_field(r#"{"budget0":4000}"#), "budget0");
        assert_eq!(
            refused_field(r#"{"lambda0":1,"lambda_max":0.5}"#),
            "lambda0"
        );
        assert_eq!(refused_field(r#"{"eta0":0.1,"eta_max":0.01}"#), "eta0");
        assert_eq!(
            refused_field(r#"{"nu0":0.1,"nu_min":0.5,"nu_max":1}"#),
            "nu0"
        );
        assert_eq!(
            refused_field(r#"{"drift_z_on":1,"drift_z_off":2}"#),
            "drift_z_off"
        );
        assert_eq!(refused_field(r#"{"eta_range":0.5}"#), "eta_range");
        assert_eq!(refused_field(r#"{"gamma":1}"#), "gamma");
        assert_eq!(refused_field(r#"{"min_samples":0}"#), "min_samples");
        assert_eq!(refused_field(r#"{"key_quantile":1.5}"#), "key_quantile");
        assert_eq!(
            refused_field(r#"{"features":{"vector":{"dim":0}}}"#),
            "features.vector.dim"
        );
        assert_eq!(
            refused_field(r#"{"features":{"vector":{"dim":3,"keying":{"simhash":65}}}}"#),
            "features.vector.keying.simhash"
        );
        assert_eq!(
            refused_field(r#"{"features":{"vector":{"dim":3,"keying":{"grid":0}}}}"#),
            "features.vector.keying.grid"
        );
        assert_eq!(
            refused_field(r#"{"features":{"vector":{"dim":3,"action_dim":2}}}"#),
            "features.vector.action_dim"
        );
    }

    #[test]
    fn bounds_not_sent_move_around_the_base_and_are_reported() {
        let paper = SessionConfig::resolve(&input(r#"{"eta0":0.14,"lambda0":1}"#)).unwrap();
        assert_eq!((paper.eta_max, paper.lambda_max), (0.14, 100.0));
        assert!((paper.eta_min - 0.014).abs() < 1e-15);
        // ν's base was not sent: its bounds are the literal defaults and not reported.
        assert_eq!((paper.nu_min, paper.nu_max), (2.5e-4, 5e-3));
        let fields: Vec<&str> = paper
            .derived_bounds(&input(r#"{"eta0":0.14,"lambda0":1}"#))
            .iter()
            .map(|d| d.field)
            .collect();
        assert_eq!(fields, ["eta_min", "eta_max", "lambda_max"]);
        let tracking =
            SessionConfig::resolve(&input(r#"{"preset":"tracking","eta0":0.1}"#)).unwrap();
        // Tabular: the Bellman law's range [η0/4, 4·η0]; vector sessions: never below base
        // unless a noise response is asked for.
        assert_eq!((tracking.eta_min, tracking.eta_max), (0.025, 0.4));
        assert_eq!(tracking.eta_range_down, 2.0);
        let vector = SessionConfig::resolve(&input(
            r#"{"preset":"tracking","eta0":0.1,"features":{"vector":{"dim":2}}}"#,
        ))
        .unwrap();
        assert_eq!((vector.eta_range_down, vector.eta_range), (1.0, 1.0));
        assert_eq!((vector.eta_min, vector.eta_max), (0.1, 0.1));
        let noisy = SessionConfig::resolve(&input(
            r#"{"preset":"tracking","eta0":0.1,"eta_range_down":2,"features":{"vector":{"dim":2}}}"#,
        ))
        .unwrap();
        assert_eq!((noisy.eta_min, noisy.eta_max), (0.05, 0.1));
        let rising = SessionConfig::resolve(&input(
            r#"{"preset":"tracking","eta0":0.1,"eta_range":4,"features":{"vector":{"dim":2}}}"#,
        ))
        .unwrap();
        assert_eq!((rising.eta_min, rising.eta_max), (0.1, 0.4));
        // The paper's policy keeps its own defaults for vector sessions.
        let paper =
            SessionConfig::resolve(&input(r#"{"eta0":0.1,"features":{"vector":{"dim":2}}}"#))
                .unwrap();
        assert_eq!((paper.eta_range, paper.eta_range_down), (4.0, 2.0));
        let windows = SessionConfig::resolve(&input(
            r#"{"preset":"tracking","eta0":0.1,"magnitude":"windows"}"#,
        ))
        .unwrap();
        assert_eq!((windows.eta_min, windows.eta_max), (0.05, 0.4));
        assert_eq!(tracking.magnitude, Magnitude::Bellman);
        // A resolved config stored before the field existed ran the windows law.
        let mut stored = serde_json::to_value(&tracking).unwrap();
        assert_eq!(stored["magnitude"], "bellman");
        let back: SessionConfig = serde_json::from_value(stored.clone()).unwrap();
        assert_eq!(back, tracking);
        stored.as_object_mut().unwrap().remove("magnitude");
        let old: SessionConfig = serde_json::from_value(stored).unwrap();
        assert_eq!(old.magnitude, Magnitude::Windows);
        assert_eq!((tracking.nu_min, tracking.nu_max), (5e-3, 5e-3));
        assert_eq!(tracking.lambda_max, 1e-4);
        assert_eq!(tracking.minibatch, 0);
        assert_eq!(tracking.policy, Policy::Tracking);
        // A bound that was sent wins.
        let sent =
            SessionConfig::resolve(&input(r#"{"preset":"tracking","eta0":0.1,"eta_max":0.2}"#))
                .unwrap();
        assert_eq!(sent.eta_max, 0.2);
    }

    #[test]
    fn unknown_fields_are_refused() {
        assert!(serde_json::from_str::<SessionConfigInput>(r#"{"w3":1}"#).is_err());
    }

    #[test]
    fn the_memory_estimate_grows_with_the_window_and_the_feature_dim() {
        let small = SessionConfig::resolve(&input(r#"{"w1":100,"h":100}"#)).unwrap();
        let big = SessionConfig::resolve(&input(r#"{"w1":10000,"h":100}"#)).unwrap();
        // Capacities 300 and 20,100 rows: each row more is at least a ring row and a key's
        // accumulators (the tracking signal's references are the same bound for both).
        let per_row = 24 + std::mem::size_of::<crate::online::window::KeyAcc>() as u64;
        assert!(big.memory_estimate_bytes() - small.memory_estimate_bytes() > 19_800 * per_row);
        let vec = SessionConfig::resolve(&input(r#"{"features":{"vector":{"dim":64}}}"#)).unwrap();
        let tab = SessionConfig::resolve(&SessionConfigInput::default()).unwrap();
        // The φ ring alone: 11,000 rows of 64 doubles.
        assert!(vec.memory_estimate_bytes() - tab.memory_estimate_bytes() > 11_000 * 64 * 8);
    }
}
