//! Strict JSON decoding, shared by the HTTP layer and the CLI (no web types here).
//!
//! serde_json on its own accepts two things the service must refuse (issue 9):
//! - **an array where an object is expected**: serde's derived structs also read a sequence of
//!   their fields in order, so `["x"]` would decode as `{"id": "x"}`;
//! - **duplicate keys**: a map or a `serde_json::Value` keeps the last of them silently.
//!
//! [`Strict`] wraps any deserializer and fixes both at every depth: a struct is read only from a
//! JSON object, and an object with a key seen twice is refused naming the key. The wrapper
//! forwards everything else, so values are decoded straight into their typed fields (no
//! `serde_json::Value` in between). [`from_slice`] decodes a whole document and classifies the
//! failure once ([`JsonErrorKind`]), with the JSON path at fault (`r[3]`, `config.w2`).

use std::collections::HashSet;
use std::fmt;

use serde::de::{
    self, DeserializeOwned, DeserializeSeed, Deserializer, EnumAccess, MapAccess, SeqAccess,
    VariantAccess, Visitor,
};

/// What went wrong, independent of any transport: the HTTP layer maps it to a status once.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JsonErrorKind {
    /// Not JSON: a syntax error, `NaN`, trailing characters, a truncated document.
    Syntax,
    /// A number outside the f64 range (`1e400`): well-formed, but it would be ±inf, and the
    /// service never accepts non-finite values.
    NonFinite,
    /// Well-formed JSON of the wrong shape: a wrong type, an array for an object, a duplicate
    /// key, an unknown or missing field.
    Shape,
}

/// A refused document: the kind, a message for people, and the JSON path at fault.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JsonError {
    pub kind: JsonErrorKind,
    pub message: String,
    /// `None` when the document as a whole is at fault.
    pub field: Option<String>,
}

impl fmt::Display for JsonError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for JsonError {}

/// Decode `bytes` as one strict JSON document of type `T`.
///
/// The fast path decodes without tracking paths; only a refused document is decoded again with
/// [`serde_path_to_error`] to name the field (about a third slower, so not for every body).
pub fn from_slice<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, JsonError> {
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    if let Ok(value) = T::deserialize(Strict(&mut deserializer)) {
        if let Err(error) = deserializer.end() {
            return Err(classify(&error, None));
        }
        return Ok(value);
    }
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(Strict(&mut deserializer)).map_err(|error| {
        let path = error.path().to_string();
        classify(error.inner(), (path != ".").then_some(path))
    })?;
    deserializer.end().map_err(|error| classify(&error, None))?;
    Ok(value)
}

/// Decode an already parsed value strictly as `T` (small documents, such as one NDJSON
/// transition, that are reshaped before they are decoded).
pub fn from_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, JsonError> {
    serde_path_to_error::deserialize(Strict(value)).map_err(|error| {
        let path = error.path().to_string();
        classify(error.inner(), (path != ".").then_some(path))
    })
}

/// Whether the document is an object whose top-level `key` holds an array, found in one pass
/// that allocates nothing but the keys (so the caller can pick the type to decode into).
/// `None` when the document is not an object or not JSON: the real decode then says why.
pub fn top_level_is_array(bytes: &[u8], key: &str) -> Option<bool> {
    struct Probe<'k>(&'k str);
    struct IsArray;
    impl<'de> Visitor<'de> for Probe<'_> {
        type Value = bool;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str(OBJECT_EXPECTED)
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<bool, A::Error> {
            let mut found = false;
            while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
                if key == self.0 {
                    found = map.next_value::<Flag>()?.0;
                } else {
                    map.next_value::<de::IgnoredAny>()?;
                }
            }
            Ok(found)
        }
    }
    struct Flag(bool);
    impl<'de> serde::Deserialize<'de> for Flag {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Flag, D::Error> {
            d.deserialize_any(IsArray).map(Flag)
        }
    }
    impl<'de> Visitor<'de> for IsArray {
        type Value = bool;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("any JSON value")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<bool, A::Error> {
            while seq.next_element::<de::IgnoredAny>()?.is_some() {}
            Ok(true)
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<bool, A::Error> {
            while map
                .next_entry::<de::IgnoredAny, de::IgnoredAny>()?
                .is_some()
            {}
            Ok(false)
        }
        fn visit_bool<E: de::Error>(self, _: bool) -> Result<bool, E> {
            Ok(false)
        }
        fn visit_i64<E: de::Error>(self, _: i64) -> Result<bool, E> {
            Ok(false)
        }
        fn visit_u64<E: de::Error>(self, _: u64) -> Result<bool, E> {
            Ok(false)
        }
        fn visit_f64<E: de::Error>(self, _: f64) -> Result<bool, E> {
            Ok(false)
        }
        fn visit_str<E: de::Error>(self, _: &str) -> Result<bool, E> {
            Ok(false)
        }
        fn visit_unit<E: de::Error>(self) -> Result<bool, E> {
            Ok(false)
        }
    }
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    deserializer.deserialize_map(Probe(key)).ok()
}

