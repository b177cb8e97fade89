//! The binary path container (issue 10, item 2): the same path as the JSON of SPEC §2.1, with
//! every knot's rewards and transitions as raw little-endian arrays beside a small JSON header.
//! A dense path of S = 1000, A = 4 and 11 knots is 969 MB of JSON and 3–4 s of number parsing;
//! as this container it is 352 MB that are copied, not parsed.
//!
//! Layout (all integers little-endian):
//!
//! | bytes | content |
//! |---|---|
//! | 0..8 | magic `HTSPATH\0` |
//! | 8..12 | format version, u32 = 1 |
//! | 12..16 | reserved, u32 = 0 |
//! | 16..24 | header length H in bytes, u64 |
//! | 24..24+H | the header: UTF-8 JSON (trailing spaces allowed, for padding) |
//! | … | the arrays, each at its `offset` (from the start of the file, a multiple of 8) |
//!
//! The header is the path JSON of SPEC §2.1 (`gamma`, `n_states`, `n_actions`, `metric`,
//! `path.kind`, `path.interpolation`, `options` exactly as there) plus `arrays`, a table of
//! `{name, dtype, shape, offset}`; inside `path.knots[k]`, `rewards` names an array and
//! `transitions` names a dense array or, for a sparse kernel, is `{indptr, indices, data}`
//! naming the three arrays of a CSR matrix of shape (S·A)×S (row s·A + a is P(·|s,a), as scipy
//! writes it). `dtype` is numpy's spelling: `<f8` for every float array, `<i4`, `<i8`, `<u4` or
//! `<u8` for `indptr` and `indices`; arrays are C-ordered. Arrays may not overlap, every one must
//! be used, and nothing may follow the last one but up to 7 bytes of padding.
//!
//! [`from_binary`] checks the container (magic, version, lengths, offsets, dtypes, ranks, the
//! CSR structure) and builds the very [`PathInput`] the JSON would give; the values — sizes
//! against S and A, finiteness, non-negative probabilities, rows summing to 1 — are then checked
//! by the engine's one validation ([`super::assess`]), with the same messages and fields
//! (`path.knots[1].transitions[2][1]`) as for JSON. So the engine, the input digest and the
//! certificate cannot tell which format came in.

#![allow(non_snake_case)]

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::{Deserialize, Serialize};

use super::input::{
    CertifyOptions, Interpolation, KnotInput, Metric, PathInput, PathKind, PathSpec, PathWire,
    TransitionsInput,
};
use crate::json::JsonError;

/// A sparse kernel as the JSON gives it: per state, per action, the `(s', p)` pairs.
type SparseKernel = Vec<Vec<Vec<(usize, f64)>>>;

/// The first 8 bytes of every binary path.
pub const MAGIC: &[u8; 8] = b"HTSPATH\0";
/// The only version written and read.
pub const VERSION: u32 = 1;
/// Magic, version, reserved word and header length.
pub const PRELUDE_BYTES: usize = 24;
/// The file extension `htsched certify` reads as binary even without the magic (so a damaged
/// file is refused as such rather than as bad JSON).
pub const EXTENSION: &str = "htspath";
/// The media type of a binary path on `POST /v1/certificates`.
pub const MEDIA_TYPE: &str = "application/vnd.htsched.path";

/// Why a binary path was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum BinaryError {
    /// Not a readable container: bad magic or version, truncated, an array outside the file,
    /// misaligned, overlapping or unused, bytes after the last array.
    Malformed {
        message: String,
        field: Option<String>,
    },
    /// The header is not the JSON it must be (the JSON route's classification).
    Header(JsonError),
    /// A well-formed container whose arrays do not fit the path: a wrong dtype or rank, an
    /// unknown array, a CSR structure that does not hold together.
    Shape { message: String, field: String },
}

impl fmt::Display for BinaryError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BinaryError::Malformed { message, .. } | BinaryError::Shape { message, .. } => {
                f.write_str(message)
            }
            BinaryError::Header(e) => f.write_str(&e.message),
        }
    }
}

impl std::error::Error for BinaryError {}

