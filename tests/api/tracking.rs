//! The `tracking` policy (docs/tracking.md) and the trainer-loop API over real HTTP: the schedule
//! stays exactly at base on stationary streams, does not change when rewards are scaled or
//! shifted, tracks a drift inside its safe range; a combined batch + snapshot counts the gap at
//! the tick of the batch's last step; bases outside bounds are never clipped silently.

use serde_json::{json, Value};

use crate::helpers::*;

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn tracking_config(eta0: f64) -> Value {
    json!({"preset": "tracking", "w1": 400, "w2": 800, "h": 100, "eta0": eta0,
           "features": {"tabular": {"n_states": 8, "n_actions": 2}}})
}

/// Noisy rewards whose per-key mean moves by `speed` per step after step `start`.
fn drifting_stream(steps: u64, seed: u64, speed: f64, start: u64) -> Vec<Transition> {
    let mut stream = noisy_stream(8, 2, steps, seed, 0.0);
    for x in &mut stream {
        x.r += speed * x.t.saturating_sub(start) as f64 * (1.0 + x.s as f64 / 8.0);
    }
    stream
}

async fn run(app: &TestApp, config: Value, stream: &[Transition]) -> (Value, Vec<Value>) {
    let created = app.create(json!({ "config": config })).await;
    let id = created["id"].as_str().expect("id").to_owned();
    for chunk in stream.chunks(250) {
        app.ingest(&id, chunk).await;
    }
    (created, app.history(&id).await)
}

#[tokio::test]
async fn a_stationary_stream_leaves_every_parameter_exactly_at_base() {
    let app = spawn_app().await;
    for seed in 0..3 {
        let stream = noisy_stream(8, 2, 20_000, seed, 0.0);
        let (created, history) = run(&app, tracking_config(0.05), &stream).await;
        let base = &created["schedule"];
        assert_eq!(history.len(), 200);
        for entry in &history {
            assert_eq!(entry["version"], 0, "seed {seed} tick {}", entry["tick"]);
            for p in ["eta", "nu", "lambda", "depth", "budget"] {
                assert_eq!(entry[p], base[p], "{p} at tick {}", entry["tick"]);
            }
            assert_eq!(entry["proxies"]["drift"]["detected"], false);
        }
        // The evidence is in units of its own noise: stationary ticks read O(1).
        let z: Vec<f64> = history
            .iter()
            .filter_map(|e| e["proxies"]["drift"]["z"].as_f64())
            .collect();
        let mean = z.iter().sum::<f64>() / z.len() as f64;
        assert!(mean.abs() < 1.0, "mean z {mean}");
    }
}

#[tokio::test]
async fn scaled_and_shifted_rewards_give_the_same_schedule() {
    let app = spawn_app().await;
    let stream = drifting_stream(12_000, 7, 2e-4, 4_000);
    let scaled: Vec<Transition> = stream
        .iter()
        .map(|x| Transition {
            r: 100.0 * x.r - 3.0,
            ..x.clone()
        })
        .collect();
    let (_, a) = run(&app, tracking_config(0.05), &stream).await;
    let (_, b) = run(&app, tracking_config(0.05), &scaled).await;
    assert!(a.iter().any(|e| e["proxies"]["drift"]["detected"] == true));
    // The same schedule up to floating-point rounding of the statistic (a few ulps).
    for (x, y) in a.iter().zip(&b) {
        for p in ["nu", "lambda", "depth", "budget", "version", "applied"] {
            assert_eq!(x[p], y[p], "{p} at tick {}", x["tick"]);
        }
        let (ex, ey) = (f(&x["eta"]), f(&y["eta"]));
        assert!((ex - ey).abs() <= 1e-12 * ex, "eta {ex} vs {ey}");
        let (zx, zy) = (
            f(&x["proxies"]["drift"]["smoothed_z"]),
            f(&y["proxies"]["drift"]["smoothed_z"]),
        );
        assert!((zx - zy).abs() <= 1e-9 * (1.0 + zx.abs()), "{zx} vs {zy}");
    }
}

