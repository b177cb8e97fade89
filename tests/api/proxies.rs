//! The schedule reacts to the stream as SPEC §1.3–1.4 say, checked number by number against an
//! independent computation of the raw proxy and the schedule formulas.

use serde_json::{json, Value};

use crate::helpers::*;

const W1: u64 = 200;
const H: u64 = 50;

fn small_config(preset: &str) -> Value {
    json!({"preset": preset, "w1": W1, "w2": 100, "h": H, "min_samples": 8, "minibatch": 0})
}

/// Feed `stream` in batches of 500 and return (resolved config, history).
async fn run(app: &TestApp, config: Value, stream: &[Transition]) -> (Value, Vec<Value>) {
    let created = app.create(json!({"config": config})).await;
    let id = created["id"].as_str().expect("id").to_owned();
    for chunk in stream.chunks(500) {
        app.ingest(&id, chunk).await;
    }
    (created["config"].clone(), app.history(&id).await)
}

/// Check every history entry against the SPEC: raw Δr against the reference, PL = Δr + L_s·ΔP,
/// the EMA recursion of the smoothed proxies (normalize = none), and the schedule formulas at
/// each applied tick, held ticks keeping the previous values.
fn check_history(config: &Value, stream: &[Transition], history: &[Value]) {
    assert!(!history.is_empty(), "no ticks recorded");
    let beta = f(&config["ema_beta"]);
    let ls = f(&config["lipschitz_scale"]);
    let (mut pl, mut curv) = (0.0, 0.0);
    let mut previous: Option<&Value> = None;
    for entry in history {
        let tick = entry["tick"].as_u64().expect("tick");
        assert_eq!(tick % H, 0, "ticks are multiples of h");
        let raw = &entry["proxies"]["raw"];
        let expected = reference_dr(stream, tick, W1, 8);
        match expected {
            None => assert!(raw["dr"].is_null(), "tick {tick}: dr should be undefined"),
            Some(dr) => {
                assert!(
                    close(f(&raw["dr"]), dr, 1e-9),
                    "tick {tick}: dr {} vs reference {dr}",
                    raw["dr"]
                );
                let expect_pl = f(&raw["dr"]) + ls * f(&raw["dp"]);
                assert!(close(f(&raw["pl"]), expect_pl, 1e-12), "tick {tick}: pl");
                pl = beta * pl + (1.0 - beta) * f(&raw["pl"]);
            }
        }
        if !raw["curv"].is_null() {
            curv = beta * curv + (1.0 - beta) * f(&raw["curv"]);
        }
        let smoothed = &entry["proxies"]["smoothed"];
        let clip = f(&config["clip_max"]);
        assert!(
            close(f(&smoothed["pl"]), pl.min(clip), 1e-9),
            "tick {tick}: smoothed pl {} vs {pl}",
            smoothed["pl"]
        );
        assert!(
            close(f(&smoothed["curv"]), curv.min(clip), 1e-9),
            "tick {tick}: smoothed curv {} vs {curv}",
            smoothed["curv"]
        );
        if entry["applied"].as_bool().expect("applied") {
            let (spl, scurv) = (f(&smoothed["pl"]), f(&smoothed["curv"]));
            assert!(
                close(f(&entry["eta"]), expected_eta(config, spl, scurv), 1e-12),
                "tick {tick}: eta"
            );
            assert!(
                close(
                    f(&entry["lambda"]),
                    expected_lambda(config, spl, scurv),
                    1e-12
                ),
                "tick {tick}: lambda"
            );
            assert_eq!(
                f(&entry["budget"]),
                expected_budget(config, spl, scurv),
                "tick {tick}: budget"
            );
        } else if let Some(previous) = previous {
            for param in ["eta", "nu", "lambda", "depth", "budget", "version"] {
                assert_eq!(
                    entry[param], previous[param],
                    "tick {tick}: a held tick keeps {param}"
                );
            }
        }
        previous = Some(entry);
    }
}

#[tokio::test]
async fn a_reward_drift_makes_eta_fall_and_lambda_rise_by_the_formula() {
    let app = spawn_app().await;
    // Reward grows by 1e-3 per step: every key's window means differ by exactly 1e-3·w1 = 0.2.
    let stream = cycle_stream(4, 2000, |t| 1e-3 * t as f64);
    let (config, history) = run(&app, small_config("paper"), &stream).await;
    check_history(&config, &stream, &history);
    let last = history.last().expect("ticks");
    assert!(close(f(&last["proxies"]["raw"]["dr"]), 0.2, 1e-9));
    assert!(
        f(&last["proxies"]["raw"]["dp"]).abs() < 1e-12,
        "next states never change"
    );
    // The EMA of the reference Δr over the ticks (the first defined ticks see a partly filled
    // old window, so their Δr is not yet 0.2).
    let smoothed = history
        .iter()
        .filter_map(|e| reference_dr(&stream, e["tick"].as_u64().expect("tick"), W1, 8))
        .fold(0.0, |x, dr| 0.9 * x + 0.1 * dr);
    assert!(smoothed > 0.18, "smoothed reference {smoothed}");
    assert!(close(f(&last["proxies"]["smoothed"]["pl"]), smoothed, 1e-9));
    let eta0 = f(&config["eta0"]);
    let lambda0 = f(&config["lambda0"]);
    // η ≈ η0/1.19 and λ ≈ 1.19·λ0, at most one hysteresis step (0.05) behind the smoothed PL.
    assert!(
        f(&last["eta"]) < eta0 / 1.14,
        "eta {} did not fall",
        last["eta"]
    );
    assert!(
        f(&last["lambda"]) > lambda0 * 1.14,
        "lambda {} did not rise",
        last["lambda"]
    );
    assert!(last["version"].as_u64().expect("version") >= 2);
}