impl BinaryError {
    /// The field at fault, when there is one.
    pub fn field(&self) -> Option<&str> {
        match self {
            BinaryError::Malformed { field, .. } => field.as_deref(),
            BinaryError::Header(e) => e.field.as_deref(),
            BinaryError::Shape { field, .. } => Some(field),
        }
    }
}

fn malformed(message: String) -> BinaryError {
    BinaryError::Malformed {
        message: format!("malformed binary path: {message}"),
        field: None,
    }
}

fn malformed_at(field: &str, message: String) -> BinaryError {
    BinaryError::Malformed {
        message: format!("malformed binary path: {message}"),
        field: Some(field.to_owned()),
    }
}

fn shape(field: &str, message: String) -> BinaryError {
    BinaryError::Shape {
        message: format!("invalid binary path at `{field}`: {message}"),
        field: field.to_owned(),
    }
}

/// Whether `bytes` start with the magic of a binary path.
pub fn is_binary(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC)
}

/// The header: the path JSON with array names where the knots' numbers were.
#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct Header {
    gamma: f64,
    n_states: usize,
    n_actions: usize,
    #[serde(default)]
    metric: Metric,
    path: PathHeader,
    #[serde(default)]
    options: CertifyOptions,
    arrays: Vec<ArrayEntry>,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct PathHeader {
    kind: PathKind,
    knots: Vec<KnotHeader>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    interpolation: Option<Interpolation>,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct KnotHeader {
    tau: f64,
    rewards: String,
    transitions: KernelRef,
}

/// A dense kernel's array name, or a sparse kernel's three CSR arrays.
#[derive(Serialize)]
#[serde(untagged)]
enum KernelRef {
    Dense(String),
    Sparse(CsrRef),
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct CsrRef {
    indptr: String,
    indices: String,
    data: String,
}

// By hand rather than untagged, so that a bad sparse reference says which key is wrong.
impl<'de> Deserialize<'de> for KernelRef {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct KernelVisitor;
        impl<'de> Visitor<'de> for KernelVisitor {
            type Value = KernelRef;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    "the name of a dense S×A×S array, or {indptr, indices, data} naming a \
                     sparse kernel's CSR arrays",
                )
            }
            fn visit_str<E: de::Error>(self, name: &str) -> Result<KernelRef, E> {
                Ok(KernelRef::Dense(name.to_owned()))
            }
            fn visit_map<M: MapAccess<'de>>(self, map: M) -> Result<KernelRef, M::Error> {
                CsrRef::deserialize(de::value::MapAccessDeserializer::new(map))
                    .map(KernelRef::Sparse)
            }
        }
        d.deserialize_any(KernelVisitor)
    }
}

#[derive(Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct ArrayEntry {
    name: String,
    dtype: String,
    shape: Vec<usize>,
    offset: u64,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Dtype {
    F8,
    I4,
    I8,
    U4,
    U8,
}

impl Dtype {
    fn parse(s: &str) -> Option<Dtype> {
        Some(match s {
            "<f8" => Dtype::F8,
            "<i4" => Dtype::I4,
            "<i8" => Dtype::I8,
            "<u4" => Dtype::U4,
            "<u8" => Dtype::U8,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Dtype::I4 | Dtype::U4 => 4,
            Dtype::F8 | Dtype::I8 | Dtype::U8 => 8,
        }
    }
}

/// One array of the file, checked to lie inside it.
struct Array<'a> {
    name: &'a str,
    dtype: Dtype,
    shape: &'a [usize],
    bytes: &'a [u8],
}

