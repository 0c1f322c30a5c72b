//! The artifact store: where job inputs, stage outputs and results live.
//!
//! [`ArtifactStore`] is a thin layer over [`object_store`] with three backends, chosen by URL:
//!
//! - `file:///abs/dir`: a local directory ([`LocalFileSystem`]). Every put is atomic (data is
//!   written to a staging file `<path>#<n>` next to the object and renamed into place), empty
//!   directories are removed as objects are deleted, and [`ArtifactStore::adopt_file`] moves a
//!   finished upload into place with a rename instead of copying it.
//! - `s3://bucket/optional/prefix`: S3 or an S3-compatible server (MinIO, moto, ...), configured
//!   from the usual `AWS_*` environment variables, or explicitly through [`ArtifactStore::s3`].
//! - `memory://`: an in-process store for tests.
//!
//! Keys are relative, `/`-separated paths such as `jobs/<id>/input/video.mp4`; see
//! [`validate_key`] for the rules. Prefixes (in [`ArtifactStore::list`] and friends) match whole
//! path segments: `jobs/ab` matches `jobs/ab/x` but not `jobs/abc/x`.
//!
//! Large objects are streamed in both directions with bounded memory: uploads above
//! [`MULTIPART_THRESHOLD`] go through a multipart upload of [`PART_SIZE`] parts, downloads are
//! written chunk by chunk to a temporary file that is renamed into place when complete.

use std::fmt;
use std::io::{self, Read, Seek, SeekFrom};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use bytes::{Bytes, BytesMut};
use futures::stream::{self, BoxStream, StreamExt, TryStreamExt};
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path as ObjectPath;
use object_store::prefix::PrefixStore;
use object_store::{
    GetOptions, GetRange, GetResultPayload, ObjectMeta, ObjectStore, ObjectStoreExt, PutPayload,
    WriteMultipart,
};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWriteExt};
use url::Url;

/// Objects larger than this are uploaded with a multipart upload; smaller ones with one put.
pub const MULTIPART_THRESHOLD: u64 = 16 * 1024 * 1024;

/// Size of each part of a multipart upload (S3 needs at least 5 MiB for all but the last).
pub const PART_SIZE: usize = 8 * 1024 * 1024;

/// Parts of one multipart upload in flight at once. Together with [`PART_SIZE`] this bounds the
/// memory of one upload to about `(PART_CONCURRENCY + 1) * PART_SIZE`.
const PART_CONCURRENCY: usize = 4;

/// Files transferred at once by [`ArtifactStore::put_dir`] and
/// [`ArtifactStore::download_prefix`].
const FILE_CONCURRENCY: usize = 4;

/// Chunk size of streams read from the local filesystem backend.
const LOCAL_READ_CHUNK: usize = 256 * 1024;

/// Longest accepted key, in bytes (S3's limit).
pub const MAX_KEY_LEN: usize = 1024;

/// Errors of the artifact store.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    /// No object exists at the key.
    #[error("artifact not found: {0}")]
    NotFound(String),
    /// The store URL could not be understood.
    #[error("invalid artifact store url: {0}")]
    InvalidUrl(String),
    /// The key (or prefix) breaks the rules of [`validate_key`].
    #[error("invalid artifact key: {0}")]
    InvalidKey(String),
    /// The backend failed.
    #[error("object store error: {0}")]
    Store(#[source] object_store::Error),
    /// A local file could not be read or written.
    #[error("i/o error: {0}")]
    Io(#[from] io::Error),
}

impl ArtifactError {
    /// Whether this is [`ArtifactError::NotFound`].
    pub fn is_not_found(&self) -> bool {
        matches!(self, Self::NotFound(_))
    }
}

/// Metadata of a stored object.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectInfo {
    /// Key relative to the store's root (without the URL's prefix).
    pub key: String,
    /// Size in bytes of the whole object.
    pub size: u64,
    /// Last modification time, in milliseconds since the Unix epoch.
    pub last_modified: i64,
}

