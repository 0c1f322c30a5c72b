//! Store URLs: opening a store by URL, and keeping credentials out of what is shown of one.

use url::Url;

use crate::key::validate_key;
use crate::{ArtifactError, ArtifactStore};

impl ArtifactStore {
    /// Opens the store named by `url`: `file:///abs/dir` (created if missing),
    /// `s3://bucket/optional/prefix` (configured from the `AWS_*` environment variables:
    /// `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION` / `AWS_DEFAULT_REGION`,
    /// `AWS_ENDPOINT_URL` / `AWS_ENDPOINT`, `AWS_ALLOW_HTTP`, ...) or `memory://`.
    pub fn from_url(url: &str) -> Result<Self, ArtifactError> {
        let parsed = Url::parse(url).map_err(|source| ArtifactError::MalformedUrl {
            url: redact_url(url),
            source,
        })?;
        let invalid = |why: &str| ArtifactError::InvalidUrl(format!("{}: {why}", redact_url(url)));
        if parsed.query().is_some() || parsed.fragment().is_some() {
            return Err(invalid("query strings and fragments are not supported"));
        }
        match parsed.scheme() {
            "file" => {
                let root = parsed
                    .to_file_path()
                    .map_err(|()| invalid("expected file:///absolute/path"))?;
                Self::local(&root)
            }
            "s3" => {
                if !parsed.username().is_empty() || parsed.password().is_some() {
                    return Err(invalid(
                        "credentials in the url are not supported, use AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY",
                    ));
                }
                let bucket = parsed
                    .host_str()
                    .filter(|b| !b.is_empty())
                    .ok_or_else(|| invalid("missing bucket name"))?;
                let prefix = url_prefix(url)?;
                Self::s3_from_env(bucket, &prefix)
            }
            "memory" => {
                if parsed.host_str().is_some_and(|h| !h.is_empty())
                    || !matches!(parsed.path(), "" | "/")
                {
                    return Err(invalid("expected memory://"));
                }
                Ok(Self::in_memory())
            }
            other => Err(invalid(&format!(
                "unsupported scheme {other:?}, expected file, s3 or memory"
            ))),
        }
    }
}

/// The prefix in an `s3://bucket/prefix` URL, validated.
///
/// Taken from the raw string: URL parsing would silently resolve `a/../b` to `b`.
fn url_prefix(url: &str) -> Result<String, ArtifactError> {
    let after_scheme = url.split_once("://").map_or("", |(_, rest)| rest);
    let path = after_scheme
        .split_once('/')
        .map_or("", |(_, path)| path)
        .trim_matches('/');
    if path.is_empty() {
        return Ok(String::new());
    }
    let decoded = percent_decode(path)
        .ok_or_else(|| ArtifactError::InvalidUrl(format!("{path}: bad percent-encoding")))?;
    validate_key(&decoded)?;
    Ok(decoded)
}

fn percent_decode(s: &str) -> Option<String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = s.get(i + 1..i + 3)?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// `url` without user name and password, for logs and errors.
pub(crate) fn redact_url(url: &str) -> String {
    match Url::parse(url) {
        Ok(mut parsed) if !parsed.username().is_empty() || parsed.password().is_some() => {
            let _ = parsed.set_username("");
            let _ = parsed.set_password(None);
            parsed.to_string()
        }
        Ok(_) => url.to_owned(),
        Err(_) => match url.rsplit_once('@') {
            Some((_, rest)) => format!("<redacted>@{rest}"),
            None => url.to_owned(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn url_prefix_is_decoded_and_validated() {
        assert_eq!(
            url_prefix("s3://bucket/some%20dir/x/").unwrap(),
            "some dir/x"
        );
        assert_eq!(url_prefix("s3://bucket").unwrap(), "");
        assert_eq!(url_prefix("s3://bucket/").unwrap(), "");
        for bad in ["s3://bucket/a//b", "s3://bucket/a/../b", "s3://bucket/%zz"] {
            assert!(url_prefix(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn malformed_url_keeps_its_parse_error() {
        let err = ArtifactStore::from_url("not a url").unwrap_err();
        assert!(
            matches!(
                err,
                ArtifactError::MalformedUrl {
                    source: url::ParseError::RelativeUrlWithoutBase,
                    ..
                }
            ),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            "invalid artifact store url: not a url: relative URL without a base"
        );
    }

    #[test]
    fn redact_url_hides_credentials() {
        assert_eq!(
            redact_url("http://user:secret@minio:9000"),
            "http://minio:9000/"
        );
        assert_eq!(redact_url("http://minio:9000"), "http://minio:9000");
        assert!(!redact_url("not a url user:secret@host").contains("secret"));
    }
}
