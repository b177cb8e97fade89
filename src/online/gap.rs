//! The action-gap proxy of a Q snapshot (SPEC §1.3, paper §5 and App. "continuous-action gap"):
//! per state best − second best value, aggregated over states (`min` or a quantile), and the
//! scale q = median over states of (max − min) that the relative kink threshold uses.

use crate::online::config::{GapAggregate, SessionConfig};
use crate::online::error::{OnlineError, Result};
use crate::online::session::QSnapshot;

/// Largest |Q| accepted, so best − second best can never overflow.
pub const MAX_ABS_Q: f64 = 1e100;

/// What one snapshot measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GapReading {
    pub gap: f64,
    /// Median over states of max − min: the scale of `gap_scale = relative`.
    pub scale: f64,
}

/// Quantile with linear interpolation between order statistics (numpy's default, "type 7").
/// `values` must be non-empty; they are sorted in place.
pub fn quantile(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    let pos = q * (values.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    values[lo] + (values[hi] - values[lo]) * frac
}

fn bad(field: String, message: impl Into<String>) -> OnlineError {
    OnlineError::InvalidInput {
        field,
        message: message.into(),
    }
}

/// Validate a snapshot and measure its gap. Exactly one of `q` / `candidates` must be given;
/// every state needs at least two finite values; `q` rows must all have the same length.
pub fn measure(snapshot: &QSnapshot, config: &SessionConfig) -> Result<GapReading> {
    let (rows, name, rectangular) = match (&snapshot.q, &snapshot.candidates) {
        (Some(q), None) => (q, "q", true),
        (None, Some(c)) => (c, "candidates", false),
        (Some(_), Some(_)) => {
            return Err(bad(
                "candidates".into(),
                "send either `q` or `candidates`, not both",
            ))
        }
        (None, None) => return Err(bad("q".into(), "a snapshot needs `q` or `candidates`")),
    };
    if rows.is_empty() {
        return Err(bad(name.into(), "needs at least one state"));
    }
    if let Some(w) = &snapshot.weights {
        if w.len() != rows.len() {
            return Err(bad(
                "weights".into(),
                format!("has {} entries for {} states", w.len(), rows.len()),
            ));
        }
        for (i, &x) in w.iter().enumerate() {
            if !x.is_finite() || x < 0.0 {
                return Err(bad(
                    format!("weights[{i}]"),
                    format!("must be finite and ≥ 0, got {x}"),
                ));
            }
        }
        if !w.iter().any(|&x| x > 0.0) {
            return Err(bad("weights".into(), "at least one weight must be > 0"));
        }
    }
    let width = rows[0].len();
    let mut gaps = Vec::with_capacity(rows.len());
    let mut ranges = Vec::with_capacity(rows.len());
    let mut weights = Vec::with_capacity(rows.len());
    for (i, row) in rows.iter().enumerate() {
        if rectangular && row.len() != width {
            return Err(bad(
                format!("q[{i}]"),
                format!("has {} actions, row 0 has {width}", row.len()),
            ));
        }
        if row.len() < 2 {
            return Err(bad(
                format!("{name}[{i}]"),
                "needs at least two action values to have a gap",
            ));
        }
        let (mut best, mut second) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        let mut lowest = f64::INFINITY;
        for (j, &v) in row.iter().enumerate() {
            if !v.is_finite() {
                let what = if v.is_nan() { "NaN" } else { "infinite" };
                return Err(bad(format!("{name}[{i}][{j}]"), format!("value is {what}")));
            }
            if v.abs() > MAX_ABS_Q {
                return Err(bad(
                    format!("{name}[{i}][{j}]"),
                    format!("|value| exceeds {MAX_ABS_Q:e}"),
                ));
            }
            if v > best {
                second = best;
                best = v;
            } else if v > second {
                second = v;
            }
            lowest = lowest.min(v);
        }
        // States of weight 0 are validated but left out of the aggregates.
        let w = snapshot.weights.as_ref().map_or(1.0, |w| w[i]);
        if w > 0.0 {
            gaps.push(best - second);
            ranges.push(best - lowest);
            weights.push(w);
        }
    }
    let (gap, scale) = match &snapshot.weights {
        None => (
            match config.gap_aggregate {
                GapAggregate::Min => gaps.iter().copied().fold(f64::INFINITY, f64::min),
                GapAggregate::Quantile => quantile(&mut gaps, config.gap_quantile),
            },
            quantile(&mut ranges, 0.5),
        ),
        Some(_) => (
            match config.gap_aggregate {
                GapAggregate::Min => gaps.iter().copied().fold(f64::INFINITY, f64::min),
                GapAggregate::Quantile => weighted_quantile(&gaps, &weights, config.gap_quantile),
            },
            weighted_quantile(&ranges, &weights, 0.5),
        ),
    };
    Ok(GapReading { gap, scale })
}

/// The weighted quantile by the inverted CDF: the smallest value whose cumulative weight
/// reaches q of the total (numpy's `quantile(a, q, weights=w, method="inverted_cdf")`).
/// `values` non-empty, weights > 0.
pub fn weighted_quantile(values: &[f64], weights: &[f64], q: f64) -> f64 {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let total: f64 = weights.iter().sum();
    let target = q * total;
    let mut cumulative = 0.0;
    for &i in &order {
        cumulative += weights[i];
        if cumulative >= target {
            return values[i];
        }
    }
    values[order[order.len() - 1]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::online::config::SessionConfigInput;

    fn config(json: &str) -> SessionConfig {
        SessionConfig::resolve(&serde_json::from_str::<SessionConfigInput>(json).unwrap()).unwrap()
    }

    #[test]
    fn the_gap_is_the_smallest_best_minus_second_best() {
        let snap = QSnapshot {
            t: None,
            q: Some(vec![
                vec![1.0, 3.0, 2.5],
                vec![0.0, 0.0, -1.0],
                vec![5.0, 1.0, 2.0],
            ]),
            candidates: None,
            weights: None,
        };
        let g = measure(&snap, &config("{}")).unwrap();
        // Per state: 0.5, 0 (a tie), 3; ranges 2, 1, 4 → median 2.
        assert_eq!(g.gap, 0.0);
        assert_eq!(g.scale, 2.0);
    }

    #[test]
    fn the_quantile_gap_interpolates_like_numpy() {
        let snap = QSnapshot {
            t: None,
            candidates: Some(vec![
                vec![1.0, 0.0],
                vec![2.0, 0.0, 0.5],
                vec![4.0, 0.0],
                vec![0.0, 8.0],
            ]),
            q: None,
            weights: None,
        };
        let g = measure(
            &snap,
            &config(r#"{"gap_aggregate":"quantile","gap_quantile":0.5}"#),
        )
        .unwrap();
        // Gaps 1, 1.5, 4, 8 → median (1.5 + 4) / 2.
        assert_eq!(g.gap, 2.75);
        let mut v = vec![3.0, 1.0, 2.0, 4.0];
        assert!((quantile(&mut v, 0.1) - 1.3).abs() < 1e-12);
    }

    #[test]
    fn malformed_snapshots_name_the_entry() {
        let c = config("{}");
        let field = |snap: QSnapshot| match measure(&snap, &c) {
            Err(OnlineError::InvalidInput { field, .. }) => field,
            other => panic!("expected InvalidInput, got {other:?}"),
        };
        let q = |rows: Vec<Vec<f64>>| QSnapshot {
            t: None,
            q: Some(rows),
            candidates: None,
            weights: None,
        };
        assert_eq!(field(q(vec![vec![1.0, 2.0], vec![1.0]])), "q[1]");
        assert_eq!(field(q(vec![vec![1.0, f64::NAN]])), "q[0][1]");
        assert_eq!(field(q(vec![vec![1.0]])), "q[0]");
        assert_eq!(field(q(vec![])), "q");
        assert_eq!(field(QSnapshot::default()), "q");
        let weighted = |w: Vec<f64>| QSnapshot {
            q: Some(vec![vec![1.0, 2.0], vec![0.0, 1.0]]),
            weights: Some(w),
            ..QSnapshot::default()
        };
        assert_eq!(field(weighted(vec![1.0])), "weights");
        assert_eq!(field(weighted(vec![1.0, -1.0])), "weights[1]");
        assert_eq!(field(weighted(vec![0.0, 0.0])), "weights");
    }

    #[test]
    fn weights_pick_the_states_that_matter() {
        // Gaps 0.1, 1, 2, 3 with visit counts 1, 1, 10, 10: the weighted 10% quantile is the
        // first value whose cumulative weight reaches 2.2, i.e. 2 (numpy inverted_cdf).
        let snap = QSnapshot {
            q: Some(vec![
                vec![0.0, 0.1],
                vec![0.0, 1.0],
                vec![0.0, 2.0],
                vec![0.0, 3.0],
            ]),
            weights: Some(vec![1.0, 1.0, 10.0, 10.0]),
            ..QSnapshot::default()
        };
        let c = config(r#"{"gap_aggregate":"quantile","gap_quantile":0.1}"#);
        assert_eq!(measure(&snap, &c).unwrap().gap, 2.0);
        // A state of weight 0 is left out of the minimum too.
        let zero = QSnapshot {
            weights: Some(vec![0.0, 1.0, 1.0, 1.0]),
            ..snap
        };
        assert_eq!(measure(&zero, &config("{}")).unwrap().gap, 1.0);
    }
}