/// The one classification of a serde_json error (see [`JsonErrorKind`]).
pub fn classify(error: &serde_json::Error, field: Option<String>) -> JsonError {
    use serde_json::error::Category;
    let text = error.to_string();
    // A duplicate key is reported at its object: name the key itself.
    let field = match text.strip_prefix(DUPLICATE_PREFIX) {
        Some(rest) => {
            let key = rest.split('`').next().unwrap_or_default();
            Some(match field {
                // serde_path_to_error may already have named the key it was reading
                Some(path) if path == key || path.ends_with(&format!(".{key}")) => path,
                Some(parent) => format!("{parent}.{key}"),
                None => key.to_owned(),
            })
        }
        None => field,
    };
    let at = field
        .as_deref()
        .map(|f| format!(" at `{f}`"))
        .unwrap_or_default();
    let (kind, message) = match error.classify() {
        Category::Data => (
            JsonErrorKind::Shape,
            format!("invalid JSON value{at}: {text}"),
        ),
        Category::Syntax if text.starts_with("number out of range") => (
            JsonErrorKind::NonFinite,
            format!("non-finite number{at} (outside the f64 range): {text}"),
        ),
        Category::Syntax | Category::Eof | Category::Io => {
            (JsonErrorKind::Syntax, format!("malformed JSON{at}: {text}"))
        }
    };
    JsonError {
        kind,
        message,
        field,
    }
}

const DUPLICATE_PREFIX: &str = "duplicate key `";
const OBJECT_EXPECTED: &str = "a JSON object";

/// A deserializer that reads structs only from objects and refuses duplicate keys (module doc).
pub struct Strict<D>(pub D);

/// The visitor of a value under [`Strict`]; `object` when the caller asked for a struct or map.
struct Wrap<V> {
    inner: V,
    object: bool,
}

impl<V> Wrap<V> {
    fn any(inner: V) -> Self {
        Wrap {
            inner,
            object: false,
        }
    }

    fn object(inner: V) -> Self {
        Wrap {
            inner,
            object: true,
        }
    }
}

macro_rules! forward_deserialize {
    ($($method:ident($($arg:ident: $ty:ty),*);)*) => {
        $(
            fn $method<V: Visitor<'de>>(self, $($arg: $ty,)* visitor: V) -> Result<V::Value, D::Error> {
                self.0.$method($($arg,)* Wrap::any(visitor))
            }
        )*
    };
}

