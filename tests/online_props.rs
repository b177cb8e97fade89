//! Property tests of the online scheduler: bounds on every schedule field whatever the stream,
//! the hysteresis dead band, and the documented difference between the two hysteresis
//! references.

use std::collections::BTreeMap;

use htsched::online::config::SessionConfigInput;
use htsched::online::smoothing::Smoother;
use htsched::online::{
    HistoryEntry, QSnapshot, Schedule, Session, SessionConfig, SmoothedProxies, TransitionBatch,
};
use proptest::prelude::*;
use serde_json::json;

fn session(value: serde_json::Value) -> Session {
    let input: SessionConfigInput = serde_json::from_value(value).expect("config input");
    Session::new(
        "p".into(),
        BTreeMap::new(),
        SessionConfig::resolve(&input).expect("valid config"),
    )
}

/// Reward generators: huge, tiny, constant, adversarial alternation, deterministic ramps.
fn rewards(n: usize) -> impl Strategy<Value = Vec<f64>> {
    prop_oneof![
        prop::collection::vec(-1e100..1e100f64, n),
        prop::collection::vec(-1e-300..1e-300f64, n),
        (-1e6..1e6f64).prop_map(move |c| vec![c; n]),
        (1.0..1e100f64)
            .prop_map(move |m| (0..n).map(|i| if i % 2 == 0 { m } else { -m }).collect()),
        (0.0..100.0f64).prop_map(move |c| (0..n).map(|i| c * (i / 50) as f64).collect()),
        prop::collection::vec(prop_oneof![Just(-100.0), Just(0.0), Just(-1.0)], n),
    ]
}

fn check_bounds(s: &Schedule, c: &SessionConfig) -> Result<(), TestCaseError> {
    let finite = [
        s.eta,
        s.nu,
        s.lambda,
        s.geometric_load,
        s.multipliers.eta,
        s.multipliers.nu,
        s.multipliers.lambda,
        s.proxies.smoothed.pl,
        s.proxies.smoothed.curv,
        s.proxies.smoothed.kink,
        s.proxies.raw.kink,
    ];
    prop_assert!(
        finite.iter().all(|x| x.is_finite()),
        "non-finite field in {s:?}"
    );
    for x in [
        s.proxies.raw.dr,
        s.proxies.raw.dp,
        s.proxies.raw.pl,
        s.proxies.raw.curv,
        s.proxies.raw.gap,
    ]
    .into_iter()
    .flatten()
    {
        prop_assert!(x.is_finite() && x >= 0.0, "raw proxy {x}");
    }
    prop_assert!(s.eta >= c.eta_min && s.eta <= c.eta_max, "eta {}", s.eta);
    prop_assert!(s.nu >= c.nu_min && s.nu <= c.nu_max, "nu {}", s.nu);
    prop_assert!(
        s.lambda >= 0.0 && s.lambda <= c.lambda_max,
        "lambda {}",
        s.lambda
    );
    prop_assert!(s.depth <= c.depth_max && s.budget <= c.budget_max);
    for x in [
        s.proxies.smoothed.pl,
        s.proxies.smoothed.curv,
        s.proxies.smoothed.kink,
    ] {
        prop_assert!((0.0..=c.clip_max).contains(&x), "smoothed {x}");
    }
    prop_assert!(s.geometric_load >= 0.0);
    Ok(())
}

