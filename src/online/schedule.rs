//! The schedule object of SPEC §1.4/§1.6 and the per-tick history entry. Field names are part of
//! the wire contract.
//!
//! CONTRACT (skeleton): the online-core owner adds the schedule formulas here.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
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

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct Multipliers {
    pub eta: f64,
    pub nu: f64,
    pub lambda: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct ProxyReport {
    pub raw: RawProxies,
    pub smoothed: SmoothedProxies,
}

/// Raw proxies at the latest tick; `None` (null) where undefined (SPEC §1.3).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
pub struct RawProxies {
    pub dr: Option<f64>,
    pub dp: Option<f64>,
    pub pl: Option<f64>,
    pub curv: Option<f64>,
    pub gap: Option<f64>,
    pub kink: f64,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
pub struct SmoothedProxies {
    pub pl: f64,
    pub curv: f64,
    pub kink: f64,
}

/// The paper's rule-of-thumb regime label (App. B).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Hash)]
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
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct HistoryEntry {
    pub tick: u64,
    pub applied: bool,
    #[serde(flatten)]
    pub schedule: Schedule,
}