impl Array<'_> {
    fn floats(
        &self,
        field: &str,
        rank: usize,
    ) -> Result<impl Iterator<Item = f64> + '_, BinaryError> {
        if self.dtype != Dtype::F8 {
            return Err(shape(
                field,
                format!("array `{}` must have dtype `<f8`", self.name),
            ));
        }
        self.rank(field, rank)?;
        Ok(self
            .bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))))
    }

    /// Integers as i128, so that every dtype (and a negative index) is represented exactly.
    fn integers(&self, field: &str) -> Result<Vec<i128>, BinaryError> {
        self.rank(field, 1)?;
        let b = self.bytes;
        Ok(match self.dtype {
            Dtype::F8 => {
                return Err(shape(
                    field,
                    format!(
                        "array `{}` must have an integer dtype (`<i4`, `<i8`, `<u4` or `<u8`), got `<f8`",
                        self.name
                    ),
                ))
            }
            Dtype::I4 => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")) as i128)
                .collect(),
            Dtype::U4 => b
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")) as i128)
                .collect(),
            Dtype::I8 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) as i128)
                .collect(),
            Dtype::U8 => b
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")) as i128)
                .collect(),
        })
    }

    fn rank(&self, field: &str, rank: usize) -> Result<(), BinaryError> {
        if self.shape.len() != rank {
            return Err(shape(
                field,
                format!(
                    "array `{}` must have {rank} dimension{}, its shape is {:?}",
                    self.name,
                    if rank == 1 { "" } else { "s" },
                    self.shape
                ),
            ));
        }
        Ok(())
    }
}

/// Read a binary path (see the module header) into the [`PathInput`] its JSON would give. Only
/// the container and the arrays' structure are checked here; [`super::assess`] validates the
/// values, as for JSON.
pub fn from_binary(bytes: &[u8]) -> Result<PathInput, BinaryError> {
    if bytes.len() < MAGIC.len() || !is_binary(bytes) {
        let shown: String = bytes
            .iter()
            .take(8)
            .map(|&b| {
                if b.is_ascii_graphic() {
                    (b as char).to_string()
                } else {
                    format!("\\x{b:02x}")
                }
            })
            .collect();
        return Err(malformed(format!(
            "it must start with the magic `HTSPATH\\0`, it starts with `{shown}`"
        )));
    }
    if bytes.len() < PRELUDE_BYTES {
        return Err(malformed(format!(
            "truncated: {} bytes, shorter than the {PRELUDE_BYTES}-byte prelude (magic, version, reserved, header length)",
            bytes.len()
        )));
    }
    let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    let version = word(8);
    if version != VERSION {
        return Err(malformed(format!(
            "format version {version} is not supported (this server reads version {VERSION})"
        )));
    }
    if word(12) != 0 {
        return Err(malformed(format!(
            "the reserved word (bytes 12..16) must be 0, got {}",
            word(12)
        )));
    }
    let header_len = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
    let available = (bytes.len() - PRELUDE_BYTES) as u64;
    if header_len > available {
        return Err(malformed(format!(
            "truncated: the header is {header_len} bytes long but only {available} bytes follow the prelude"
        )));
    }
    let data_start = PRELUDE_BYTES + header_len as usize;
    let header: Header =
        crate::json::from_slice(&bytes[PRELUDE_BYTES..data_start]).map_err(|mut e| {
            e.message = format!("invalid binary path header: {}", e.message);
            BinaryError::Header(e)
        })?;
    let arrays = locate_arrays(&header.arrays, bytes, data_start)?;
    let mut used = BTreeSet::new();
    let mut get = |name: &str, field: &str| lookup(&arrays, &mut used, name, field);
    let (S, A) = (header.n_states, header.n_actions);
    let mut knots = Vec::with_capacity(header.path.knots.len());
    for (k, knot) in header.path.knots.iter().enumerate() {
        let field = format!("path.knots[{k}].rewards");
        let r = get(&knot.rewards, &field)?;
        let rewards = nest2(r, r.floats(&field, 2)?);
        let transitions = match &knot.transitions {
            KernelRef::Dense(name) => {
                let field = format!("path.knots[{k}].transitions");
                let p = get(name, &field)?;
                TransitionsInput::Dense(nest3(p, p.floats(&field, 3)?))
            }
            KernelRef::Sparse(csr) => {
                let base = format!("path.knots[{k}].transitions");
                let indptr = get(&csr.indptr, &format!("{base}.indptr"))?;
                let indices = get(&csr.indices, &format!("{base}.indices"))?;
                let data = get(&csr.data, &format!("{base}.data"))?;
                TransitionsInput::Sparse(sparse_rows(&base, S, A, indptr, indices, data)?)
            }
        };
        knots.push(KnotInput {
            tau: knot.tau,
            rewards,
            transitions,
        });
    }
    if let Some(unused) = arrays.keys().find(|name| !used.contains(**name)) {
        return Err(malformed_at(
            "arrays",
            format!("array `{unused}` is not used by any knot"),
        ));
    }
    let path = PathSpec::try_from(PathWire {
        kind: header.path.kind,
        knots,
        interpolation: header.path.interpolation,
    })
    .map_err(|message| shape("path.interpolation", message))?;
    Ok(PathInput {
        gamma: header.gamma,
        n_states: S,
        n_actions: A,
        metric: header.metric,
        path,
        options: header.options,
    })
}