impl ObjectInfo {
    fn from_meta(key: String, meta: &ObjectMeta) -> Self {
        Self {
            key,
            size: meta.size,
            last_modified: meta.last_modified.timestamp_millis(),
        }
    }
}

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

/// A handle on the artifact store: cheap to clone, safe to share between tasks.
#[derive(Clone)]
pub struct ArtifactStore {
    inner: Arc<Inner>,
}

struct Inner {
    /// The store, with the URL's prefix already applied.
    store: Arc<dyn ObjectStore>,
    backend: Backend,
    description: String,
}

enum Backend {
    /// The local filesystem, kept so that object paths can be mapped to files.
    Local(LocalFileSystem),
    S3,
    Memory,
}

impl fmt::Debug for ArtifactStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("ArtifactStore")
            .field(&self.inner.description)
            .finish()
    }
}

/// How [`ArtifactStore::put_file`] sent a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum UploadKind {
    Single,
    Multipart,
}

impl ArtifactStore {
    /// Opens the store named by `url`: `file:///abs/dir` (created if missing),
    /// `s3://bucket/optional/prefix` (configured from the `AWS_*` environment variables:
    /// `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION` / `AWS_DEFAULT_REGION`,
    /// `AWS_ENDPOINT_URL` / `AWS_ENDPOINT`, `AWS_ALLOW_HTTP`, ...) or `memory://`.
    pub fn from_url(url: &str) -> Result<Self, ArtifactError> {
        let parsed = Url::parse(url)
            .map_err(|e| ArtifactError::InvalidUrl(format!("{}: {e}", redact_url(url))))?;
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
                let builder = AmazonS3Builder::from_env();
                let endpoint = builder
                    .get_config_value(&AmazonS3ConfigKey::S3Endpoint)
                    .or_else(|| builder.get_config_value(&AmazonS3ConfigKey::Endpoint));
                Self::build_s3(builder, bucket, &prefix, endpoint.as_deref())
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

    /// A store in a local directory, created if it does not exist.
    pub fn local(root: &Path) -> Result<Self, ArtifactError> {
        if !root.is_absolute() {
            return Err(ArtifactError::InvalidUrl(format!(
                "file://{}: the directory must be an absolute path",
                root.display()
            )));
        }
        std::fs::create_dir_all(root)?;
        let root = std::fs::canonicalize(root)?;
        let fs = LocalFileSystem::new_with_prefix(&root)
            .map_err(ArtifactError::Store)?
            .with_automatic_cleanup(true);
        Ok(Self::new(
            Arc::new(fs.clone()),
            Backend::Local(fs),
            format!("file://{}", root.display()),
        ))
    }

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
        let s3 = builder.build().map_err(ArtifactError::Store)?;
        let store: Arc<dyn ObjectStore> = if prefix.is_empty() {
            Arc::new(s3)
        } else {
            Arc::new(PrefixStore::new(s3, parse_path(prefix)?))
        };
        let mut description = format!("s3://{bucket}");
        if !prefix.is_empty() {
            description.push('/');
            description.push_str(prefix);
        }
        if let Some(endpoint) = endpoint {
            description.push_str(&format!(" (endpoint {})", redact_url(endpoint)));
        }
        Ok(Self::new(store, Backend::S3, description))
    }

    /// An empty store in memory, for tests.
    pub fn in_memory() -> Self {
        Self::new(
            Arc::new(InMemory::new()),
            Backend::Memory,
            "memory://".into(),
        )
    }

    fn new(store: Arc<dyn ObjectStore>, backend: Backend, description: String) -> Self {
        Self {
            inner: Arc::new(Inner {
                store,
                backend,
                description,
            }),
        }
    }

    /// Where the store lives, for logs: a URL without credentials.
    pub fn describe(&self) -> String {
        self.inner.description.clone()
    }

    /// Stores `data` at `key`, replacing any object there, atomically.
    pub async fn put_bytes(&self, key: &str, data: Bytes) -> Result<(), ArtifactError> {
        let location = location(key)?;
        let size = data.len();
        self.inner
            .store
            .put(&location, PutPayload::from(data))
            .await
            .map_err(|e| store_error(key, e))?;
        tracing::debug!(key, size, "artifact stored");
        Ok(())
    }

