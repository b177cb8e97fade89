//! The uploaded path of tabular MDPs (SPEC §2.1) and its options. Field names are the wire
//! contract.
//!
//! CONTRACT (skeleton): the engine owner completes this.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PathInput {
    pub gamma: f64,
    pub n_states: usize,
    pub n_actions: usize,
    #[serde(default)]
    pub metric: Metric,
    pub path: PathSpec,
    #[serde(default)]
    pub options: CertifyOptions,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
pub enum Metric {
    #[default]
    #[serde(rename = "discrete")]
    Discrete,
    #[serde(rename = "line")]
    Line,
    #[serde(rename = "ring")]
    Ring,
    #[serde(rename = "matrix")]
    Matrix(Vec<Vec<f64>>),
}

/// `path`: `{kind: "knots", knots, interpolation?}` or `{kind: "samples", knots}`. Decoded
/// through [`PathWire`] rather than as an internally tagged enum, which serde would buffer whole
/// (every number of every kernel) before looking at `kind`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(
    tag = "kind",
    rename_all = "lowercase",
    deny_unknown_fields,
    try_from = "PathWire"
)]
pub enum PathSpec {
    Knots {
        knots: Vec<KnotInput>,
        #[serde(default)]
        interpolation: Interpolation,
    },
    Samples {
        knots: Vec<KnotInput>,
    },
}

/// The wire form of [`PathSpec`]: a plain struct, decoded as it streams.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathWire {
    pub(crate) kind: PathKind,
    pub(crate) knots: Vec<KnotInput>,
    pub(crate) interpolation: Option<Interpolation>,
}

#[derive(Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub(crate) enum PathKind {
    Knots,
    Samples,
}

impl TryFrom<PathWire> for PathSpec {
    type Error = String;

    fn try_from(w: PathWire) -> Result<Self, String> {
        match (w.kind, w.interpolation) {
            (PathKind::Knots, interpolation) => Ok(PathSpec::Knots {
                knots: w.knots,
                interpolation: interpolation.unwrap_or_default(),
            }),
            (PathKind::Samples, None) => Ok(PathSpec::Samples { knots: w.knots }),
            (PathKind::Samples, Some(_)) => Err(
                "`interpolation` belongs to kind \"knots\": samples are always read as linear"
                    .into(),
            ),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    #[default]
    Linear,
    Smoothstep,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct KnotInput {
    pub tau: f64,
    /// S×A
    pub rewards: Vec<Vec<f64>>,
    pub transitions: TransitionsInput,
}

/// Dense S×A×S, or per (s,a) a sparse row of `[s', p]` pairs.
///
/// Deserialised by hand (`kernel_wire`): the first entry that is a number or a pair fixes the
/// layout of the whole knot, and every other entry must agree. An untagged enum would have serde
/// buffer the whole kernel and try each layout in turn.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum TransitionsInput {
    Dense(Vec<Vec<Vec<f64>>>),
    Sparse(Vec<Vec<Vec<(usize, f64)>>>),
}

impl<'de> Deserialize<'de> for TransitionsInput {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        kernel_wire::deserialize(d)
    }
}

mod kernel_wire {
    use std::cell::Cell;
    use std::fmt;

    use serde::de::{self, DeserializeSeed, SeqAccess, Visitor};

    use super::TransitionsInput;

    #[derive(Clone, Copy, PartialEq, Eq)]
    enum Layout {
        Dense,
        Sparse,
    }

    /// One entry of a row: a probability (dense) or an `[s', p]` pair (sparse).
    enum Entry {
        Prob(f64),
        Pair(usize, f64),
    }

    /// A row; empty rows wait for the layout of the others.
    enum Row {
        Dense(Vec<f64>),
        Sparse(Vec<(usize, f64)>),
        Empty,
    }

    pub fn deserialize<'de, D: de::Deserializer<'de>>(d: D) -> Result<TransitionsInput, D::Error> {
        let layout = Cell::new(None);
        let states = d.deserialize_seq(Many {
            layout: &layout,
            what: "states",
            item: |l| StateSeed { layout: l },
        })?;
        Ok(match layout.get() {
            Some(Layout::Sparse) => TransitionsInput::Sparse(
                states
                    .into_iter()
                    .map(|rows| rows.into_iter().map(Row::into_sparse).collect())
                    .collect(),
            ),
            _ => TransitionsInput::Dense(
                states
                    .into_iter()
                    .map(|rows| rows.into_iter().map(Row::into_dense).collect())
                    .collect(),
            ),
        })
    }

