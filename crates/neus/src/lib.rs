//! Decomposed neural surface reconstruction (paper §4.2): a NeuS SDF radiance field inside
//! the object's region, a background NeRF over the contracted space outside it and a small
//! ground NeRF over the region's bottom, trained with the coarse decomposition's point
//! priors; then a foreground mask per view and the object's mesh.
//!
//! The hash-grid encoding and the volume compositing are candle custom ops with their own
//! CPU forward and backward; everything else is ordinary candle tensors. Positions are
//! normalised to the region ([`scene::Domain`]).

pub mod ball;
pub mod composite;
mod cpu;
pub mod error;
pub mod extract;
pub mod field;
pub mod hashgrid;
pub mod model;
pub mod ops;
pub mod optim;
pub mod scene;
pub mod train;

pub use candle_core::Device;
pub use error::NeusError;
pub use extract::{extract_mesh, render_mask};
pub use field::FieldConfig;
pub use hashgrid::{HashGrid, HashGridConfig};
pub use model::{RayBatch, RenderConfig, SceneModel};
pub use scene::{Domain, OccupancyGrid, View};
pub use train::{
    ModelMeta, PointPrior, Preset, Priors, Resume, StepSeconds, StepStats, TrainConfig, Trainer,
    TrainingImage, load_model,
};

#[cfg(test)]
mod tests;
