//! Bearer API keys: lookup by SHA-256 with a short-lived cache, and per-key rate limits.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::FromRequestParts;
use axum::http::header;
use axum::http::request::Parts;
use subtle::ConstantTimeEq;

use autorecon_jobs::{ApiKey, hash_secret};

use crate::AppState;
use crate::error::ApiError;
use crate::request::{RateLimitState, record_rate_limit};

/// The key a request was made with.
#[derive(Debug, Clone)]
pub struct Caller {
    pub key: Arc<ApiKey>,
}

/// Remembers keys looked up recently so that polling does not hit the database for every
/// request. A revoked key stops working once its entry expires.
#[derive(Debug)]
pub struct KeyCache {
    ttl: Duration,
    entries: Mutex<HashMap<String, (Arc<ApiKey>, Instant)>>,
}

impl KeyCache {
    pub fn new(ttl: Duration) -> Self {
        Self {
            ttl,
            entries: Mutex::new(HashMap::new()),
        }
    }

    fn get(&self, hash: &str) -> Option<Arc<ApiKey>> {
        let entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        let (key, at) = entries.get(hash)?;
        (at.elapsed() < self.ttl).then(|| key.clone())
    }

    fn put(&self, hash: String, key: Arc<ApiKey>) {
        let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        if entries.len() > 10_000 {
            let ttl = self.ttl;
            entries.retain(|_, (_, at)| at.elapsed() < ttl);
        }
        entries.insert(hash, (key, Instant::now()));
    }
}

/// Token buckets per key: `rate` tokens a second, bursts up to twice that.
#[derive(Debug, Default)]
pub struct RateLimiter {
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl RateLimiter {
    /// Takes a token and says what is left (none for an unlimited key), or says how many
    /// seconds until one is available.
    pub fn check(&self, key_id: &str, rate: u32) -> Result<Option<RateLimitState>, u64> {
        if rate == 0 {
            return Ok(None);
        }
        let rate = f64::from(rate);
        let burst = rate * 2.0;
        let now = Instant::now();
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let (tokens, last) = buckets.entry(key_id.to_string()).or_insert((burst, now));
        *tokens = (*tokens + now.duration_since(*last).as_secs_f64() * rate).min(burst);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(Some(RateLimitState {
                limit: burst as u32,
                remaining: tokens.floor() as u32,
                reset_seconds: ((burst - *tokens) / rate).ceil() as u64,
            }))
        } else {
            Err(((1.0 - *tokens) / rate).ceil() as u64)
        }
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let key = match &state.anonymous {
            Some(anonymous) => anonymous.clone(),
            None => authenticate(parts, state).await?,
        };
        let rate_limit = state
            .rate_limiter
            .check(&key.id, key.limits.rate_per_second)
            .map_err(|retry| {
                ApiError::rate_limited(
                    format!(
                        "this key is limited to {} requests per second: slow down",
                        key.limits.rate_per_second
                    ),
                    retry,
                )
            })?;
        if let Some(rate_limit) = rate_limit {
            record_rate_limit(rate_limit);
        }
        Ok(Caller { key })
    }
}

async fn authenticate(parts: &Parts, state: &AppState) -> Result<Arc<ApiKey>, ApiError> {
    let header = parts
        .headers
        .get(header::AUTHORIZATION)
        .ok_or_else(|| {
            ApiError::unauthorized(
                "missing api key: send an Authorization: Bearer <key> header (create one with autorecon keys create)",
            )
        })?
        .to_str()
        .map_err(|_| ApiError::unauthorized("the Authorization header is not valid text"))?;
    let secret = header
        .strip_prefix("Bearer ")
        .or_else(|| header.strip_prefix("bearer "))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .ok_or_else(|| ApiError::unauthorized("the Authorization header must be Bearer <key>"))?;
    let hash = hash_secret(secret);
    if let Some(key) = state.key_cache.get(&hash) {
        return Ok(key);
    }
    let key = state
        .store
        .find_key_by_hash(&hash)
        .await?
        .filter(|key| bool::from(key.key_hash.as_bytes().ct_eq(hash.as_bytes())))
        .ok_or_else(|| ApiError::unauthorized("unknown or revoked api key"))?;
    let key = Arc::new(key);
    state.key_cache.put(hash, key.clone());
    Ok(key)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bucket_allows_a_burst_then_refuses_with_a_wait() {
        let limiter = RateLimiter::default();
        let first = limiter.check("k", 2).unwrap().unwrap();
        assert_eq!(
            (first.limit, first.remaining, first.reset_seconds),
            (4, 3, 1)
        );
        for left in [2, 1, 0] {
            assert_eq!(limiter.check("k", 2).unwrap().unwrap().remaining, left);
        }
        assert_eq!(limiter.check("k", 2), Err(1));
        assert!(limiter.check("other", 2).is_ok());
        assert_eq!(limiter.check("unlimited", 0), Ok(None));
    }
}
