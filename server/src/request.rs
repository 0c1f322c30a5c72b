//! Each request's id (`X-Request-Id`: the caller's when it is usable, else a new one), echoed
//! on the response and in error bodies, the key's rate-limit state on the response
//! (`RateLimit-*`), and the request's span and access log line.

use std::cell::Cell;
use std::time::Instant;

use axum::extract::Request;
use axum::http::{HeaderName, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use tracing::Instrument;

pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// Longest caller-chosen id that is kept; a longer or unprintable one is replaced.
const MAX_REQUEST_ID: usize = 128;

/// Where a key stands against its rate limit after taking a request's token.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimitState {
    /// The bucket's size: requests that may come at once.
    pub limit: u32,
    pub remaining: u32,
    /// Seconds until the bucket is full again.
    pub reset_seconds: u64,
}

struct RequestContext {
    id: String,
    rate_limit: Cell<Option<RateLimitState>>,
}

tokio::task_local! {
    static CURRENT: RequestContext;
}

/// The id of the request being answered on this task, if any.
pub fn current_request_id() -> Option<String> {
    CURRENT.try_with(|context| context.id.clone()).ok()
}

/// Notes the caller's rate-limit state for the response's headers.
pub fn record_rate_limit(state: RateLimitState) {
    let _ = CURRENT.try_with(|context| context.rate_limit.set(Some(state)));
}

/// The caller's id when it is 1 to 128 visible ASCII characters, else a fresh UUID.
fn request_id_of(request: &Request) -> String {
    request
        .headers()
        .get(&REQUEST_ID)
        .and_then(|value| value.to_str().ok())
        .filter(|id| {
            !id.is_empty() && id.len() <= MAX_REQUEST_ID && id.bytes().all(|b| b.is_ascii_graphic())
        })
        .map_or_else(|| uuid::Uuid::now_v7().to_string(), str::to_string)
}

/// Gives the request its id, runs it in a span that carries it and logs one line when the
/// response head is ready.
pub async fn trace_request(mut request: Request, next: Next) -> Response {
    let id = request_id_of(&request);
    if let Ok(value) = HeaderValue::from_str(&id) {
        request.headers_mut().insert(REQUEST_ID, value);
    }
    let method = request.method().clone();
    let path = request.uri().path().to_string();
    let span = tracing::info_span!("request", request_id = %id, %method, %path);
    let started = Instant::now();
    let context = RequestContext {
        id: id.clone(),
        rate_limit: Cell::new(None),
    };
    let (mut response, rate_limit) = CURRENT
        .scope(context, async {
            let response = next.run(request).await;
            (response, CURRENT.with(|context| context.rate_limit.get()))
        })
        .instrument(span.clone())
        .await;
    let status = response.status().as_u16();
    span.in_scope(|| {
        tracing::info!(
            status,
            duration_ms = started.elapsed().as_secs_f64() * 1000.0,
            "request"
        );
    });
    let headers = response.headers_mut();
    if let Ok(value) = HeaderValue::from_str(&id) {
        headers.insert(REQUEST_ID, value);
    }
    if let Some(rate) = rate_limit {
        headers.insert("ratelimit-limit", HeaderValue::from(rate.limit));
        headers.insert("ratelimit-remaining", HeaderValue::from(rate.remaining));
        headers.insert("ratelimit-reset", HeaderValue::from(rate.reset_seconds));
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_header(value: &str) -> Request {
        Request::builder()
            .header(REQUEST_ID, value)
            .body(axum::body::Body::empty())
            .unwrap()
    }

    #[test]
    fn a_usable_caller_id_is_kept_and_others_are_replaced() {
        assert_eq!(request_id_of(&with_header("req-42")), "req-42");
        for bad in ["", "has space", &"x".repeat(MAX_REQUEST_ID + 1)] {
            let id = request_id_of(&with_header(bad));
            assert!(uuid::Uuid::parse_str(&id).is_ok(), "{bad:?} gave {id}");
        }
        let missing = Request::new(axum::body::Body::empty());
        assert!(uuid::Uuid::parse_str(&request_id_of(&missing)).is_ok());
    }
}
