//! Artifact links that work without a header, for `<img src>`, model viewers and plain
//! download links: the download path with `expires` (unix seconds) and `signature`, an
//! HMAC-SHA256 over the job, the artifact's name and the expiry with a key every server
//! process shares.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use hmac::{Hmac, Mac};
use sha2::Sha256;

use autorecon_api as api;

/// Name of the links' key among the server's shared secrets.
pub const LINK_SECRET_NAME: &str = "artifact_links";

/// Longest lifetime a link may be given.
pub const MAX_LINK_LIFETIME: Duration = Duration::from_secs(7 * 24 * 3600);

/// Why a signed link is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LinkError {
    #[error("the link's signature does not match: fetch the job again for a fresh link")]
    Invalid,
    #[error("the link has expired: fetch the job again for a fresh link")]
    Expired,
}

/// Signs and checks artifact links.
#[derive(Clone)]
pub struct LinkSigner {
    key: [u8; 32],
    lifetime: Duration,
}

impl std::fmt::Debug for LinkSigner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkSigner")
            .field("key", &"<redacted>")
            .field("lifetime", &self.lifetime)
            .finish()
    }
}

impl LinkSigner {
    pub fn new(key: [u8; 32], lifetime: Duration) -> Self {
        Self {
            key,
            lifetime: lifetime.clamp(Duration::from_secs(1), MAX_LINK_LIFETIME),
        }
    }

    /// The expiry of a link made at `now`: at least the lifetime away, rounded up to a
    /// twelfth of it (at most 5 minutes), so that a page polling a job gets the same URL for a
    /// while and the browser's cache keeps working.
    fn expiry(&self, now: u64) -> u64 {
        let step = (self.lifetime.as_secs() / 12).clamp(1, 300);
        (now + self.lifetime.as_secs()).div_ceil(step) * step
    }

    fn signature(&self, job_id: &str, name: &str, expires: u64) -> Hmac<Sha256> {
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.key).expect("any key length");
        mac.update(format!("{job_id}\n{name}\n{expires}").as_bytes());
        mac
    }

    /// `path` (the artifact's download path) with the query that makes it work alone.
    pub fn sign(&self, path: &str, job_id: &str, name: &str, now: u64) -> String {
        let expires = self.expiry(now);
        let signature = URL_SAFE_NO_PAD.encode(
            self.signature(job_id, name, expires)
                .finalize()
                .into_bytes(),
        );
        format!("{path}?expires={expires}&signature={signature}")
    }

    /// Gives each artifact of `job` a signed link.
    pub fn sign_job(&self, job: &mut api::Job) {
        let now = unix_now();
        for artifact in &mut job.artifacts {
            artifact.url = self.sign(&artifact.url, &job.id, &artifact.name, now);
        }
    }

    /// Checks a link's query; returns its expiry.
    pub fn verify(
        &self,
        job_id: &str,
        name: &str,
        expires: &str,
        signature: &str,
        now: u64,
    ) -> Result<u64, LinkError> {
        let expires: u64 = expires.parse().map_err(|_| LinkError::Invalid)?;
        let signature = URL_SAFE_NO_PAD
            .decode(signature)
            .map_err(|_| LinkError::Invalid)?;
        self.signature(job_id, name, expires)
            .verify_slice(&signature)
            .map_err(|_| LinkError::Invalid)?;
        if now > expires {
            return Err(LinkError::Expired);
        }
        Ok(expires)
    }
}

pub fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

#[cfg(test)]
mod tests {
    use super::*;

    const JOB: &str = "0190a0b0-0000-7000-8000-000000000001";

    fn query(url: &str) -> (String, String) {
        let (_, query) = url.split_once('?').unwrap();
        let mut expires = String::new();
        let mut signature = String::new();
        for pair in query.split('&') {
            match pair.split_once('=').unwrap() {
                ("expires", v) => expires = v.into(),
                ("signature", v) => signature = v.into(),
                other => panic!("unexpected {other:?}"),
            }
        }
        (expires, signature)
    }

    #[test]
    fn a_link_opens_its_own_artifact_until_it_expires_and_nothing_else() {
        let signer = LinkSigner::new([7; 32], Duration::from_secs(3600));
        let now = 1_800_000_000;
        let url = signer.sign("/v1/jobs/x/artifacts/mesh.glb", JOB, "mesh.glb", now);
        assert!(
            url.starts_with("/v1/jobs/x/artifacts/mesh.glb?expires="),
            "{url}"
        );
        let (expires, signature) = query(&url);
        let until: u64 = expires.parse().unwrap();
        assert!(until >= now + 3600 && until <= now + 3600 + 300, "{until}");
        assert_eq!(
            signer.verify(JOB, "mesh.glb", &expires, &signature, now),
            Ok(until)
        );
        assert_eq!(
            signer.verify(JOB, "mesh.glb", &expires, &signature, until + 1),
            Err(LinkError::Expired)
        );
        let other_job = "0190a0b0-0000-7000-8000-000000000002";
        let later = (until + 100).to_string();
        for (job, name, expires, signature) in [
            (other_job, "mesh.glb", expires.as_str(), signature.as_str()),
            (JOB, "box.json", &expires, &signature),
            (JOB, "mesh.glb", &later, &signature),
            (JOB, "mesh.glb", &expires, "AAAA"),
            (JOB, "mesh.glb", "soon", &signature),
            (JOB, "mesh.glb", &expires, "not base64!"),
        ] {
            assert_eq!(
                signer.verify(job, name, expires, signature, now),
                Err(LinkError::Invalid),
                "{job} {name} {expires} {signature}"
            );
        }
        let other_key = LinkSigner::new([8; 32], Duration::from_secs(3600));
        assert_eq!(
            other_key.verify(JOB, "mesh.glb", &expires, &signature, now),
            Err(LinkError::Invalid)
        );
    }

    #[test]
    fn links_made_minutes_apart_are_the_same_url() {
        let signer = LinkSigner::new([1; 32], Duration::from_secs(3600));
        let at = |now| signer.sign("/p", JOB, "preview.png", now);
        let start = 1_800_000_100 - 1_800_000_100 % 300;
        assert_eq!(at(start + 1), at(start + 299));
        assert_ne!(at(start), at(start + 301));
    }
}