#[tokio::test]
async fn a_drift_raises_eta_inside_its_safe_range_and_nothing_else() {
    let app = spawn_app().await;
    let stream = drifting_stream(12_000, 3, 5e-4, 4_000);
    let (created, history) = run(&app, tracking_config(0.02), &stream).await;
    let config = &created["config"];
    // A tabular session's range is the Bellman law's, [eta0/4, 4·eta0].
    assert_eq!(f(&config["eta_min"]), 0.005);
    assert_eq!(f(&config["eta_max"]), 0.08);
    let last = history.last().expect("ticks");
    assert_eq!(last["proxies"]["drift"]["detected"], true, "{last}");
    assert!(f(&last["eta"]) > 0.02, "{last}");
    assert!(f(&last["proxies"]["drift"]["q_ratio"]) > 0.0, "{last}");
    for entry in &history {
        let eta = f(&entry["eta"]);
        assert!((0.005..=0.08).contains(&eta), "eta {eta}");
        assert_eq!(entry["proxies"]["drift"]["noise_multiplier"], 1.0);
        assert_eq!(entry["nu"], created["schedule"]["nu"]);
        assert_eq!(entry["lambda"], created["schedule"]["lambda"]);
        assert_eq!(entry["depth"], created["schedule"]["depth"]);
        let multiplier = f(&entry["multipliers"]["eta"]);
        assert!((multiplier - eta / 0.02).abs() < 1e-12);
    }
    // Held at base before `hold_steps` (the trainer's exploration phase), then the same drift.
    let mut held_config = tracking_config(0.02);
    held_config["hold_steps"] = json!(9_000);
    let (_, held) = run(&app, held_config, &stream).await;
    for (entry, free) in held.iter().zip(&history) {
        if f(&entry["tick"]) < 9_000.0 {
            assert_eq!(f(&entry["eta"]), 0.02, "tick {}", entry["tick"]);
            assert_eq!(entry["proxies"]["drift"], free["proxies"]["drift"]);
        }
    }
    assert!(f(&held.last().expect("ticks")["eta"]) > 0.02);
    // The hysteresis on η keeps changes rare: far fewer updates than ticks.
    let updates = history.iter().filter(|e| e["applied"] == true).count();
    assert!(
        updates <= 12,
        "{updates} updates in {} ticks",
        history.len()
    );
}

#[tokio::test]
async fn a_combined_snapshot_counts_at_the_tick_of_the_batch_last_step() {
    let app = spawn_app().await;
    let created = app
        .create(json!({"config": {"w1": 20, "w2": 40, "h": 10, "min_samples": 1}}))
        .await;
    let id = created["id"].as_str().expect("id").to_owned();
    let stream = cycle_stream(4, 10, |_| 0.0);
    // The batch ends at step 10, a tick: its snapshot must count at tick 10, not 20.
    let mut body = batch_json(&stream);
    body["snapshot"] = json!({"q": [[1.0, 0.996], [3.0, 1.0]]});
    let (status, answer) = app
        .post_json(&format!("/v1/sessions/{id}/transitions"), &body)
        .await;
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["snapshot"]["tick"], 10);
    assert_eq!(answer["snapshot"]["kink"], true);
    let history = app.history(&id).await;
    assert_eq!(history.len(), 1);
    assert!((f(&history[0]["proxies"]["raw"]["gap"]) - 0.004).abs() < 1e-12);
    // The separate route says where its snapshot counts too: a snapshot at step 10 (already
    // evaluated) joins tick 20.
    let (status, answer) = app
        .post_json(
            &format!("/v1/sessions/{id}/q-snapshots"),
            &json!({"t": 10, "q": [[1.0, 0.5]]}),
        )
        .await;
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["tick"], 20);
    // A bad combined snapshot refuses the whole batch, naming the field; nothing is applied.
    let mut bad = batch_json(&cycle_stream(4, 15, |_| 0.0)[10..]);
    bad["snapshot"] = json!({"q": [[1.0, 0.5], [1.0]]});
    let (status, answer) = app
        .post_json(&format!("/v1/sessions/{id}/transitions"), &bad)
        .await;
    assert_eq!(status, 422, "{answer}");
    assert_eq!(answer["error"]["field"], "snapshot.q[1]");
    let (_, detail) = app.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(detail["transitions_total"], 10);
}

#[tokio::test]
async fn weights_make_the_quantile_gap_follow_the_visited_states() {
    let app = spawn_app().await;
    let created = app
        .create(json!({"config": {"gap_aggregate": "quantile", "gap_quantile": 0.1}}))
        .await;
    let id = created["id"].as_str().expect("id").to_owned();
    let q = json!([[0.0, 0.1], [0.0, 1.0], [0.0, 2.0], [0.0, 3.0]]);
    let (status, answer) = app
        .post_json(
            &format!("/v1/sessions/{id}/q-snapshots"),
            &json!({"q": q, "weights": [1, 1, 10, 10]}),
        )
        .await;
    assert_eq!(status, 200, "{answer}");
    // numpy.quantile([0.1, 1, 2, 3], 0.1, weights=[1, 1, 10, 10], method="inverted_cdf") = 2.
    assert_eq!(f(&answer["gap"]), 2.0);
    let (status, answer) = app
        .post_json(
            &format!("/v1/sessions/{id}/q-snapshots"),
            &json!({"q": q, "weights": [1, 1]}),
        )
        .await;
    assert_eq!(status, 422, "{answer}");
    assert_eq!(answer["error"]["field"], "weights");
}