    impl Row {
        fn into_dense(self) -> Vec<f64> {
            match self {
                Row::Dense(v) => v,
                _ => Vec::new(),
            }
        }
        fn into_sparse(self) -> Vec<(usize, f64)> {
            match self {
                Row::Sparse(v) => v,
                _ => Vec::new(),
            }
        }
    }

    /// A sequence whose items are decoded by seeds sharing the layout cell.
    struct Many<'l, F> {
        layout: &'l Cell<Option<Layout>>,
        what: &'static str,
        item: F,
    }

    impl<'de, 'l, F, S> Visitor<'de> for Many<'l, F>
    where
        F: Fn(&'l Cell<Option<Layout>>) -> S,
        S: DeserializeSeed<'de>,
    {
        type Value = Vec<S::Value>;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "a list of {}", self.what)
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0));
            while let Some(x) = seq.next_element_seed((self.item)(self.layout))? {
                out.push(x);
            }
            Ok(out)
        }
    }

    struct StateSeed<'l> {
        layout: &'l Cell<Option<Layout>>,
    }

    impl<'de> DeserializeSeed<'de> for StateSeed<'_> {
        type Value = Vec<Row>;

        fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Vec<Row>, D::Error> {
            d.deserialize_seq(Many {
                layout: self.layout,
                what: "actions (one transition row each)",
                item: |l| RowSeed { layout: l },
            })
        }
    }

    struct RowSeed<'l> {
        layout: &'l Cell<Option<Layout>>,
    }

    impl<'de> DeserializeSeed<'de> for RowSeed<'_> {
        type Value = Row;

        fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Row, D::Error> {
            d.deserialize_seq(self)
        }
    }

    impl<'de> Visitor<'de> for RowSeed<'_> {
        type Value = Row;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a transition row: S probabilities, or a list of [s', p] pairs")
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Row, A::Error> {
            let mut dense = Vec::new();
            let mut sparse = Vec::new();
            let mut j = 0;
            while let Some(e) = seq.next_element::<Entry>()? {
                let (layout, which) = match e {
                    Entry::Prob(p) => {
                        dense.push(p);
                        (Layout::Dense, "a probability")
                    }
                    Entry::Pair(j, p) => {
                        sparse.push((j, p));
                        (Layout::Sparse, "an [s', p] pair")
                    }
                };
                match self.layout.get() {
                    None => self.layout.set(Some(layout)),
                    Some(l) if l != layout => {
                        let expected = match l {
                            Layout::Dense => "probabilities (dense rows)",
                            Layout::Sparse => "[s', p] pairs (sparse rows)",
                        };
                        return Err(de::Error::custom(format!(
                            "entry {j} is {which} where this knot's transitions hold \
                             {expected}: every row of a knot uses one layout"
                        )));
                    }
                    _ => {}
                }
                j += 1;
            }
            Ok(match (dense.is_empty(), sparse.is_empty()) {
                (false, _) => Row::Dense(dense),
                (_, false) => Row::Sparse(sparse),
                _ => Row::Empty,
            })
        }
    }

    impl<'de> de::Deserialize<'de> for Entry {
        fn deserialize<D: de::Deserializer<'de>>(d: D) -> Result<Entry, D::Error> {
            d.deserialize_any(EntryVisitor)
        }
    }

    struct EntryVisitor;

    impl<'de> Visitor<'de> for EntryVisitor {
        type Value = Entry;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a probability or an [s', p] pair")
        }

        fn visit_f64<E: de::Error>(self, x: f64) -> Result<Entry, E> {
            Ok(Entry::Prob(x))
        }

        fn visit_u64<E: de::Error>(self, x: u64) -> Result<Entry, E> {
            Ok(Entry::Prob(x as f64))
        }

        fn visit_i64<E: de::Error>(self, x: i64) -> Result<Entry, E> {
            Ok(Entry::Prob(x as f64))
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Entry, A::Error> {
            let pair = "an [s', p] pair: a next-state index and a probability";
            let j: usize = seq
                .next_element()?
                .ok_or_else(|| de::Error::invalid_length(0, &pair))?;
            let p: f64 = seq
                .next_element()?
                .ok_or_else(|| de::Error::invalid_length(1, &pair))?;
            if seq.next_element::<de::IgnoredAny>()?.is_some() {
                return Err(de::Error::invalid_length(3, &pair));
            }
            Ok(Entry::Pair(j, p))
        }
    }
}

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CertifyOptions {
    pub grid: Option<usize>,
    pub refine: Option<usize>,
    pub xi: Option<f64>,
    pub delta: Option<f64>,
    pub kink_window: Option<f64>,
    pub tube_epsilons: Option<Vec<f64>>,
    pub tube_origins: Option<Vec<f64>>,
    pub lipschitz_scale: Option<f64>,
    pub directions: Option<Vec<DirectionInput>>,
    #[serde(default)]
    pub include_q: bool,
    /// A gap constraint h_s = gap_s − ξ is active in the cone when |h_s| ≤ this (default ξ).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cone_tolerance: Option<f64>,
}

