//! An independent, naive recomputation of the raw proxies (two-pass means and variances straight
//! from the stream at every tick, no incremental state) checked against the session's history on
//! random tabular and vector streams, for both estimators and every key aggregate.

use std::collections::{BTreeMap, HashMap};

use htsched::online::{Session, SessionConfig, SessionConfigInput, TransitionBatch};
use proptest::prelude::*;
use serde_json::json;

#[derive(Clone, Debug)]
struct Row {
    t: u64,
    key: u64,
    r: f64,
    /// φ(s'): one-hot for tabular streams.
    phi: Vec<f64>,
}

fn mean_var(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = if xs.len() >= 2 {
        xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, v)
}

/// (Δr∞, ΔP) at tick `t` by brute force over all keys of the recent window (minibatch 0).
fn reference(
    rows: &[Row],
    t: u64,
    w1: u64,
    n_min: usize,
    debiased: bool,
    agg: &str,
) -> Option<(f64, f64)> {
    let (t, w1) = (t as i64, w1 as i64);
    let mut recent: BTreeMap<u64, Vec<&Row>> = BTreeMap::new();
    let mut old: HashMap<u64, Vec<&Row>> = HashMap::new();
    for row in rows {
        let s = row.t as i64;
        if s > t - w1 && s <= t {
            recent.entry(row.key).or_default().push(row);
        } else if s > t - 2 * w1 && s <= t - w1 {
            old.entry(row.key).or_default().push(row);
        }
    }
    let mut drs = Vec::new();
    let mut dps = Vec::new();
    let mut ws = Vec::new();
    for (key, rs) in &recent {
        let Some(os) = old.get(key) else { continue };
        if rs.len() < n_min || os.len() < n_min {
            continue;
        }
        let (nr, no) = (rs.len() as f64, os.len() as f64);
        let (mr, vr) = mean_var(&rs.iter().map(|x| x.r).collect::<Vec<_>>());
        let (mo, vo) = mean_var(&os.iter().map(|x| x.r).collect::<Vec<_>>());
        let dim = rs[0].phi.len();
        let mut dp2 = 0.0;
        let (mut tr_r, mut tr_o) = (0.0, 0.0);
        for j in 0..dim {
            let (a, va) = mean_var(&rs.iter().map(|x| x.phi[j]).collect::<Vec<_>>());
            let (b, vb) = mean_var(&os.iter().map(|x| x.phi[j]).collect::<Vec<_>>());
            dp2 += (a - b) * (a - b);
            tr_r += va;
            tr_o += vb;
        }
        let (dr, dp) = if debiased {
            (
                ((mr - mo).powi(2) - vr / nr - vo / no).max(0.0).sqrt(),
                (dp2 - tr_r / nr - tr_o / no).max(0.0).sqrt(),
            )
        } else {
            ((mr - mo).abs(), dp2.sqrt())
        };
        drs.push(dr);
        dps.push(dp);
        ws.push(nr + no);
    }
    if drs.is_empty() {
        return None;
    }
    let combine = |v: &[f64]| match agg {
        "max" => v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        "mean" => v.iter().zip(&ws).map(|(x, w)| x * w).sum::<f64>() / ws.iter().sum::<f64>(),
        _ => unreachable!(),
    };
    Some((combine(&drs), combine(&dps)))
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()))
}