/// `magnitude = windows` keeps the law read from the rewards' drift: no model is solved
/// (`q_ratio` null), drift never lowers η, and the derived floor is the noise response's η0/2.
#[tokio::test]
async fn the_windows_magnitude_reads_the_rewards_and_never_lowers_eta_for_drift() {
    let app = spawn_app().await;
    let stream = drifting_stream(12_000, 3, 5e-4, 4_000);
    let mut config = tracking_config(0.02);
    config["magnitude"] = json!("windows");
    let (created, history) = run(&app, config, &stream).await;
    assert_eq!(created["config"]["magnitude"], "windows");
    assert_eq!(f(&created["config"]["eta_min"]), 0.01);
    let last = history.last().expect("ticks");
    assert_eq!(last["proxies"]["drift"]["detected"], true, "{last}");
    assert!(f(&last["eta"]) > 0.02, "{last}");
    for entry in &history {
        assert!(entry["proxies"]["drift"]["q_ratio"].is_null(), "{entry}");
        let eta = f(&entry["eta"]);
        assert!((0.02..=0.08).contains(&eta), "eta {eta}");
    }
    let mut bad = tracking_config(0.02);
    bad["magnitude"] = json!("rewards");
    let (status, answer) = app.post_json("/v1/sessions", &json!({"config": bad})).await;
    assert_eq!(status, 400, "{answer}");
    assert!(answer.to_string().contains("magnitude"), "{answer}");
}

/// The same means throughout; from step 6,000 the noise is 4× larger (variance ×16).
fn noisier_stream() -> Vec<Transition> {
    let mut stream = noisy_stream(8, 2, 16_000, 11, 0.0);
    for x in &mut stream {
        let mean = x.s as f64 * 0.1 + x.a as f64 * 0.05;
        if x.t > 6_000 {
            x.r = mean + 4.0 * (x.r - mean);
        }
    }
    stream
}

/// Noise alone lowers η by its multiplier, but only to the tracking step of the largest drift
/// of Q the windows cannot rule out, never above base, and moves nothing else. At the default horizon (γ = 0.99) the
/// noise the windows leave in Q is far larger than in the rewards and leaves room for a drift
/// that needs the base; with γ = 0 (a bandit) Q is the reward, the bound is tight and η falls
/// below base.
#[tokio::test]
async fn rewards_that_grow_noisier_lower_eta_only_as_far_as_the_drift_allows() {
    let app = spawn_app().await;
    let stream = noisier_stream();
    let mut lowest = vec![];
    for gamma in [0.99, 0.0] {
        let mut config = tracking_config(0.04);
        // 125 visits per key and window: enough for the bound to be tight at γ = 0.
        config["gamma"] = json!(gamma);
        config["w1"] = json!(2000);
        config["w2"] = json!(4000);
        let (created, history) = run(&app, config, &stream).await;
        let base = &created["schedule"];
        for entry in history.iter().filter(|e| f(&e["tick"]) <= 6_000.0) {
            assert_eq!(entry["version"], 0, "tick {}", entry["tick"]);
        }
        let last = history.last().expect("ticks");
        let drift = &last["proxies"]["drift"];
        assert!(f(&drift["smoothed_noise_ratio"]) > 8.0, "{drift}");
        assert_eq!(drift["detected"], false, "{drift}");
        for p in ["nu", "lambda", "depth", "budget"] {
            assert_eq!(last[p], base[p], "{p}");
        }
        for entry in &history {
            let eta = f(&entry["eta"]);
            assert!(
                (0.01..=0.04).contains(&eta),
                "eta {eta} at tick {}",
                entry["tick"]
            );
        }
        let updates = history.iter().filter(|e| e["applied"] == true).count();
        assert!(updates <= 5, "{updates} updates");
        // What the step is, from what the answer reports: η0·m, but not below κ·(4·ρ̃_up)^{1/3},
        // within [η0/4, η0] and the η hysteresis.
        let upper = f(&drift["smoothed_q_ratio_upper"]);
        let by_noise = 0.04 * f(&drift["noise_multiplier"]);
        let want = by_noise.max(2.0 * (4.0 * upper).cbrt()).clamp(0.01, 0.04);
        let eta = f(&last["eta"]);
        assert!(
            (eta / want).ln().abs() <= 1.2f64.ln() + 1e-9,
            "{eta} vs {want}: {last}"
        );
        lowest.push(eta);
    }
    assert_eq!(lowest[0], 0.04, "γ = 0.99 keeps the base");
    assert!(lowest[1] < 0.035, "γ = 0 lowers η: {lowest:?}");
}

