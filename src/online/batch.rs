//! Whole-batch validation (SPEC §1.2, §3 "nothing silently lost"): a `TransitionBatch` is checked
//! completely and turned into flat, ready-to-apply columns before the session is touched, so a
//! refused batch leaves the session exactly as it was.
//!
//! Ranges: tabular ids are below `n_states` / `n_actions` when configured, else below 2^32 (the
//! key packs (s, a) into 64 bits); steps are below 2^62; |r|, |φ|, |state| and |action| are at
//! most 1e100, so every sum and square the estimators form stays finite; a batch may cross at
//! most `MAX_TICKS_PER_BATCH` ticks; at most `transitions_per_step` transitions share a step.

use serde_json::Value;

use crate::online::config::{Features, SessionConfig, VectorFeatures};
use crate::online::error::{OnlineError, Result};
use crate::online::features::{combine_key, VectorEncoder};
use crate::online::session::{ActionColumn, TransitionBatch};

/// Largest magnitude accepted for any number in a batch.
pub const MAX_ABS_VALUE: f64 = 1e100;
/// Steps must stay below this (tick arithmetic never overflows).
pub const MAX_STEP: u64 = 1 << 62;
/// Most ticks one batch may make the session evaluate (each costs O(minibatch)); a larger jump
/// of the step counter is refused rather than stalling the session.
pub const MAX_TICKS_PER_BATCH: u64 = 1_000_000;

/// Where the session stands, as validation needs it.
#[derive(Clone, Copy, Debug)]
pub struct Position {
    pub step: u64,
    /// Transitions already applied at `step`.
    pub at_step: u64,
    pub any_transition: bool,
    pub last_tick: u64,
}

/// A validated batch in the form the windows store.
#[derive(Debug, Default)]
pub struct Prepared {
    pub steps: Vec<u64>,
    pub keys: Vec<u64>,
    pub rewards: Vec<f64>,
    /// Tabular: next-state ids.
    pub nexts: Vec<u64>,
    /// Vector: φ rows (after the optional map), `phi_dim` values each.
    pub phi: Vec<f64>,
}