    /// Uploads the file at `path` to `key` and returns its size.
    ///
    /// The file is streamed: one put up to [`MULTIPART_THRESHOLD`], a multipart upload above,
    /// which is aborted on failure so that no partial object remains.
    pub async fn put_file(&self, key: &str, path: &Path) -> Result<u64, ArtifactError> {
        self.put_file_inner(key, path).await.map(|(size, _)| size)
    }

    async fn put_file_inner(
        &self,
        key: &str,
        path: &Path,
    ) -> Result<(u64, UploadKind), ArtifactError> {
        let location = location(key)?;
        let mut file = tokio::fs::File::open(path)
            .await
            .map_err(|e| with_path(e, path))?;
        let head = read_up_to(&mut file, MULTIPART_THRESHOLD as usize + 1).await?;
        if head.len() as u64 <= MULTIPART_THRESHOLD {
            let size = head.len() as u64;
            self.inner
                .store
                .put(&location, PutPayload::from(head))
                .await
                .map_err(|e| store_error(key, e))?;
            tracing::debug!(key, size, "artifact stored");
            return Ok((size, UploadKind::Single));
        }

        let upload = self
            .inner
            .store
            .put_multipart(&location)
            .await
            .map_err(|e| store_error(key, e))?;
        let mut writer = WriteMultipart::new_with_chunk_size(upload, PART_SIZE);
        let streamed: Result<u64, ArtifactError> = async {
            let mut size = head.len() as u64;
            writer.put(head);
            loop {
                writer
                    .wait_for_capacity(PART_CONCURRENCY)
                    .await
                    .map_err(|e| store_error(key, e))?;
                let chunk = read_up_to(&mut file, PART_SIZE).await?;
                if chunk.is_empty() {
                    return Ok(size);
                }
                size += chunk.len() as u64;
                writer.put(chunk);
            }
        }
        .await;
        match streamed {
            Ok(size) => {
                // `finish` aborts the upload itself when completing fails.
                writer.finish().await.map_err(|e| store_error(key, e))?;
                tracing::debug!(key, size, "artifact stored with a multipart upload");
                Ok((size, UploadKind::Multipart))
            }
            Err(e) => {
                if let Err(abort) = writer.abort().await {
                    tracing::warn!(key, error = %abort, "could not abort multipart upload");
                }
                Err(e)
            }
        }
    }