impl<'de, D: Deserializer<'de>> Deserializer<'de> for Strict<D> {
    type Error = D::Error;

    forward_deserialize! {
        deserialize_any();
        deserialize_bool();
        deserialize_i8();
        deserialize_i16();
        deserialize_i32();
        deserialize_i64();
        deserialize_i128();
        deserialize_u8();
        deserialize_u16();
        deserialize_u32();
        deserialize_u64();
        deserialize_u128();
        deserialize_f32();
        deserialize_f64();
        deserialize_char();
        deserialize_str();
        deserialize_string();
        deserialize_bytes();
        deserialize_byte_buf();
        deserialize_option();
        deserialize_unit();
        deserialize_unit_struct(name: &'static str);
        deserialize_newtype_struct(name: &'static str);
        deserialize_seq();
        deserialize_tuple(len: usize);
        deserialize_tuple_struct(name: &'static str, len: usize);
        deserialize_enum(name: &'static str, variants: &'static [&'static str]);
        deserialize_identifier();
        deserialize_ignored_any();
    }

    fn deserialize_map<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, D::Error> {
        self.0.deserialize_map(Wrap::object(visitor))
    }

    /// Read as a map, never as a sequence of the fields.
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        self.0.deserialize_map(Wrap::object(visitor))
    }

    fn is_human_readable(&self) -> bool {
        self.0.is_human_readable()
    }
}

macro_rules! forward_visit {
    ($($method:ident($ty:ty);)*) => {
        $(
            fn $method<E: de::Error>(self, value: $ty) -> Result<Self::Value, E> {
                self.inner.$method(value)
            }
        )*
    };
}

impl<'de, V: Visitor<'de>> Visitor<'de> for Wrap<V> {
    type Value = V::Value;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.object {
            f.write_str(OBJECT_EXPECTED)
        } else {
            self.inner.expecting(f)
        }
    }

    forward_visit! {
        visit_bool(bool);
        visit_i8(i8);
        visit_i16(i16);
        visit_i32(i32);
        visit_i64(i64);
        visit_i128(i128);
        visit_u8(u8);
        visit_u16(u16);
        visit_u32(u32);
        visit_u64(u64);
        visit_u128(u128);
        visit_f32(f32);
        visit_f64(f64);
        visit_char(char);
        visit_str(&str);
        visit_borrowed_str(&'de str);
        visit_string(String);
        visit_bytes(&[u8]);
        visit_borrowed_bytes(&'de [u8]);
        visit_byte_buf(Vec<u8>);
    }

    fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
        self.inner.visit_none()
    }

    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        self.inner.visit_unit()
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        self.inner.visit_some(Strict(d))
    }

    fn visit_newtype_struct<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        self.inner.visit_newtype_struct(Strict(d))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Self::Value, A::Error> {
        if self.object {
            return Err(de::Error::invalid_type(de::Unexpected::Seq, &self));
        }
        self.inner.visit_seq(StrictSeq(seq))
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
        self.inner.visit_map(StrictMap {
            inner: map,
            seen: HashSet::new(),
        })
    }

    fn visit_enum<A: EnumAccess<'de>>(self, data: A) -> Result<Self::Value, A::Error> {
        self.inner.visit_enum(StrictEnum(data))
    }
}

/// A seed whose value is decoded under [`Strict`].
struct StrictSeed<S>(S);

impl<'de, S: DeserializeSeed<'de>> DeserializeSeed<'de> for StrictSeed<S> {
    type Value = S::Value;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<S::Value, D::Error> {
        self.0.deserialize(Strict(d))
    }
}

struct StrictSeq<A>(A);

impl<'de, A: SeqAccess<'de>> SeqAccess<'de> for StrictSeq<A> {
    type Error = A::Error;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, A::Error> {
        self.0.next_element_seed(StrictSeed(seed))
    }

    fn size_hint(&self) -> Option<usize> {
        self.0.size_hint()
    }
}

/// An object's entries; keys are remembered so a second one is refused.
struct StrictMap<A> {
    inner: A,
    seen: HashSet<String>,
}

impl<'de, A: MapAccess<'de>> MapAccess<'de> for StrictMap<A> {
    type Error = A::Error;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, A::Error> {
        let mut key = None;
        let value = self.inner.next_key_seed(KeySeed {
            inner: seed,
            key: &mut key,
        })?;
        if let Some(key) = key {
            if !self.seen.insert(key.clone()) {
                return Err(de::Error::custom(format_args!(
                    "{DUPLICATE_PREFIX}{key}` (each key may appear once in an object)"
                )));
            }
        }
        Ok(value)
    }

    fn next_value_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<T::Value, A::Error> {
        self.inner.next_value_seed(StrictSeed(seed))
    }

    fn size_hint(&self) -> Option<usize> {
        self.inner.size_hint()
    }
}

