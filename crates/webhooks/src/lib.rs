//! Outgoing webhooks in the Standard Webhooks format (<https://www.standardwebhooks.com/>).
//!
//! [`sign`] and [`verify`] implement the `v1` HMAC-SHA256 signature scheme, [`UrlPolicy`]
//! decides which targets a webhook may reach (public addresses, plus an operator allow
//! list), [`Deliverer`] makes one signed delivery attempt pinned to the checked addresses,
//! and [`Backoff`] is the retry schedule. Storing deliveries and attempts is the caller's job.

mod backoff;
mod delivery;
mod policy;
mod signing;

pub use backoff::Backoff;
pub use delivery::{AttemptOutcome, Deliverer, DeliveryRequest};
pub use policy::{UrlPolicy, is_public};
pub use signing::{generate_secret, sign, verify};

/// Errors of signing, verification, URL policy and schedule parsing.
#[derive(Debug, thiserror::Error)]
pub enum WebhookError {
    #[error("invalid webhook url: {0}")]
    InvalidUrl(String),
    /// The target is syntactically fine but not allowed by the policy.
    #[error("{0}")]
    Forbidden(String),
    #[error("invalid webhook secret: expected whsec_ followed by base64")]
    InvalidSecret,
    #[error("{0}")]
    Resolve(String),
    #[error("no valid webhook signature")]
    InvalidSignature,
    #[error("webhook timestamp {timestamp} is more than {tolerance_s}s away from now ({now})")]
    TimestampOutOfTolerance {
        timestamp: i64,
        now: i64,
        tolerance_s: i64,
    },
    #[error("invalid webhook allow entry {0:?}: expected a host name, an ip address or a cidr")]
    InvalidAllowEntry(String),
    #[error("invalid webhook backoff: {0}")]
    InvalidBackoff(String),
}
