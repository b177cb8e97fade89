//! Bearer-token authentication and the tenant of each request (issue 9).
//!
//! One middleware, [`authenticate`], runs on every route. With `[auth] enabled = false` (the
//! default) it lets everything through as the anonymous tenant `""`: one namespace, exactly the
//! service without tenancy. With auth on, a request needs `Authorization: Bearer <token>`; the
//! token's SHA-256 is compared with every configured tenant's `token_sha256` in constant time
//! (all of them, without stopping at a match), and a missing or unknown token answers 401 in the
//! usual error body with `WWW-Authenticate: Bearer`. Open without a token: `/healthz`,
//! `/readyz`, `/v1/openapi.json` (a description of the API, no data), and `/metrics` unless
//! `auth.metrics = "token"`.
//!
//! Handlers never read headers: they take the [`Tenant`] extractor (or [`Sessions`], the session
//! store seen by that tenant), which fails closed with 401 if the middleware did not run. Ids of
//! another tenant's sessions and certificates are simply not in the caller's namespace, so they
//! answer 404 exactly like ids that never existed (no existence oracle).

use std::borrow::Cow;
use std::sync::Arc;

use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::api::ApiError;
use crate::config::{AuthConfig, MetricsAccess};
use crate::online::Namespace;
use crate::state::AppState;

/// Who a request acts for. The anonymous tenant (`""`) is the only one while auth is off.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tenant {
    name: Arc<str>,
    /// May read every tenant's series on a token-protected `/metrics`.
    pub scrape_all: bool,
}

impl Tenant {
    /// The tenant of a server without authentication.
    pub fn anonymous() -> Tenant {
        Tenant {
            name: Arc::from(""),
            scrape_all: true,
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The `session` label of a session's metric series: its id for the anonymous tenant,
    /// `tenant/id` otherwise (ids and tenant names have no `/`, so the two cannot collide).
    pub fn series<'a>(&self, id: &'a str) -> Cow<'a, str> {
        series_label(&self.name, id)
    }

    /// Whether a series labelled `session` belongs to this tenant (see [`Tenant::series`]).
    pub fn owns_series(&self, session: &str) -> bool {
        self.scrape_all
            || session
                .strip_prefix(&*self.name)
                .is_some_and(|rest| rest.starts_with('/'))
    }
}

/// The `session` label of session `id` of `tenant` (see [`Tenant::series`]).
pub fn series_label<'a>(tenant: &str, id: &'a str) -> Cow<'a, str> {
    if tenant.is_empty() {
        Cow::Borrowed(id)
    } else {
        Cow::Owned(format!("{tenant}/{id}"))
    }
}

/// Rejections of the extractors: the middleware always inserts a tenant, so a handler without
/// one is a wiring bug, and it fails closed.
fn no_tenant() -> ApiError {
    ApiError::unauthorized("no authenticated tenant for this request")
}

impl<S: Send + Sync> FromRequestParts<S> for Tenant {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        parts
            .extensions
            .get::<Tenant>()
            .cloned()
            .ok_or_else(no_tenant)
    }
}

/// The session store as the request's tenant sees it (derefs to the [`Namespace`]).
#[derive(Clone)]
pub struct Sessions {
    pub tenant: Tenant,
    namespace: Namespace,
}

impl Sessions {
    /// The store of `state` as `tenant` sees it.
    pub fn new(state: &AppState, tenant: Tenant) -> Sessions {
        Sessions {
            namespace: state.sessions.namespace(tenant.name()),
            tenant,
        }
    }

    /// The `session` label of the metric series of session `id` (see [`Tenant::series`]).
    pub fn series<'a>(&self, id: &'a str) -> Cow<'a, str> {
        self.tenant.series(id)
    }
}

impl std::ops::Deref for Sessions {
    type Target = Namespace;

    fn deref(&self) -> &Namespace {
        &self.namespace
    }
}

impl FromRequestParts<AppState> for Sessions {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let tenant = Tenant::from_request_parts(parts, state).await?;
        Ok(Sessions::new(state, tenant))
    }
}

