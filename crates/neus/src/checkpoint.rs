//! Checkpoints and trained models on disk. A checkpoint at `<name>.safetensors` is three
//! files, completed in this order: the optimiser's moments (`<name>.optimizer.safetensors`),
//! the weights (`<name>.safetensors`), then [`ModelMeta`] (`<name>.json`: the step reached,
//! the training settings and the domain), whose presence marks the checkpoint whole. Each is
//! written beside its place and renamed into it. The weights and the metadata alone are a
//! trained model ([`load_model`]).

use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::error::{CheckpointError, NeusError};
use crate::model::SceneModel;
use crate::scene::{Domain, OccupancyGrid};
use crate::train::{TrainConfig, Trainer};

impl Trainer {
    /// Writes the weights (safetensors) and the step reached (JSON beside them): what
    /// [`load_model`] needs.
    pub fn save_weights(&self, path: &Path) -> Result<(), NeusError> {
        let tmp = path.with_extension("safetensors.tmp");
        self.model
            .varmap
            .save(&tmp)
            .map_err(|e| checkpoint_error(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| io_error(path, e))?;
        let domain = &self.model.domain;
        let meta = ModelMeta {
            step: self.step_index(),
            config: self.config.clone(),
            domain_min: (domain.center - domain.half_extents).into(),
            domain_max: (domain.center + domain.half_extents).into(),
        };
        meta.write(&path.with_extension("json"))
    }

    /// The files of a checkpoint at `path`, in the order [`Trainer::save_checkpoint`] completes
    /// them: optimiser state, weights, then the step, whose file marks the checkpoint whole.
    pub fn checkpoint_files(path: &Path) -> [PathBuf; 3] {
        [
            path.with_extension("optimizer.safetensors"),
            path.to_path_buf(),
            path.with_extension("json"),
        ]
    }

    /// Writes the optimiser's moments, then [`Trainer::save_weights`], so that a resumed run
    /// goes on as this one would.
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), NeusError> {
        let [optimizer, _, _] = Self::checkpoint_files(path);
        let tmp = optimizer.with_extension("tmp");
        candle_core::safetensors::save(&self.adam.state()?, &tmp)
            .map_err(|e| checkpoint_error(&tmp, e))?;
        std::fs::rename(&tmp, &optimizer).map_err(|e| io_error(&optimizer, e))?;
        self.save_weights(path)
    }

    /// Loads weights, the step and the optimiser's moments from a checkpoint written with the
    /// same configuration. Moments missing or of another step start afresh.
    pub fn load_checkpoint(&mut self, path: &Path) -> Result<Resume, NeusError> {
        let [optimizer, _, meta_path] = Self::checkpoint_files(path);
        let meta = ModelMeta::read(&meta_path)?;
        if meta.config != self.config || !meta.domain().approx_eq(&self.model.domain) {
            return Err(NeusError::Checkpoint {
                path: path.to_path_buf(),
                source: CheckpointError::OtherSettings,
            });
        }
        self.model
            .varmap
            .load(path)
            .map_err(|e| checkpoint_error(path, e))?;
        self.resume_at(meta.step);
        let moments_restored = optimizer.is_file()
            && candle_core::safetensors::load(&optimizer, &Device::Cpu)
                .ok()
                .filter(|state| {
                    state
                        .get("steps")
                        .and_then(|t| t.to_vec1::<u32>().ok())
                        .is_some_and(|v| v == [meta.step as u32])
                })
                .is_some_and(|state| self.adam.restore(&state).is_ok());
        if self.step_index() >= self.config.occupancy_start {
            self.update_occupancy()?;
        }
        Ok(Resume {
            step: self.step_index(),
            moments_restored,
        })
    }
}

/// Where [`Trainer::load_checkpoint`] took training up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resume {
    pub step: usize,
    /// The optimiser's moments came back too (else they start afresh).
    pub moments_restored: bool,
}

/// What accompanies a checkpoint's weights (`<name>.json` beside `<name>.safetensors`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    pub step: usize,
    pub config: TrainConfig,
    pub domain_min: [f64; 3],
    pub domain_max: [f64; 3],
}

impl ModelMeta {
    pub fn read(path: &Path) -> Result<Self, NeusError> {
        let bytes = std::fs::read(path).map_err(|e| io_error(path, e))?;
        serde_json::from_slice(&bytes).map_err(|e| checkpoint_error(path, e))
    }

    /// Writes the metadata as pretty JSON beside `path` and renames it into place.
    fn write(&self, path: &Path) -> Result<(), NeusError> {
        let tmp = path.with_extension("json.tmp");
        let bytes = serde_json::to_vec_pretty(self).map_err(|e| checkpoint_error(path, e))?;
        std::fs::write(&tmp, bytes)
            .and_then(|()| std::fs::rename(&tmp, path))
            .map_err(|e| io_error(path, e))
    }

    pub fn domain(&self) -> Domain {
        Domain::from_bounds(self.domain_min.into(), self.domain_max.into())
    }
}

/// A trained model from weights written by [`Trainer::save_weights`], with its occupancy
/// grid rebuilt from the SDF.
pub fn load_model(
    path: &Path,
    device: &Device,
) -> Result<(SceneModel, OccupancyGrid, ModelMeta), NeusError> {
    let meta = ModelMeta::read(&path.with_extension("json"))?;
    let domain = meta.domain();
    let mut model = SceneModel::new(
        &meta.config.field,
        meta.config.render.clone(),
        domain,
        device,
        meta.config.seed,
    )?;
    model
        .varmap
        .load(path)
        .map_err(|e| checkpoint_error(path, e))?;
    let mut occupancy = OccupancyGrid::full(meta.config.occupancy_resolution, &domain);
    model.mark_occupancy(&mut occupancy)?;
    Ok((model, occupancy, meta))
}

fn io_error(path: &Path, source: std::io::Error) -> NeusError {
    NeusError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn checkpoint_error(path: &Path, source: impl Into<CheckpointError>) -> NeusError {
    NeusError::Checkpoint {
        path: path.to_path_buf(),
        source: source.into(),
    }
}