    /// Moves the local file at `path` into the store at `key` and returns its size.
    ///
    /// On the local filesystem backend this is a rename into the object's final path (a copy
    /// when the file is on another filesystem), so a large upload is not written twice. On
    /// other backends the file is uploaded with [`put_file`](Self::put_file) and then removed.
    pub async fn adopt_file(&self, key: &str, path: &Path) -> Result<u64, ArtifactError> {
        let location = location(key)?;
        let meta = tokio::fs::symlink_metadata(path)
            .await
            .map_err(|e| with_path(e, path))?;
        if meta.is_dir() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{} is a directory, not a file", path.display()),
            )
            .into());
        }
        if let (Backend::Local(fs), true) = (&self.inner.backend, meta.is_file()) {
            let dest = fs
                .path_to_filesystem(&location)
                .map_err(|e| store_error(key, e))?;
            if let Some(parent) = dest.parent() {
                tokio::fs::create_dir_all(parent)
                    .await
                    .map_err(|e| with_path(e, parent))?;
            }
            match tokio::fs::rename(path, &dest).await {
                Ok(()) => {
                    tracing::debug!(key, size = meta.len(), "artifact adopted by rename");
                    return Ok(meta.len());
                }
                Err(e) if e.kind() == io::ErrorKind::CrossesDevices => {
                    tracing::debug!(key, "artifact on another filesystem, copying it");
                }
                Err(e) => return Err(with_path(e, path).into()),
            }
        }
        let size = self.put_file(key, path).await?;
        tokio::fs::remove_file(path)
            .await
            .map_err(|e| with_path(e, path))?;
        Ok(size)
    }

    /// Uploads every file under `dir`, recursively, to `prefix/<relative path>` and returns what
    /// was written, sorted by key.
    ///
    /// Symbolic links to files are followed; symbolic links to directories are skipped.
    pub async fn put_dir(
        &self,
        prefix: &str,
        dir: &Path,
    ) -> Result<Vec<ObjectInfo>, ArtifactError> {
        let prefix = normalize_prefix(prefix)?;
        let root = dir.to_owned();
        let files = tokio::task::spawn_blocking(move || walk_files(&root))
            .await
            .map_err(io::Error::other)??;
        let uploads = files
            .into_iter()
            .map(|(relative, path)| {
                let key = join_key(&prefix, &relative);
                validate_key(&key)?;
                Ok((key, path))
            })
            .collect::<Result<Vec<_>, ArtifactError>>()?;
        let mut written: Vec<ObjectInfo> = stream::iter(uploads)
            .map(|(key, path)| async move {
                let size = self.put_file(&key, &path).await?;
                Ok::<_, ArtifactError>(ObjectInfo {
                    key,
                    size,
                    last_modified: now_ms(),
                })
            })
            .buffer_unordered(FILE_CONCURRENCY)
            .try_collect()
            .await?;
        written.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(written)
    }

    /// The whole object at `key`, in memory.
    pub async fn get_bytes(&self, key: &str) -> Result<Bytes, ArtifactError> {
        let location = location(key)?;
        let result = self
            .inner
            .store
            .get(&location)
            .await
            .map_err(|e| store_error(key, e))?;
        result.bytes().await.map_err(|e| store_error(key, e))
    }

    /// Metadata of the object at `key`, or `None` if there is none.
    pub async fn head(&self, key: &str) -> Result<Option<ObjectInfo>, ArtifactError> {
        let location = location(key)?;
        match self.inner.store.head(&location).await {
            Ok(meta) => Ok(Some(ObjectInfo::from_meta(key.to_owned(), &meta))),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(ArtifactError::Store(e)),
        }
    }

    /// Streams the object at `key`, or the part of it in `range`.
    ///
    /// The returned [`ObjectInfo`] describes the whole object (its `size` is the object's size,
    /// not the range's). The end of `range` is clamped to the object's size; a range that is
    /// empty or starts at or past the end yields an empty stream.
    pub async fn get_stream(
        &self,
        key: &str,
        range: Option<Range<u64>>,
    ) -> Result<(ObjectInfo, BoxStream<'static, Result<Bytes, ArtifactError>>), ArtifactError> {
        let location = location(key)?;
        if let Some(r) = &range
            && r.start >= r.end
        {
            let info = self
                .head(key)
                .await?
                .ok_or_else(|| ArtifactError::NotFound(key.to_owned()))?;
            return Ok((info, stream::empty().boxed()));
        }
        let options = GetOptions::new().with_range(range.clone().map(GetRange::from));
        let result = match self.inner.store.get_opts(&location, options).await {
            Ok(result) => result,
            Err(object_store::Error::NotFound { .. }) => {
                return Err(ArtifactError::NotFound(key.to_owned()));
            }
            Err(e) => {
                // A range starting past the end is refused by the backends: answer it with an
                // empty stream, like an empty range.
                if let Some(r) = &range
                    && let Some(info) = self.head(key).await?
                    && r.start >= info.size
                {
                    return Ok((info, stream::empty().boxed()));
                }
                return Err(store_error(key, e));
            }
        };
        let info = ObjectInfo::from_meta(key.to_owned(), &result.meta);
        let key = key.to_owned();
        let body = match result.payload {
            GetResultPayload::File(file, path) => local_file_stream(file, path, result.range),
            GetResultPayload::Stream(s) => s.map_err(move |e| store_error(&key, e)).boxed(),
        };
        Ok((info, body))
    }

    /// Downloads the object at `key` to `path` and returns its size.
    ///
    /// The data goes to a temporary file next to `path` that is renamed over `path` once
    /// complete, so `path` never holds a partial download. Missing parent directories are
    /// created.
    pub async fn download_to(&self, key: &str, path: &Path) -> Result<u64, ArtifactError> {
        let (info, mut body) = self.get_stream(key, None).await?;
        let parent = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
            _ => PathBuf::from("."),
        };
        tokio::fs::create_dir_all(&parent)
            .await
            .map_err(|e| with_path(e, &parent))?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let temp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".part")
            .tempfile_in(&parent)
            .map_err(|e| with_path(e, &parent))?;
        let mut file = tokio::fs::File::from_std(temp.as_file().try_clone()?);
        let mut size = 0u64;
        while let Some(chunk) = body.try_next().await? {
            file.write_all(&chunk).await?;
            size += chunk.len() as u64;
        }
        file.flush().await?;
        drop(file);
        if size != info.size {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!("{key}: got {size} of {} bytes", info.size),
            )
            .into());
        }
        let dest = path.to_owned();
        tokio::task::spawn_blocking(move || {
            temp.persist(&dest).map_err(|e| with_path(e.error, &dest))
        })
        .await
        .map_err(io::Error::other)??;
        Ok(size)
    }

    /// Downloads every object under `prefix` to `dir/<path relative to prefix>` and returns how
    /// many were written.
    pub async fn download_prefix(&self, prefix: &str, dir: &Path) -> Result<usize, ArtifactError> {
        let prefix = normalize_prefix(prefix)?;
        let objects = self.list(&prefix).await?;
        let downloads: Vec<(String, PathBuf)> = objects
            .into_iter()
            .filter_map(|object| {
                let relative = if prefix.is_empty() {
                    object.key.as_str()
                } else {
                    object.key.strip_prefix(&prefix)?.strip_prefix('/')?
                };
                let dest = relative
                    .split('/')
                    .fold(dir.to_owned(), |path, part| path.join(part));
                Some((object.key, dest))
            })
            .collect();
        let count = downloads.len();
        stream::iter(downloads)
            .map(|(key, dest)| async move { self.download_to(&key, &dest).await })
            .buffer_unordered(FILE_CONCURRENCY)
            .try_for_each(|_| async { Ok(()) })
            .await?;
        Ok(count)
    }

    /// Every object under `prefix` (`""` for all), sorted by key. Keys are relative to the
    /// store's root.
    pub async fn list(&self, prefix: &str) -> Result<Vec<ObjectInfo>, ArtifactError> {
        let prefix = normalize_prefix(prefix)?;
        let location = if prefix.is_empty() {
            None
        } else {
            Some(parse_path(&prefix)?)
        };
        let mut objects: Vec<ObjectInfo> = self
            .inner
            .store
            .list(location.as_ref())
            .map_ok(|meta| ObjectInfo::from_meta(meta.location.to_string(), &meta))
            .try_collect()
            .await
            .map_err(ArtifactError::Store)?;
        objects.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(objects)
    }

    /// Deletes the object at `key`; a missing object is not an error.
    pub async fn delete(&self, key: &str) -> Result<(), ArtifactError> {
        let location = location(key)?;
        match self.inner.store.delete(&location).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => {
                tracing::debug!(key, "artifact deleted");
                Ok(())
            }
            Err(e) => Err(ArtifactError::Store(e)),
        }
    }

    /// Deletes every object under `prefix` and returns how many were deleted.
    ///
    /// `prefix` must not be empty: emptying the whole store is not something to do by accident.
    pub async fn delete_prefix(&self, prefix: &str) -> Result<usize, ArtifactError> {
        let prefix = normalize_prefix(prefix)?;
        if prefix.is_empty() {
            return Err(ArtifactError::InvalidKey(
                "refusing to delete the whole store (empty prefix)".into(),
            ));
        }
        let location = parse_path(&prefix)?;
        // List first, then delete, so that deleting (and the removal of emptied directories)
        // never races the listing.
        let locations: Vec<ObjectPath> = self
            .inner
            .store
            .list(Some(&location))
            .map_ok(|meta| meta.location)
            .try_collect()
            .await
            .map_err(ArtifactError::Store)?;
        let mut deleted = 0;
        let mut results = self
            .inner
            .store
            .delete_stream(stream::iter(locations.into_iter().map(Ok)).boxed());
        while let Some(result) = results.next().await {
            match result {
                Ok(_) => deleted += 1,
                Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(ArtifactError::Store(e)),
            }
        }
        if let Backend::Local(fs) = &self.inner.backend {
            // Staging files of interrupted uploads are not listed: remove what is left.
            let dir = fs
                .path_to_filesystem(&location)
                .map_err(ArtifactError::Store)?;
            match tokio::fs::symlink_metadata(&dir).await {
                Ok(meta) if meta.is_dir() => match tokio::fs::remove_dir_all(&dir).await {
                    Ok(()) => {}
                    Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                    Err(e) => return Err(e.into()),
                },
                _ => {}
            }
        }
        tracing::debug!(prefix, deleted, "artifacts deleted");
        Ok(deleted)
    }
}

