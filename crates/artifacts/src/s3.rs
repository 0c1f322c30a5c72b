//! The S3 backend: explicit settings or the `AWS_*` environment, and the store built from them.

use std::fmt;
use std::sync::Arc;

use std::time::Duration;

use object_store::ObjectStore;
use object_store::aws::{AmazonS3, AmazonS3Builder, AmazonS3ConfigKey};
use object_store::prefix::PrefixStore;
use object_store::signer::{Method, SignedUrlOptions, Signer};

use crate::key::{parse_path, validate_key};
use crate::store_url::redact_url;
use crate::{ArtifactError, ArtifactStore, Backend};

/// Explicit connection settings for an S3-compatible store (see [`ArtifactStore::s3`]).
#[derive(Clone, Default)]
pub struct S3Settings {
    /// Endpoint URL such as `http://127.0.0.1:9000`; `None` means AWS. When set, requests are
    /// path-style (`<endpoint>/<bucket>/<key>`), which MinIO and moto expect.
    pub endpoint: Option<String>,
    /// Region; `us-east-1` when `None`.
    pub region: Option<String>,
    /// Access key id.
    pub access_key: Option<String>,
    /// Secret access key.
    pub secret_key: Option<String>,
    /// Session token for temporary credentials.
    pub session_token: Option<String>,
    /// Allow plain `http://` endpoints.
    pub allow_http: bool,
}

impl fmt::Debug for S3Settings {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("S3Settings")
            .field("endpoint", &self.endpoint.as_deref().map(redact_url))
            .field("region", &self.region)
            .field("access_key", &self.access_key)
            .field(
                "secret_key",
                &self.secret_key.as_ref().map(|_| "<redacted>"),
            )
            .field(
                "session_token",
                &self.session_token.as_ref().map(|_| "<redacted>"),
            )
            .field("allow_http", &self.allow_http)
            .finish()
    }
}

impl ArtifactStore {
    /// An S3-compatible store with explicit settings (the environment is not read).
    ///
    /// `prefix` (possibly empty) is prepended to every key.
    pub fn s3(bucket: &str, prefix: &str, settings: S3Settings) -> Result<Self, ArtifactError> {
        let mut builder = AmazonS3Builder::new()
            .with_region(settings.region.as_deref().unwrap_or("us-east-1"))
            .with_allow_http(settings.allow_http);
        if let Some(endpoint) = &settings.endpoint {
            builder = builder.with_endpoint(endpoint);
        }
        if let Some(key) = &settings.access_key {
            builder = builder.with_access_key_id(key);
        }
        if let Some(secret) = &settings.secret_key {
            builder = builder.with_secret_access_key(secret);
        }
        if let Some(token) = &settings.session_token {
            builder = builder.with_token(token);
        }
        let prefix = prefix.trim_matches('/');
        if !prefix.is_empty() {
            validate_key(prefix)?;
        }
        Self::build_s3(builder, bucket, prefix, settings.endpoint.as_deref())
    }

    /// An S3-compatible store configured from the `AWS_*` environment variables; `prefix` must
    /// be validated already.
    pub(crate) fn s3_from_env(bucket: &str, prefix: &str) -> Result<Self, ArtifactError> {
        let builder = AmazonS3Builder::from_env();
        let endpoint = builder
            .get_config_value(&AmazonS3ConfigKey::S3Endpoint)
            .or_else(|| builder.get_config_value(&AmazonS3ConfigKey::Endpoint));
        Self::build_s3(builder, bucket, prefix, endpoint.as_deref())
    }

    fn build_s3(
        mut builder: AmazonS3Builder,
        bucket: &str,
        prefix: &str,
        endpoint: Option<&str>,
    ) -> Result<Self, ArtifactError> {
        if bucket.is_empty() {
            return Err(ArtifactError::InvalidUrl("missing bucket name".into()));
        }
        builder = builder.with_bucket_name(bucket);
        if endpoint.is_some() {
            // MinIO, moto and friends serve buckets under the endpoint's path.
            builder = builder.with_virtual_hosted_style_request(false);
        }
        let s3 = Arc::new(builder.build().map_err(ArtifactError::Store)?);
        let store: Arc<dyn ObjectStore> = if prefix.is_empty() {
            s3.clone()
        } else {
            Arc::new(PrefixStore::new(s3.clone(), parse_path(prefix)?))
        };
        let mut description = format!("s3://{bucket}");
        if !prefix.is_empty() {
            description.push('/');
            description.push_str(prefix);
        }
        if let Some(endpoint) = endpoint {
            description.push_str(&format!(" (endpoint {})", redact_url(endpoint)));
        }
        let signer = S3Signer {
            s3,
            prefix: prefix.to_string(),
        };
        Ok(Self::new(store, Backend::S3(signer), description))
    }

    /// A presigned `GET` URL of `key` that works for `expires_in` without credentials, when
    /// the store is S3; `None` for other stores. The answer carries `content_type` and
    /// `content_disposition` (S3's `response-content-*` parameters, signed with the rest).
    pub async fn presigned_get(
        &self,
        key: &str,
        expires_in: Duration,
        content_type: &str,
        content_disposition: &str,
    ) -> Result<Option<url::Url>, ArtifactError> {
        let Backend::S3(signer) = &self.inner.backend else {
            return Ok(None);
        };
        validate_key(key)?;
        let path = if signer.prefix.is_empty() {
            parse_path(key)?
        } else {
            parse_path(&format!("{}/{key}", signer.prefix))?
        };
        let options = SignedUrlOptions::default().with_query([
            ("response-content-type", content_type),
            ("response-content-disposition", content_disposition),
        ]);
        let url = signer
            .s3
            .signed_url_opts(Method::GET, &path, expires_in, &options)
            .await
            .map_err(ArtifactError::Store)?;
        Ok(Some(url))
    }

    /// Whether the store can hand out presigned URLs.
    pub fn can_presign(&self) -> bool {
        matches!(self.inner.backend, Backend::S3(_))
    }
}

/// What presigning needs: the bucket's own client and the store's key prefix.
pub(crate) struct S3Signer {
    s3: Arc<AmazonS3>,
    prefix: String,
}
