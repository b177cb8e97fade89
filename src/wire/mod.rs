//! Wire types (issue 9, "one HTTP layer"; issue 10, protobuf on the wire): the messages of
//! `proto/htsched.proto` as prost types ([`pb`]), and their conversions to and from the domain
//! values of [`crate::online`]. Requests convert into domain values with `TryFrom` (the checks
//! that only the wire can make: a JSON-only field set in protobuf, two forms of one column);
//! everything else, lengths, ranges, finiteness, is validated by the domain core exactly as for
//! JSON, so both encodings give the same answers and the same errors.
//!
//! The domain core keeps no protobuf type. The JSON request bodies are wire types too
//! ([`ingest`], [`session`]), converted into the domain's values with `From`; the domain's
//! `TransitionBatch` and `QSnapshot` keep serde only for the journal's CBOR records. The session
//! config (`SessionConfigInput`) is still deserialized by the domain itself.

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

/// Decode a `TransitionBatch` body made only of packed numeric columns (`t`, `s`, `r`,
/// `s_next`, `key`, `a_ids`: what a tabular trainer or a vector session with explicit keys
/// sends) straight into the domain batch, each column reserved to its exact length, with no
/// prost message in between. `None` for every other body: row columns, a snapshot, the JSON-only
/// `a`, unpacked or unknown fields, multi-byte tags, and anything malformed. The caller then
/// decodes with prost and [`TryFrom`], so every refusal and its message stay those of the
/// general path, and for the bodies taken here the result is the one that path gives (empty
/// columns absent, `a_ids` as [`ActionColumn::Ids`]; a column sent in several pieces is
/// concatenated, as prost does).
///
/// Why: prost grows each packed vector one push at a time and the conversion then moves the
/// columns again; this was most of the protobuf decode in the ingest profile
/// (docs/capacity.md, "Ingest hot path").
pub fn decode_packed_batch(bytes: &[u8]) -> Option<TransitionBatch> {
    let (mut t, mut s, mut r, mut s_next, mut key, mut a_ids) = (
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
    );
    let mut rest = bytes;
    while let Some((&tag, after)) = rest.split_first() {
        let (len, used) = varint(after)?;
        let end = used.checked_add(usize::try_from(len).ok()?)?;
        let field = after.get(used..end)?;
        rest = &after[end..];
        // Field number << 3 | wire type 2 (length-delimited, i.e. packed).
        match tag {
            0x0a => packed_varints(field, &mut t)?,
            0x12 => packed_varints(field, &mut s)?,
            0x22 => packed_doubles(field, &mut r)?,
            0x2a => packed_varints(field, &mut s_next)?,
            0x32 => packed_varints(field, &mut key)?,
            0x52 => packed_varints(field, &mut a_ids)?,
            _ => return None,
        }
    }
    Some(TransitionBatch {
        t: column(t),
        s: column(s),
        a: column(a_ids).map(ActionColumn::Ids),
        r,
        s_next: column(s_next),
        key: column(key),
        state: None,
        phi_next: None,
        snapshot: None,
    })
}

/// One base-128 varint at the start of `bytes` and its length, as prost reads it (at most ten
/// bytes, the tenth below 2); `None` where prost would refuse it.
#[inline]
fn varint(bytes: &[u8]) -> Option<(u64, usize)> {
    let mut value = 0u64;
    for (i, &b) in bytes.iter().take(10).enumerate() {
        if i == 9 && b >= 0x02 {
            return None;
        }
        value |= u64::from(b & 0x7f) << (7 * i);
        if b < 0x80 {
            return Some((value, i + 1));
        }
    }
    None
}

/// Append the varints of a packed field; `None` if one is truncated or invalid.
fn packed_varints(mut field: &[u8], out: &mut Vec<u64>) -> Option<()> {
    if field.last().is_some_and(|&b| b >= 0x80) {
        return None;
    }
    // Every varint ends with the one byte of it below 0x80.
    out.reserve(field.iter().filter(|&&b| b < 0x80).count());
    loop {
        // Eight one-byte varints at a time: ids below 128 (states, actions) are the common case,
        // and one test of the eight high bits replaces eight branches.
        while let Some((eight, rest)) = field.split_first_chunk::<8>() {
            if u64::from_le_bytes(*eight) & 0x8080_8080_8080_8080 != 0 {
                break;
            }
            out.extend(eight.iter().map(|&b| u64::from(b)));
            field = rest;
        }
        let Some((&b, rest)) = field.split_first() else {
            return Some(());
        };
        if b < 0x80 {
            out.push(u64::from(b));
            field = rest;
        } else {
            let (value, used) = varint(field)?;
            out.push(value);
            field = &field[used..];
        }
    }
}

/// Append the little-endian doubles of a packed field; `None` unless it is whole doubles.
fn packed_doubles(field: &[u8], out: &mut Vec<f64>) -> Option<()> {
    if field.len() % 8 != 0 {
        return None;
    }
    out.extend(
        field
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("chunks of 8"))),
    );
    Some(())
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

/// Rows as protobuf `Row` messages (none for an absent column).
fn rows_out(rows: Option<&[Vec<f64>]>) -> Vec<pb::Row> {
    rows.unwrap_or_default()
        .iter()
        .map(|values| pb::Row {
            values: values.clone(),
        })
        .collect()
}