/// Checks that `key` is a valid artifact key.
///
/// A key is a relative, `/`-separated path of at most [`MAX_KEY_LEN`] bytes: not empty, no
/// leading `/`, no empty, `.` or `..` segments (so no trailing or doubled `/`), no backslash,
/// no control characters, and no `#` (the local filesystem backend names its staging files
/// `<path>#<n>`).
pub fn validate_key(key: &str) -> Result<(), ArtifactError> {
    let invalid = |why: &str| {
        let shown: String = key.chars().take(80).collect();
        Err(ArtifactError::InvalidKey(format!("{shown:?}: {why}")))
    };
    if key.is_empty() {
        return invalid("empty key");
    }
    if key.len() > MAX_KEY_LEN {
        return invalid(&format!("longer than {MAX_KEY_LEN} bytes"));
    }
    if key.starts_with('/') {
        return invalid("keys are relative and must not start with '/'");
    }
    if key.contains('\\') {
        return invalid("backslash is not allowed");
    }
    if key.contains('#') {
        return invalid("'#' is not allowed");
    }
    if key.chars().any(char::is_control) {
        return invalid("control characters are not allowed");
    }
    for segment in key.split('/') {
        match segment {
            "" => return invalid("empty path segment"),
            "." | ".." => return invalid(&format!("{segment:?} segment is not allowed")),
            _ => {}
        }
    }
    Ok(())
}

