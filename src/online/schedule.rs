//! The schedule object of SPEC §1.4/§1.6 and the per-tick history entry. Field names are part of
//! the wire contract.
//!
//! The formulas (SPEC §1.4 step 3, paper §5.2 and Alg. 1–2) are pure functions of the config,
//! the smoothed proxies and the gap, so they are tested on hand-computed values. Every output is
//! finite and inside its bounds because the smoothed proxies are clipped to [0, clip_max], the
//! gap is floored at δ > 0 and every sensitivity is a finite non-negative number (validated).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::online::config::{EtaDirection, SessionConfig};

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct Schedule {
    /// 0 is the base schedule; bumped at every applied update.
    pub version: u64,
    /// The session's current step.
    pub step: u64,
    /// The next step at which proxies will be evaluated.
    pub next_tick: u64,
    pub eta: f64,
    pub nu: f64,
    pub lambda: f64,
    pub depth: u32,
    pub budget: u32,
    pub multipliers: Multipliers,
    pub proxies: ProxyReport,
    pub geometric_load: f64,
    pub regime: Regime,
    pub warming_up: bool,
    /// Steps since the gap was last measured; null while the gap is unknown.
    pub gap_age: Option<u64>,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct Multipliers {
    pub eta: f64,
    pub nu: f64,
    pub lambda: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct ProxyReport {
    pub raw: RawProxies,
    pub smoothed: SmoothedProxies,
    /// The unitless drift signal of the `tracking` policy (computed under every policy).
    pub drift: crate::online::tracking::DriftSignal,
}

/// Raw proxies at the latest tick; `None` (null) where undefined (SPEC §1.3).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct RawProxies {
    pub dr: Option<f64>,
    pub dp: Option<f64>,
    pub pl: Option<f64>,
    pub curv: Option<f64>,
    pub gap: Option<f64>,
    pub kink: f64,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct SmoothedProxies {
    pub pl: f64,
    pub curv: f64,
    pub kink: f64,
}

/// The paper's rule-of-thumb regime label (App. B).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Hash, ToSchema)]
pub enum Regime {
    #[serde(rename = "stationary")]
    Stationary,
    #[serde(rename = "length")]
    Length,
    #[serde(rename = "curvature")]
    Curvature,
    #[serde(rename = "kink")]
    Kink,
    #[serde(rename = "length+kink")]
    LengthKink,
}

impl Regime {
    pub fn as_str(self) -> &'static str {
        match self {
            Regime::Stationary => "stationary",
            Regime::Length => "length",
            Regime::Curvature => "curvature",
            Regime::Kink => "kink",
            Regime::LengthKink => "length+kink",
        }
    }
}

/// The schedule as it stood after a tick, plus the tick and whether that tick changed it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct HistoryEntry {
    pub tick: u64,
    pub applied: bool,
    #[serde(flatten)]
    pub schedule: Schedule,
}

/// The five scheduled hyperparameters.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
pub struct Params {
    pub eta: f64,
    pub nu: f64,
    pub lambda: f64,
    pub depth: u32,
    pub budget: u32,
}

/// 1 / max(gap, δ), and 0 while the gap is unknown (SPEC §1.3).
pub fn inverse_gap(config: &SessionConfig, gap: Option<f64>) -> f64 {
    gap.map_or(0.0, |g| 1.0 / g.max(config.delta))
}

fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    x.max(lo).min(hi)
}