/// The seed of a key: decodes it as asked and keeps its text.
struct KeySeed<'a, S> {
    inner: S,
    key: &'a mut Option<String>,
}

impl<'de, S: DeserializeSeed<'de>> DeserializeSeed<'de> for KeySeed<'_, S> {
    type Value = S::Value;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<S::Value, D::Error> {
        self.inner.deserialize(KeyDeserializer {
            inner: d,
            key: self.key,
        })
    }
}

struct KeyDeserializer<'a, D> {
    inner: D,
    key: &'a mut Option<String>,
}

struct KeyVisitor<'a, V> {
    inner: V,
    key: &'a mut Option<String>,
}

macro_rules! forward_key_deserialize {
    ($($method:ident($($arg:ident: $ty:ty),*);)*) => {
        $(
            fn $method<V: Visitor<'de>>(self, $($arg: $ty,)* visitor: V) -> Result<V::Value, D::Error> {
                self.inner.$method($($arg,)* KeyVisitor { inner: visitor, key: self.key })
            }
        )*
    };
}

impl<'de, D: Deserializer<'de>> Deserializer<'de> for KeyDeserializer<'_, D> {
    type Error = D::Error;

    forward_key_deserialize! {
        deserialize_any();
        deserialize_bool();
        deserialize_i8();
        deserialize_i16();
        deserialize_i32();
        deserialize_i64();
        deserialize_i128();
        deserialize_u8();
        deserialize_u16();
        deserialize_u32();
        deserialize_u64();
        deserialize_u128();
        deserialize_f32();
        deserialize_f64();
        deserialize_char();
        deserialize_str();
        deserialize_string();
        deserialize_bytes();
        deserialize_byte_buf();
        deserialize_option();
        deserialize_unit();
        deserialize_unit_struct(name: &'static str);
        deserialize_newtype_struct(name: &'static str);
        deserialize_seq();
        deserialize_tuple(len: usize);
        deserialize_tuple_struct(name: &'static str, len: usize);
        deserialize_map();
        deserialize_struct(name: &'static str, fields: &'static [&'static str]);
        deserialize_enum(name: &'static str, variants: &'static [&'static str]);
        deserialize_identifier();
        deserialize_ignored_any();
    }

    fn is_human_readable(&self) -> bool {
        self.inner.is_human_readable()
    }
}

macro_rules! record_visit {
    ($($method:ident($ty:ty);)*) => {
        $(
            fn $method<E: de::Error>(self, value: $ty) -> Result<Self::Value, E> {
                *self.key = Some(value.to_string());
                self.inner.$method(value)
            }
        )*
    };
}

impl<'de, V: Visitor<'de>> Visitor<'de> for KeyVisitor<'_, V> {
    type Value = V::Value;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.inner.expecting(f)
    }

    record_visit! {
        visit_bool(bool);
        visit_i64(i64);
        visit_u64(u64);
        visit_f64(f64);
        visit_str(&str);
        visit_borrowed_str(&'de str);
    }

    fn visit_string<E: de::Error>(self, value: String) -> Result<Self::Value, E> {
        *self.key = Some(value.clone());
        self.inner.visit_string(value)
    }

    fn visit_bytes<E: de::Error>(self, value: &[u8]) -> Result<Self::Value, E> {
        *self.key = Some(String::from_utf8_lossy(value).into_owned());
        self.inner.visit_bytes(value)
    }

    fn visit_borrowed_bytes<E: de::Error>(self, value: &'de [u8]) -> Result<Self::Value, E> {
        *self.key = Some(String::from_utf8_lossy(value).into_owned());
        self.inner.visit_borrowed_bytes(value)
    }
}

struct StrictEnum<A>(A);

impl<'de, A: EnumAccess<'de>> EnumAccess<'de> for StrictEnum<A> {
    type Error = A::Error;
    type Variant = StrictVariant<A::Variant>;

    fn variant_seed<S: DeserializeSeed<'de>>(
        self,
        seed: S,
    ) -> Result<(S::Value, Self::Variant), A::Error> {
        let (value, variant) = self.0.variant_seed(seed)?;
        Ok((value, StrictVariant(variant)))
    }
}

struct StrictVariant<A>(A);

impl<'de, A: VariantAccess<'de>> VariantAccess<'de> for StrictVariant<A> {
    type Error = A::Error;

    fn unit_variant(self) -> Result<(), A::Error> {
        self.0.unit_variant()
    }

    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, seed: T) -> Result<T::Value, A::Error> {
        self.0.newtype_variant_seed(StrictSeed(seed))
    }

    fn tuple_variant<V: Visitor<'de>>(self, len: usize, visitor: V) -> Result<V::Value, A::Error> {
        self.0.tuple_variant(len, Wrap::any(visitor))
    }

    fn struct_variant<V: Visitor<'de>>(
        self,
        fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, A::Error> {
        self.0.struct_variant(fields, Wrap::object(visitor))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;
    use std::collections::BTreeMap;

    #[derive(Debug, Deserialize, PartialEq)]
    struct Inner {
        #[serde(default)]
        w: Option<u32>,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    struct Outer {
        #[serde(default)]
        id: Option<String>,
        #[serde(default)]
        inner: Option<Inner>,
        #[serde(default)]
        labels: BTreeMap<String, String>,
        #[serde(default)]
        any: Option<serde_json::Value>,
    }

    #[test]
    fn a_well_formed_object_decodes_as_plain_serde_json_would() {
        let text = r#"{"id": "x", "inner": {"w": 3}, "labels": {"a": "b"}, "any": {"k": [1, 2]}}"#;
        let strict: Outer = from_slice(text.as_bytes()).unwrap();
        assert_eq!(strict.id.as_deref(), Some("x"));
        assert_eq!(strict.inner, Some(Inner { w: Some(3) }));
        assert_eq!(strict.any, Some(serde_json::json!({"k": [1, 2]})));
    }

    #[test]
    fn an_array_for_an_object_is_refused_at_every_depth() {
        let error = from_slice::<Outer>(br#"["x"]"#).unwrap_err();
        assert_eq!(error.kind, JsonErrorKind::Shape);
        assert!(error.message.contains("expected a JSON object"), "{error}");
        // Plain serde_json reads the array as the fields in order: the bug this module fixes.
        assert!(serde_json::from_slice::<Outer>(br#"["x"]"#).is_ok());
        let error = from_slice::<Outer>(br#"{"inner": [3]}"#).unwrap_err();
        assert_eq!(error.field.as_deref(), Some("inner"));
        assert!(error.message.contains("expected a JSON object"), "{error}");
    }

    #[test]
    fn a_duplicate_key_is_refused_in_structs_maps_and_values() {
        for (text, field) in [
            (r#"{"id": "a", "id": "b"}"#, "id"),
            (r#"{"labels": {"k": "1", "k": "2"}}"#, "labels.k"),
            (r#"{"any": {"x": 1, "x": 2}}"#, "any.x"),
            (r#"{"inner": {"w": 1, "w": 2}}"#, "inner.w"),
        ] {
            let error = from_slice::<Outer>(text.as_bytes()).unwrap_err();
            assert_eq!(error.kind, JsonErrorKind::Shape, "{text}");
            assert_eq!(error.field.as_deref(), Some(field), "{text}: {error}");
            assert!(error.message.contains("duplicate key"), "{error}");
        }
        let error = from_slice::<serde_json::Value>(br#"[{"a": 1, "a": 1}]"#).unwrap_err();
        assert!(error.message.contains("duplicate key `a`"), "{error}");
    }

    #[test]
    fn syntax_range_and_shape_are_told_apart() {
        let kind = |text: &str| from_slice::<Outer>(text.as_bytes()).unwrap_err().kind;
        assert_eq!(kind(r#"{"id": "#), JsonErrorKind::Syntax);
        assert_eq!(kind(r#"{"id": "x"} x"#), JsonErrorKind::Syntax);
        assert_eq!(kind(r#"{"any": NaN}"#), JsonErrorKind::Syntax);
        assert_eq!(kind(r#"{"any": 1e400}"#), JsonErrorKind::NonFinite);
        assert_eq!(kind(r#"{"id": 3}"#), JsonErrorKind::Shape);
    }
}
