//! The JSON bodies of the ingest routes (SPEC §1.6): a columnar [`TransitionBatch`] (also one
//! NDJSON line) and a [`QSnapshot`]. They are decoded strictly ([`crate::json`]: objects where
//! objects are expected, no key twice, no unknown field) and then converted into the domain's
//! values of the same name. Nothing here can fail once serde has accepted the shape: which
//! columns a session needs, lengths, ranges and finiteness are the domain's checks, made alike
//! for JSON and protobuf bodies, so the conversions are `From` (and `TryFrom` with
//! `Infallible` through the standard blanket impl).
//!
//! The `a` column is decoded by its own visitor ([`Actions`]): integer ids or action vectors go
//! straight into typed vectors, anything else is kept as JSON values, so that the domain, which
//! knows whether the session takes ids or vectors, can name the element at fault (`a[3]`).

use serde::Deserialize;
use utoipa::ToSchema;

use crate::online::{self, ActionColumn};

/// A columnar batch of transitions as sent on the wire (SPEC §1.6). Which columns are required
/// depends on the session's `features`: `tabular` needs `s`, `a`, `r`, `s_next`; `vector` needs
/// `r`, `phi_next` and either `key` or `state` (with `state`, `a` too: integer actions, or action
/// vectors when `action_dim` is configured). `t` is optional everywhere: when omitted,
/// transitions are numbered consecutively after the session's current step.
#[derive(Clone, Debug, Default, Deserialize, PartialEq, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TransitionBatch {
    #[serde(default)]
    pub t: Option<Vec<u64>>,
    #[serde(default)]
    pub s: Option<Vec<u64>>,
    /// Integer actions, or (vector sessions with continuous actions) action vectors.
    #[serde(default)]
    #[schema(value_type = Option<Vec<Object>>)]
    pub a: Option<Actions>,
    /// Rewards: the one column every batch needs (the others depend on the features).
    #[serde(default)]
    #[schema(required = true)]
    pub r: Vec<f64>,
    #[serde(default)]
    pub s_next: Option<Vec<u64>>,
    #[serde(default)]
    pub key: Option<Vec<u64>>,
    #[serde(default)]
    pub state: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub phi_next: Option<Vec<Vec<f64>>>,
    /// The Q snapshot taken at the batch's last step (the combined request of a trainer loop):
    /// it counts at the tick that step closes, even when that tick is evaluated by this very
    /// batch. Its `t`, if sent, must be that step.
    #[serde(default)]
    pub snapshot: Option<QSnapshot>,
}

impl From<TransitionBatch> for online::TransitionBatch {
    fn from(batch: TransitionBatch) -> Self {
        online::TransitionBatch {
            t: batch.t,
            s: batch.s,
            a: batch.a.map(|a| a.0),
            r: batch.r,
            s_next: batch.s_next,
            key: batch.key,
            state: batch.state,
            phi_next: batch.phi_next,
            snapshot: batch.snapshot.map(online::QSnapshot::from),
        }
    }
}

/// A Q-value snapshot (SPEC §1.3, §1.6): a B×A matrix `q` for discrete actions, or per state the
/// values of a few candidate actions (`candidates`, ragged allowed). Exactly one is given.
#[derive(Clone, Debug, Default, Deserialize, PartialEq, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct QSnapshot {
    #[serde(default)]
    pub t: Option<u64>,
    #[serde(default)]
    pub q: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub candidates: Option<Vec<Vec<f64>>>,
    /// Optional per-state weights (e.g. visit counts, ≥ 0, one per row): the quantile gap is
    /// then the weighted quantile, and states of weight 0 are left out of every aggregate.
    #[serde(default)]
    pub weights: Option<Vec<f64>>,
}

impl From<QSnapshot> for online::QSnapshot {
    fn from(snapshot: QSnapshot) -> Self {
        online::QSnapshot {
            t: snapshot.t,
            q: snapshot.q,
            candidates: snapshot.candidates,
            weights: snapshot.weights,
        }
    }
}

/// The `a` column as decoded from JSON: integer ids or action vectors straight into typed
/// vectors (a `serde_json::Value` per id would cost 32 bytes for a 2-byte token), and anything
/// else kept as JSON values ([`ActionColumn::Values`], [`ActionColumn::NotArray`]) for the
/// domain's validation to name.
#[derive(Clone, Debug, PartialEq)]
pub struct Actions(pub ActionColumn);

impl<'de> Deserialize<'de> for Actions {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::{MapAccess, SeqAccess, Visitor};
        use serde_json::Value;

        /// One element: an id, a row of numbers, or another value.
        enum Item {
            Id(u64),
            Row(Vec<f64>),
            Other(Value),
        }

