//! Cross-origin access for web pages on the origins the operator lists.

use std::time::Duration;

use axum::http::{HeaderName, HeaderValue, Method, header};
use tower_http::cors::{AllowOrigin, CorsLayer};

use crate::request::REQUEST_ID;

/// How long a browser may reuse a preflight's answer.
const PREFLIGHT_MAX_AGE: Duration = Duration::from_secs(3600);

/// Why an origin cannot be listed.
#[derive(Debug, thiserror::Error)]
#[error("invalid CORS origin {origin:?}: give scheme://host[:port] without a path, or *")]
pub struct InvalidOrigin {
    pub origin: String,
}

/// Origins that may call the API from a browser: none (CORS off), some, or any (`*`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum CorsOrigins {
    #[default]
    Off,
    List(Vec<HeaderValue>),
    Any,
}

impl CorsOrigins {
    /// From a comma-separated list such as `https://tools.example.com,http://localhost:3000`.
    pub fn parse(list: &str) -> Result<Self, InvalidOrigin> {
        let mut origins = Vec::new();
        for origin in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            if origin == "*" {
                return Ok(Self::Any);
            }
            let invalid = || InvalidOrigin {
                origin: origin.to_string(),
            };
            let (scheme, rest) = origin.split_once("://").ok_or_else(invalid)?;
            let host_ok = !rest.is_empty()
                && !rest.contains(['/', '?', '#', '@'])
                && rest.bytes().all(|b| b.is_ascii_graphic());
            if !matches!(scheme, "http" | "https") || !host_ok {
                return Err(invalid());
            }
            origins.push(HeaderValue::from_str(origin).map_err(|_| invalid())?);
        }
        Ok(if origins.is_empty() {
            Self::Off
        } else {
            Self::List(origins)
        })
    }

    /// The layer answering preflights and marking responses; none when CORS is off.
    pub fn layer(&self) -> Option<CorsLayer> {
        let allow = match self {
            Self::Off => return None,
            Self::List(origins) => AllowOrigin::list(origins.clone()),
            Self::Any => AllowOrigin::any(),
        };
        Some(
            CorsLayer::new()
                .allow_origin(allow)
                .allow_methods([Method::GET, Method::HEAD, Method::POST, Method::DELETE])
                .allow_headers([
                    header::AUTHORIZATION,
                    header::CONTENT_TYPE,
                    HeaderName::from_static("idempotency-key"),
                    HeaderName::from_static("last-event-id"),
                    header::RANGE,
                    header::IF_NONE_MATCH,
                    REQUEST_ID,
                ])
                .expose_headers([
                    header::LOCATION,
                    HeaderName::from_static("idempotent-replayed"),
                    header::RETRY_AFTER,
                    REQUEST_ID,
                    header::CONTENT_RANGE,
                    header::CONTENT_DISPOSITION,
                    header::ETAG,
                    HeaderName::from_static("ratelimit-limit"),
                    HeaderName::from_static("ratelimit-remaining"),
                    HeaderName::from_static("ratelimit-reset"),
                ])
                .max_age(PREFLIGHT_MAX_AGE),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origins_parse_from_a_list_and_bad_ones_are_named() {
        assert_eq!(CorsOrigins::parse("").unwrap(), CorsOrigins::Off);
        assert_eq!(CorsOrigins::parse(" , ").unwrap(), CorsOrigins::Off);
        assert_eq!(CorsOrigins::parse("*").unwrap(), CorsOrigins::Any);
        assert_eq!(
            CorsOrigins::parse("https://a.example, http://localhost:3000").unwrap(),
            CorsOrigins::List(vec![
                HeaderValue::from_static("https://a.example"),
                HeaderValue::from_static("http://localhost:3000"),
            ])
        );
        for bad in [
            "a.example",
            "ftp://a.example",
            "https://a.example/path",
            "https://",
        ] {
            let err = CorsOrigins::parse(bad).unwrap_err();
            assert_eq!(err.origin, bad);
        }
    }
}