#[tokio::test]
async fn an_oscillating_drift_raises_curvature_and_the_budget() {
    let app = spawn_app().await;
    let stream = cycle_stream(4, 4000, |t| {
        (2.0 * std::f64::consts::PI * t as f64 / 800.0).sin()
    });
    let (config, history) = run(&app, small_config("paper"), &stream).await;
    check_history(&config, &stream, &history);
    let max_curv = history
        .iter()
        .filter_map(|e| e["proxies"]["raw"]["curv"].as_f64())
        .fold(0.0, f64::max);
    assert!(max_curv > 0.3, "raw curvature peaks at {max_curv}");
    let last = history.last().expect("ticks");
    assert!(
        f(&last["proxies"]["smoothed"]["curv"]) > 0.1,
        "smoothed curv {}",
        last["proxies"]["smoothed"]["curv"]
    );
    assert!(
        f(&last["budget"]) > f(&config["budget0"]) * 1.1,
        "budget {}",
        last["budget"]
    );
}

#[tokio::test]
async fn q_snapshots_with_small_gaps_make_nu_fall_and_depth_rise() {
    let app = spawn_app().await;
    let created = app.create(json!({"config": small_config("paper")})).await;
    let id = created["id"].as_str().expect("id").to_owned();
    let config = created["config"].clone();
    let stream = cycle_stream(4, 1000, |_| 0.0);
    // One snapshot per period, gap 0.003 on its closest state (below ε_gap = 0.01; above δ, and
    // chosen so that no D lands on a rounding boundary).
    for (k, chunk) in stream.chunks(H as usize).enumerate() {
        let t = k as u64 * H + 1;
        let snapshot = json!({"t": t, "q": [[1.0, 0.997, 0.0], [2.0, 1.0, 0.5]]});
        let (status, body) = app
            .post_json(&format!("/v1/sessions/{id}/q-snapshots"), &snapshot)
            .await;
        assert_eq!(status, 200, "{body}");
        assert!(close(f(&body["gap"]), 0.003, 1e-9), "gap {}", body["gap"]);
        assert_eq!(body["kink"], true);
        app.ingest(&id, chunk).await;
    }
    let history = app.history(&id).await;
    assert_eq!(history.len(), 20);
    let mut kink = 0.0;
    for entry in &history {
        let gap = f(&entry["proxies"]["raw"]["gap"]);
        assert!(close(gap, 0.003, 1e-9));
        assert_eq!(f(&entry["proxies"]["raw"]["kink"]), 1.0);
        kink = 0.9 * kink + 0.1;
        assert!(close(f(&entry["proxies"]["smoothed"]["kink"]), kink, 1e-9));
        if entry["applied"] == true {
            let s = &entry["proxies"]["smoothed"];
            let k = f(&s["kink"]);
            assert!(
                close(f(&entry["nu"]), expected_nu(&config, k, Some(gap)), 1e-12),
                "nu at {}",
                entry["tick"]
            );
            let depth = expected_depth(&config, f(&s["pl"]), f(&s["curv"]), k, Some(gap));
            assert_eq!(f(&entry["depth"]), depth, "depth at {}", entry["tick"]);
        }
    }
    let schedule = app.schedule(&id).await;
    // Kink̃ ≈ 0.88 (at most one hysteresis step behind): ν = ν0/(1 + Kink̃·(1 + 0.01/0.003))
    // ≈ ν0/4.8 and D = round(8 + 1 + 1 + 0.05·Kink̃/0.003) ≈ 25.
    assert!(
        f(&schedule["nu"]) < f(&config["nu0"]) / 4.0,
        "nu {}",
        schedule["nu"]
    );
    assert!(f(&schedule["depth"]) >= 23.0, "depth {}", schedule["depth"]);
    assert!(close(f(&schedule["proxies"]["raw"]["gap"]), 0.003, 1e-9));
}

#[tokio::test]
async fn a_stationary_stream_stays_at_the_base_schedule_under_robust() {
    let app = spawn_app().await;
    // 200 keys and ~20 samples per key and window: the visit-weighted mean over keys averages
    // the per-key noise down, and ticks 1,000 steps apart are only half-overlapping windows.
    // β = 0.95 and 40 warm-up ticks: measured with the defaults (β = 0.9, 20 ticks) on this
    // stream, Curv (|ΔPL_t − ΔPL_t'| of pure noise, a coefficient of variation ≈ 1) normalised by
    // its warm-up mean reached 0.12 = 2.4·Δ_hys and moved the schedule 5 times in 51 ticks,
    // while PL stayed at 0; PL alone is quiet at the defaults.
    let stream = noisy_stream(50, 4, 108_000, 7, 0.0);
    let config = json!({"preset": "robust", "w1": 4000, "w2": 2000, "h": 1000, "min_samples": 8, "ema_beta": 0.95, "warmup_ticks": 40});
    let (config, history) = run(&app, config, &stream).await;
    let last = history.last().expect("ticks");
    let hysteresis = f(&config["hysteresis"]);
    assert!(
        last["version"].as_u64().expect("version") <= 1,
        "version {}",
        last["version"]
    );
    for entry in &history {
        for proxy in ["pl", "curv", "kink"] {
            let value = f(&entry["proxies"]["smoothed"][proxy]);
            assert!(
                value < 2.0 * hysteresis,
                "tick {}: smoothed {proxy} = {value}",
                entry["tick"]
            );
        }
    }
    let eta0 = f(&config["eta0"]);
    assert!(
        f(&last["eta"]) > eta0 / (1.0 + 4.0 * hysteresis),
        "eta {}",
        last["eta"]
    );
    assert_eq!(last["regime"], "stationary");
}