/// The array `name`, marked used; refused naming `field` when the table has none of that name.
fn lookup<'m, 'a>(
    arrays: &'m BTreeMap<&'a str, Array<'a>>,
    used: &mut BTreeSet<String>,
    name: &str,
    field: &str,
) -> Result<&'m Array<'a>, BinaryError> {
    used.insert(name.to_owned());
    arrays.get(name).ok_or_else(|| {
        shape(
            field,
            format!("no array named `{name}` in the header's `arrays`"),
        )
    })
}

/// Check every entry of the table: a known dtype, inside the file past the header, aligned, no
/// two overlapping, nothing after the last but padding.
fn locate_arrays<'a>(
    table: &'a [ArrayEntry],
    bytes: &'a [u8],
    data_start: usize,
) -> Result<BTreeMap<&'a str, Array<'a>>, BinaryError> {
    let mut arrays = BTreeMap::new();
    let mut extents = Vec::with_capacity(table.len());
    for (i, entry) in table.iter().enumerate() {
        let field = format!("arrays[{i}]");
        let name = entry.name.as_str();
        let dtype = Dtype::parse(&entry.dtype).ok_or_else(|| {
            malformed_at(
                &field,
                format!(
                    "array `{name}` has dtype `{}`; use `<f8`, `<i4`, `<i8`, `<u4` or `<u8` (little-endian)",
                    entry.dtype
                ),
            )
        })?;
        let len = entry
            .shape
            .iter()
            .try_fold(dtype.size() as u64, |n, &d| n.checked_mul(d as u64))
            .ok_or_else(|| {
                malformed_at(
                    &field,
                    format!("array `{name}`: shape {:?} is too large", entry.shape),
                )
            })?;
        if entry.offset % 8 != 0 {
            return Err(malformed_at(
                &field,
                format!(
                    "array `{name}`: offset {} is not a multiple of 8",
                    entry.offset
                ),
            ));
        }
        if entry.offset < data_start as u64 {
            return Err(malformed_at(
                &field,
                format!(
                    "array `{name}`: offset {} lies inside the prelude and header (they end at byte {data_start})",
                    entry.offset
                ),
            ));
        }
        let end = entry.offset.saturating_add(len);
        if end > bytes.len() as u64 {
            return Err(malformed_at(
                &field,
                format!(
                    "truncated: array `{name}` (dtype {}, shape {:?}) ends at byte {end} but the file has {} bytes",
                    entry.dtype,
                    entry.shape,
                    bytes.len()
                ),
            ));
        }
        let (start, end) = (entry.offset as usize, end as usize);
        let array = Array {
            name,
            dtype,
            shape: &entry.shape,
            bytes: &bytes[start..end],
        };
        if arrays.insert(name, array).is_some() {
            return Err(malformed_at(
                &field,
                format!("two arrays are named `{name}`"),
            ));
        }
        extents.push((start, end, name));
    }
    extents.sort_unstable();
    for pair in extents.windows(2) {
        let ((_, end, a), (start, _, b)) = (pair[0], pair[1]);
        if start < end {
            return Err(malformed_at(
                "arrays",
                format!("arrays `{a}` and `{b}` overlap (bytes {start}..{end})"),
            ));
        }
    }
    let last = extents.last().map_or(data_start, |&(_, end, _)| end);
    if bytes.len() > last.next_multiple_of(8) {
        return Err(malformed(format!(
            "{} bytes follow the last array (it ends at byte {last}): the header's shapes do not describe the file",
            bytes.len() - last
        )));
    }
    Ok(arrays)
}

/// A 2-D array as rows (shape [n, m]).
fn nest2(array: &Array, values: impl Iterator<Item = f64>) -> Vec<Vec<f64>> {
    let (n, m) = (array.shape[0], array.shape[1]);
    let mut values = values;
    (0..n).map(|_| values.by_ref().take(m).collect()).collect()
}

