//! What every stage folder shares: the names of the reports, writing `report.json`, and
//! linking files from the folder of the stage before.

use std::path::Path;

use autorecon_api::ErrorCode;
use autorecon_geometry::ply::{self, PlyError};
use autorecon_geometry::{BoxFile, CamerasFile, FormatError, PointCloud};
use serde::Serialize;

use crate::StageError;

/// A stage's own report, in every stage folder.
pub const REPORT_FILE: &str = "report.json";
/// The sfm folder's `report.json`, carried forward.
pub const SFM_REPORT_FILE: &str = "sfm-report.json";
/// The decompose folder's `report.json`, carried forward.
pub const DECOMPOSE_REPORT_FILE: &str = "decompose-report.json";

/// Writes a stage's `report.json`.
pub(crate) fn write_report(out_dir: &Path, report: &impl Serialize) -> Result<(), StageError> {
    let json =
        serde_json::to_vec_pretty(report).map_err(|e| StageError::internal(REPORT_FILE, e))?;
    std::fs::write(out_dir.join(REPORT_FILE), json)?;
    Ok(())
}

/// Reads and checks a stage folder's `cameras.json`: a file that breaks its format is the
/// input's fault (`invalid_input`, naming the file and the field).
pub fn read_cameras(path: &Path) -> Result<CamerasFile, StageError> {
    CamerasFile::read(path).map_err(|err| {
        let invalid = matches!(err, FormatError::Invalid { .. });
        stage_file_error(err, invalid)
    })
}

/// Reads and checks a `box.json` or `region.json`, as [`read_cameras`] does.
pub fn read_box(path: &Path) -> Result<BoxFile, StageError> {
    BoxFile::read(path).map_err(|err| {
        let invalid = matches!(err, FormatError::Invalid { .. });
        stage_file_error(err, invalid)
    })
}

/// Reads a stage folder's `points.ply`, as [`read_cameras`] does.
pub fn read_points(path: &Path) -> Result<PointCloud, StageError> {
    ply::read_points(path).map_err(|err| {
        let invalid = matches!(err, PlyError::Invalid { .. });
        stage_file_error(err, invalid)
    })
}

/// A stage file that could not be used: the input's fault when its content is `invalid`,
/// else (it could not be read at all) an internal error.
fn stage_file_error<E>(err: E, invalid: bool) -> StageError
where
    E: std::error::Error + Send + Sync + 'static,
{
    if invalid {
        StageError::Input {
            code: ErrorCode::InvalidInput,
            message: err.to_string(),
        }
    } else {
        StageError::internal("reading a stage file", err)
    }
}

/// Hard-links `from` to `to` (replacing it), copying where linking fails.
pub fn link_or_copy(from: &Path, to: &Path) -> std::io::Result<()> {
    if to.exists() {
        std::fs::remove_file(to)?;
    }
    if std::fs::hard_link(from, to).is_err() {
        std::fs::copy(from, to)?;
    }
    Ok(())
}