/// A stationary but autocorrelated vector stream (a trajectory crossing a cell of a continuous
/// state for ten steps at a time, its next-state feature an AR(1) in time): treated as
/// independent transitions its window means look like drift; as clusters of `block_steps` steps
/// the schedule stays at base.
#[tokio::test]
async fn an_autocorrelated_stationary_vector_stream_stays_at_base_with_blocks() {
    use rand::{Rng, SeedableRng};
    let app = spawn_app().await;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    // Eight cells, visited in runs of ten consecutive steps; each cell's feature follows its own
    // AR(1) in time, so visits within a run are correlated and runs are not.
    let n = 16_000usize;
    let mut x = [0.0f64; 8];
    let mut phi = Vec::with_capacity(n);
    for i in 0..n {
        for v in &mut x {
            *v = 0.9 * *v + 0.2 * rng.random_range(-1.0..1.0);
        }
        phi.push(x[(i / 10) % 8]);
    }
    let run = |block_steps: u64| {
        let app = &app;
        let phi = &phi;
        async move {
            // `eta_range` 4 lets detected drift raise η (vector sessions hold base without
            // it), so that the version shows what the statistic detected.
            let config = json!({"preset": "tracking", "w1": 2000, "w2": 6000, "h": 500,
                                "eta0": 0.01, "eta_range": 4, "block_steps": block_steps,
                                "features": {"vector": {"dim": 1}}});
            let created = app.create(json!({ "config": config })).await;
            let id = created["id"].as_str().expect("id").to_owned();
            for start in (0..n).step_by(1000) {
                let rows = start..start + 1000;
                let body = json!({
                    "t": rows.clone().map(|i| i + 1).collect::<Vec<_>>(),
                    "key": rows.clone().map(|i| (i / 10) % 8).collect::<Vec<_>>(),
                    "a": rows.clone().map(|_| 0).collect::<Vec<_>>(),
                    "r": rows.clone().map(|_| 1.0).collect::<Vec<_>>(),
                    "phi_next": rows.map(|i| vec![phi[i]]).collect::<Vec<_>>(),
                });
                let (status, answer) = app
                    .post_json(&format!("/v1/sessions/{id}/transitions"), &body)
                    .await;
                assert_eq!(status, 200, "{answer}");
            }
            app.history(&id).await
        }
    };
    let independent = run(1).await;
    assert!(
        independent
            .iter()
            .any(|e| e["proxies"]["drift"]["detected"] == true),
        "the independent-transition statistic should read this stream as drift"
    );
    let blocked = run(100).await;
    for entry in &blocked {
        assert_eq!(
            entry["version"], 0,
            "tick {}: {}",
            entry["tick"], entry["proxies"]["drift"]
        );
    }
}

#[tokio::test]
async fn a_base_outside_the_default_bounds_moves_them_and_says_so() {
    let app = spawn_app().await;
    let created = app
        .create(json!({"config": {"eta0": 0.14, "nu0": 1.0}}))
        .await;
    assert_eq!(f(&created["schedule"]["eta"]), 0.14);
    assert_eq!(f(&created["schedule"]["nu"]), 1.0);
    assert_eq!(f(&created["config"]["eta_max"]), 0.14);
    assert!((f(&created["config"]["eta_min"]) - 0.014).abs() < 1e-15);
    let derived: Vec<&str> = created["derived_bounds"]
        .as_array()
        .expect("derived_bounds")
        .iter()
        .map(|d| d["field"].as_str().expect("field"))
        .collect();
    assert_eq!(derived, ["eta_min", "eta_max", "nu_min", "nu_max"]);
    // Bounds that were sent are kept, and a base outside them is refused naming the base.
    let (status, body) = app
        .post_json(
            "/v1/sessions",
            &json!({"config": {"eta0": 0.14, "eta_max": 0.01}}),
        )
        .await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["field"], "eta0");
    // With nothing sent the paper's defaults stand, and nothing is reported as derived.
    let plain = app.create(json!({})).await;
    assert_eq!(f(&plain["config"]["eta_min"]), 3e-5);
    assert_eq!(f(&plain["config"]["nu_min"]), 2.5e-4);
    assert_eq!(f(&plain["config"]["lambda_max"]), 1e-2);
    assert_eq!(plain["derived_bounds"], json!([]));
}