        impl<'de> Deserialize<'de> for Item {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let value = Value::deserialize(d)?;
                Ok(match value {
                    Value::Number(ref n) if n.is_u64() => Item::Id(n.as_u64().unwrap_or(0)),
                    Value::Array(ref xs) if xs.iter().all(Value::is_number) => {
                        Item::Row(xs.iter().filter_map(Value::as_f64).collect())
                    }
                    other => Item::Other(other),
                })
            }
        }

        struct ColumnVisitor;

        impl<'de> Visitor<'de> for ColumnVisitor {
            type Value = ActionColumn;

            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("an array of actions")
            }

            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<ActionColumn, A::Error> {
                let mut column = ActionColumn::Ids(Vec::new());
                while let Some(item) = seq.next_element::<Item>()? {
                    column = match (column, item) {
                        (ActionColumn::Ids(mut ids), Item::Id(id)) => {
                            ids.push(id);
                            ActionColumn::Ids(ids)
                        }
                        (ActionColumn::Ids(ids), Item::Row(row)) if ids.is_empty() => {
                            ActionColumn::Vectors(vec![row])
                        }
                        (ActionColumn::Vectors(mut rows), Item::Row(row)) => {
                            rows.push(row);
                            ActionColumn::Vectors(rows)
                        }
                        (column, item) => {
                            let mut values = column.to_values().unwrap_or_default();
                            values.push(match item {
                                Item::Id(id) => id.into(),
                                Item::Row(row) => row.into(),
                                Item::Other(value) => value,
                            });
                            ActionColumn::Values(values)
                        }
                    };
                }
                Ok(column)
            }

            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<ActionColumn, A::Error> {
                let value = Value::deserialize(serde::de::value::MapAccessDeserializer::new(map))?;
                Ok(ActionColumn::NotArray(value))
            }

            fn visit_bool<E: serde::de::Error>(self, v: bool) -> Result<ActionColumn, E> {
                Ok(ActionColumn::NotArray(v.into()))
            }

            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<ActionColumn, E> {
                Ok(ActionColumn::NotArray(v.into()))
            }

            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<ActionColumn, E> {
                Ok(ActionColumn::NotArray(v.into()))
            }

            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<ActionColumn, E> {
                Ok(ActionColumn::NotArray(v.into()))
            }

            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<ActionColumn, E> {
                Ok(ActionColumn::NotArray(v.into()))
            }

            fn visit_unit<E: serde::de::Error>(self) -> Result<ActionColumn, E> {
                Ok(ActionColumn::NotArray(Value::Null))
            }
        }

        d.deserialize_any(ColumnVisitor).map(Actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn actions(text: &str) -> ActionColumn {
        let batch: TransitionBatch =
            crate::json::from_slice(format!(r#"{{"r": [], "a": {text}}}"#).as_bytes()).unwrap();
        online::TransitionBatch::from(batch)
            .a
            .expect("an `a` column")
    }

    #[test]
    fn ids_and_vectors_decode_typed_and_anything_else_is_kept_for_the_domain_to_name() {
        assert_eq!(actions("[0, 2, 1]"), ActionColumn::Ids(vec![0, 2, 1]));
        assert_eq!(actions("[]"), ActionColumn::Ids(Vec::new()));
        assert_eq!(
            actions("[[0.5, 1], [2, -3]]"),
            ActionColumn::Vectors(vec![vec![0.5, 1.0], vec![2.0, -3.0]])
        );
        assert_eq!(
            actions(r#"[0, "x", -1]"#),
            ActionColumn::Values(vec![json!(0), json!("x"), json!(-1)])
        );
        assert_eq!(
            actions("[[1], 2]"),
            ActionColumn::Values(vec![json!([1.0]), json!(2)])
        );
        assert_eq!(actions("7"), ActionColumn::NotArray(json!(7)));
        assert_eq!(
            actions(r#"{"k": 1}"#),
            ActionColumn::NotArray(json!({"k": 1}))
        );
    }

    #[test]
    fn a_batch_and_its_snapshot_convert_field_for_field() {
        let text = br#"{"t": [4, 5], "s": [1, 2], "a": [0, 1], "r": [0.5, 0.25],
            "s_next": [2, 3], "snapshot": {"t": 5, "q": [[1.0, 0.5]], "weights": [2.0]}}"#;
        let batch: online::TransitionBatch = crate::json::from_slice::<TransitionBatch>(text)
            .unwrap()
            .into();
        assert_eq!(batch.t, Some(vec![4, 5]));
        assert_eq!(batch.s, Some(vec![1, 2]));
        assert_eq!(batch.a, Some(ActionColumn::Ids(vec![0, 1])));
        assert_eq!(batch.r, vec![0.5, 0.25]);
        assert_eq!(batch.s_next, Some(vec![2, 3]));
        assert_eq!((batch.key, batch.state, batch.phi_next), (None, None, None));
        let snapshot = batch.snapshot.expect("the snapshot");
        assert_eq!(snapshot.t, Some(5));
        assert_eq!(snapshot.q, Some(vec![vec![1.0, 0.5]]));
        assert_eq!(snapshot.candidates, None);
        assert_eq!(snapshot.weights, Some(vec![2.0]));
    }

    #[test]
    fn an_unknown_field_a_duplicate_key_or_an_array_body_is_refused() {
        for text in [
            r#"{"r": [], "rewards": []}"#,
            r#"{"r": [], "r": []}"#,
            r#"[[0], [0], [1.0]]"#,
            r#"{"r": [], "snapshot": [[1.0]]}"#,
        ] {
            let error = crate::json::from_slice::<TransitionBatch>(text.as_bytes()).unwrap_err();
            assert_eq!(error.kind, crate::json::JsonErrorKind::Shape, "{text}");
        }
        let error = crate::json::from_slice::<QSnapshot>(br#"{"q": [], "w": 1}"#).unwrap_err();
        assert_eq!(error.kind, crate::json::JsonErrorKind::Shape);
    }
}