fn config_strategy() -> impl Strategy<Value = serde_json::Value> {
    (
        prop_oneof![Just("paper"), Just("robust")],
        prop_oneof![Just("none"), Just("zscore"), Just("scale"), Just("warmup")],
        prop_oneof![Just("down"), Just("up")],
        prop_oneof![Just("max"), Just("mean"), Just("quantile")],
        1u64..4,
        prop_oneof![Just(0u64), Just(16)],
        0.0..0.99f64,
    )
        .prop_map(|(preset, normalize, dir, agg, n, m, beta)| {
            json!({"preset": preset, "normalize": normalize, "eta_direction": dir,
                   "key_aggregate": agg, "min_samples": n, "minibatch": m, "ema_beta": beta,
                   "eta_max": 1e-3, "w1": 40, "w2": 40, "h": 20, "warmup_ticks": 2})
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn every_schedule_field_stays_finite_and_within_its_bounds(
        cfg in config_strategy(),
        r in rewards(400),
        states in prop::collection::vec(0u64..4, 400),
        gaps in prop::collection::vec(prop_oneof![Just(0.0), 0.0..1e-2f64, 0.0..1e100f64], 8),
    ) {
        let mut s = session(cfg);
        let c = s.config.clone();
        for (chunk, gap) in (0..400).step_by(50).zip(&gaps) {
            let idx = chunk..chunk + 50;
            s.q_snapshot(QSnapshot { t: None, q: Some(vec![vec![0.0, *gap], vec![1.0, -1.0]]), candidates: None, weights: None }).unwrap();
            let out = s.ingest(TransitionBatch {
                s: Some(states[idx.clone()].to_vec()),
                a: Some(json!(states[idx.clone()].iter().map(|x| x % 2).collect::<Vec<_>>()).into()),
                r: r[idx.clone()].to_vec(),
                s_next: Some(states[idx.clone()].iter().map(|x| (x + 1) % 4).collect()),
                ..TransitionBatch::default()
            }).unwrap();
            check_bounds(&out.schedule, &c)?;
        }
        let h = s.history();
        prop_assert_eq!(h.len(), 20);
        for e in &h {
            check_bounds(&e.schedule, &c)?;
        }
    }

    #[test]
    fn the_schedule_never_changes_while_every_smoothed_proxy_stays_in_the_dead_band(
        r in rewards(600),
        hys in 0.01..0.5f64,
        beta in 0.0..0.95f64,
    ) {
        let cfg = json!({"w1": 40, "w2": 40, "h": 20, "min_samples": 2, "minibatch": 0,
                         "hysteresis": hys, "ema_beta": beta});
        let mut s = session(cfg.clone());
        let c = s.config.clone();
        let states: Vec<u64> = (0..600u64).map(|i| (i * 7 + i / 13) % 5).collect();
        for chunk in (0..600).step_by(60) {
            let idx = chunk..chunk + 60;
            s.ingest(TransitionBatch {
                s: Some(states[idx.clone()].to_vec()),
                a: Some(json!(vec![0; 60]).into()),
                r: r[idx.clone()].to_vec(),
                s_next: Some(states[idx.clone()].iter().map(|x| (x * 3) % 5).collect()),
                ..TransitionBatch::default()
            }).unwrap();
        }
        let params = |e: &Schedule| (e.eta, e.nu, e.lambda, e.depth, e.budget, e.version);
        let mut reference = SmoothedProxies::default();
        let mut previous = params(&session(cfg).schedule().clone());
        let h: Vec<HistoryEntry> = s.history();
        for e in &h {
            let x = &e.schedule.proxies.smoothed;
            let moved = (x.pl - reference.pl).abs() >= c.hysteresis
                || (x.curv - reference.curv).abs() >= c.hysteresis
                || (x.kink - reference.kink).abs() >= c.hysteresis;
            prop_assert_eq!(e.applied, moved, "tick {}", e.tick);
            if moved {
                reference = x.clone();
            } else {
                prop_assert_eq!(params(&e.schedule), previous, "held tick {} changed the schedule", e.tick);
            }
            previous = params(&e.schedule);
        }
    }

    #[test]
    fn a_slow_creep_never_fires_previous_tick_but_eventually_fires_last_applied(
        steps in prop::collection::vec(0.0..1.0f64, 5..60),
        hys in 0.01..0.2f64,
    ) {
        // β = 0: the smoothed PL is the raw one, rising by less than Δ_hys at every tick.
        let cfg = |reference: &str| {
            let input: SessionConfigInput = serde_json::from_value(json!({
                "ema_beta": 0.0, "hysteresis": hys, "hysteresis_reference": reference,
                "clip_max": 1e6
            })).unwrap();
            SessionConfig::resolve(&input).unwrap()
        };
        let (prev, last) = (cfg("previous_tick"), cfg("last_applied"));
        let (mut sp, mut sl) = (Smoother::default(), Smoother::default());
        let mut level = 0.0;
        let mut fired_last = false;
        for u in &steps {
            level += hys * (0.05 + 0.9 * u);
            sp.update(Some(level), None, 0.0, &prev);
            sl.update(Some(level), None, 0.0, &last);
            prop_assert!(!sp.passes_hysteresis(&prev), "previous_tick fired at level {level}");
            fired_last |= sl.passes_hysteresis(&last);
        }
        // The creep is at least 0.05·Δ per tick; after ≥ 20 ticks it has covered Δ.
        if level >= hys {
            prop_assert!(fired_last, "last_applied never fired though the proxy moved {level} ≥ {hys}");
        }
    }
}
