//! Domain-level tests of the online scheduler through its public API: hand-computed proxies,
//! batch-cut invariance, explicit versus quantised keys, refused batches, and the documented
//! behaviour of the `paper` and `robust` presets on stationary and drifting streams.

use std::collections::BTreeMap;

use htsched::online::config::Features;
use htsched::online::features::{combine_key, VectorEncoder};
use htsched::online::{
    HistoryEntry, OnlineError, QSnapshot, Session, SessionConfig, SessionConfigInput,
    TransitionBatch,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

fn config(value: serde_json::Value) -> SessionConfig {
    let input: SessionConfigInput = serde_json::from_value(value).expect("config input");
    SessionConfig::resolve(&input).expect("valid config")
}

fn session(value: serde_json::Value) -> Session {
    Session::new("s".into(), BTreeMap::new(), config(value))
}

/// One tabular transition.
#[derive(Clone, Copy, Debug)]
struct Tr {
    t: u64,
    s: u64,
    a: u64,
    r: f64,
    s_next: u64,
}

fn tabular_batch(trs: &[Tr]) -> TransitionBatch {
    TransitionBatch {
        t: Some(trs.iter().map(|x| x.t).collect()),
        s: Some(trs.iter().map(|x| x.s).collect()),
        a: Some(json!(trs.iter().map(|x| x.a).collect::<Vec<_>>()).into()),
        r: trs.iter().map(|x| x.r).collect(),
        s_next: Some(trs.iter().map(|x| x.s_next).collect()),
        ..TransitionBatch::default()
    }
}

fn feed(session: &mut Session, trs: &[Tr], batch: usize) {
    for chunk in trs.chunks(batch) {
        session
            .ingest(tabular_batch(chunk))
            .expect("batch accepted");
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * (1.0 + a.abs().max(b.abs()))
}

fn entry(history: &[HistoryEntry], tick: u64) -> &HistoryEntry {
    history
        .iter()
        .find(|e| e.tick == tick)
        .unwrap_or_else(|| panic!("no history entry for tick {tick}"))
}

/// A ring MDP whose reward bump moves with `speed` (0 = stationary): the kind of stream the
/// paper's experiments use, small enough for tests.
fn ring_stream(n: usize, n_states: u64, speed: f64, seed: u64) -> Vec<Tr> {
    ring_stream_from(n, n_states, speed, 0, seed)
}

/// As `ring_stream`, stationary until step `drift_from`.
fn ring_stream_from(n: usize, n_states: u64, speed: f64, drift_from: u64, seed: u64) -> Vec<Tr> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = 0u64;
    (1..=n as u64)
        .map(|t| {
            let a = rng.random_range(0..3u64);
            let step = [n_states - 1, 0, 1][a as usize];
            let s_next = if rng.random::<f64>() < 0.1 {
                rng.random_range(0..n_states)
            } else {
                (s + step) % n_states
            };
            let centre = (speed * t.saturating_sub(drift_from) as f64).rem_euclid(n_states as f64);
            let d = (s as f64 - centre).abs();
            let d = d.min(n_states as f64 - d);
            let r = (-d * d / 4.0).exp() + 0.3 * (rng.random::<f64>() - 0.5);
            let tr = Tr { t, s, a, r, s_next };
            s = s_next;
            tr
        })
        .collect()
}

#[test]
fn every_proxy_and_the_schedule_match_a_hand_computation() {
    let mut sess = session(json!({
        "w1": 4, "w2": 4, "h": 4, "min_samples": 1, "minibatch": 0, "ema_beta": 0.5
    }));
    let a = |t, r, s_next| Tr {
        t,
        s: 0,
        a: 0,
        r,
        s_next,
    };
    let b = |t, r, s_next| Tr {
        t,
        s: 1,
        a: 0,
        r,
        s_next,
    };
    let stream = [
        a(1, 1.0, 1),
        a(2, 3.0, 2),
        b(3, 0.0, 0),
        b(4, 0.0, 0),
        a(5, 2.0, 1),
        a(6, 2.0, 1),
        b(7, 1.0, 0),
        b(8, 0.0, 1),
        a(9, 2.0, 1),
        a(10, 2.0, 1),
        b(11, 2.0, 1),
        b(12, 2.0, 1),
    ];
    sess.ingest(tabular_batch(&stream[..9])).unwrap();
    // A snapshot in the period (8, 12] with gap 0.005 ≤ ε_gap = 0.01.
    let snap = sess
        .q_snapshot(QSnapshot {
            t: Some(10),
            q: Some(vec![vec![1.0, 1.005], vec![0.0, 2.0]]),
            candidates: None,
            weights: None,
        })
        .unwrap();
    assert!(close(snap.gap, 0.005));
    assert!(snap.kink);
    sess.ingest(tabular_batch(&stream[9..])).unwrap();
    let history = sess.history();
    assert_eq!(
        history.iter().map(|e| e.tick).collect::<Vec<_>>(),
        [4, 8, 12]
    );

    // Tick 4: the old window (−4, 0] is empty, no key is eligible: everything undefined.
    let e4 = entry(&history, 4);
    assert_eq!(e4.schedule.proxies.raw.pl, None);
    assert_eq!(e4.schedule.proxies.raw.curv, None);
    assert_eq!(e4.schedule.proxies.raw.gap, None);
    assert!(!e4.applied);
    assert_eq!(e4.schedule.version, 0);
    assert!(e4.schedule.warming_up);

    // Tick 8: R = (4, 8], O = (0, 4].
    // key A: r̂ 2 vs 2; μ_R = e1, μ_O = (0, ½, ½) → ‖Δμ‖ = √½.
    // key B: r̂ ½ vs 0; μ_R = (½, ½, 0), μ_O = e0 → ‖Δμ‖ = √½.
    let e8 = entry(&history, 8);
    let raw = &e8.schedule.proxies.raw;
    let half = 0.5f64.sqrt();
    assert!(close(raw.dr.unwrap(), 0.5));
    assert!(close(raw.dp.unwrap(), half));
    assert!(close(raw.pl.unwrap(), 0.5 + half));
    // No tick ≤ 8 − w2 = 4 had ΔPL defined.
    assert_eq!(raw.curv, None);
    let pl8 = 0.5 + half;
    assert!(close(e8.schedule.proxies.smoothed.pl, 0.5 * pl8));
    assert!(e8.applied);
    assert_eq!(e8.schedule.version, 1);
    assert!(close(e8.schedule.eta, 3e-4 / (1.0 + 0.5 * pl8)));
    assert!(close(e8.schedule.lambda, 1e-4 * (1.0 + 0.5 * pl8)));
    assert_eq!(
        e8.schedule.depth,
        (8.0 + 1.0 + 0.5 * pl8 + 1.0f64).round() as u32
    );
    assert_eq!(
        e8.schedule.budget,
        (64.0 * (1.0 + 0.5 * pl8)).round() as u32
    );
    assert!(!e8.schedule.warming_up);

    // Tick 12: R = (8, 12], O = (4, 8]. A: no drift. B: r̂ 2 vs ½, μ_R = e1 vs (½, ½, 0).
    let e12 = entry(&history, 12);
    let raw = &e12.schedule.proxies.raw;
    let pl12 = 1.5 + half;
    assert!(close(raw.dr.unwrap(), 1.5));
    assert!(close(raw.dp.unwrap(), half));
    assert!(close(raw.pl.unwrap(), pl12));
    // ΔCurv against tick 8 = 12 − w2.
    assert!(close(raw.curv.unwrap(), (pl12 - pl8).abs()));
    assert!(close(raw.gap.unwrap(), 0.005));
    assert_eq!(raw.kink, 1.0);
    let sm = &e12.schedule.proxies.smoothed;
    let (pl_s, curv_s, kink_s) = (0.25 * pl8 + 0.5 * pl12, 0.5, 0.5);
    assert!(close(sm.pl, pl_s));
    assert!(close(sm.curv, curv_s));
    assert!(close(sm.kink, kink_s));
    let s = &e12.schedule;
    assert!(close(s.eta, (3e-4 / (1.0 + pl_s + curv_s)).max(3e-5)));
    // ν = ν0 / (1 + β1·Kink̃·(1 + β2 / max(gap, δ))) = 5e-3 / (1 + 0.5·(1 + 0.01/0.005)).
    let inv_gap = 1.0 / raw.gap.unwrap();
    assert!(close(s.nu, 5e-3 / (1.0 + 0.5 * (1.0 + 0.01 * inv_gap))));
    let depth = 8.0 + (1.0 + pl_s) + (1.0 + curv_s).sqrt() + 0.05 * kink_s * inv_gap;
    assert_eq!(s.depth, depth.round() as u32);
    assert_eq!(s.budget, (64.0 * (1.0 + pl_s + curv_s)).round() as u32);
    let load = pl_s / 0.01f64.powi(2) + curv_s / 0.01f64.powi(3) + kink_s * inv_gap;
    assert!((s.geometric_load - load).abs() <= 1e-6 * load);
    assert_eq!(s.gap_age, Some(2));
    assert_eq!(s.regime, htsched::online::Regime::LengthKink);
    assert!(close(s.multipliers.nu, s.nu / 5e-3));
}

#[test]
fn the_visit_weighted_mean_and_the_debiased_estimator_match_hand_values() {
    // Same first 8 steps as above: per-key dr = (0, ½), dp = (√½, √½), four visits each.
    let stream: Vec<Tr> = [
        (1, 0, 1.0, 1),
        (2, 0, 3.0, 2),
        (3, 1, 0.0, 0),
        (4, 1, 0.0, 0),
        (5, 0, 2.0, 1),
        (6, 0, 2.0, 1),
        (7, 1, 1.0, 0),
        (8, 1, 0.0, 1),
    ]
    .iter()
    .map(|&(t, s, r, s_next)| Tr {
        t,
        s,
        a: 0,
        r,
        s_next,
    })
    .collect();
    let base = json!({"w1": 4, "w2": 4, "h": 4, "min_samples": 1, "minibatch": 0});
    let with = |extra: serde_json::Value| {
        let mut v = base.clone();
        v.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let mut s = session(v);
        feed(&mut s, &stream, 8);
        entry(&s.history(), 8).schedule.proxies.raw.clone()
    };
    let mean = with(json!({"key_aggregate": "mean"}));
    assert!(close(mean.dr.unwrap(), 0.25));
    assert!(close(mean.dp.unwrap(), 0.5f64.sqrt()));
    // Debiased: key B's d² = ¼ equals s²_R/n_R = ½/2, and every ‖Δμ‖² = ½ equals the trace
    // terms (one of the windows holds two distinct next states: tr Σ = 1, / n = ½).
    let debiased = with(json!({"drift_estimator": "debiased"}));
    assert_eq!(debiased.dr, Some(0.0));
    assert_eq!(debiased.dp, Some(0.0));
    let q = with(json!({"key_aggregate": "quantile", "key_quantile": 0.5}));
    assert!(close(q.dr.unwrap(), 0.25));
}

#[test]
fn a_recorded_stream_gives_identical_histories_whatever_the_batch_cuts() {
    let stream = ring_stream(12_000, 12, 0.002, 7);
    let cfg = json!({"w1": 600, "w2": 1200, "h": 200, "minibatch": 64, "min_samples": 4,
                     "seed": 3, "normalize": "zscore"});
    let snapshots = [
        QSnapshot {
            t: Some(1500),
            q: Some(vec![vec![0.0, 0.5, 0.2]]),
            candidates: None,
            weights: None,
        },
        QSnapshot {
            t: Some(5000),
            candidates: Some(vec![vec![1.0, 0.995], vec![3.0, 0.0, 1.0]]),
            q: None,
            weights: None,
        },
    ];
    let run = |batch: usize| {
        let mut s = session(cfg.clone());
        for snap in &snapshots {
            s.q_snapshot(snap.clone()).unwrap();
        }
        feed(&mut s, &stream, batch);
        (s.history(), s.schedule().clone())
    };
    let (h1, s1) = run(1);
    let (h7, s7) = run(7);
    let (h5000, s5000) = run(5000);
    assert_eq!(h1.len(), 60);
    assert!(h1.iter().filter(|e| e.applied).count() >= 2);
    assert!(h1.iter().any(|e| e.schedule.proxies.raw.curv.is_some()));
    assert!(h1.iter().any(|e| e.schedule.proxies.raw.kink == 1.0));
    assert_eq!(h1, h7);
    assert_eq!(h1, h5000);
    assert_eq!(s1, s7);
    assert_eq!(s1, s5000);
}

#[test]
fn only_steps_up_to_the_tick_count_even_when_the_batch_carries_later_ones() {
    let cfg = json!({"w1": 4, "w2": 4, "h": 4, "min_samples": 1, "minibatch": 0});
    let stream: Vec<Tr> = (1..=12)
        .map(|t| Tr {
            t,
            s: 0,
            a: 0,
            r: if t > 8 { 100.0 } else { t as f64 },
            s_next: 0,
        })
        .collect();
    let mut whole = session(cfg.clone());
    feed(&mut whole, &stream, 12);
    let mut upto = session(cfg);
    feed(&mut upto, &stream[..8], 8);
    // Tick 8 in the long batch saw steps 1..=8 only.
    assert_eq!(entry(&whole.history(), 8), entry(&upto.history(), 8));
    // r̂ over (4, 8] vs (0, 4] = 6.5 − 2.5.
    assert_eq!(
        entry(&whole.history(), 8).schedule.proxies.raw.dr,
        Some(4.0)
    );
}

#[test]
fn a_vector_session_with_grid_keys_matches_the_same_stream_with_explicit_keys() {
    let spec = json!({"vector": {"dim": 2, "keying": {"grid": 0.5}}});
    let cfg = |features: serde_json::Value| {
        json!({"w1": 300, "w2": 600, "h": 100, "minibatch": 32, "min_samples": 3,
               "features": features})
    };
    let mut quantised = session(cfg(spec.clone()));
    let mut explicit = session(cfg(json!({"vector": {"dim": 2}})));
    let Features::Vector(v) = &quantised.config.features.clone() else {
        unreachable!()
    };
    let encoder = VectorEncoder::new(v, quantised.config.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for chunk in 0..20 {
        let n = 150;
        let state: Vec<Vec<f64>> = (0..n)
            .map(|_| vec![rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
            .collect();
        let a: Vec<u64> = (0..n).map(|_| rng.random_range(0..2)).collect();
        let drift = chunk as f64 * 0.05;
        let phi: Vec<Vec<f64>> = state
            .iter()
            .map(|x| vec![x[0] + drift + rng.random_range(-0.1..0.1), x[1]])
            .collect();
        let r: Vec<f64> = state.iter().map(|x| x[0] * drift).collect();
        quantised
            .ingest(TransitionBatch {
                state: Some(state.clone()),
                a: Some(json!(a).into()),
                r: r.clone(),
                phi_next: Some(phi.clone()),
                ..TransitionBatch::default()
            })
            .unwrap();
        let keys = state
            .iter()
            .map(|x| encoder.state_key(x).unwrap())
            .collect::<Vec<_>>();
        explicit
            .ingest(TransitionBatch {
                key: Some(keys),
                a: Some(json!(a).into()),
                r,
                phi_next: Some(phi),
                ..TransitionBatch::default()
            })
            .unwrap();
    }
    let (hq, he) = (quantised.history(), explicit.history());
    assert_eq!(hq.len(), 30);
    assert!(
        hq.iter()
            .filter(|e| e.schedule.proxies.raw.pl.is_some())
            .count()
            > 20
    );
    let raw = |h: &[HistoryEntry]| {
        h.iter()
            .map(|e| e.schedule.proxies.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(raw(&hq), raw(&he));
    // And the combined key is the documented function of the two parts.
    let k = encoder.state_key(&[0.1, 0.2]).unwrap();
    assert_ne!(combine_key(k, 0), combine_key(k, 1));
}

#[test]
fn continuous_actions_are_keyed_by_the_same_quantiser() {
    let cfg = json!({"w1": 10, "w2": 10, "h": 10, "min_samples": 1, "minibatch": 0,
                     "features": {"vector": {"dim": 1, "keying": {"grid": 1.0}, "action_dim": 2}}});
    let mut s = session(cfg);
    let Features::Vector(v) = &s.config.features.clone() else {
        unreachable!()
    };
    let enc = VectorEncoder::new(v, 0);
    let a0 = enc.action_key(&[0.2, 0.3]).unwrap();
    assert_eq!(a0, enc.action_key(&[0.9, 0.1]).unwrap());
    assert_ne!(a0, enc.action_key(&[1.2, 0.1]).unwrap());
    let out = s
        .ingest(TransitionBatch {
            state: Some(vec![vec![0.5]; 3]),
            a: Some(json!([[0.2, 0.3], [0.9, 0.1], [1.2, 0.1]]).into()),
            r: vec![0.0; 3],
            phi_next: Some(vec![vec![0.0]; 3]),
            ..TransitionBatch::default()
        })
        .unwrap();
    assert_eq!(out.accepted, 3);
    // Two distinct (state, action-cell) keys.
    assert_eq!(s.detail().window_keys, 2);
    let bad = s.ingest(TransitionBatch {
        state: Some(vec![vec![0.5]]),
        a: Some(json!([[0.2]]).into()),
        r: vec![0.0],
        phi_next: Some(vec![vec![0.0]]),
        ..TransitionBatch::default()
    });
    assert!(matches!(bad, Err(OnlineError::InvalidInput { field, .. }) if field == "a[0]"));
}

fn state_json(s: &Session) -> String {
    serde_json::to_string(s).expect("session serialises")
}

#[test]
fn a_refused_batch_leaves_the_session_unchanged() {
    let mut s = session(json!({"w1": 20, "w2": 20, "h": 10, "min_samples": 1,
                               "features": {"tabular": {"n_states": 5, "n_actions": 2}}}));
    feed(
        &mut s,
        &ring_stream(35, 5, 0.01, 1)
            .iter()
            .map(|x| Tr { a: x.a % 2, ..*x })
            .collect::<Vec<_>>(),
        10,
    );
    let before = state_json(&s);
    let good = |t: u64| Tr {
        t,
        s: 1,
        a: 1,
        r: 0.5,
        s_next: 2,
    };
    // The last transition of each batch is bad, after good ones that cross a tick.
    let cases: Vec<(TransitionBatch, &str, &str)> = vec![
        (
            {
                let mut b = tabular_batch(&[good(36), good(40), good(41)]);
                b.r[2] = f64::NAN;
                b
            },
            "r[2]",
            "reward is NaN",
        ),
        (
            {
                let mut b = tabular_batch(&[good(36), good(41)]);
                b.r[1] = f64::INFINITY;
                b
            },
            "r[1]",
            "reward is infinite",
        ),
        (
            tabular_batch(&[good(36), good(41), Tr { s: 5, ..good(42) }]),
            "s[2]",
            "out of range",
        ),
        (
            tabular_batch(&[good(36), good(41), Tr { a: 2, ..good(42) }]),
            "a[2]",
            "out of range",
        ),
        (
            tabular_batch(&[
                good(36),
                good(41),
                Tr {
                    s_next: 9,
                    ..good(42)
                },
            ]),
            "s_next[2]",
            "out of range",
        ),
        (
            tabular_batch(&[good(36), good(44), good(41)]),
            "t[2]",
            "decreases",
        ),
        (
            tabular_batch(&[good(36), good(41), good(41)]),
            "t[2]",
            "transitions_per_step",
        ),
        (
            {
                let mut b = tabular_batch(&[good(36), good(41)]);
                b.s_next = Some(vec![1]);
                b
            },
            "s_next",
            "equal lengths",
        ),
        (
            {
                let mut b = tabular_batch(&[good(36), good(41)]);
                b.s = None;
                b
            },
            "s",
            "required",
        ),
        (
            {
                let mut b = tabular_batch(&[good(36)]);
                b.phi_next = Some(vec![vec![0.0]]);
                b
            },
            "phi_next",
            "not accepted",
        ),
        (
            {
                let mut b = tabular_batch(&[good(36)]);
                b.a = Some(json!([1.5]).into());
                b
            },
            "a[0]",
            "integer",
        ),
        (
            {
                let mut b = tabular_batch(&[good(36), good(41)]);
                b.t = Some(vec![36]);
                b
            },
            "t",
            "equal lengths",
        ),
        (
            tabular_batch(&[
                good(36),
                Tr {
                    t: 1 << 62,
                    ..good(0)
                },
            ]),
            "t[1]",
            "2^62",
        ),
        (
            tabular_batch(&[
                good(36),
                Tr {
                    t: 1 << 40,
                    ..good(0)
                },
            ]),
            "t[1]",
            "ticks",
        ),
    ];
    for (batch, field, message) in cases {
        match s.ingest(batch) {
            Err(OnlineError::InvalidInput {
                field: f,
                message: m,
            }) => {
                assert_eq!(f, field, "{m}");
                assert!(m.contains(message), "{f}: {m}");
            }
            other => panic!("expected InvalidInput at {field}, got {other:?}"),
        }
        assert_eq!(
            state_json(&s),
            before,
            "a refused batch at {field} changed the session"
        );
    }
    match s.ingest(tabular_batch(&[good(20)])) {
        Err(OnlineError::StepConflict { field, .. }) => assert_eq!(field, "t[0]"),
        other => panic!("expected StepConflict, got {other:?}"),
    }
    assert_eq!(state_json(&s), before);
    // A bad snapshot changes nothing either.
    assert!(s
        .q_snapshot(QSnapshot {
            t: None,
            q: Some(vec![vec![1.0, f64::NAN]]),
            candidates: None,
            weights: None,
        })
        .is_err());
    assert!(matches!(
        s.q_snapshot(QSnapshot {
            t: Some(3),
            q: Some(vec![vec![1.0, 2.0]]),
            candidates: None,
            weights: None,
        }),
        Err(OnlineError::StepConflict { .. })
    ));
    assert_eq!(state_json(&s), before);
    // And the same good prefix is then accepted.
    let out = s
        .ingest(tabular_batch(&[good(36), good(40), good(41)]))
        .unwrap();
    assert_eq!((out.accepted, out.step, out.ticks), (3, 41, 1));
}

#[test]
fn vector_batches_are_validated_against_the_session_features() {
    let mut s = session(json!({"features": {"vector": {"dim": 3, "keying": {"simhash": 8}}}}));
    let before = state_json(&s);
    let base = TransitionBatch {
        state: Some(vec![vec![0.0, 1.0, 2.0]; 2]),
        a: Some(json!([0, 1]).into()),
        r: vec![0.0, 1.0],
        phi_next: Some(vec![vec![0.0, 1.0, 2.0]; 2]),
        ..TransitionBatch::default()
    };
    let cases: Vec<(TransitionBatch, &str)> = vec![
        (
            TransitionBatch {
                phi_next: Some(vec![vec![0.0, 1.0, 2.0], vec![0.0, 1.0]]),
                ..base.clone()
            },
            "phi_next[1]",
        ),
        (
            TransitionBatch {
                phi_next: Some(vec![vec![0.0, 1.0, 2.0], vec![0.0, f64::NAN, 1.0]]),
                ..base.clone()
            },
            "phi_next[1][1]",
        ),
        (
            TransitionBatch {
                state: Some(vec![vec![0.0, 1.0, 2.0], vec![0.0; 4]]),
                ..base.clone()
            },
            "state[1]",
        ),
        (
            TransitionBatch {
                key: Some(vec![1, 2]),
                ..base.clone()
            },
            "state",
        ),
        (
            TransitionBatch {
                state: None,
                ..base.clone()
            },
            "key",
        ),
        (
            TransitionBatch {
                s: Some(vec![0, 0]),
                ..base.clone()
            },
            "s",
        ),
        (
            TransitionBatch {
                a: None,
                ..base.clone()
            },
            "a",
        ),
        (
            TransitionBatch {
                phi_next: None,
                ..base.clone()
            },
            "phi_next",
        ),
        (
            TransitionBatch {
                r: vec![0.0, 1e200],
                ..base.clone()
            },
            "r[1]",
        ),
    ];
    for (batch, field) in cases {
        match s.ingest(batch) {
            Err(OnlineError::InvalidInput { field: f, .. }) => assert_eq!(f, field),
            other => panic!("expected InvalidInput at {field}, got {other:?}"),
        }
        assert_eq!(state_json(&s), before);
    }
    assert_eq!(s.ingest(base).unwrap().accepted, 2);
}

#[test]
fn omitted_steps_are_numbered_after_the_session_step() {
    let mut s = session(json!({"h": 2, "w1": 2, "w2": 2}));
    let mut b = tabular_batch(
        &[Tr {
            t: 0,
            s: 0,
            a: 0,
            r: 0.0,
            s_next: 0,
        }; 3],
    );
    b.t = None;
    let out = s.ingest(b.clone()).unwrap();
    assert_eq!((out.step, out.ticks), (3, 1));
    let out = s.ingest(b).unwrap();
    assert_eq!((out.step, out.ticks), (6, 2));
    assert_eq!(out.schedule.next_tick, 8);
    assert_eq!(
        s.history().iter().map(|e| e.tick).collect::<Vec<_>>(),
        [2, 4, 6]
    );
}

/// Mean of the smoothed PL over the last half of a run.
fn late_smoothed_pl(preset: &str, speed: f64, seed: u64) -> f64 {
    let mut s = session(json!({"preset": preset, "w1": 2000, "w2": 4000, "h": 500,
                               "minibatch": 0, "min_samples": 8}));
    // Stationary through the warm-up (≈ 12,500 steps), drifting after step 15,000.
    feed(
        &mut s,
        &ring_stream_from(60_000, 10, speed, 15_000, seed),
        4096,
    );
    let h = s.history();
    let late = &h[h.len() / 2..];
    late.iter()
        .map(|e| e.schedule.proxies.smoothed.pl)
        .sum::<f64>()
        / late.len() as f64
}

#[test]
fn robust_reads_near_zero_when_stationary_while_paper_shows_its_noise_floor() {
    let (paper_still, robust_still) = (
        late_smoothed_pl("paper", 0.0, 5),
        late_smoothed_pl("robust", 0.0, 5),
    );
    let (paper_drift, robust_drift) = (
        late_smoothed_pl("paper", 0.003, 5),
        late_smoothed_pl("robust", 0.003, 5),
    );
    eprintln!("paper: still {paper_still:.3} drift {paper_drift:.3}; robust: still {robust_still:.3} drift {robust_drift:.3}");
    // The plain max of noisy per-key differences has a clear floor on a stationary stream.
    assert!(paper_still > 0.1, "paper noise floor {paper_still}");
    // The debiased, visit-weighted, warm-up normalised signal stays near 0 when stationary …
    assert!(robust_still < 0.15, "robust stationary {robust_still}");
    // … and both rise when the bump moves.
    assert!(
        paper_drift > paper_still * 1.2,
        "paper {paper_still} → {paper_drift}"
    );
    assert!(
        robust_drift > robust_still + 0.3,
        "robust {robust_still} → {robust_drift}"
    );
}

#[test]
fn the_random_feature_map_equals_sending_the_mapped_features() {
    use htsched::online::features::RandomFeatures;
    let cfg = |features: serde_json::Value| {
        json!({"w1": 50, "w2": 100, "h": 25, "minibatch": 0, "min_samples": 2, "seed": 9,
               "features": features})
    };
    let mut mapped = session(cfg(
        json!({"vector": {"dim": 3, "phi_map": {"random_features": 5}}}),
    ));
    let mut direct = session(cfg(json!({"vector": {"dim": 5}})));
    let map = RandomFeatures::new(3, 5, 9);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let n = 400;
    let raw: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            (0..3)
                .map(|_| rng.random_range(-1.0..1.0) + i as f64 / 200.0)
                .collect()
        })
        .collect();
    let phi: Vec<Vec<f64>> = raw
        .iter()
        .map(|x| {
            let mut out = vec![0.0; 5];
            map.apply(x, &mut out);
            out
        })
        .collect();
    let keys: Vec<u64> = (0..n as u64).map(|i| i % 4).collect();
    let r = vec![0.0; n];
    for (s, rows) in [(&mut mapped, raw), (&mut direct, phi)] {
        s.ingest(TransitionBatch {
            key: Some(keys.clone()),
            r: r.clone(),
            phi_next: Some(rows),
            ..TransitionBatch::default()
        })
        .unwrap();
    }
    let (hm, hd) = (mapped.history(), direct.history());
    assert_eq!(hm.len(), 16);
    assert!(hm
        .iter()
        .any(|e| e.schedule.proxies.raw.dp.unwrap_or(0.0) > 0.0));
    assert_eq!(hm, hd);
}

#[test]
fn the_gap_is_kept_with_its_age_and_the_relative_threshold_scales_with_q() {
    let run = |gap_scale: &str| {
        let mut s = session(json!({"w1": 10, "w2": 10, "h": 10, "gap_scale": gap_scale}));
        let quiet = |s: &mut Session, from: u64| {
            let trs: Vec<Tr> = (from..from + 10)
                .map(|t| Tr {
                    t,
                    s: 0,
                    a: 0,
                    r: 0.0,
                    s_next: 0,
                })
                .collect();
            feed(s, &trs, 10);
        };
        // Large Q values, as a DQN reports: gap 0.5, ranges 100 and 300 → median 200.
        let out = s
            .q_snapshot(QSnapshot {
                t: Some(5),
                q: Some(vec![vec![100.0, 99.5, 0.0], vec![300.0, 0.0, 10.0]]),
                candidates: None,
                weights: None,
            })
            .unwrap();
        assert!(close(out.gap, 0.5));
        quiet(&mut s, 1);
        quiet(&mut s, 11);
        quiet(&mut s, 21);
        (s.history(), out.kink)
    };
    let (abs, abs_kink) = run("absolute");
    // 0.5 > ε_gap = 0.01: no kink; the gap is kept, and ages, through periods without snapshots.
    assert!(!abs_kink);
    assert_eq!(
        abs.iter()
            .map(|e| e.schedule.proxies.raw.kink)
            .collect::<Vec<_>>(),
        [0.0; 3]
    );
    assert_eq!(
        abs.iter().map(|e| e.schedule.gap_age).collect::<Vec<_>>(),
        [Some(5), Some(15), Some(25)]
    );
    assert!(abs.iter().all(|e| e.schedule.proxies.raw.gap == Some(0.5)));
    // Relative: 0.5 ≤ 0.01 · 200, a kink at every tick while the gap is kept.
    let (rel, rel_kink) = run("relative");
    assert!(rel_kink);
    assert_eq!(
        rel.iter()
            .map(|e| e.schedule.proxies.raw.kink)
            .collect::<Vec<_>>(),
        [1.0; 3]
    );
    assert!(rel[2].schedule.proxies.smoothed.kink > rel[0].schedule.proxies.smoothed.kink);
}
