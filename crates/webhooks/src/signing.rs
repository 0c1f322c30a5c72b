use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use hmac::{Hmac, Mac};
use sha2::Sha256;

use crate::WebhookError;

type HmacSha256 = Hmac<Sha256>;

const SECRET_PREFIX: &str = "whsec_";
const SECRET_BYTES: usize = 32;

/// A fresh signing secret: `whsec_` followed by the base64 of 32 random bytes.
pub fn generate_secret() -> String {
    let key: [u8; SECRET_BYTES] = rand::random();
    format!("{SECRET_PREFIX}{}", STANDARD.encode(key))
}

/// The `webhook-signature` header value for one message: `v1,<base64 HMAC-SHA256>` of
/// `{msg_id}.{timestamp}.{body}`, keyed with the base64-decoded part of the secret.
pub fn sign(
    secret: &str,
    msg_id: &str,
    timestamp: i64,
    body: &[u8],
) -> Result<String, WebhookError> {
    let tag = mac(&decode_secret(secret)?, msg_id, timestamp, body).finalize();
    Ok(format!("v1,{}", STANDARD.encode(tag.into_bytes())))
}

/// Checks a `webhook-signature` header (one or more space-separated `v1,<base64>` entries;
/// entries of other versions are ignored) and that `timestamp` is within `tolerance_s`
/// seconds of `now`, either way.
pub fn verify(
    secret: &str,
    msg_id: &str,
    timestamp: i64,
    body: &[u8],
    signature_header: &str,
    now: i64,
    tolerance_s: i64,
) -> Result<(), WebhookError> {
    let expected = mac(&decode_secret(secret)?, msg_id, timestamp, body);
    let tolerance = u64::try_from(tolerance_s).unwrap_or(0);
    if now.abs_diff(timestamp) > tolerance {
        return Err(WebhookError::TimestampOutOfTolerance {
            timestamp,
            now,
            tolerance_s,
        });
    }
    let matches = signature_header
        .split_whitespace()
        .filter_map(|entry| entry.split_once(','))
        .filter(|(version, _)| *version == "v1")
        .filter_map(|(_, sig)| STANDARD.decode(sig).ok())
        .any(|sig| expected.clone().verify_slice(&sig).is_ok());
    if matches {
        Ok(())
    } else {
        Err(WebhookError::InvalidSignature)
    }
}

fn decode_secret(secret: &str) -> Result<Vec<u8>, WebhookError> {
    let encoded = secret.strip_prefix(SECRET_PREFIX).unwrap_or(secret);
    match STANDARD.decode(encoded) {
        Ok(key) if !key.is_empty() => Ok(key),
        _ => Err(WebhookError::InvalidSecret),
    }
}

fn mac(key: &[u8], msg_id: &str, timestamp: i64, body: &[u8]) -> HmacSha256 {
    let mut mac = HmacSha256::new_from_slice(key).expect("hmac accepts keys of any length");
    mac.update(msg_id.as_bytes());
    mac.update(b".");
    mac.update(timestamp.to_string().as_bytes());
    mac.update(b".");
    mac.update(body);
    mac
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECRET: &str = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw";
    const MSG_ID: &str = "msg_p5jXN8AQM9LWM0D4loKWxJek";
    const TIMESTAMP: i64 = 1614265330;
    const BODY: &[u8] = br#"{"test": 2432232314}"#;
    const EXPECTED: &str = "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE=";

    #[test]
    fn sign_matches_reference_vector() {
        assert_eq!(sign(SECRET, MSG_ID, TIMESTAMP, BODY).unwrap(), EXPECTED);
    }

    #[test]
    fn sign_accepts_secret_without_prefix() {
        let bare = SECRET.strip_prefix(SECRET_PREFIX).unwrap();
        assert_eq!(sign(bare, MSG_ID, TIMESTAMP, BODY).unwrap(), EXPECTED);
    }

    #[test]
    fn sign_rejects_bad_secrets() {
        for secret in ["whsec_", "whsec_not base64!", ""] {
            assert!(matches!(
                sign(secret, MSG_ID, TIMESTAMP, BODY),
                Err(WebhookError::InvalidSecret)
            ));
        }
    }

    #[test]
    fn generated_secrets_are_usable_and_distinct() {
        let a = generate_secret();
        let b = generate_secret();
        assert_ne!(a, b);
        let key = decode_secret(&a).unwrap();
        assert_eq!(key.len(), SECRET_BYTES);
        assert!(a.starts_with(SECRET_PREFIX));
        let sig = sign(&a, "msg_1", 10, b"{}").unwrap();
        verify(&a, "msg_1", 10, b"{}", &sig, 10, 300).unwrap();
    }

    #[test]
    fn verify_accepts_good_signature() {
        verify(
            SECRET,
            MSG_ID,
            TIMESTAMP,
            BODY,
            EXPECTED,
            TIMESTAMP + 60,
            300,
        )
        .unwrap();
        verify(
            SECRET,
            MSG_ID,
            TIMESTAMP,
            BODY,
            EXPECTED,
            TIMESTAMP - 60,
            300,
        )
        .unwrap();
    }

    #[test]
    fn verify_rejects_tampering() {
        let now = TIMESTAMP;
        let check = |secret: &str, msg_id: &str, body: &[u8], header: &str| {
            verify(secret, msg_id, TIMESTAMP, body, header, now, 300)
        };
        let other_secret = generate_secret();
        assert!(matches!(
            check(SECRET, MSG_ID, br#"{"test": 2432232315}"#, EXPECTED),
            Err(WebhookError::InvalidSignature)
        ));
        assert!(matches!(
            check(&other_secret, MSG_ID, BODY, EXPECTED),
            Err(WebhookError::InvalidSignature)
        ));
        assert!(matches!(
            check(SECRET, "msg_other", BODY, EXPECTED),
            Err(WebhookError::InvalidSignature)
        ));
        for header in [
            "",
            "v1,",
            "v1,!!!",
            "v2,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE=",
        ] {
            assert!(matches!(
                check(SECRET, MSG_ID, BODY, header),
                Err(WebhookError::InvalidSignature)
            ));
        }
    }

    #[test]
    fn verify_rejects_timestamps_outside_tolerance() {
        for now in [TIMESTAMP + 301, TIMESTAMP - 301, i64::MAX, i64::MIN] {
            assert!(matches!(
                verify(SECRET, MSG_ID, TIMESTAMP, BODY, EXPECTED, now, 300),
                Err(WebhookError::TimestampOutOfTolerance { .. })
            ));
        }
    }

    #[test]
    fn verify_accepts_one_valid_among_several() {
        let rotated = sign(&generate_secret(), MSG_ID, TIMESTAMP, BODY).unwrap();
        let header = format!("v1a,abc {rotated} {EXPECTED}");
        verify(SECRET, MSG_ID, TIMESTAMP, BODY, &header, TIMESTAMP, 300).unwrap();
        assert!(verify(SECRET, MSG_ID, TIMESTAMP, BODY, &rotated, TIMESTAMP, 300).is_err());
    }
}
