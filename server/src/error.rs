use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use autorecon_api::{ErrorBody, ErrorCode, ErrorInfo};

/// An error answer: status, stable code and a message a person can act on.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: ErrorCode,
    pub message: String,
    pub retry_after: Option<u64>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            retry_after: None,
        }
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidInput, message)
    }

    pub fn unprocessable(message: impl Into<String>) -> Self {
        Self::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            ErrorCode::InvalidInput,
            message,
        )
    }

    pub fn not_found(what: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            ErrorCode::NotFound,
            format!("{what} not found"),
        )
    }

    pub fn unauthorized(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNAUTHORIZED, ErrorCode::Unauthorized, message)
    }

    pub fn conflict(message: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, ErrorCode::Conflict, message)
    }

    pub fn too_large(limit: u64) -> Self {
        Self::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            ErrorCode::PayloadTooLarge,
            format!(
                "the upload is larger than the limit of {} bytes: send a shorter clip or fewer images",
                limit
            ),
        )
    }

    pub fn rate_limited(message: impl Into<String>, retry_after: u64) -> Self {
        Self {
            retry_after: Some(retry_after.max(1)),
            ..Self::new(
                StatusCode::TOO_MANY_REQUESTS,
                ErrorCode::RateLimited,
                message,
            )
        }
    }

    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(
            StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::Unavailable,
            message,
        )
    }

    /// 507 when the service's disk is full (nothing was stored; a retry later may work),
    /// [`ApiError::internal`] otherwise.
    pub fn storage(context: &str, err: impl std::error::Error + 'static) -> Self {
        if storage_full(&err) {
            return Self::disk_full(context, &err);
        }
        Self::internal(context, err)
    }

    fn disk_full(context: &str, err: &dyn std::fmt::Display) -> Self {
        tracing::error!(error = %err, context, "storage full");
        Self::new(
            StatusCode::INSUFFICIENT_STORAGE,
            ErrorCode::InsufficientStorage,
            "the service's disk is full and nothing was stored: try again later, and tell the operator if it keeps happening",
        )
    }

    /// Logs the cause and answers 500 without exposing it.
    pub fn internal(context: &str, err: impl std::fmt::Display) -> Self {
        tracing::error!(error = %err, context, "internal error");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            ErrorCode::Internal,
            "internal error: try again later",
        )
    }
}

impl From<autorecon_jobs::StoreError> for ApiError {
    fn from(err: autorecon_jobs::StoreError) -> Self {
        if err.is_storage_full() {
            return ApiError::disk_full("job store", &err);
        }
        if let autorecon_jobs::StoreError::Conflict(message) = err {
            return ApiError::conflict(message);
        }
        ApiError::internal("job store", err)
    }
}

/// Whether an I/O error in `err`'s source chain says the disk or quota is full.
fn storage_full(err: &(dyn std::error::Error + 'static)) -> bool {
    let mut next = Some(err);
    while let Some(err) = next {
        if let Some(io) = err.downcast_ref::<std::io::Error>()
            && autorecon_jobs::is_storage_full_io(io)
        {
            return true;
        }
        next = err.source();
    }
    false
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorInfo {
                code: self.code,
                message: self.message,
                request_id: crate::request::current_request_id(),
            },
        };
        let mut response = (self.status, Json(body)).into_response();
        if let Some(seconds) = self.retry_after
            && let Ok(value) = HeaderValue::from_str(&seconds.to_string())
        {
            response.headers_mut().insert(header::RETRY_AFTER, value);
        }
        if self.status == StatusCode::UNAUTHORIZED {
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("writing the object")]
    struct Wrapper(#[source] std::io::Error);

    #[test]
    fn a_full_disk_anywhere_in_the_chain_is_507_and_other_faults_500() {
        let full = ApiError::storage(
            "storing the upload",
            Wrapper(std::io::Error::from_raw_os_error(28)),
        );
        assert_eq!(full.status, StatusCode::INSUFFICIENT_STORAGE);
        assert_eq!(full.code, ErrorCode::InsufficientStorage);
        assert!(full.message.contains("disk is full"), "{}", full.message);
        let other = ApiError::storage(
            "storing the upload",
            Wrapper(std::io::Error::from(std::io::ErrorKind::PermissionDenied)),
        );
        assert_eq!(other.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(other.code, ErrorCode::Internal);
    }
}