fn location(key: &str) -> Result<ObjectPath, ArtifactError> {
    validate_key(key)?;
    parse_path(key)
}

fn parse_path(key: &str) -> Result<ObjectPath, ArtifactError> {
    ObjectPath::parse(key).map_err(|e| ArtifactError::InvalidKey(format!("{key:?}: {e}")))
}

/// A prefix without its trailing `/`, validated like a key; `""` stays `""` (the whole store).
fn normalize_prefix(prefix: &str) -> Result<String, ArtifactError> {
    let prefix = prefix.strip_suffix('/').unwrap_or(prefix);
    if !prefix.is_empty() {
        validate_key(prefix)?;
    }
    Ok(prefix.to_owned())
}

fn join_key(prefix: &str, relative: &str) -> String {
    if prefix.is_empty() {
        relative.to_owned()
    } else {
        format!("{prefix}/{relative}")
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
fn redact_url(url: &str) -> String {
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

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Reads until `limit` bytes or the end of the input, whichever comes first.
async fn read_up_to<R: AsyncRead + Unpin>(reader: &mut R, limit: usize) -> io::Result<Bytes> {
    let mut buf = BytesMut::with_capacity(limit);
    let mut limited = reader.take(limit as u64);
    while buf.len() < limit {
        if limited.read_buf(&mut buf).await? == 0 {
            break;
        }
    }
    Ok(buf.freeze())
}

/// Every file under `root` as (relative path with `/` separators, absolute path), sorted.
fn walk_files(root: &Path) -> Result<Vec<(String, PathBuf)>, ArtifactError> {
    let mut files = Vec::new();
    let mut pending = vec![(root.to_owned(), String::new())];
    while let Some((dir, relative)) = pending.pop() {
        for entry in std::fs::read_dir(&dir).map_err(|e| with_path(e, &dir))? {
            let entry = entry?;
            let name = entry.file_name();
            let name = name.to_str().ok_or_else(|| {
                ArtifactError::InvalidKey(format!(
                    "{}: file name is not valid utf-8",
                    entry.path().display()
                ))
            })?;
            let child = join_key(&relative, name);
            let file_type = entry.file_type()?;
            if file_type.is_dir() {
                pending.push((entry.path(), child));
            } else if file_type.is_file()
                || (file_type.is_symlink() && std::fs::metadata(entry.path())?.is_file())
            {
                files.push((child, entry.path()));
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Streams `range` of a local file in [`LOCAL_READ_CHUNK`] chunks, off the async runtime.
fn local_file_stream(
    file: std::fs::File,
    path: PathBuf,
    range: Range<u64>,
) -> BoxStream<'static, Result<Bytes, ArtifactError>> {
    let state = (file, path, range.start, range.end - range.start, true);
    stream::try_unfold(
        state,
        |(mut file, path, start, remaining, first)| async move {
            if remaining == 0 {
                return Ok(None);
            }
            let (file, path, chunk) = tokio::task::spawn_blocking(move || {
                if first {
                    file.seek(SeekFrom::Start(start))?;
                }
                let want = remaining.min(LOCAL_READ_CHUNK as u64);
                let mut chunk = Vec::with_capacity(want as usize);
                (&mut file).take(want).read_to_end(&mut chunk)?;
                if chunk.is_empty() {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        format!("{} ended early", path.display()),
                    ));
                }
                Ok((file, path, chunk))
            })
            .await
            .map_err(io::Error::other)??;
            let read = chunk.len() as u64;
            Ok(Some((
                Bytes::from(chunk),
                (file, path, start, remaining - read, false),
            )))
        },
    )
    .boxed()
}

/// `error` with `path` in its message, keeping its kind.
fn with_path(error: io::Error, path: &Path) -> io::Error {
    io::Error::new(error.kind(), format!("{}: {error}", path.display()))
}

fn store_error(key: &str, error: object_store::Error) -> ArtifactError {
    match error {
        object_store::Error::NotFound { .. } => ArtifactError::NotFound(key.to_owned()),
        other => ArtifactError::Store(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(len: usize, seed: u64) -> Vec<u8> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 33) as u8
            })
            .collect()
    }

    #[tokio::test]
    async fn put_file_picks_single_put_or_multipart_by_size() {
        let dir = tempfile::tempdir().unwrap();
        let stores = [
            ArtifactStore::in_memory(),
            ArtifactStore::local(&dir.path().join("store")).unwrap(),
        ];
        let exact = dir.path().join("exact.bin");
        let exact_data = pattern(MULTIPART_THRESHOLD as usize, 1);
        std::fs::write(&exact, &exact_data).unwrap();
        let large = dir.path().join("large.bin");
        let large_data = pattern(MULTIPART_THRESHOLD as usize + 3 * PART_SIZE / 2 + 7, 2);
        std::fs::write(&large, &large_data).unwrap();
        for store in stores {
            let (size, kind) = store.put_file_inner("a/exact.bin", &exact).await.unwrap();
            assert_eq!((size, kind), (MULTIPART_THRESHOLD, UploadKind::Single));
            assert_eq!(store.get_bytes("a/exact.bin").await.unwrap(), exact_data);

            let (size, kind) = store.put_file_inner("a/large.bin", &large).await.unwrap();
            assert_eq!(size, large_data.len() as u64);
            assert_eq!(kind, UploadKind::Multipart);
            assert!(store.get_bytes("a/large.bin").await.unwrap() == large_data);
        }
    }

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
    fn redact_url_hides_credentials() {
        assert_eq!(
            redact_url("http://user:secret@minio:9000"),
            "http://minio:9000/"
        );
        assert_eq!(redact_url("http://minio:9000"), "http://minio:9000");
        assert!(!redact_url("not a url user:secret@host").contains("secret"));
    }
}
