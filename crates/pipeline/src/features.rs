//! `features`: 2D features of every registered frame aggregated onto the SfM points, stored so
//! that the decomposition (and a takeover) does not compute them again.
//!
//! The output folder is the sfm folder (hard links, copies where linking fails; its
//! `report.json` becomes `sfm-report.json`) plus `point-features.safetensors` (tensors
//! `point_ids` u64 `[n]`, `data` f32 `[n, heads·head_dim]`, `observations` u32 `[n]`,
//! `prototype` f32 `[heads·head_dim]`; metadata `backend`, `heads`, `head_dim`) and this
//! stage's `report.json`.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use autorecon_api::{ErrorCode, FeatureBackend, Stage};
use autorecon_features::{FeatureError, PointFeatures, aggregate};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::files::{REPORT_FILE, SFM_REPORT_FILE, link_or_copy, write_report};
use crate::{StageContext, StageError, StageOutput, StageProgress};

/// The aggregated point features.
pub const FEATURES_FILE: &str = "point-features.safetensors";

/// `report.json` of the features folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeaturesReport {
    /// Feature backend that ran (`color`, `dinov2`).
    pub backend: String,
    pub heads: usize,
    pub head_dim: usize,
    pub points: usize,
    /// Points that no frame observed (their features are zero).
    pub points_unobserved: usize,
    pub seconds: f64,
}

fn internal(what: &str, err: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> StageError {
    StageError::internal(what, err)
}

pub(crate) fn feature_error(err: FeatureError) -> StageError {
    match err {
        FeatureError::Unavailable(message) => StageError::Input {
            code: ErrorCode::InvalidInput,
            message,
        },
        other => StageError::internal("features", other),
    }
}

/// Point features of an sfm folder (progress 0–0.6).
pub fn point_features(
    sfm_dir: &Path,
    backend: &dyn autorecon_features::FeatureBackend,
    progress: &mut dyn StageProgress,
) -> Result<PointFeatures, StageError> {
    progress.report(0.0, &format!("features: {} backend", backend.name()));
    let mut stopped = false;
    let features = {
        let mut cb = |done: usize, total: usize| {
            let f = if total == 0 {
                0.0
            } else {
                done as f64 / total as f64
            };
            progress.report(0.6 * f, &format!("features: {done}/{total} images"));
            stopped |= progress.should_stop();
        };
        aggregate(sfm_dir, backend, &mut cb).map_err(feature_error)?
    };
    if stopped || progress.should_stop() {
        return Err(StageError::Stopped);
    }
    Ok(features)
}

/// Hard-links every file under `from` into `to`, keeping the tree; `rename` maps top-level
/// names (a `None` skips the file).
pub(crate) fn link_tree(
    from: &Path,
    to: &Path,
    rename: &dyn Fn(&str) -> Option<String>,
) -> Result<(), StageError> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(target) = rename(&name) else {
            continue;
        };
        let path = entry.path();
        if entry.file_type()?.is_dir() {
            link_tree(&path, &to.join(&target), &|n| Some(n.to_string()))?;
        } else {
            link_or_copy(&path, &to.join(&target))?;
        }
    }
    Ok(())
}

/// Computes the point features of the sfm folder `sfm_dir` with `backend` and writes the
/// features folder `out_dir`.
pub fn run_features(
    sfm_dir: &Path,
    out_dir: &Path,
    backend: FeatureBackend,
    models_dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<FeaturesReport, StageError> {
    let started = Instant::now();
    let backend = autorecon_dinov2::select_backend(backend, models_dir).map_err(feature_error)?;
    let mut scaled = crate::Rescaled {
        inner: progress,
        from: 0.0,
        to: 0.6,
    };
    let features = point_features(sfm_dir, backend.as_ref(), &mut scaled)?;
    link_tree(sfm_dir, out_dir, &|name| match name {
        REPORT_FILE => Some(SFM_REPORT_FILE.to_string()),
        FEATURES_FILE => None,
        other => Some(other.to_string()),
    })?;
    write_features(&out_dir.join(FEATURES_FILE), &features, backend.name())?;
    let report = FeaturesReport {
        backend: backend.name().into(),
        heads: features.heads,
        head_dim: features.head_dim,
        points: features.len(),
        points_unobserved: features.observations.iter().filter(|&&o| o == 0).count(),
        seconds: started.elapsed().as_secs_f64(),
    };
    write_report(out_dir, &report)?;
    progress.report(
        1.0,
        &format!(
            "features: {} points described by the {} backend",
            report.points, report.backend
        ),
    );
    Ok(report)
}

fn bytes_of<T: Copy>(values: &[T], to_le: impl Fn(T) -> Vec<u8>) -> Vec<u8> {
    values.iter().flat_map(|&v| to_le(v)).collect()
}

fn view(dtype: Dtype, shape: Vec<usize>, bytes: &[u8]) -> Result<TensorView<'_>, StageError> {
    TensorView::new(dtype, shape, bytes).map_err(|e| internal("encoding point features", e))
}