/// SPEC §1.4 step 3 at smoothed proxies `x` and gap `gap` (round = nearest, half away from 0).
pub fn compute_params(config: &SessionConfig, x: &SmoothedProxies, gap: Option<f64>) -> Params {
    let c = config;
    let inv_gap = inverse_gap(c, gap);
    let drive = 1.0 + c.alpha1 * x.pl + c.alpha2 * x.curv;
    let eta = match c.eta_direction {
        EtaDirection::Down => c.eta0 / drive,
        EtaDirection::Up => c.eta0 * drive,
    };
    let nu = c.nu0 / (1.0 + c.beta1 * x.kink * (1.0 + c.beta2 * inv_gap));
    let lambda = (c.lambda0 * (1.0 + c.c1 * x.pl + c.c2 * x.curv.sqrt())).min(c.lambda_max);
    let depth = (c.depth0 as f64
        + c.g1 * (1.0 + x.pl)
        + c.g2 * (1.0 + x.curv).sqrt()
        + c.g3 * x.kink * inv_gap)
        .round()
        .min(c.depth_max as f64);
    let budget = (c.budget0 as f64 * (1.0 + c.g1 * x.pl + c.g2 * x.curv))
        .round()
        .min(c.budget_max as f64);
    Params {
        eta: clip(eta, c.eta_min, c.eta_max),
        nu: clip(nu, c.nu_min, c.nu_max),
        lambda,
        // Both are finite and in [0, cap] (every term is ≥ 0); `as` cannot wrap.
        depth: depth as u32,
        budget: budget as u32,
    }
}

/// η/η0, ν/ν0, λ/λ0 for trainers that keep their own base schedule (λ0 = 0 reads 1).
pub fn multipliers(config: &SessionConfig, p: &Params) -> Multipliers {
    Multipliers {
        eta: p.eta / config.eta0,
        nu: p.nu / config.nu0,
        lambda: if config.lambda0 > 0.0 {
            p.lambda / config.lambda0
        } else {
            1.0
        },
    }
}

/// L = PL̃/(1−γ)² + Curṽ/(1−γ)³ + Kink̃/max(gap, δ) (SPEC §1.4 step 4, Theorem 4.4's shape).
pub fn geometric_load(config: &SessionConfig, x: &SmoothedProxies, gap: Option<f64>) -> f64 {
    let one_minus = 1.0 - config.gamma;
    x.pl / (one_minus * one_minus)
        + x.curv / (one_minus * one_minus * one_minus)
        + x.kink * inverse_gap(config, gap)
}

