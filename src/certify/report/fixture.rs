//! Hand-made certificates for tests of the report and the job pool (the engine is not needed).
//!
//! The main fixture is a path on τ ∈ [0, 1] with knots at 0, 0.5 and 1, 17 evaluation points,
//! one kink at τ = 0.6 where the gap g(τ) = 0.5·|τ − 0.6| closes, the regular region
//! {g ≥ ξ = 0.01} = [0, 0.58] ∪ [0.62, 1], and tubes at two origins.

use serde_json::{json, Value};

use crate::certify::output::Certificate;

pub const XI: f64 = 0.01;

pub fn gap(tau: f64) -> f64 {
    0.5 * (tau - 0.6).abs()
}

pub fn certificate() -> Certificate {
    // Built through serde so fields the engine adds (all `#[serde(default)]`) need no edits here.
    let points: Vec<Value> = (0..=16)
        .map(|i| {
            let tau = f64::from(i) / 16.0;
            let speed = 0.2 + 0.1 * tau;
            json!({
                "tau": tau,
                "gap": gap(tau),
                "speed": speed,
                "speed_bound_resolvent": 2.0 * speed,
                "speed_bound_lemma": 20.0 * speed,
                "curvature": 0.1,
                "regular": gap(tau) >= XI,
            })
        })
        .collect();
    let interval = |tau0: f64, tau1: f64, true_drift: f64| {
        json!({
            "tau0": tau0,
            "tau1": tau1,
            "pl": 0.5 * (tau1 - tau0),
            "curv": 0.05 * (tau1 - tau0),
            "phi": if tau0 < 0.6 && 0.6 < tau1 { 0.2 } else { 0.0 },
            "theorem_bound": 800.0 * (tau1 - tau0),
            "resolvent_bound": 0.9 * (tau1 - tau0),
            "speed_integral": 0.25 * (tau1 - tau0),
            "true_drift": true_drift,
        })
    };
    let tube = |origin: f64, epsilon: f64, order: &str, half: f64| {
        json!({
            "origin": origin,
            "epsilon": epsilon,
            "order": order,
            "lower": (origin - half).max(0.0),
            "upper": (origin + half).min(1.0),
            "coverage": 1.0,
            "efficiency": 0.8,
        })
    };
    let tubes: Vec<Value> = [0.0, 1.0]
        .into_iter()
        .flat_map(|origin| {
            [0.1, 0.5].into_iter().flat_map(move |eps| {
                [
                    tube(origin, eps, "first", eps * 3.0),
                    tube(origin, eps, "first_bound", eps),
                    tube(origin, eps, "second", eps * 2.5),
                ]
            })
        })
        .collect();
    let value = json!({
        "meta": {
            "input_sha256": "ab".repeat(32),
            "engine_version": crate::certify::ENGINE_VERSION,
            "wall_ms": 12.5,
            "max_bellman_residual": 3e-13,
            "w1": "exact",
            "lipschitz_scale": 4.0,
            "gamma": 0.9,
            "n_states": 3,
            "n_actions": 2,
        },
        "summary": {
            "pl": 0.5,
            "curv": 0.05,
            "phi": 0.2,
            "theorem_bound": 800.0,
            "resolvent_bound": 0.9,
            "speed_integral": 0.25,
            "true_drift": 0.22,
            "n_kinks": 1,
            "regular_fraction": 0.96,
        },
        "points": points,
        "kinks": [{"tau": 0.6, "states": [0, 2], "from_action": 0, "to_action": 1, "phi": 0.2}],
        "regular_intervals": [[0.0, 0.58], [0.62, 1.0]],
        "segments": [interval(0.0, 0.5, 0.11), interval(0.5, 1.0, 0.115)],
        "prefixes": [interval(0.0, 0.5, 0.11), interval(0.0, 1.0, 0.22)],
        "tubes": tubes,
        "gap_safe": [{"origin": 0.0, "epsilon": 0.1, "certified": [0.0, 0.2], "verified": [0.0, 0.58]}],
    });
    serde_json::from_value(value).expect("the fixture matches the certificate's shape")
}

/// The same certificate with every kind of awkward number in it.
pub fn awkward_certificate() -> Certificate {
    let mut cert = certificate();
    cert.meta.engine_version = "<script>alert('x')</script> & \"friends\"".to_owned();
    cert.meta.wall_ms = f64::NAN;
    cert.summary.true_drift = 0.0;
    cert.summary.theorem_bound = f64::INFINITY;
    cert.points[0].speed = 0.0;
    cert.points[1].speed = f64::NAN;
    cert.points[2].gap = f64::INFINITY;
    cert.points[3].speed_bound_lemma = f64::NEG_INFINITY;
    cert.points[4].tau = f64::NAN;
    cert.points[5].gap = -1e300;
    cert.prefixes[0].true_drift = 0.0;
    cert.prefixes[1].theorem_bound = f64::NAN;
    cert.kinks[0].tau = f64::INFINITY;
    cert.regular_intervals.push([f64::NAN, 2.0]);
    cert.tubes[0].upper = f64::INFINITY;
    cert.tubes[1].coverage = f64::NAN;
    cert.findings.push("<b>bound</b> below & beyond".to_owned());
    cert
}
