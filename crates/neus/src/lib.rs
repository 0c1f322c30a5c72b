//! Decomposed neural surface reconstruction (paper §4.2): a NeuS SDF radiance field inside
//! the object's region, a background NeRF over the contracted space outside it and a small
//! ground NeRF over the region's bottom, trained with the coarse decomposition's point
//! priors; then a foreground mask per view and the object's mesh.
//!
//! # Fields
//!
//! Positions are normalised to the foreground domain: the region, floor at the ground
//! ([`Domain`]). The foreground is an SDF MLP on a multiresolution hash grid plus the raw
//! position, with a colour MLP on its geometry feature and the view direction's spherical
//! harmonics. The background is a NeRF on a second hash grid over the foreground-aware L∞
//! contraction ([`Domain::contract`], the identity inside the domain). A small ground NeRF on
//! a third hash grid covers a thin slab at the domain's floor, 5 % of its height
//! ([`scene::GroundSlab`]), overlapping the foreground, so that the ground's surface and
//! shading near the object need not be the SDF's, while the object above the slab is the
//! SDF's alone ([`field`]).
//!
//! # Rendering
//!
//! A ray's foreground samples cover its occupied span (an [`OccupancyGrid`] re-marked from the
//! SDF during training) and get NeuS's discrete opacity from consecutive SDF values, so no
//! normals are needed ([`model`]). The ground field's samples are merged with the
//! foreground's by depth and the compositing op is told which samples are the foreground's
//! ([`composite::ForegroundSamples`]), so that foreground opacity (the masks, the beta prior)
//! counts the SDF alone. The compositing's backward gives no gradient to samples behind a
//! transmittance of 10⁻³ ([`composite::MIN_TRANSMITTANCE`]), whose colour the renderer does
//! not evaluate either, so that the networks' backward skips them.
//!
//! # Training
//!
//! The losses are those of the paper's eq. 7 ([`train`]): the colour, the eikonal term from
//! central differences (an optional curvature term, the mean absolute Laplacian, reuses the
//! same samples), the point priors of eqs. 5–6 ([`Priors`]) and a beta prior on foreground
//! opacity; besides them, the ground field's opacity at foreground points is penalised so
//! that it cannot take the object's lower part, and optionally `L_free`, which holds the
//! SDF outside the object along lines of sight ([`FreeSegment`]: a camera sees a point
//! across empty space, whatever the point's label, so gaps between legs and holes seen
//! through have samples that say so). The SDF's encoding can be switched on coarse
//! to fine, and its inverse deviation can be held under a cap that rises over part of
//! training, as the pipeline's `preview` and `standard` presets do, so that the surface keeps
//! feeling rays that pass near it while it settles. A step evaluates the SDF at its
//! rendering, eikonal and prior points in one pass ([`SceneModel::render_with`]).
//!
//! Ground priors must not contradict the object points: the pipeline caps a ground point's
//! clearance at half its distance to the nearest object point and leaves out ground points
//! within an object point's threshold, so that sparse ground cannot carve away the object's
//! base.
//!
//! # Custom ops and the optimiser
//!
//! The hash encoding, the compositing and the MLPs' dense layers (product, bias and ReLU in
//! one op that calls gemm into buffers it does not zero first) are candle custom ops with
//! their own CPU forward and backward ([`hashgrid`], [`composite`], [`ops`]); everything else
//! is ordinary candle tensors. While training, each hash grid collects its table's gradient
//! in a buffer of its own ([`hashgrid::TableGradient`]) that the optimiser reads and clears,
//! since candle's backward would allocate, zero and add a table-sized tensor for every
//! encoding. [`optim`] is Adam on host memory with lazy updates of the hash tables.
//!
//! # Results
//!
//! [`extract`] renders masks coarse to fine and meshes the SDF with `autorecon_geometry`'s
//! marching cubes; [`checkpoint`] writes and reads checkpoints and trained models. [`ball`] is
//! a ray-traced scene with exact ground truth for tests and the throughput benchmark.
//! [`refine`] moves a mask's contour onto its frame's colour edges with a guided filter.

pub mod ball;
pub mod checkpoint;
pub mod composite;
mod cpu;
pub mod error;
pub mod extract;
pub mod field;
pub mod hashgrid;
pub mod model;
pub mod ops;
pub mod optim;
pub mod refine;
pub mod scene;
pub mod train;

pub use candle_core::Device;
pub use checkpoint::{ModelMeta, Resume, load_model};
pub use error::{CheckpointError, NeusError};
pub use extract::{
    RayOpacity, extract_mesh, extract_mesh_with, render_mask, render_opacity, render_opacity_with,
};
pub use field::FieldConfig;
pub use hashgrid::{HashGrid, HashGridConfig};
pub use model::{GroundLayout, RayBatch, RenderConfig, SampleLayout, SceneModel};
pub use refine::MaskRefinement;
pub use scene::{Domain, OccupancyGrid, View};
pub use train::{
    FreeSegment, InitialSurface, PointPrior, Priors, StepSeconds, StepStats, TrainConfig, Trainer,
    TrainingImage,
};

#[cfg(test)]
mod tests;
