//! The capture and result files of `data/FORMAT.md`: `cameras.json` and `box.json`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::camera::{Intrinsics, Pose};
use crate::obb::OrientedBox;

#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not valid: {message}")]
    Invalid { path: String, message: String },
}

/// `cameras.json`: one shared pinhole camera and a pose per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CamerasFile {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub frames: Vec<FrameEntry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEntry {
    /// Image path relative to the folder holding the file.
    pub file: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    pub world_to_camera: [[f64; 4]; 4],
    /// Decoded frame number in the source video.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_index: Option<u64>,
}

impl CamerasFile {
    pub fn new(k: &Intrinsics, frames: Vec<FrameEntry>) -> Self {
        CamerasFile {
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            frames,
        }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    pub fn poses(&self) -> Vec<Pose> {
        self.frames
            .iter()
            .map(|f| Pose::from_rows(&f.world_to_camera))
            .collect()
    }

    pub fn read(path: &Path) -> Result<Self, FormatError> {
        read_json(path)
    }

    pub fn write(&self, path: &Path) -> Result<(), FormatError> {
        write_json(path, self)
    }
}

/// `box.json`: an oriented box and, optionally, the ground plane `a x + b y + c z + d = 0`
/// with unit normal pointing up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxFile {
    pub center: [f64; 3],
    /// World-from-box; columns are the box axes.
    pub rotation: [[f64; 3]; 3],
    pub half_extents: [f64; 3],
    pub corners: [[f64; 3]; 8],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_plane: Option<[f64; 4]>,
}

impl BoxFile {
    pub fn from_box(obb: &OrientedBox, ground_plane: Option<[f64; 4]>) -> Self {
        let mut rotation = [[0.0; 3]; 3];
        for (r, row) in rotation.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = obb.rotation[(r, c)];
            }
        }
        BoxFile {
            center: obb.center.into(),
            rotation,
            half_extents: obb.half_extents.into(),
            corners: obb.corners().map(Into::into),
            ground_plane,
        }
    }

    pub fn to_box(&self) -> OrientedBox {
        OrientedBox {
            center: self.center.into(),
            rotation: nalgebra::Matrix3::from_fn(|r, c| self.rotation[r][c]),
            half_extents: self.half_extents.into(),
        }
    }

    pub fn read(path: &Path) -> Result<Self, FormatError> {
        read_json(path)
    }

    pub fn write(&self, path: &Path) -> Result<(), FormatError> {
        write_json(path, self)
    }
}

pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, FormatError> {
    let bytes = std::fs::read(path).map_err(|source| FormatError::Read {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|e| FormatError::Invalid {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Writes pretty JSON through a temporary file, so readers never see half a file.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), FormatError> {
    let err = |source| FormatError::Write {
        path: path.display().to_string(),
        source,
    };
    let json = serde_json::to_vec_pretty(value).map_err(|e| err(std::io::Error::other(e)))?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, json).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}
