//! What can go wrong while extracting or aggregating features.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The requested backend cannot be used.
    #[error("{0}")]
    Unavailable(String),
    #[error("cannot read the sfm model: {0}")]
    Sfm(#[from] autorecon_sfm::SfmError),
    #[error("cannot read image {path}: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("invalid input: {0}")]
    Input(String),
    /// A model backend failed (loading weights, running the network).
    #[error("{0}")]
    Backend(String),
}