/// The configured tenants, ready to compare tokens against.
pub struct Authenticator {
    enabled: bool,
    metrics: MetricsAccess,
    tenants: Vec<(Tenant, [u8; 32])>,
}

impl Authenticator {
    /// From a validated config (`Config::validate` has checked every hash).
    pub fn new(config: &AuthConfig) -> Authenticator {
        let tenants = config
            .tenants
            .iter()
            .filter_map(|t| {
                let hash = decode_hex(&t.token_sha256)?;
                Some((
                    Tenant {
                        name: Arc::from(t.name.as_str()),
                        scrape_all: t.scrape_all,
                    },
                    hash,
                ))
            })
            .collect();
        Authenticator {
            enabled: config.enabled,
            metrics: config.metrics,
            tenants,
        }
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Routes that answer without a token.
    fn is_open(&self, path: &str) -> bool {
        matches!(path, "/healthz" | "/readyz" | "/v1/openapi.json")
            || (path == "/metrics" && self.metrics == MetricsAccess::Open)
    }

    /// The tenant whose token this is. Every tenant's hash is compared, in constant time, so the
    /// time taken does not depend on which tenant (if any) matched or where the hashes differ.
    pub fn tenant_of(&self, token: &str) -> Option<Tenant> {
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        let mut found: Option<&Tenant> = None;
        for (tenant, hash) in &self.tenants {
            if bool::from(digest.ct_eq(hash)) {
                found = Some(tenant);
            }
        }
        found.cloned()
    }

    /// The tenant of a request, or why it has none.
    fn authenticate(&self, request: &Request) -> Result<Tenant, ApiError> {
        if !self.enabled {
            return Ok(Tenant::anonymous());
        }
        let Some(value) = request.headers().get(header::AUTHORIZATION) else {
            return Err(ApiError::unauthorized(
                "this server requires `Authorization: Bearer <token>`",
            ));
        };
        let token = value
            .to_str()
            .ok()
            .and_then(|v| {
                let (scheme, token) = v.trim().split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
            })
            .filter(|token| !token.is_empty())
            .ok_or_else(|| {
                ApiError::unauthorized("the `Authorization` header must be `Bearer <token>`")
            })?;
        self.tenant_of(token)
            .ok_or_else(|| ApiError::unauthorized("the bearer token is not valid on this server"))
    }
}

fn decode_hex(hex: &str) -> Option<[u8; 32]> {
    let bytes = hex.as_bytes();
    if bytes.len() != 64 {
        return None;
    }
    let nibble = |b: u8| (b as char).to_digit(16).map(|d| d as u8);
    let mut out = [0u8; 32];
    for (i, pair) in bytes.chunks_exact(2).enumerate() {
        out[i] = nibble(pair[0])? << 4 | nibble(pair[1])?;
    }
    Some(out)
}

/// The middleware: attach the request's [`Tenant`], or answer 401.
pub async fn authenticate(
    State(auth): State<Arc<Authenticator>>,
    mut request: Request,
    next: Next,
) -> Response {
    let open = auth.is_open(request.uri().path());
    match auth.authenticate(&request) {
        Ok(tenant) => {
            request.extensions_mut().insert(tenant);
            next.run(request).await
        }
        // An open route answers without a token, as nobody in particular.
        Err(_) if open => {
            request.extensions_mut().insert(Tenant {
                name: Arc::from(""),
                scrape_all: true,
            });
            next.run(request).await
        }
        Err(error) => {
            debug_assert_eq!(error.status, StatusCode::UNAUTHORIZED);
            error.into_response()
        }
    }
}

/// Describe the bearer scheme in the OpenAPI document: every operation but `/healthz` and
/// `/readyz` may answer 401 and accepts the token; the requirement is optional (`{}` first)
/// because a server without `[auth]` needs none.
pub fn document(openapi: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement};
    use utoipa::openapi::{RefOr, ResponseBuilder};
    openapi
        .components
        .get_or_insert_with(Default::default)
        .add_security_scheme(
            "bearer",
            utoipa::openapi::security::SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "A tenant's token, when the server has `[auth] enabled = true` (its \
                         SHA-256 is in the server's config). Without auth no token is needed.",
                    ))
                    .build(),
            ),
        );
    for (path, item) in openapi.paths.paths.iter_mut() {
        if matches!(path.as_str(), "/healthz" | "/readyz") {
            continue;
        }
        let operations = [
            &mut item.get,
            &mut item.post,
            &mut item.delete,
            &mut item.put,
        ];
        for operation in operations.into_iter().flatten() {
            operation.security = Some(vec![
                SecurityRequirement::default(),
                SecurityRequirement::new("bearer", Vec::<String>::new()),
            ]);
            operation
                .responses
                .responses
                .entry("401".into())
                .or_insert_with(|| {
                    RefOr::T(
                        ResponseBuilder::new()
                            .description(
                                "auth is enabled and the bearer token is missing or names no \
                                 tenant (`unauthorized`, with `WWW-Authenticate: Bearer`)",
                            )
                            .build(),
                    )
                });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TenantConfig;

    fn hex(token: &str) -> String {
        Sha256::digest(token.as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }

    fn auth(metrics: MetricsAccess) -> Authenticator {
        Authenticator::new(&AuthConfig {
            enabled: true,
            metrics,
            tenants: vec![
                TenantConfig {
                    name: "team-a".into(),
                    token_sha256: hex("secret-a"),
                    scrape_all: false,
                },
                TenantConfig {
                    name: "team-b".into(),
                    token_sha256: hex("secret-b").to_ascii_uppercase(),
                    scrape_all: false,
                },
            ],
        })
    }

    fn request(authorization: Option<&str>) -> Request {
        let mut builder = Request::builder().uri("/v1/sessions");
        if let Some(value) = authorization {
            builder = builder.header(header::AUTHORIZATION, value);
        }
        builder.body(axum::body::Body::empty()).unwrap()
    }

    #[test]
    fn a_token_names_its_tenant_and_anything_else_is_refused() {
        let auth = auth(MetricsAccess::Open);
        let tenant = |v: Option<&str>| auth.authenticate(&request(v)).map(|t| t.name().to_owned());
        assert_eq!(tenant(Some("Bearer secret-a")).unwrap(), "team-a");
        assert_eq!(tenant(Some("bearer  secret-b ")).unwrap(), "team-b");
        for bad in [
            None,
            Some("Bearer"),
            Some("Basic c2VjcmV0LWE="),
            Some("Bearer secret-c"),
        ] {
            let error = tenant(bad).unwrap_err();
            assert_eq!(error.status, StatusCode::UNAUTHORIZED, "{bad:?}");
            assert_eq!(error.code, "unauthorized");
        }
    }

    #[test]
    fn without_auth_every_request_is_the_anonymous_tenant() {
        let auth = Authenticator::new(&AuthConfig::default());
        let tenant = auth.authenticate(&request(None)).unwrap();
        assert_eq!(tenant, Tenant::anonymous());
        assert_eq!(tenant.series("run-1"), "run-1");
    }

    #[test]
    fn only_health_readiness_the_document_and_open_metrics_need_no_token() {
        let open = auth(MetricsAccess::Open);
        let token = auth(MetricsAccess::Token);
        for path in ["/healthz", "/readyz", "/v1/openapi.json"] {
            assert!(open.is_open(path) && token.is_open(path), "{path}");
        }
        assert!(open.is_open("/metrics") && !token.is_open("/metrics"));
        for path in [
            "/v1/sessions",
            "/v1/certificates",
            "/v1/examples/ring",
            "/nope",
        ] {
            assert!(!open.is_open(path), "{path}");
        }
    }

    #[test]
    fn a_tenant_owns_only_its_own_series() {
        let a = auth(MetricsAccess::Token).tenant_of("secret-a").unwrap();
        assert_eq!(a.series("run-1"), "team-a/run-1");
        assert!(a.owns_series("team-a/run-1"));
        assert!(!a.owns_series("team-b/run-1"));
        assert!(!a.owns_series("team-ab/run-1"));
        assert!(!a.owns_series("run-1"));
    }
}
