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

mod error;
mod key;
mod local;
mod s3;
mod store_url;
mod stream;

pub use error::ArtifactError;
pub use key::{MAX_KEY_LEN, validate_key};
pub use s3::S3Settings;
pub use stream::{MULTIPART_THRESHOLD, PART_SIZE};

use std::fmt;
use std::sync::Arc;

use bytes::Bytes;
use futures::{StreamExt, TryStreamExt};
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectMeta, ObjectStore, ObjectStoreExt, PutPayload};

use crate::error::store_error;
use crate::key::{location, normalize_prefix, parse_path};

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
    S3(s3::S3Signer),
    Memory,
}

impl fmt::Debug for ArtifactStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("ArtifactStore")
            .field(&self.inner.description)
            .finish()
    }
}

impl ArtifactStore {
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
            .delete_stream(futures::stream::iter(locations.into_iter().map(Ok)).boxed());
        while let Some(result) = results.next().await {
            match result {
                Ok(_) => deleted += 1,
                Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(ArtifactError::Store(e)),
            }
        }
        if let Backend::Local(fs) = &self.inner.backend {
            local::remove_prefix_dir(fs, &location).await?;
        }
        tracing::debug!(prefix, deleted, "artifacts deleted");
        Ok(deleted)
    }
}
