//! Metrics of the paper's evaluation (section 5) and of the pipeline's intermediate
//! results, scored against the rendered benchmark scenes of `data/FORMAT.md`:
//!
//! - [`pose`]: camera registration and pose errors after a similarity alignment;
//! - [`boxes`]: exact oriented 3D box IoU and AP at an IoU threshold;
//! - [`masks`]: Mask IoU and Boundary IoU (Cheng et al. 2021);
//! - [`mesh`]: Chamfer-L2 and F-score with the ground-truth box's longest side as unit;
//! - [`labels`]: quality of the foreground labels of SfM points;
//! - [`report`]: scoring a result folder against a scene folder, and the summary table.
//!
//! Pure computation on values and paths: no network, database or async.

pub mod boxes;
pub mod images;
pub mod labels;
pub mod masks;
pub mod mesh;
pub mod pose;
pub mod report;
pub(crate) mod sampling;
pub mod texture;

pub use boxes::{average_precision, box_iou};
pub use labels::{LabelScores, label_scores};
pub use masks::{Mask, boundary_iou, gap_iou, mask_iou, read_png, windowed_iou};
pub use mesh::{ChamferResult, chamfer};
pub use pose::{Alignment, PoseErrors, align_cameras, pose_errors};
pub use report::{SceneScores, format_export_table, format_table, score_result};
pub use texture::{TextureScores, read_glb, score_texture};

/// Why a scene or result could not be scored.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Format(#[from] autorecon_geometry::FormatError),
    #[error("cannot read ply {path}: {message}")]
    Ply { path: String, message: String },
    #[error("cannot read image {path}: {message}")]
    Image { path: String, message: String },
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("too few common frames to align cameras: {matched} matched, 3 needed")]
    TooFewFrames { matched: usize },
    #[error("camera centres are degenerate (collinear or coincident); cannot align")]
    DegenerateAlignment,
    #[error("{0}")]
    Invalid(String),
}