/// One direction of the multi-parameter embedding (SPEC §2.4).
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DirectionInput {
    pub name: String,
    pub at_tau: f64,
    pub d_rewards: Vec<Vec<f64>>,
    pub d_transitions: Vec<Vec<Vec<f64>>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transitions(text: &str) -> Result<TransitionsInput, String> {
        serde_json::from_str(text).map_err(|e| e.to_string())
    }

    #[test]
    fn dense_and_sparse_rows_are_told_apart_by_their_first_entry() {
        // integers are probabilities too
        match transitions("[[[1, 0], [0.5, 0.5]], [[0, 1], [1e0, 0]]]").unwrap() {
            TransitionsInput::Dense(p) => {
                assert_eq!(
                    p,
                    vec![
                        vec![vec![1.0, 0.0], vec![0.5, 0.5]],
                        vec![vec![0.0, 1.0], vec![1.0, 0.0]]
                    ]
                );
            }
            TransitionsInput::Sparse(_) => panic!("dense rows read as sparse"),
        }
        // an empty row waits for the others' layout
        match transitions("[[[], [[1, 1]]], [[[0, 0.25], [1, 0.75]], [[0, 1]]]]").unwrap() {
            TransitionsInput::Sparse(p) => {
                assert_eq!(p[0], vec![vec![], vec![(1, 1.0)]]);
                assert_eq!(p[1], vec![vec![(0, 0.25), (1, 0.75)], vec![(0, 1.0)]]);
            }
            TransitionsInput::Dense(_) => panic!("sparse rows read as dense"),
        }
        assert!(matches!(
            transitions("[[[]]]").unwrap(),
            TransitionsInput::Dense(_)
        ));
    }

    #[test]
    fn probabilities_are_read_correctly_rounded() {
        // 17-significant-digit decimals, as numpy and Rust print them: serde_json's default
        // float parser misrounds about one in ten of these by an ulp; `float_roundtrip` is exact
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let digits: Vec<String> = (0..2000)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                format!("0.{:017}", state % 100_000_000_000_000_000)
            })
            .collect();
        let text = format!("[[[{}]]]", digits.join(","));
        let TransitionsInput::Dense(p) = transitions(&text).unwrap() else {
            panic!("dense")
        };
        for (x, d) in p[0][0].iter().zip(&digits) {
            assert_eq!(x.to_bits(), d.parse::<f64>().unwrap().to_bits(), "{d}");
        }
    }

    #[test]
    fn a_kernel_serialises_and_parses_back_to_itself() {
        for text in [
            "[[[0.25, 0.75]], [[1, 0]]]",
            "[[[[1, 0.5], [0, 0.5]]], [[[1, 1]]]]",
        ] {
            let t = transitions(text).unwrap();
            let again = transitions(&serde_json::to_string(&t).unwrap()).unwrap();
            assert_eq!(format!("{t:?}"), format!("{again:?}"));
        }
    }

    #[test]
    fn malformed_rows_say_what_is_wrong() {
        let cases = [
            (
                "[[[0.5, [1, 0.5]]]]",
                "entry 1 is an [s', p] pair where this knot's transitions hold probabilities",
            ),
            (
                "[[[[0, 1]]], [[0.5, 0.5]]]",
                "entry 0 is a probability where this knot's transitions hold [s', p] pairs",
            ),
            ("[[[[0, 0.5, 1]]]]", "invalid length 3"),
            ("[[[[-1, 1]]]]", "invalid value"),
            ("[[[\"x\"]]]", "a probability or an [s', p] pair"),
            ("[[0.5]]", "a transition row"),
        ];
        for (text, words) in cases {
            let e = transitions(text).unwrap_err();
            assert!(e.contains(words), "{text}: `{e}` lacks `{words}`");
        }
    }
}

