use std::error::Error as _;
use std::fmt;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use reqwest::header::{CONTENT_LENGTH, CONTENT_TYPE};
use url::Host;

use crate::{UrlPolicy, sign};

/// How much of a receiver's response body is read before the connection is dropped.
const MAX_RESPONSE_BYTES: usize = 4096;

/// One message to deliver once.
#[derive(Clone, Copy)]
pub struct DeliveryRequest<'a> {
    pub url: &'a str,
    pub msg_id: &'a str,
    /// Every secret the message is signed with (the current one first; the one before a
    /// rotation while its overlap lasts), one `v1,` entry each.
    pub secrets: &'a [&'a str],
    pub body: &'a [u8],
}

impl fmt::Debug for DeliveryRequest<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DeliveryRequest")
            .field("url", &self.url)
            .field("msg_id", &self.msg_id)
            .field("secrets", &format!("<{} redacted>", self.secrets.len()))
            .field("body_len", &self.body.len())
            .finish()
    }
}

/// What one attempt came to: the receiver's status, or why there was none.
#[derive(Debug, Clone)]
pub struct AttemptOutcome {
    pub status: Option<u16>,
    pub error: Option<String>,
    pub duration: Duration,
    /// The `webhook-timestamp` this attempt was signed with (unix seconds).
    pub timestamp: i64,
    /// How long a receiver answering 429 or 503 asked to be left alone (`Retry-After`).
    pub retry_after: Option<Duration>,
}

impl AttemptOutcome {
    pub fn is_success(&self) -> bool {
        self.status.is_some_and(|s| (200..300).contains(&s))
    }

    /// The receiver answered 410 Gone: no further attempts should be made.
    pub fn is_gone(&self) -> bool {
        self.status == Some(410)
    }
}

/// Makes signed delivery attempts to URLs that pass a [`UrlPolicy`].
#[derive(Debug, Clone)]
pub struct Deliverer {
    policy: UrlPolicy,
    timeout: Duration,
    user_agent: String,
}

impl Deliverer {
    pub fn new(policy: UrlPolicy, timeout: Duration, user_agent: &str) -> Self {
        Self {
            policy,
            timeout,
            user_agent: user_agent.to_owned(),
        }
    }

    pub fn policy(&self) -> &UrlPolicy {
        &self.policy
    }

    /// One attempt: checks and resolves the URL now, connects only to the checked
    /// addresses, and POSTs the body signed with a fresh timestamp. Never fails; problems
    /// are reported in [`AttemptOutcome::error`].
    pub async fn deliver(&self, req: DeliveryRequest<'_>) -> AttemptOutcome {
        let timestamp = unix_now();
        let started = Instant::now();
        let result = self.attempt(&req, timestamp, started + self.timeout).await;
        let duration = started.elapsed();
        let (status, retry_after, error) = match result {
            Ok((status, retry_after)) => (Some(status), retry_after, None),
            Err(error) => (None, None, Some(error)),
        };
        tracing::debug!(
            msg_id = req.msg_id,
            ?status,
            error = error.as_deref(),
            ?duration,
            "webhook attempt"
        );
        AttemptOutcome {
            status,
            error,
            duration,
            timestamp,
            retry_after,
        }
    }

    async fn attempt(
        &self,
        req: &DeliveryRequest<'_>,
        timestamp: i64,
        deadline: Instant,
    ) -> Result<(u16, Option<Duration>), String> {
        let url = self
            .policy
            .check_syntax(req.url)
            .map_err(|e| e.to_string())?;
        let addrs = tokio::time::timeout_at(deadline.into(), self.policy.resolve(&url))
            .await
            .map_err(|_| self.timed_out())?
            .map_err(|e| e.to_string())?;
        let signature = req
            .secrets
            .iter()
            .map(|secret| sign(secret, req.msg_id, timestamp, req.body))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| e.to_string())?
            .join(" ");
        let remaining = deadline
            .checked_duration_since(Instant::now())
            .filter(|d| !d.is_zero())
            .ok_or_else(|| self.timed_out())?;

        let mut builder = reqwest::Client::builder()
            .redirect(reqwest::redirect::Policy::none())
            .retry(reqwest::retry::never())
            .no_proxy()
            .pool_max_idle_per_host(0)
            .timeout(remaining)
            .user_agent(self.user_agent.as_str());
        if let Some(Host::Domain(domain)) = url.host() {
            builder = builder.resolve_to_addrs(domain, &addrs);
        }
        let client = builder.build().map_err(|e| describe(&e))?;

        let mut response = client
            .post(url)
            .header(CONTENT_TYPE, "application/json")
            .header(CONTENT_LENGTH, req.body.len())
            .header("webhook-id", req.msg_id)
            .header("webhook-timestamp", timestamp)
            .header("webhook-signature", signature)
            .body(req.body.to_vec())
            .send()
            .await
            .map_err(|e| describe(&e))?;
        let status = response.status().as_u16();
        let retry_after = if matches!(status, 429 | 503) {
            response
                .headers()
                .get(reqwest::header::RETRY_AFTER)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| parse_retry_after(v, SystemTime::now()))
        } else {
            None
        };
        let mut read = 0;
        while read < MAX_RESPONSE_BYTES {
            match response.chunk().await {
                Ok(Some(chunk)) => read += chunk.len(),
                Ok(None) | Err(_) => break,
            }
        }
        Ok((status, retry_after))
    }

    fn timed_out(&self) -> String {
        format!("timed out after {:?}", self.timeout)
    }
}

/// A lowercase description of a request failure, without the URL (which may carry a token).
fn describe(err: &reqwest::Error) -> String {
    if err.is_timeout() {
        return "request timed out".into();
    }
    let kind = if err.is_connect() {
        "connection failed"
    } else if err.is_builder() {
        "invalid request"
    } else {
        "request failed"
    };
    let mut cause = err.source();
    while let Some(next) = cause.and_then(|c| c.source()) {
        cause = Some(next);
    }
    match cause {
        Some(cause) => format!("{kind}: {}", cause.to_string().to_lowercase()),
        None => kind.into(),
    }
}

/// A `Retry-After` value: seconds, or an HTTP date (RFC 9110 §10.2.3).
fn parse_retry_after(value: &str, now: SystemTime) -> Option<Duration> {
    let value = value.trim();
    if let Ok(seconds) = value.parse::<u64>() {
        return Some(Duration::from_secs(seconds));
    }
    let at = httpdate::parse_http_date(value).ok()?;
    Some(at.duration_since(now).unwrap_or(Duration::ZERO))
}

fn unix_now() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .ok()
        .and_then(|d| i64::try_from(d.as_secs()).ok())
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_after_is_read_as_seconds_or_as_a_date() {
        let now = UNIX_EPOCH + Duration::from_secs(1_700_000_000);
        assert_eq!(
            parse_retry_after("120", now),
            Some(Duration::from_secs(120))
        );
        let later = httpdate::fmt_http_date(now + Duration::from_secs(90));
        assert_eq!(
            parse_retry_after(&later, now),
            Some(Duration::from_secs(90))
        );
        let earlier = httpdate::fmt_http_date(now - Duration::from_secs(90));
        assert_eq!(parse_retry_after(&earlier, now), Some(Duration::ZERO));
        assert_eq!(parse_retry_after("soon", now), None);
        assert_eq!(parse_retry_after("-5", now), None);
    }
}
