//! The crate's error type.

use std::io;
use std::path::{Path, PathBuf};

/// Errors of the artifact store.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    /// No object exists at the key.
    #[error("artifact not found: {0}")]
    NotFound(String),
    /// The store URL could not be understood.
    #[error("invalid artifact store url: {0}")]
    InvalidUrl(String),
    /// The store URL is not a well-formed URL.
    #[error("invalid artifact store url: {url}: {source}")]
    MalformedUrl {
        /// The URL, without credentials.
        url: String,
        /// Why it could not be parsed.
        #[source]
        source: url::ParseError,
    },
    /// The key (or prefix) breaks the rules of [`validate_key`](crate::validate_key).
    #[error("invalid artifact key: {0}")]
    InvalidKey(String),
    /// The backend does not accept the key as an object path.
    #[error("invalid artifact key: {key:?}: {source}")]
    MalformedKey {
        /// The key (or prefix).
        key: String,
        /// Why the backend refused it.
        #[source]
        source: object_store::path::Error,
    },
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

/// A backend error on `key`, with a missing object reported as [`ArtifactError::NotFound`].
pub(crate) fn store_error(key: &str, error: object_store::Error) -> ArtifactError {
    match error {
        object_store::Error::NotFound { .. } => ArtifactError::NotFound(key.to_owned()),
        other => ArtifactError::Store(other),
    }
}

/// `error` with `path` in its message, keeping its kind and itself as the source.
pub(crate) fn with_path(error: io::Error, path: &Path) -> io::Error {
    io::Error::new(
        error.kind(),
        PathIoError {
            path: path.to_owned(),
            source: error,
        },
    )
}

#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
struct PathIoError {
    path: PathBuf,
    #[source]
    source: io::Error,
}

#[cfg(test)]
mod tests {
    use std::error::Error;

    use super::*;

    #[test]
    fn with_path_keeps_kind_and_source() {
        let error = with_path(
            io::Error::new(io::ErrorKind::NotFound, "gone"),
            Path::new("/x/y"),
        );
        assert_eq!(error.kind(), io::ErrorKind::NotFound);
        assert_eq!(error.to_string(), "/x/y: gone");
        let source = error.source().map(ToString::to_string);
        assert_eq!(source.as_deref(), Some("gone"));
    }
}