impl PathInput {
    /// Decode a path JSON strictly ([`crate::json`]: objects where objects are expected, no
    /// duplicate keys), naming the JSON path of the first error; only shapes are checked here,
    /// [`super::assess`] validates the values.
    pub fn from_json(bytes: &[u8]) -> Result<PathInput, crate::json::JsonError> {
        crate::json::from_slice(bytes).map_err(|mut error| {
            if error.kind == crate::json::JsonErrorKind::Shape {
                if let Some((deeper, why)) =
                    locate_data_error(bytes, error.field.as_deref().unwrap_or("."))
                {
                    error.message = format!("invalid JSON value at `{deeper}`: {why}");
                    error.field = Some(deeper);
                }
            }
            error.message = format!("invalid path JSON: {}", error.message);
            error
        })
    }
}

/// The knots of either path kind, for locating errors inside them.
#[derive(Deserialize)]
struct KnotsProbe {
    #[allow(dead_code)]
    knots: Vec<KnotInput>,
}

/// Serde buffers internally tagged (`path.kind`) and untagged (`transitions`) enums before it
/// decodes them, so a type error inside is reported at the enum, not at the value. Decode that
/// part again on its own to find the exact element; returns the deeper
/// path and the reason, or `None` if nothing deeper is found. Runs only on a refused body.
fn locate_data_error(bytes: &[u8], path: &str) -> Option<(String, String)> {
    let root: serde_json::Value = serde_json::from_slice(bytes).ok()?;
    let mut path = path.to_owned();
    let mut found = None;
    // Each round goes one enum deeper: `path` → `path.knots[k].transitions` → the element.
    // Transitions are decoded in the layout their first entry shows (a number: dense).
    for _ in 0..3 {
        let value = navigate(&root, &path)?;
        let last = path.rsplit('.').next().unwrap_or("");
        let error: Option<serde_path_to_error::Error<serde_json::Error>> = if path == "path" {
            serde_path_to_error::deserialize::<_, KnotsProbe>(crate::json::Strict(value)).err()
        } else if last.starts_with("transitions") && !last.contains('[') {
            // Sparse rows hold `[s', p]` pairs where dense rows hold numbers: the first entry
            // that is either tells which layout was meant.
            let looks_sparse = value
                .as_array()
                .into_iter()
                .flatten()
                .flat_map(|state| state.as_array().into_iter().flatten())
                .flat_map(|row| row.as_array().into_iter().flatten())
                .find(|entry| entry.is_number() || entry.is_array())
                .is_some_and(serde_json::Value::is_array);
            if looks_sparse {
                serde_path_to_error::deserialize::<_, Vec<Vec<Vec<(usize, f64)>>>>(value).err()
            } else {
                serde_path_to_error::deserialize::<_, Vec<Vec<Vec<f64>>>>(value).err()
            }
        } else {
            None
        };
        let Some(best) = error else {
            break;
        };
        let sub = best.path().to_string();
        if sub == "." {
            break;
        }
        path = if sub.starts_with('[') {
            format!("{path}{sub}")
        } else {
            format!("{path}.{sub}")
        };
        found = Some((path.clone(), best.into_inner().to_string()));
    }
    found
}

/// The value at a serde_path_to_error path such as `path.knots[0].rewards[1]`.
fn navigate<'a>(root: &'a serde_json::Value, path: &str) -> Option<&'a serde_json::Value> {
    let mut value = root;
    for part in path.split('.') {
        let (name, indices) = match part.split_once('[') {
            Some((name, rest)) => (name, Some(rest)),
            None => (part, None),
        };
        if !name.is_empty() {
            value = value.get(name)?;
        }
        if let Some(indices) = indices {
            for index in indices.trim_end_matches(']').split("][") {
                value = value.get(index.parse::<usize>().ok()?)?;
            }
        }
    }
    Some(value)
}

#[cfg(test)]
mod json_tests {
    use super::*;

    #[test]
    fn navigation_follows_names_and_indices() {
        let root = serde_json::json!({"a": {"b": [[1, 2], [3, {"c": 4}]]}});
        assert_eq!(navigate(&root, "a.b[1][1].c"), Some(&serde_json::json!(4)));
        assert_eq!(navigate(&root, "a.b[2]"), None);
    }
}