/// The protobuf form of a domain batch (what a client sends; used by tests and the load
/// example). Action columns of JSON values have no protobuf form and are dropped.
impl From<&TransitionBatch> for pb::TransitionBatch {
    fn from(batch: &TransitionBatch) -> Self {
        let (a_ids, a_vectors) = match &batch.a {
            Some(ActionColumn::Ids(ids)) => (ids.clone(), Vec::new()),
            Some(ActionColumn::Vectors(v)) => (Vec::new(), rows_out(Some(v))),
            _ => (Vec::new(), Vec::new()),
        };
        pb::TransitionBatch {
            t: batch.t.clone().unwrap_or_default(),
            s: batch.s.clone().unwrap_or_default(),
            a: Vec::new(),
            r: batch.r.clone(),
            s_next: batch.s_next.clone().unwrap_or_default(),
            key: batch.key.clone().unwrap_or_default(),
            state: rows_out(batch.state.as_deref()),
            phi_next: rows_out(batch.phi_next.as_deref()),
            snapshot: batch.snapshot.as_ref().map(pb::QSnapshot::from),
            a_ids,
            a_vectors,
        }
    }
}

impl From<&QSnapshot> for pb::QSnapshot {
    fn from(snapshot: &QSnapshot) -> Self {
        pb::QSnapshot {
            t: snapshot.t,
            q: rows_out(snapshot.q.as_deref()),
            candidates: rows_out(snapshot.candidates.as_deref()),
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
                    q_ratio: d.q_ratio,
                    q_ratio_upper: d.q_ratio_upper,
                    smoothed_q_ratio_upper: d.smoothed_q_ratio_upper,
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

    /// prost and [`TryFrom`]: the general path that [`decode_packed_batch`] must agree with.
    fn general(bytes: &[u8]) -> Option<TransitionBatch> {
        use prost::Message;
        TransitionBatch::try_from(pb::TransitionBatch::decode(bytes).ok()?).ok()
    }

    #[test]
    fn the_packed_fast_path_decodes_what_prost_decodes() {
        use prost::Message;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for case in 0..200 {
            let n = rng.random_range(0..80usize);
            // Values of every varint length, and the extremes; in every other case mostly
            // one-byte values, in runs as long as the eight-at-a-time path reads.
            let small = if case % 2 == 0 { 0 } else { 30 };
            let ids = |rng: &mut rand_chacha::ChaCha8Rng| -> Vec<u64> {
                (0..n)
                    .map(|_| match rng.random_range(0..4 + small) {
                        0 | 4.. => rng.random_range(0..128),
                        1 => u64::MAX,
                        _ => rng.random::<u64>() >> rng.random_range(0..64),
                    })
                    .collect()
            };
            let message = pb::TransitionBatch {
                t: if case % 3 == 0 {
                    ids(&mut rng)
                } else {
                    Vec::new()
                },
                s: ids(&mut rng),
                a_ids: if case % 5 == 0 {
                    Vec::new()
                } else {
                    ids(&mut rng)
                },
                r: (0..n).map(|_| rng.random_range(-1e6..1e6)).collect(),
                s_next: ids(&mut rng),
                key: if case % 2 == 0 {
                    ids(&mut rng)
                } else {
                    Vec::new()
                },
                ..Default::default()
            };
            let bytes = message.encode_to_vec();
            let fast = decode_packed_batch(&bytes).expect("packed columns only");
            assert_eq!(Some(&fast), general(&bytes).as_ref(), "case {case}");
            // A column in two pieces is concatenated, as prost does.
            let mut twice = bytes.clone();
            twice.extend_from_slice(
                &pb::TransitionBatch {
                    s: vec![5, 300],
                    ..Default::default()
                }
                .encode_to_vec(),
            );
            assert_eq!(decode_packed_batch(&twice), general(&twice), "case {case}");
            // Every truncation is either refused by both or read alike.
            let cut = rng.random_range(0..=bytes.len());
            if let Some(fast) = decode_packed_batch(&bytes[..cut]) {
                assert_eq!(Some(fast), general(&bytes[..cut]), "case {case} cut {cut}");
            }
        }
    }

    #[test]
    fn bodies_beyond_packed_columns_are_left_to_prost() {
        use prost::Message;
        let with = |message: pb::TransitionBatch| message.encode_to_vec();
        for bytes in [
            with(pb::TransitionBatch {
                a: vec![pb::Any {}],
                ..Default::default()
            }),
            with(pb::TransitionBatch {
                phi_next: vec![pb::Row { values: vec![0.5] }],
                ..Default::default()
            }),
            with(pb::TransitionBatch {
                snapshot: Some(pb::QSnapshot::default()),
                ..Default::default()
            }),
            // `s` unpacked (wire type 0), an unknown field, a double column of 7 bytes, an
            // eleven-byte varint.
            vec![0x10, 0x01],
            vec![0x78, 0x01],
            vec![0x22, 0x07, 0, 0, 0, 0, 0, 0, 0],
            vec![
                0x12, 0x0b, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01,
            ],
            vec![
                0x12, 0x0a, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x02,
            ],
        ] {
            assert_eq!(decode_packed_batch(&bytes), None, "{bytes:?}");
        }
        // The largest varint prost reads is read alike.
        let max = [
            0x12, 0x0a, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01,
        ];
        assert_eq!(decode_packed_batch(&max).unwrap().s, Some(vec![u64::MAX]));
        assert_eq!(decode_packed_batch(&max), general(&max));
        assert_eq!(decode_packed_batch(&[]), general(&[]));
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