/// Writes point features as safetensors (layout in the module docs).
pub fn write_features(
    path: &Path,
    features: &PointFeatures,
    backend: &str,
) -> Result<(), StageError> {
    let n = features.len();
    let dim = features.dim();
    let ids = bytes_of(&features.point_ids, |v| v.to_le_bytes().to_vec());
    let data = bytes_of(&features.data, |v| v.to_le_bytes().to_vec());
    let observations = bytes_of(&features.observations, |v| v.to_le_bytes().to_vec());
    let prototype = bytes_of(&features.prototype, |v| v.to_le_bytes().to_vec());
    let tensors = vec![
        ("point_ids", view(Dtype::U64, vec![n], &ids)?),
        ("data", view(Dtype::F32, vec![n, dim], &data)?),
        ("observations", view(Dtype::U32, vec![n], &observations)?),
        (
            "prototype",
            view(Dtype::F32, vec![features.prototype.len()], &prototype)?,
        ),
    ];
    let metadata = HashMap::from([
        ("backend".to_string(), backend.to_string()),
        ("heads".to_string(), features.heads.to_string()),
        ("head_dim".to_string(), features.head_dim.to_string()),
    ]);
    let partial = path.with_extension("safetensors.partial");
    safetensors::tensor::serialize_to_file(tensors, Some(metadata), &partial)
        .map_err(|e| internal("writing point features", e))?;
    std::fs::rename(&partial, path)?;
    Ok(())
}

/// Reads point features written by [`write_features`], with the backend's name.
pub fn read_features(path: &Path) -> Result<(PointFeatures, String), StageError> {
    let bytes = std::fs::read(path).map_err(|e| internal(&path.display().to_string(), e))?;
    let bad = |what: &str| StageError::unexpected(format!("{}: {what}", path.display()));
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| internal("point features", e))?;
    let (_, meta) =
        SafeTensors::read_metadata(&bytes).map_err(|e| internal("point features", e))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let number = |key: &str| -> Result<usize, StageError> {
        meta.get(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad(&format!("no {key} in the metadata")))
    };
    let (heads, head_dim) = (number("heads")?, number("head_dim")?);
    let backend = meta
        .get("backend")
        .cloned()
        .ok_or_else(|| bad("no backend in the metadata"))?;
    let raw = |name: &str, dtype: Dtype| -> Result<Vec<u8>, StageError> {
        let t = tensors
            .tensor(name)
            .map_err(|_| bad(&format!("no tensor {name}")))?;
        if t.dtype() != dtype {
            return Err(bad(&format!("tensor {name} is not {dtype:?}")));
        }
        Ok(t.data().to_vec())
    };
    let u64s = |b: Vec<u8>| -> Vec<u64> {
        b.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect()
    };
    let u32s = |b: Vec<u8>| -> Vec<u32> {
        b.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect()
    };
    let f32s = |b: Vec<u8>| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect()
    };
    let features = PointFeatures {
        point_ids: u64s(raw("point_ids", Dtype::U64)?),
        heads,
        head_dim,
        data: f32s(raw("data", Dtype::F32)?),
        observations: u32s(raw("observations", Dtype::U32)?),
        prototype: f32s(raw("prototype", Dtype::F32)?),
    };
    let n = features.point_ids.len();
    if features.data.len() != n * heads * head_dim || features.observations.len() != n {
        return Err(bad("tensor sizes disagree"));
    }
    Ok((features, backend))
}

/// The service's `features` stage: reads the `sfm` folder, writes `dir`.
pub(crate) fn run(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let report = run_features(
        &ctx.stage_dir(Stage::Sfm),
        dir,
        ctx.options.features,
        ctx.models_dir,
        progress,
    )?;
    tracing::info!(
        job_id = ctx.job_id,
        backend = %report.backend,
        points = report.points,
        seconds = report.seconds,
        "features finished"
    );
    Ok(StageOutput::default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_features_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let features = PointFeatures {
            point_ids: vec![3, 7, 11],
            heads: 2,
            head_dim: 2,
            data: (0..12).map(|i| i as f32 * 0.5).collect(),
            observations: vec![1, 0, 4],
            prototype: vec![0.1, 0.2, 0.3, 0.4],
        };
        let path = dir.path().join(FEATURES_FILE);
        write_features(&path, &features, "color").unwrap();
        let (back, backend) = read_features(&path).unwrap();
        assert_eq!(backend, "color");
        assert_eq!(back.point_ids, features.point_ids);
        assert_eq!(back.data, features.data);
        assert_eq!(back.observations, features.observations);
        assert_eq!(back.prototype, features.prototype);
        assert_eq!((back.heads, back.head_dim), (2, 2));
        assert!(
            !dir.path()
                .join("point-features.safetensors.partial")
                .exists()
        );
    }

    #[test]
    fn a_truncated_features_file_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(FEATURES_FILE);
        std::fs::write(&path, b"\x10\0\0\0\0\0\0\0{}").unwrap();
        assert!(read_features(&path).is_err());
    }
}
