//! What can go wrong while loading, converting or running the DINOv2 model.

use std::path::PathBuf;

use autorecon_features::FeatureError;

#[derive(Debug, thiserror::Error)]
pub enum Dinov2Error {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a valid safetensors file: {source}")]
    Format {
        path: PathBuf,
        #[source]
        source: safetensors::SafeTensorError,
    },
    #[error("the weights lack tensor {0}")]
    MissingTensor(String),
    #[error("tensor {name} has shape {found:?}, expected {expected:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("tensor {name} has dtype {dtype}, expected a floating-point type")]
    Dtype { name: String, dtype: String },
    #[error(
        "unrecognised weight names: expected the official dinov2 names (pos_embed, blocks.0.attn.qkv.weight, ...) \
         or the hugging face ones (embeddings.position_embeddings, encoder.layer.0.attention.attention.query.weight, ...)"
    )]
    UnknownNaming,
    #[error("{0} is in hugging face naming: convert it with `autorecon models import` first")]
    NeedsImport(PathBuf),
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("invalid input: {0}")]
    Input(String),
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

impl From<Dinov2Error> for FeatureError {
    fn from(e: Dinov2Error) -> Self {
        match e {
            Dinov2Error::Input(msg) => FeatureError::Input(msg),
            other => FeatureError::Backend(format!("dinov2: {other}")),
        }
    }
}
