//! Wire types (issue 9, "one HTTP layer"; issue 10, protobuf on the wire): the messages of
//! `proto/htsched.proto` as prost types ([`pb`]), and their conversions to and from the domain
//! values of [`crate::online`]. Requests convert into domain values with `TryFrom` (the checks
//! that only the wire can make: a JSON-only field set in protobuf, two forms of one column);
//! everything else, lengths, ranges, finiteness, is validated by the domain core exactly as for
//! JSON, so both encodings give the same answers and the same errors.
//!
//! The domain core keeps no protobuf type. (The JSON request bodies still decode straight into
//! the domain's `TransitionBatch` and `QSnapshot` through serde, which the journal also uses for
//! its CBOR records; see the module of each.)

use crate::online::{
    ActionColumn, HistoryEntry, IngestOutcome, OnlineError, QSnapshot, Schedule, SnapshotOutcome,
    TransitionBatch,
};

pub mod ingest;
pub mod session;

/// The prost messages compiled from `proto/htsched.proto` by `build.rs`.
pub mod pb {
    #![allow(clippy::all, clippy::pedantic, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/htsched.v1.rs"));
}

/// The media type of protobuf bodies and answers.
pub const PROTOBUF: &str = "application/x-protobuf";

fn invalid(field: &str, message: impl Into<String>) -> OnlineError {
    OnlineError::InvalidInput {
        field: field.to_owned(),
        message: message.into(),
    }
}

/// Proto3 has no absent repeated field: an empty column is an absent one.
fn column<T>(values: Vec<T>) -> Option<Vec<T>> {
    (!values.is_empty()).then_some(values)
}

fn rows(rows: Vec<pb::Row>) -> Option<Vec<Vec<f64>>> {
    column(rows.into_iter().map(|row| row.values).collect())
}

impl TryFrom<pb::TransitionBatch> for TransitionBatch {
    type Error = OnlineError;

    fn try_from(batch: pb::TransitionBatch) -> Result<Self, OnlineError> {
        if !batch.a.is_empty() {
            return Err(invalid(
                "a",
                "is the JSON form of the actions; in protobuf send `a_ids` (integer actions) or \
                 `a_vectors` (action vectors)",
            ));
        }
        let a = match (batch.a_ids.is_empty(), batch.a_vectors.is_empty()) {
            (true, true) => None,
            (false, true) => Some(ActionColumn::Ids(batch.a_ids)),
            (true, false) => Some(ActionColumn::Vectors(
                batch.a_vectors.into_iter().map(|row| row.values).collect(),
            )),
            (false, false) => {
                return Err(invalid(
                    "a_vectors",
                    "send either `a_ids` or `a_vectors`, not both",
                ))
            }
        };
        Ok(TransitionBatch {
            t: column(batch.t),
            s: column(batch.s),
            a,
            r: batch.r,
            s_next: column(batch.s_next),
            key: column(batch.key),
            state: rows(batch.state),
            phi_next: rows(batch.phi_next),
            snapshot: batch.snapshot.map(QSnapshot::from),
        })
    }
}

impl From<pb::QSnapshot> for QSnapshot {
    fn from(snapshot: pb::QSnapshot) -> Self {
        QSnapshot {
            t: snapshot.t,
            q: rows(snapshot.q),
            candidates: rows(snapshot.candidates),
            weights: column(snapshot.weights),
        }
    }
}

/// The protobuf form of a domain batch (what a client sends; used by tests and the load
/// example). Action columns of JSON values have no protobuf form and are dropped.
impl From<&TransitionBatch> for pb::TransitionBatch {
    fn from(batch: &TransitionBatch) -> Self {
        let to_rows = |rows: &Option<Vec<Vec<f64>>>| -> Vec<pb::Row> {
            rows.iter()
                .flatten()
                .map(|values| pb::Row {
                    values: values.clone(),
                })
                .collect()
        };
        let (a_ids, a_vectors) = match &batch.a {
            Some(ActionColumn::Ids(ids)) => (ids.clone(), Vec::new()),
            Some(ActionColumn::Vectors(v)) => (Vec::new(), to_rows(&Some(v.clone()))),
            _ => (Vec::new(), Vec::new()),
        };
        pb::TransitionBatch {
            t: batch.t.clone().unwrap_or_default(),
            s: batch.s.clone().unwrap_or_default(),
            a: Vec::new(),
            r: batch.r.clone(),
            s_next: batch.s_next.clone().unwrap_or_default(),
            key: batch.key.clone().unwrap_or_default(),
            state: to_rows(&batch.state),
            phi_next: to_rows(&batch.phi_next),
            snapshot: batch.snapshot.as_ref().map(pb::QSnapshot::from),
            a_ids,
            a_vectors,
        }
    }
}

impl From<&QSnapshot> for pb::QSnapshot {
    fn from(snapshot: &QSnapshot) -> Self {
        let to_rows = |rows: &Option<Vec<Vec<f64>>>| -> Vec<pb::Row> {
            rows.iter()
                .flatten()
                .map(|values| pb::Row {
                    values: values.clone(),
                })
                .collect()
        };
        pb::QSnapshot {
            t: snapshot.t,
            q: to_rows(&snapshot.q),
            candidates: to_rows(&snapshot.candidates),
            weights: snapshot.weights.clone().unwrap_or_default(),
        }
    }
}