fn check(
    rows: Vec<Row>,
    tabular: bool,
    dim: usize,
    debiased: bool,
    agg: &str,
) -> Result<(), TestCaseError> {
    let (w1, h, n_min) = (30u64, 10u64, 3usize);
    let features = if tabular {
        json!("tabular")
    } else {
        json!({"vector": {"dim": dim}})
    };
    let input: SessionConfigInput = serde_json::from_value(json!({
        "w1": w1, "w2": 20, "h": h, "minibatch": 0, "min_samples": n_min, "features": features,
        "drift_estimator": if debiased { "debiased" } else { "plain" }, "key_aggregate": agg
    }))
    .unwrap();
    let mut s = Session::new(
        "r".into(),
        BTreeMap::new(),
        SessionConfig::resolve(&input).unwrap(),
    );
    for chunk in rows.chunks(17) {
        let batch = if tabular {
            TransitionBatch {
                t: Some(chunk.iter().map(|x| x.t).collect()),
                s: Some(chunk.iter().map(|x| x.key).collect()),
                a: Some(json!(vec![0; chunk.len()]).into()),
                r: chunk.iter().map(|x| x.r).collect(),
                s_next: Some(
                    chunk
                        .iter()
                        .map(|x| x.phi.iter().position(|&v| v == 1.0).unwrap() as u64)
                        .collect(),
                ),
                ..TransitionBatch::default()
            }
        } else {
            TransitionBatch {
                t: Some(chunk.iter().map(|x| x.t).collect()),
                key: Some(chunk.iter().map(|x| x.key).collect()),
                r: chunk.iter().map(|x| x.r).collect(),
                phi_next: Some(chunk.iter().map(|x| x.phi.clone()).collect()),
                ..TransitionBatch::default()
            }
        };
        s.ingest(batch).unwrap();
    }
    let mut defined = 0;
    for e in s.history() {
        let raw = &e.schedule.proxies.raw;
        match reference(&rows, e.tick, w1, n_min, debiased, agg) {
            None => prop_assert_eq!(raw.pl, None, "tick {}", e.tick),
            Some((dr, dp)) => {
                defined += 1;
                // The debiased √max(0, ·) is ill-conditioned near 0: a key whose bias-corrected
                // square is a rounding error (~1e-17) reads ~5e-9 instead of 0, and that survives
                // the max or mean over keys. So debiased values get an absolute 1e-7 slack.
                let same = |a: f64, b: f64| {
                    if debiased {
                        (a - b).abs() <= 1e-7 || close(a, b)
                    } else {
                        close(a, b)
                    }
                };
                prop_assert!(
                    same(raw.dr.unwrap(), dr),
                    "tick {} dr {:?} vs {}",
                    e.tick,
                    raw.dr,
                    dr
                );
                prop_assert!(
                    same(raw.dp.unwrap(), dp),
                    "tick {} dp {:?} vs {}",
                    e.tick,
                    raw.dp,
                    dp
                );
                prop_assert!(close(raw.pl.unwrap(), raw.dr.unwrap() + raw.dp.unwrap()));
            }
        }
    }
    prop_assert!(defined > 0, "no tick had an eligible key");
    Ok(())
}

fn rows(tabular: bool, dim: usize) -> impl Strategy<Value = Vec<Row>> {
    let n_next = 4usize;
    prop::collection::vec(
        (
            0u64..3,
            0u64..3,
            -5.0..5.0f64,
            0..n_next,
            prop::collection::vec(-2.0..2.0f64, dim),
        ),
        150..260,
    )
    .prop_map(move |raw| {
        let mut t = 0;
        raw.into_iter()
            .map(|(gap, key, r, next, v)| {
                // Steps strictly increase (gaps of 1–3), so a step never repeats.
                t += 1 + gap % 3;
                let phi = if tabular {
                    (0..n_next)
                        .map(|j| if j == next { 1.0 } else { 0.0 })
                        .collect()
                } else {
                    v
                };
                Row { t, key, r, phi }
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn tabular_proxies_match_a_naive_recomputation(
        rows in rows(true, 0), debiased in any::<bool>(), mean in any::<bool>()
    ) {
        check(rows, true, 0, debiased, if mean { "mean" } else { "max" })?;
    }

    #[test]
    fn vector_proxies_match_a_naive_recomputation(
        rows in rows(false, 3), debiased in any::<bool>(), mean in any::<bool>()
    ) {
        check(rows, false, 3, debiased, if mean { "mean" } else { "max" })?;
    }
}
