//! A JSON extractor whose rejections come back in our own error body (axum
//! `examples/error-handling`).

use axum::extract::FromRequest;
use axum::response::{IntoResponse, Response};

use crate::api::ApiError;

#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct Json<T>(pub T);

impl<T: serde::Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}
