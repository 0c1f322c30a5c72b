//! 2D feature backends and their aggregation onto SfM points.
//!
//! A [`FeatureBackend`] turns an image into a dense [`FeatureMap`] whose descriptors are
//! grouped into heads (the paper's DINO key facet has 6 heads); [`aggregate`] averages
//! the descriptors sampled at each SfM point's 2D observations into [`PointFeatures`].
//! Similarity between descriptors is [`grouped_cosine`], the maximum over heads of the
//! per-head cosine (paper eq. 3).

mod color;
mod error;
mod map;
mod points;

pub use color::ColorBackend;
pub use error::FeatureError;
pub use map::{FeatureMap, grouped_cosine, normalize_heads};
pub use points::{PointFeatures, aggregate};

/// A dense 2D feature extractor.
pub trait FeatureBackend: Send + Sync {
    /// Short name (`color`, `dinov2`), as reports name the backend that ran.
    fn name(&self) -> &'static str;
    /// Number of descriptor heads.
    fn heads(&self) -> usize;
    /// Dimensions per head.
    fn head_dim(&self) -> usize;
    /// Dense features of one image.
    fn extract(&self, image: &image::RgbImage) -> Result<FeatureMap, FeatureError>;
}
