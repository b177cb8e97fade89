//! The JSON bodies that create a session (SPEC §1.1, §1.6): [`CreateSession`] for
//! `POST /v1/sessions` and [`CreateSessionAt`] for `PUT /v1/sessions/{id}`, decoded strictly
//! ([`crate::json`]) and converted into the domain's [`online::CreateSession`]. The config stays
//! the domain's partial [`SessionConfigInput`], which `SessionConfig::resolve` validates field
//! by field; the id and the labels are checked by the store (their rules are the server's).

use std::collections::BTreeMap;

use serde::Deserialize;
use utoipa::ToSchema;

use crate::online::{self, SessionConfigInput};

/// `POST /v1/sessions` body.
#[derive(Clone, Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSession {
    pub id: Option<String>,
    #[serde(default)]
    pub config: SessionConfigInput,
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
}

impl From<CreateSession> for online::CreateSession {
    fn from(body: CreateSession) -> Self {
        online::CreateSession {
            id: body.id,
            config: body.config,
            labels: body.labels,
        }
    }
}

/// The `PUT /v1/sessions/{id}` body: `POST`'s without `id`, which the path carries.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSessionAt {
    /// Any fields of SPEC §1.1; omitted ones take the defaults.
    #[serde(default)]
    pub config: SessionConfigInput,
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
    /// Read only to refuse it by name (the id is the path's); not part of the schema.
    #[serde(default)]
    #[schema(ignore)]
    id: Option<serde::de::IgnoredAny>,
}

impl CreateSessionAt {
    /// Whether the body carried an `id` (the handler refuses it: the path names the session).
    pub fn has_id(&self) -> bool {
        self.id.is_some()
    }

    /// The creation of the session `id` named by the path.
    pub fn at(self, id: String) -> online::CreateSession {
        online::CreateSession {
            id: Some(id),
            config: self.config,
            labels: self.labels,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::json::{from_slice, JsonErrorKind};

    #[test]
    fn a_creation_body_converts_with_its_config_and_labels() {
        let body: CreateSession =
            from_slice(br#"{"id": "run", "config": {"w1": 60}, "labels": {"k": "v"}}"#).unwrap();
        let create = online::CreateSession::from(body);
        assert_eq!(create.id.as_deref(), Some("run"));
        assert_eq!(create.config.w1, Some(60));
        assert_eq!(create.labels.get("k").map(String::as_str), Some("v"));
    }

    #[test]
    fn an_array_a_duplicate_key_or_an_unknown_field_is_refused() {
        for text in [
            r#"["run"]"#,
            r#"{"id": "a", "id": "b"}"#,
            r#"{"labels": {"k": "1", "k": "2"}}"#,
            r#"{"name": "run"}"#,
        ] {
            let error = from_slice::<CreateSession>(text.as_bytes()).unwrap_err();
            assert_eq!(error.kind, JsonErrorKind::Shape, "{text}");
        }
    }

    #[test]
    fn a_put_body_takes_the_paths_id_and_tells_whether_it_carried_one() {
        let body: CreateSessionAt = from_slice(br#"{"labels": {"k": "v"}}"#).unwrap();
        assert!(!body.has_id());
        let create = body.at("from-path".into());
        assert_eq!(create.id.as_deref(), Some("from-path"));
        assert_eq!(create.labels.len(), 1);
        let body: CreateSessionAt = from_slice(br#"{"id": {"any": "shape"}}"#).unwrap();
        assert!(body.has_id());
    }
}
