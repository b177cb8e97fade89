//! Helpers of the real-socket API tests: session creation, batch posting, and a seeded generator
//! of tabular streams whose drift is known in closed form.

#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

pub use crate::common::{spawn_app, spawn_app_with, TestApp};

/// One tabular transition with an explicit step.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub t: u64,
    pub s: u64,
    pub a: u64,
    pub r: f64,
    pub s_next: u64,
}

pub fn batch_json(transitions: &[Transition]) -> Value {
    json!({
        "t": transitions.iter().map(|x| x.t).collect::<Vec<_>>(),
        "s": transitions.iter().map(|x| x.s).collect::<Vec<_>>(),
        "a": transitions.iter().map(|x| x.a).collect::<Vec<_>>(),
        "r": transitions.iter().map(|x| x.r).collect::<Vec<_>>(),
        "s_next": transitions.iter().map(|x| x.s_next).collect::<Vec<_>>(),
    })
}

pub fn transition_json(x: &Transition) -> Value {
    json!({"t": x.t, "s": x.s, "a": x.a, "r": x.r, "s_next": x.s_next})
}

/// A deterministic cycle over `n` states: s → s+1 whatever the action, and action
/// `(t / n) % 2`. Every key (s, a) then recurs with period 2n, so any window of w1 consecutive
/// steps (w1 a multiple of 2n) holds each key exactly w1/(2n) times, the next-state distribution of
/// a key never changes (ΔP = 0), and with reward `reward(t)` the per-key window means are exact.
pub fn cycle_stream(n: u64, steps: u64, reward: impl Fn(u64) -> f64) -> Vec<Transition> {
    (1..=steps)
        .map(|t| {
            let s = t % n;
            Transition {
                t,
                s,
                a: (t / n) % 2,
                r: reward(t),
                s_next: (s + 1) % n,
            }
        })
        .collect()
}

/// A stationary, noisy stream: uniform random actions, a random next state, noisy rewards.
pub fn noisy_stream(n: u64, actions: u64, steps: u64, seed: u64, drift: f64) -> Vec<Transition> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = 0;
    (1..=steps)
        .map(|t| {
            let a = rng.random_range(0..actions);
            let s_next = if rng.random_bool(0.8) {
                (s + a + 1) % n
            } else {
                rng.random_range(0..n)
            };
            let r =
                (s as f64) * 0.1 + a as f64 * 0.05 + drift * t as f64 + rng.random_range(-0.5..0.5);
            let x = Transition { t, s, a, r, s_next };
            s = s_next;
            x
        })
        .collect()
}

/// Independent reference for the raw reward proxy Δr∞ at tick `tick` (SPEC §1.3) with every
/// eligible key in B_t (`minibatch = 0`): max over keys with ≥ `min_samples` samples in both
/// windows of |mean reward in (t−w1, t] − mean reward in (t−2w1, t−w1]|. `None` if no key is
/// eligible.
pub fn reference_dr(stream: &[Transition], tick: u64, w1: u64, min_samples: usize) -> Option<f64> {
    use std::collections::BTreeMap;
    let mut windows: BTreeMap<(u64, u64), ([f64; 2], [usize; 2])> = BTreeMap::new();
    for x in stream.iter().filter(|x| x.t <= tick && x.t + 2 * w1 > tick) {
        let w = usize::from(x.t + w1 <= tick);
        let entry = windows.entry((x.s, x.a)).or_default();
        entry.0[w] += x.r;
        entry.1[w] += 1;
    }
    windows
        .values()
        .filter(|(_, n)| n[0] >= min_samples && n[1] >= min_samples)
        .map(|(sum, n)| (sum[0] / n[0] as f64 - sum[1] / n[1] as f64).abs())
        .reduce(f64::max)
}

impl TestApp {
    pub async fn create(&self, body: Value) -> Value {
        let response = self
            .client
            .post(self.url("/v1/sessions"))
            .json(&body)
            .send()
            .await
            .expect("request sent");
        let status = response.status();
        let body: Value = response.json().await.expect("JSON body");
        assert_eq!(status, 201, "create failed: {body}");
        body
    }