impl From<&Schedule> for pb::Schedule {
    fn from(s: &Schedule) -> Self {
        let raw = &s.proxies.raw;
        let smoothed = &s.proxies.smoothed;
        let d = &s.proxies.drift;
        pb::Schedule {
            version: s.version,
            step: s.step,
            next_tick: s.next_tick,
            eta: s.eta,
            nu: s.nu,
            lambda: s.lambda,
            depth: s.depth,
            budget: s.budget,
            multipliers: Some(pb::Multipliers {
                eta: s.multipliers.eta,
                nu: s.multipliers.nu,
                lambda: s.multipliers.lambda,
            }),
            proxies: Some(pb::Proxies {
                raw: Some(pb::RawProxies {
                    dr: raw.dr,
                    dp: raw.dp,
                    pl: raw.pl,
                    curv: raw.curv,
                    gap: raw.gap,
                    kink: raw.kink,
                }),
                smoothed: Some(pb::SmoothedProxies {
                    pl: smoothed.pl,
                    curv: smoothed.curv,
                    kink: smoothed.kink,
                }),
                drift: Some(pb::DriftSignal {
                    z: d.z,
                    z_reward: d.z_reward,
                    z_transition: d.z_transition,
                    ratio: d.ratio,
                    smoothed_z: d.smoothed_z,
                    smoothed_ratio: d.smoothed_ratio,
                    gain: d.gain,
                    detected: d.detected,
                    keys: d.keys,
                    noise_ratio: d.noise_ratio,
                    smoothed_noise_ratio: d.smoothed_noise_ratio,
                    noise_multiplier: d.noise_multiplier,
                    ratio_reference: d.ratio_reference,
                }),
            }),
            geometric_load: s.geometric_load,
            regime: s.regime.as_str().to_owned(),
            warming_up: s.warming_up,
            gap_age: s.gap_age,
        }
    }
}

impl From<&IngestOutcome> for pb::IngestResponse {
    fn from(outcome: &IngestOutcome) -> Self {
        pb::IngestResponse {
            accepted: outcome.accepted as u64,
            step: outcome.step,
            ticks: outcome.ticks,
            updates: outcome.updates,
            holds: outcome.holds,
            lines: None,
            schedule: Some(pb::Schedule::from(&outcome.schedule)),
            snapshot: outcome.snapshot.map(|s| pb::SnapshotReading {
                gap: s.gap,
                kink: s.kink,
                tick: s.tick,
            }),
        }
    }
}

impl From<&SnapshotOutcome> for pb::SnapshotResponse {
    fn from(outcome: &SnapshotOutcome) -> Self {
        pb::SnapshotResponse {
            gap: outcome.gap,
            kink: outcome.kink,
            schedule: Some(pb::Schedule::from(&outcome.schedule)),
            tick: outcome.tick,
        }
    }
}

impl From<&HistoryEntry> for pb::HistoryEntry {
    fn from(entry: &HistoryEntry) -> Self {
        let s = pb::Schedule::from(&entry.schedule);
        pb::HistoryEntry {
            tick: entry.tick,
            applied: entry.applied,
            version: s.version,
            step: s.step,
            next_tick: s.next_tick,
            eta: s.eta,
            nu: s.nu,
            lambda: s.lambda,
            depth: s.depth,
            budget: s.budget,
            multipliers: s.multipliers,
            proxies: s.proxies,
            geometric_load: s.geometric_load,
            regime: s.regime,
            warming_up: s.warming_up,
            gap_age: s.gap_age,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_columns_are_absent_and_actions_take_their_concrete_form() {
        let batch = TransitionBatch::try_from(pb::TransitionBatch {
            s: vec![1, 2],
            a_ids: vec![0, 1],
            r: vec![0.5, 0.25],
            s_next: vec![2, 3],
            ..Default::default()
        })
        .unwrap();
        assert_eq!(batch.t, None);
        assert_eq!(batch.key, None);
        assert_eq!(batch.a, Some(ActionColumn::Ids(vec![0, 1])));
        let back = TransitionBatch::try_from(pb::TransitionBatch::from(&batch)).unwrap();
        assert_eq!(back, batch);
    }

    #[test]
    fn a_json_only_field_or_two_action_forms_are_refused_naming_the_field() {
        let error = TransitionBatch::try_from(pb::TransitionBatch {
            a: vec![pb::Any {}],
            ..Default::default()
        })
        .unwrap_err();
        assert!(matches!(error, OnlineError::InvalidInput { ref field, .. } if field == "a"));
        let error = TransitionBatch::try_from(pb::TransitionBatch {
            a_ids: vec![1],
            a_vectors: vec![pb::Row { values: vec![0.5] }],
            ..Default::default()
        })
        .unwrap_err();
        assert!(
            matches!(error, OnlineError::InvalidInput { ref field, .. } if field == "a_vectors")
        );
    }
}
