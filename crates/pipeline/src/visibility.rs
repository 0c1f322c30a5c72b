//! `visibility.json` of a decompose folder: for every point of `points.ply`, in its order,
//! the indices into `cameras.json`'s frames that observe it (the sparse model's tracks). A
//! camera sees its point along an empty ray, which `reconstruct` turns into free space.

use std::collections::HashMap;
use std::path::Path;

use autorecon_geometry::CamerasFile;
use serde::{Deserialize, Serialize};

use crate::StageError;

pub const VISIBILITY_FILE: &str = "visibility.json";

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Visibility {
    /// Per point, the frames that observe it.
    pub frames: Vec<Vec<u32>>,
}

impl Visibility {
    /// The tracks of the sparse model in `sparse_dir` for the points `ids` (points.ply's
    /// `point_id`s, in order), as frame indices of `cameras` matched by file name.
    pub fn from_model(
        sparse_dir: &Path,
        ids: &[f64],
        cameras: &CamerasFile,
    ) -> Result<Self, StageError> {
        let model = autorecon_sfm::model::read_model(sparse_dir)
            .map_err(|e| StageError::internal("cannot read the sparse model", e))?;
        let file_name = |p: &str| {
            Path::new(p)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
        };
        let frame_of_name: HashMap<String, u32> = cameras
            .frames
            .iter()
            .enumerate()
            .filter_map(|(i, f)| Some((file_name(&f.file)?, i as u32)))
            .collect();
        let frame_of_image: HashMap<u32, u32> = model
            .images
            .values()
            .filter_map(|im| Some((im.id, *frame_of_name.get(&file_name(&im.name)?)?)))
            .collect();
        let frames = ids
            .iter()
            .map(|&id| {
                let mut seen: Vec<u32> = model
                    .points
                    .get(&(id as u64))
                    .map(|p| {
                        p.track
                            .iter()
                            .filter_map(|t| frame_of_image.get(&t.image_id).copied())
                            .collect()
                    })
                    .unwrap_or_default();
                seen.sort_unstable();
                seen.dedup();
                seen
            })
            .collect();
        Ok(Self { frames })
    }

    pub fn write(&self, path: &Path) -> Result<(), StageError> {
        let json =
            serde_json::to_vec(self).map_err(|e| StageError::internal(VISIBILITY_FILE, e))?;
        std::fs::write(path, json)?;
        Ok(())
    }

    /// The folder's visibility, or None when it has none (folders written before it).
    pub fn read(dir: &Path) -> Result<Option<Self>, StageError> {
        let path = dir.join(VISIBILITY_FILE);
        if !path.is_file() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path)?;
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| StageError::internal(VISIBILITY_FILE, e))
    }
}