impl Prepared {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

fn bad(field: impl Into<String>, message: impl Into<String>) -> OnlineError {
    OnlineError::InvalidInput {
        field: field.into(),
        message: message.into(),
    }
}

fn check_number(field: impl FnOnce() -> String, what: &str, x: f64) -> Result<()> {
    if x.is_nan() {
        return Err(bad(field(), format!("{what} is NaN")));
    }
    if x.is_infinite() {
        return Err(bad(field(), format!("{what} is infinite")));
    }
    if x.abs() > MAX_ABS_VALUE {
        return Err(bad(field(), format!("|{what}| exceeds {MAX_ABS_VALUE:e}")));
    }
    Ok(())
}

fn check_len(name: &str, len: usize, n: usize) -> Result<()> {
    if len != n {
        return Err(bad(
            name,
            format!("has {len} entries but `r` has {n} (columns must have equal lengths)"),
        ));
    }
    Ok(())
}

fn check_rows(name: &str, rows: &[Vec<f64>], dim: usize, what: &str) -> Result<()> {
    for (i, row) in rows.iter().enumerate() {
        if row.len() != dim {
            return Err(bad(
                format!("{name}[{i}]"),
                format!("has dimension {} but the session expects {dim}", row.len()),
            ));
        }
        for (j, &x) in row.iter().enumerate() {
            check_number(|| format!("{name}[{i}][{j}]"), what, x)?;
        }
    }
    Ok(())
}

fn not_accepted(name: &str, kind: &str) -> OnlineError {
    bad(name, format!("is not accepted by a {kind} session"))
}

/// The `a` column of a batch: integers, or action vectors for continuous actions.
enum Actions {
    Ids(Vec<u64>),
    Vectors(Vec<Vec<f64>>),
}

fn parse_actions(
    a: ActionColumn,
    n: usize,
    action_dim: Option<usize>,
    bound: u64,
) -> Result<Actions> {
    // The fast paths: a column that decoded into the typed form the session expects.
    let a = match (a, action_dim) {
        (ActionColumn::Ids(ids), None) => {
            check_len("a", ids.len(), n)?;
            if let Some(i) = ids.iter().position(|&id| id >= bound) {
                return Err(bad(
                    format!("a[{i}]"),
                    format!("action id {} is out of range (must be < {bound})", ids[i]),
                ));
            }
            return Ok(Actions::Ids(ids));
        }
        (ActionColumn::Vectors(rows), Some(dim)) if rows.iter().all(|r| r.len() == dim) => {
            check_len("a", rows.len(), n)?;
            for (i, row) in rows.iter().enumerate() {
                for (j, &x) in row.iter().enumerate() {
                    check_number(|| format!("a[{i}][{j}]"), "action", x)?;
                }
            }
            return Ok(Actions::Vectors(rows));
        }
        (a, _) => a,
    };
    let Some(items) = a.to_values() else {
        return Err(bad("a", "must be an array"));
    };
    check_len("a", items.len(), n)?;
    match action_dim {
        None => {
            let mut ids = Vec::with_capacity(n);
            for (i, v) in items.iter().enumerate() {
                match v.as_u64() {
                    Some(id) if id < bound => ids.push(id),
                    Some(id) => {
                        return Err(bad(
                            format!("a[{i}]"),
                            format!("action id {id} is out of range (must be < {bound})"),
                        ))
                    }
                    None => {
                        return Err(bad(
                            format!("a[{i}]"),
                            "action must be a non-negative integer",
                        ))
                    }
                }
            }
            Ok(Actions::Ids(ids))
        }
        Some(dim) => {
            let mut rows = Vec::with_capacity(n);
            for (i, v) in items.iter().enumerate() {
                let Value::Array(xs) = v else {
                    return Err(bad(
                        format!("a[{i}]"),
                        format!("continuous action must be an array of {dim} numbers"),
                    ));
                };
                if xs.len() != dim {
                    return Err(bad(
                        format!("a[{i}]"),
                        format!("has dimension {} but the session expects {dim}", xs.len()),
                    ));
                }
                let mut row = Vec::with_capacity(dim);
                for (j, x) in xs.iter().enumerate() {
                    let Some(x) = x.as_f64() else {
                        return Err(bad(format!("a[{i}][{j}]"), "action entry must be a number"));
                    };
                    check_number(|| format!("a[{i}][{j}]"), "action", x)?;
                    row.push(x);
                }
                rows.push(row);
            }
            Ok(Actions::Vectors(rows))
        }
    }
}

/// Validate steps and number them; checks monotonicity, the session's step, the per-step cap
/// and the tick budget.
fn steps(t: Option<Vec<u64>>, n: usize, pos: Position, config: &SessionConfig) -> Result<Vec<u64>> {
    let sent = t.is_some();
    let steps = match t {
        Some(t) => {
            check_len("t", t.len(), n)?;
            if let Some(&first) = t.first() {
                if first < pos.step {
                    return Err(OnlineError::StepConflict {
                        field: "t[0]".into(),
                        message: format!("step {first} is below the session's step {}", pos.step),
                    });
                }
            }
            for i in 1..n {
                if t[i] < t[i - 1] {
                    return Err(bad(
                        format!("t[{i}]"),
                        format!(
                            "step {} decreases within the batch (after {})",
                            t[i],
                            t[i - 1]
                        ),
                    ));
                }
            }
            t
        }
        None => {
            let first = pos.step + 1;
            (0..n as u64).map(|i| first + i).collect()
        }
    };
    if let Some(&last) = steps.last() {
        if last >= MAX_STEP {
            return Err(bad(
                format!("t[{}]", n - 1),
                format!("step must be below 2^62, got {last}"),
            ));
        }
        let ticks = last / config.h - pos.last_tick / config.h;
        if ticks > MAX_TICKS_PER_BATCH {
            return Err(bad(
                format!("t[{}]", n - 1),
                format!(
                    "the batch would advance {ticks} ticks (h = {}); at most {MAX_TICKS_PER_BATCH} per batch",
                    config.h
                ),
            ));
        }
    }
    let cap = config.transitions_per_step;
    if !sent && cap >= 1 {
        // Numbered after the session's step: every step is new and holds one transition.
        return Ok(steps);
    }
    let (mut current, mut count) = (pos.step, if pos.any_transition { pos.at_step } else { 0 });
    for (i, &s) in steps.iter().enumerate() {
        if s == current {
            count += 1;
        } else {
            current = s;
            count = 1;
        }
        if count > cap {
            return Err(bad(
                format!("t[{i}]"),
                format!(
                    "more than transitions_per_step = {cap} transitions at step {s}; raise `transitions_per_step` at session creation"
                ),
            ));
        }
    }
    Ok(steps)
}

/// Validate a whole batch against the session's features and position.
pub fn prepare(
    batch: TransitionBatch,
    config: &SessionConfig,
    encoder: Option<&VectorEncoder>,
    pos: Position,
) -> Result<Prepared> {
    let n = batch.r.len();
    // One pass without branches (NaN and ±∞ fail `|r| ≤ MAX` too); the checks that name the
    // first bad reward only when there is one.
    let rewards_ok = batch
        .r
        .iter()
        .fold(true, |ok, &r| ok & (r.abs() <= MAX_ABS_VALUE));
    if !rewards_ok {
        for (i, &r) in batch.r.iter().enumerate() {
            check_number(|| format!("r[{i}]"), "reward", r)?;
        }
    }
    match &config.features {
        Features::Tabular(tab) => {
            for (name, present) in [
                ("key", batch.key.is_some()),
                ("state", batch.state.is_some()),
                ("phi_next", batch.phi_next.is_some()),
            ] {
                if present {
                    return Err(not_accepted(name, "tabular"));
                }
            }
            let s = batch
                .s
                .ok_or_else(|| bad("s", "is required for a tabular session"))?;
            let a = batch
                .a
                .ok_or_else(|| bad("a", "is required for a tabular session"))?;
            let s_next = batch
                .s_next
                .ok_or_else(|| bad("s_next", "is required for a tabular session"))?;
            check_len("s", s.len(), n)?;
            check_len("s_next", s_next.len(), n)?;
            let n_states = tab.n_states.unwrap_or(1 << 32);
            let n_actions = tab.n_actions.unwrap_or(1 << 32);
            // The common case in one pass without branches: integer actions and every id in
            // range, where the checks that name the bad element could not fail.
            let in_range = match &a {
                ActionColumn::Ids(ids) if ids.len() == n => {
                    let rows = s.iter().zip(&s_next).zip(ids);
                    rows.fold(true, |ok, ((&s, &x), &a)| {
                        ok & (s < n_states) & (x < n_states) & (a < n_actions)
                    })
                }
                _ => false,
            };
            let a = match a {
                ActionColumn::Ids(ids) if in_range => ids,
                a => {
                    let Actions::Ids(a) = parse_actions(a, n, None, n_actions)? else {
                        unreachable!("integer actions requested")
                    };
                    for (name, col) in [("s", &s), ("s_next", &s_next)] {
                        for (i, &id) in col.iter().enumerate() {
                            if id >= n_states {
                                return Err(bad(
                                    format!("{name}[{i}]"),
                                    format!("state id {id} is out of range (must be < {n_states})"),
                                ));
                            }
                        }
                    }
                    a
                }
            };
            let steps = steps(batch.t, n, pos, config)?;
            let keys = s.iter().zip(&a).map(|(&s, &a)| (s << 32) | a).collect();
            Ok(Prepared {
                steps,
                keys,
                rewards: batch.r,
                nexts: s_next,
                phi: Vec::new(),
            })
        }
        Features::Vector(spec) => {
            let encoder = encoder.expect("vector sessions have an encoder");
            prepare_vector(batch, n, spec, encoder, config, pos)
        }
    }
}

fn prepare_vector(
    batch: TransitionBatch,
    n: usize,
    spec: &VectorFeatures,
    encoder: &VectorEncoder,
    config: &SessionConfig,
    pos: Position,
) -> Result<Prepared> {
    for (name, present) in [("s", batch.s.is_some()), ("s_next", batch.s_next.is_some())] {
        if present {
            return Err(not_accepted(name, "vector"));
        }
    }
    let phi_next = batch
        .phi_next
        .ok_or_else(|| bad("phi_next", "is required for a vector session"))?;
    check_len("phi_next", phi_next.len(), n)?;
    check_rows("phi_next", &phi_next, spec.dim, "feature")?;
    let from_state = batch.state.is_some();
    let state_keys: Vec<u64> = match (batch.key, batch.state) {
        (Some(_), Some(_)) => return Err(bad("state", "send either `key` or `state`, not both")),
        (Some(key), None) => {
            check_len("key", key.len(), n)?;
            key
        }
        (None, Some(state)) => {
            if spec.keying.is_none() {
                return Err(bad(
                    "state",
                    "this session has no `keying` quantiser: send an explicit `key` column",
                ));
            }
            check_len("state", state.len(), n)?;
            check_rows("state", &state, spec.state_dim(), "state feature")?;
            state
                .iter()
                .map(|x| encoder.state_key(x).expect("keying configured"))
                .collect()
        }
        (None, None) => {
            return Err(bad(
                "key",
                "a vector session needs a `key` column or a `state` column",
            ))
        }
    };
    if from_state && batch.a.is_none() {
        return Err(bad(
            "a",
            "is required when keys are made from `state` (an explicit `key` may omit it)",
        ));
    }
    let keys = match batch.a {
        Some(a) => match parse_actions(a, n, spec.action_dim, u64::MAX)? {
            Actions::Ids(ids) => state_keys
                .iter()
                .zip(&ids)
                .map(|(&s, &a)| combine_key(s, a))
                .collect(),
            Actions::Vectors(rows) => state_keys
                .iter()
                .zip(&rows)
                .map(|(&s, a)| combine_key(s, encoder.action_key(a).expect("action quantiser")))
                .collect(),
        },
        None => state_keys,
    };
    let steps = steps(batch.t, n, pos, config)?;
    let width = spec.phi_dim();
    let mut phi = Vec::with_capacity(n * width);
    match &encoder.phi_map {
        Some(map) => {
            let mut out = vec![0.0; width];
            for row in &phi_next {
                map.apply(row, &mut out);
                phi.extend_from_slice(&out);
            }
        }
        None => {
            for row in &phi_next {
                phi.extend_from_slice(row);
            }
        }
    }
    Ok(Prepared {
        steps,
        keys,
        rewards: batch.r,
        nexts: Vec::new(),
        phi,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tabular session of 5 states and 2 actions.
    fn config() -> SessionConfig {
        SessionConfig::resolve(
            &serde_json::from_str(r#"{"features": {"tabular": {"n_states": 5, "n_actions": 2}}}"#)
                .unwrap(),
        )
        .unwrap()
    }

    fn field(batch: TransitionBatch) -> String {
        let pos = Position {
            step: 0,
            at_step: 0,
            any_transition: false,
            last_tick: 0,
        };
        match prepare(batch, &config(), None, pos) {
            Err(OnlineError::InvalidInput { field, .. }) => field,
            other => panic!("expected a refusal, got {other:?}"),
        }
    }

    fn batch(s: &[u64], a: &[u64], s_next: &[u64]) -> TransitionBatch {
        TransitionBatch {
            s: Some(s.to_vec()),
            a: Some(ActionColumn::Ids(a.to_vec())),
            r: vec![0.5; s.len()],
            s_next: Some(s_next.to_vec()),
            ..TransitionBatch::default()
        }
    }

    /// Out-of-range ids are named as the per-column checks name them (actions, then states,
    /// then next states, each at its first bad row), whatever the one-pass check saw first.
    #[test]
    fn the_first_bad_id_is_named_in_column_order() {
        assert_eq!(field(batch(&[0, 9, 1], &[0, 1, 2], &[7, 0, 0])), "a[2]");
        assert_eq!(field(batch(&[0, 9, 1], &[0, 1, 1], &[7, 0, 0])), "s[1]");
        assert_eq!(
            field(batch(&[0, 1, 1], &[0, 1, 1], &[0, 7, 8])),
            "s_next[1]"
        );
        assert_eq!(field(batch(&[0, 1], &[0, 1, 1], &[0, 1])), "a");
        let mut b = batch(&[0, 1, 1], &[0, 1, 1], &[0, 7, 8]);
        b.r[2] = f64::NAN;
        assert_eq!(field(b), "r[2]");
        let mut b = batch(&[0, 1, 1], &[0, 1, 1], &[0, 1, 1]);
        b.r[1] = -2e100;
        assert_eq!(field(b), "r[1]");
    }

    #[test]
    fn a_batch_in_range_is_prepared() {
        let config = config();
        let pos = Position {
            step: 7,
            at_step: 1,
            any_transition: true,
            last_tick: 0,
        };
        let p = prepare(
            batch(&[0, 4, 1], &[1, 0, 1], &[4, 1, 0]),
            &config,
            None,
            pos,
        )
        .unwrap();
        assert_eq!(p.steps, [8, 9, 10]);
        assert_eq!(p.keys, [1, 4 << 32, (1 << 32) | 1]);
        assert_eq!(p.nexts, [4, 1, 0]);
    }
}
