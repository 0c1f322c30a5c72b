//! `points.ply` through the shared writer (`autorecon_geometry::ply`): binary, every point in
//! COLMAP point-id order, with colour and the scalars `track_length`, `reprojection_error`
//! and `point_id`.

use std::path::Path;

use autorecon_geometry::{PointCloud, Vector3, write_points};

use crate::error::SfmError;
use crate::model::Model;

/// The model's points as a cloud, in point-id order.
pub fn point_cloud(model: &Model) -> PointCloud {
    let points: Vec<_> = model.points.values().collect();
    PointCloud::new(points.iter().map(|p| Vector3::from(p.xyz)).collect())
        .with_colors(points.iter().map(|p| p.color).collect())
        .with_scalar(
            "track_length",
            points.iter().map(|p| p.track.len() as f64).collect(),
        )
        .with_scalar(
            "reprojection_error",
            points.iter().map(|p| p.error).collect(),
        )
        .with_scalar("point_id", points.iter().map(|p| p.id as f64).collect())
}

pub(crate) fn write_points_ply(path: &Path, model: &Model) -> Result<(), SfmError> {
    let tmp = path.with_extension("ply.tmp");
    write_points(&tmp, &point_cloud(model), true)
        .map_err(|e| SfmError::Io(std::io::Error::other(e.to_string())))?;
    std::fs::rename(&tmp, path).map_err(|e| crate::error::io_at(path, e))
}