    pub async fn post_json(&self, path: &str, body: &Value) -> (u16, Value) {
        let response = self
            .client
            .post(self.url(path))
            .json(body)
            .send()
            .await
            .expect("request sent");
        let status = response.status().as_u16();
        (status, response.json().await.expect("JSON body"))
    }

    /// POST raw bytes with a content type, for bodies serde_json would not produce.
    pub async fn post_raw(&self, path: &str, content_type: &str, body: Vec<u8>) -> (u16, Value) {
        let response = self
            .client
            .post(self.url(path))
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .expect("request sent");
        let status = response.status().as_u16();
        let text = response.text().await.expect("body");
        let value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("not JSON: {text}"));
        (status, value)
    }

    pub async fn get_json(&self, path: &str) -> (u16, Value) {
        let response = self
            .client
            .get(self.url(path))
            .send()
            .await
            .expect("request sent");
        let status = response.status().as_u16();
        (status, response.json().await.expect("JSON body"))
    }

    pub async fn ingest(&self, id: &str, transitions: &[Transition]) -> Value {
        let (status, body) = self
            .post_json(
                &format!("/v1/sessions/{id}/transitions"),
                &batch_json(transitions),
            )
            .await;
        assert_eq!(status, 200, "ingest failed: {body}");
        body
    }

    pub async fn history(&self, id: &str) -> Vec<Value> {
        let (status, body) = self.get_json(&format!("/v1/sessions/{id}/history")).await;
        assert_eq!(status, 200, "history failed: {body}");
        body["entries"].as_array().expect("entries").clone()
    }

    pub async fn schedule(&self, id: &str) -> Value {
        let (status, body) = self.get_json(&format!("/v1/sessions/{id}/schedule")).await;
        assert_eq!(status, 200, "schedule failed: {body}");
        body
    }
}

pub fn f(value: &Value) -> f64 {
    value
        .as_f64()
        .unwrap_or_else(|| panic!("expected a number, got {value}"))
}

/// SPEC §1.4 formulas with the default sensitivities, from an entry's smoothed proxies.
pub fn expected_eta(config: &Value, pl: f64, curv: f64) -> f64 {
    let eta = f(&config["eta0"]) / (1.0 + f(&config["alpha1"]) * pl + f(&config["alpha2"]) * curv);
    eta.clamp(f(&config["eta_min"]), f(&config["eta_max"]))
}

pub fn expected_lambda(config: &Value, pl: f64, curv: f64) -> f64 {
    (f(&config["lambda0"]) * (1.0 + f(&config["c1"]) * pl + f(&config["c2"]) * curv.sqrt()))
        .min(f(&config["lambda_max"]))
}

pub fn expected_budget(config: &Value, pl: f64, curv: f64) -> f64 {
    (f(&config["budget0"]) * (1.0 + f(&config["g1"]) * pl + f(&config["g2"]) * curv))
        .round()
        .min(f(&config["budget_max"]))
}

pub fn expected_nu(config: &Value, kink: f64, gap: Option<f64>) -> f64 {
    let delta = f(&config["delta"]);
    let inverse_gap = gap.map_or(0.0, |g| 1.0 / g.max(delta));
    let nu = f(&config["nu0"])
        / (1.0 + f(&config["beta1"]) * kink * (1.0 + f(&config["beta2"]) * inverse_gap));
    nu.clamp(f(&config["nu_min"]), f(&config["nu_max"]))
}

pub fn expected_depth(config: &Value, pl: f64, curv: f64, kink: f64, gap: Option<f64>) -> f64 {
    let delta = f(&config["delta"]);
    let inverse_gap = gap.map_or(0.0, |g| 1.0 / g.max(delta));
    (f(&config["depth0"])
        + f(&config["g1"]) * (1.0 + pl)
        + f(&config["g2"]) * (1.0 + curv).sqrt()
        + f(&config["g3"]) * kink * inverse_gap)
        .round()
        .min(f(&config["depth_max"]))
}

pub fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}
