//! The local directory backend: opening it, moving finished files into place with a rename,
//! and removing what interrupted uploads leave behind.

use std::io;
use std::path::Path;
use std::sync::Arc;

use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;

use crate::error::{store_error, with_path};
use crate::key::location;
use crate::{ArtifactError, ArtifactStore, Backend};

impl ArtifactStore {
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
}

/// Removes the directory of the prefix `location`, if there is one: once its objects are
/// deleted, what is left are staging files of interrupted uploads, which listing does not show.
pub(crate) async fn remove_prefix_dir(
    fs: &LocalFileSystem,
    location: &ObjectPath,
) -> Result<(), ArtifactError> {
    let dir = fs
        .path_to_filesystem(location)
        .map_err(ArtifactError::Store)?;
    match tokio::fs::symlink_metadata(&dir).await {
        Ok(meta) if meta.is_dir() => match tokio::fs::remove_dir_all(&dir).await {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(e.into()),
        },
        _ => {}
    }
    Ok(())
}