/// The paper's rule of thumb (App. B): imminent switches (Kink̃ ≥ `regime_kink`) dominate, with
/// `length+kink` when the path is also long; otherwise the larger of length (PL̃ ≥ `regime_pl`)
/// and curvature (Curṽ ≥ `regime_curv`, and Curṽ ≥ PL̃ when both are over) names the regime.
pub fn regime(config: &SessionConfig, x: &SmoothedProxies) -> Regime {
    let long = x.pl >= config.regime_pl;
    let curved = x.curv >= config.regime_curv;
    let kinky = x.kink >= config.regime_kink;
    match (kinky, long, curved) {
        (true, true, _) => Regime::LengthKink,
        (true, false, _) => Regime::Kink,
        (false, true, true) if x.curv >= x.pl => Regime::Curvature,
        (false, true, _) => Regime::Length,
        (false, false, true) => Regime::Curvature,
        (false, false, false) => Regime::Stationary,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::online::config::SessionConfigInput;

    fn config(json: &str) -> SessionConfig {
        SessionConfig::resolve(&serde_json::from_str::<SessionConfigInput>(json).unwrap()).unwrap()
    }

    fn x(pl: f64, curv: f64, kink: f64) -> SmoothedProxies {
        SmoothedProxies { pl, curv, kink }
    }

    #[test]
    fn the_base_schedule_is_the_formulas_at_zero_with_the_gap_unknown() {
        let c = config("{}");
        let p = compute_params(&c, &x(0.0, 0.0, 0.0), None);
        assert_eq!(p.eta, 3e-4);
        assert_eq!(p.nu, 5e-3);
        assert_eq!(p.lambda, 1e-4);
        // round(8 + 1 + 1) = 10, B = B0.
        assert_eq!(p.depth, 10);
        assert_eq!(p.budget, 64);
    }

    #[test]
    fn every_formula_matches_a_hand_computation() {
        let c = config(
            r#"{"eta_max":1.0,"eta_min":0.0,"nu_min":0.0,"nu_max":1.0,"lambda_max":100.0,
                "eta0":1.0,"nu0":1.0,"lambda0":1.0,"alpha1":2.0,"alpha2":3.0,"beta1":1.0,
                "beta2":0.5,"c1":1.0,"c2":2.0,"depth0":4,"depth_max":100,"budget0":10,
                "budget_max":1000,"g1":1.0,"g2":2.0,"g3":0.1,"delta":0.01}"#,
        );
        let s = x(0.5, 4.0, 0.25);
        let p = compute_params(&c, &s, Some(0.2));
        // η = 1 / (1 + 2·0.5 + 3·4) = 1/14.
        assert!((p.eta - 1.0 / 14.0).abs() < 1e-15);
        // ν = 1 / (1 + 0.25·(1 + 0.5/0.2)) = 1 / 1.875.
        assert!((p.nu - 1.0 / 1.875).abs() < 1e-15);
        // λ = 1 + 0.5 + 2·2 = 5.5.
        assert!((p.lambda - 5.5).abs() < 1e-15);
        // D = round(4 + 1.5 + 2·√5 + 0.1·0.25/0.2) = round(10.097…) = 10.
        assert_eq!(p.depth, 10);
        // B = round(10·(1 + 0.5 + 8)) = 95.
        assert_eq!(p.budget, 95);
        // A gap below δ is floored: 1/max(0.001, 0.01) = 100.
        let p = compute_params(&c, &s, Some(0.001));
        assert!((p.nu - 1.0 / (1.0 + 0.25 * (1.0 + 50.0))).abs() < 1e-15);
        // D = round(4 + 1.5 + 4.472 + 0.1·0.25·100) = round(12.47) = 12.
        assert_eq!(p.depth, 12);
        let up = config(r#"{"eta_direction":"up","eta_max":1.0,"alpha1":2.0}"#);
        let p = compute_params(&up, &x(0.5, 0.0, 0.0), None);
        assert!((p.eta - 3e-4 * 2.0).abs() < 1e-18);
    }

    #[test]
    fn clips_and_caps_bound_the_schedule() {
        let c = config("{}");
        let p = compute_params(&c, &x(10.0, 10.0, 1.0), Some(0.0));
        assert_eq!(p.eta, c.eta_min.max(3e-4 / 21.0));
        assert_eq!(p.nu, (5e-3 / 12.0f64).max(c.nu_min));
        assert_eq!(p.lambda, (1e-4 * (1.0 + 10.0 + 10f64.sqrt())).min(1e-2));
        assert_eq!(p.depth, 32);
        assert_eq!(p.budget, 1024);
    }

    #[test]
    fn the_geometric_load_and_multipliers_follow_their_definitions() {
        let c = config(r#"{"gamma":0.9}"#);
        let s = x(0.1, 0.01, 0.5);
        let l = geometric_load(&c, &s, Some(0.25));
        assert!((l - (0.1 / 0.01 + 0.01 / 0.001 + 0.5 * 4.0)).abs() < 1e-9);
        assert!((geometric_load(&c, &s, None) - 20.0).abs() < 1e-9);
        let p = compute_params(&c, &s, None);
        let m = multipliers(&c, &p);
        assert_eq!(m.eta, p.eta / 3e-4);
        assert_eq!(m.lambda, p.lambda / 1e-4);
    }

    #[test]
    fn the_regime_label_follows_the_rule_of_thumb() {
        let c = config("{}");
        assert_eq!(regime(&c, &x(0.0, 0.0, 0.0)), Regime::Stationary);
        assert_eq!(regime(&c, &x(0.5, 0.05, 0.0)), Regime::Length);
        assert_eq!(regime(&c, &x(0.05, 0.5, 0.0)), Regime::Curvature);
        assert_eq!(regime(&c, &x(0.3, 0.5, 0.0)), Regime::Curvature);
        assert_eq!(regime(&c, &x(0.5, 0.3, 0.0)), Regime::Length);
        assert_eq!(regime(&c, &x(0.0, 0.0, 0.9)), Regime::Kink);
        assert_eq!(regime(&c, &x(0.5, 0.0, 0.9)), Regime::LengthKink);
    }
}