/// A 3-D array as rows of rows (shape [n, m, l]).
fn nest3(array: &Array, values: impl Iterator<Item = f64>) -> Vec<Vec<Vec<f64>>> {
    let (n, m, l) = (array.shape[0], array.shape[1], array.shape[2]);
    let mut values = values;
    (0..n)
        .map(|_| (0..m).map(|_| values.by_ref().take(l).collect()).collect())
        .collect()
}

/// The (S·A)×S CSR arrays as per-(s,a) rows of `(s', p)`. Next states ≥ S, duplicates and the
/// probabilities themselves are left to the engine's validation.
fn sparse_rows(
    base: &str,
    S: usize,
    A: usize,
    indptr: &Array,
    indices: &Array,
    data: &Array,
) -> Result<SparseKernel, BinaryError> {
    let f_indptr = format!("{base}.indptr");
    let f_indices = format!("{base}.indices");
    let f_data = format!("{base}.data");
    let ptr = indptr.integers(&f_indptr)?;
    let idx = indices.integers(&f_indices)?;
    let probs: Vec<f64> = data.floats(&f_data, 1)?.collect();
    let rows = S.saturating_mul(A);
    if ptr.len() != rows.saturating_add(1) {
        return Err(shape(
            &f_indptr,
            format!(
                "array `{}` must hold S·A + 1 = {} offsets (one row per state and action), got {}",
                indptr.name,
                rows.saturating_add(1),
                ptr.len()
            ),
        ));
    }
    if idx.len() != probs.len() {
        return Err(shape(
            &f_data,
            format!(
                "array `{}` has {} probabilities but `{}` has {} next states",
                data.name,
                probs.len(),
                indices.name,
                idx.len()
            ),
        ));
    }
    if ptr[0] != 0 || ptr[rows] != idx.len() as i128 {
        return Err(shape(
            &f_indptr,
            format!(
                "array `{}` must run from 0 to the number of entries {}, it runs from {} to {}",
                indptr.name,
                idx.len(),
                ptr[0],
                ptr[rows]
            ),
        ));
    }
    let mut out = Vec::with_capacity(S);
    for s in 0..S {
        let mut state = Vec::with_capacity(A);
        for a in 0..A {
            let row = s * A + a;
            let (lo, hi) = (ptr[row], ptr[row + 1]);
            if hi < lo {
                return Err(shape(
                    &f_indptr,
                    format!(
                        "array `{}` decreases at row {row} (state {s}, action {a}): {lo} then {hi}",
                        indptr.name
                    ),
                ));
            }
            let mut entries = Vec::with_capacity((hi - lo) as usize);
            for e in lo as usize..hi as usize {
                let j = usize::try_from(idx[e]).map_err(|_| {
                    shape(
                        &format!("{base}[{s}][{a}]"),
                        format!(
                            "state {s}, action {a}: next state {} (entry {e} of `{}`) is negative",
                            idx[e], indices.name
                        ),
                    )
                })?;
                entries.push((j, probs[e]));
            }
            state.push(entries);
        }
        out.push(state);
    }
    Ok(out)
}

/// Write `input` as a binary path: arrays `knots[k].rewards` and `knots[k].transitions` (dense,
/// `<f8`) or `knots[k].transitions.{indptr,indices,data}` (sparse; `<u8` offsets, `<u4` next
/// states), each 8-byte aligned, in knot order. Fails on ragged knot arrays (which the JSON
/// could hold but no container can), naming the knot.
pub fn to_binary(input: &PathInput) -> Result<Vec<u8>, String> {
    let knots = match &input.path {
        PathSpec::Knots { knots, .. } | PathSpec::Samples { knots } => knots,
    };
    let (kind, interpolation) = match &input.path {
        PathSpec::Knots { interpolation, .. } => (PathKind::Knots, Some(*interpolation)),
        PathSpec::Samples { .. } => (PathKind::Samples, None),
    };
    let mut arrays: Vec<(ArrayEntry, Vec<u8>)> = Vec::new();
    let mut push = |name: String, dtype: &str, shape: Vec<usize>, data: Vec<u8>| {
        arrays.push((
            ArrayEntry {
                name: name.clone(),
                dtype: dtype.into(),
                shape,
                offset: 0,
            },
            data,
        ));
        name
    };
    let mut header_knots = Vec::with_capacity(knots.len());
    for (k, knot) in knots.iter().enumerate() {
        let rows = knot.rewards.len();
        let cols = knot.rewards.first().map_or(0, Vec::len);
        if knot.rewards.iter().any(|r| r.len() != cols) {
            return Err(format!("knot {k}: the rewards are ragged"));
        }
        let r = floats_le(knot.rewards.iter().flatten());
        let rewards = push(format!("knots[{k}].rewards"), "<f8", vec![rows, cols], r);
        let transitions = match &knot.transitions {
            TransitionsInput::Dense(p) => {
                let a = p.first().map_or(0, Vec::len);
                let s = p.first().and_then(|x| x.first()).map_or(0, Vec::len);
                if p.iter()
                    .any(|x| x.len() != a || x.iter().any(|row| row.len() != s))
                {
                    return Err(format!("knot {k}: the transitions are ragged"));
                }
                let data = floats_le(p.iter().flatten().flatten());
                KernelRef::Dense(push(
                    format!("knots[{k}].transitions"),
                    "<f8",
                    vec![p.len(), a, s],
                    data,
                ))
            }
            TransitionsInput::Sparse(p) => {
                let mut indptr = vec![0u64];
                let mut indices = Vec::new();
                let mut probs = Vec::new();
                for row in p.iter().flatten() {
                    for &(j, x) in row {
                        let j = u32::try_from(j)
                            .map_err(|_| format!("knot {k}: next state {j} exceeds u32"))?;
                        indices.extend_from_slice(&j.to_le_bytes());
                        probs.extend_from_slice(&x.to_le_bytes());
                    }
                    indptr.push(probs.len() as u64 / 8);
                }
                let nnz = probs.len() / 8;
                let ptr: Vec<u8> = indptr.iter().flat_map(|x| x.to_le_bytes()).collect();
                let base = format!("knots[{k}].transitions");
                KernelRef::Sparse(CsrRef {
                    indptr: push(format!("{base}.indptr"), "<u8", vec![indptr.len()], ptr),
                    indices: push(format!("{base}.indices"), "<u4", vec![nnz], indices),
                    data: push(format!("{base}.data"), "<f8", vec![nnz], probs),
                })
            }
        };
        header_knots.push(KnotHeader {
            tau: knot.tau,
            rewards,
            transitions,
        });
    }
    let mut header = Header {
        gamma: input.gamma,
        n_states: input.n_states,
        n_actions: input.n_actions,
        metric: input.metric.clone(),
        path: PathHeader {
            kind,
            knots: header_knots,
            interpolation,
        },
        options: input.options.clone(),
        arrays: arrays.iter().map(|(e, _)| e.clone()).collect(),
    };
    // Offsets depend on the header's length, which depends on the offsets' digits: lay out with
    // a guess, and again until the header fits in the room left for it.
    let mut room = 0usize;
    let text = loop {
        let mut at = (PRELUDE_BYTES + room).next_multiple_of(8) as u64;
        for (entry, (_, data)) in header.arrays.iter_mut().zip(&arrays) {
            entry.offset = at;
            at = (at + data.len() as u64).next_multiple_of(8);
        }
        let text = serde_json::to_vec(&header).map_err(|e| e.to_string())?;
        if text.len() <= room {
            break text;
        }
        room = text.len() + 64;
    };
    let data_start = (PRELUDE_BYTES + room).next_multiple_of(8);
    let header_len = data_start - PRELUDE_BYTES;
    let mut out =
        Vec::with_capacity(data_start + arrays.iter().map(|(_, d)| d.len() + 8).sum::<usize>());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&(header_len as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.resize(data_start, b' ');
    for (entry, (_, data)) in header.arrays.iter().zip(&arrays) {
        out.resize(entry.offset as usize, 0);
        out.extend_from_slice(data);
    }
    Ok(out)
}

fn floats_le<'a>(xs: impl Iterator<Item = &'a f64>) -> Vec<u8> {
    xs.flat_map(|x| x.to_le_bytes()).collect()
}
