//! Aggregation of dense image features onto SfM points.

use std::path::Path;

use crate::{FeatureBackend, FeatureError, normalize_heads};

/// Per-point descriptors, averaged over each point's observations.
#[derive(Debug, Clone, PartialEq)]
pub struct PointFeatures {
    /// Point ids, sorted ascending; row `i` of `data` belongs to `point_ids[i]`.
    pub point_ids: Vec<u64>,
    pub heads: usize,
    pub head_dim: usize,
    /// `heads * head_dim` per point, each head L2-normalised after averaging; zeros for
    /// points without observations.
    pub data: Vec<f32>,
    /// Observations per point that contributed.
    pub observations: Vec<u32>,
    /// Mean of the per-image prototypes, each head L2-normalised.
    pub prototype: Vec<f32>,
}

impl PointFeatures {
    /// Descriptor length, `heads * head_dim`.
    pub fn dim(&self) -> usize {
        self.heads * self.head_dim
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.point_ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.point_ids.is_empty()
    }

    /// Descriptor of row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        let d = self.dim();
        &self.data[i * d..(i + 1) * d]
    }

    /// Descriptor of a point id, if present.
    pub fn get(&self, point_id: u64) -> Option<&[f32]> {
        self.point_ids
            .binary_search(&point_id)
            .ok()
            .map(|i| self.row(i))
    }
}

/// Reads the model in `sfm_dir/sparse`, extracts features of every registered image
/// (`sfm_dir/images/<name>`) one at a time and averages them at each point's
/// observations. `progress` gets (images done, images total).
pub fn aggregate(
    sfm_dir: &Path,
    backend: &dyn FeatureBackend,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<PointFeatures, FeatureError> {
    let model = autorecon_sfm::model::read_model(&sfm_dir.join("sparse"))?;
    let (heads, head_dim) = (backend.heads(), backend.head_dim());
    let dim = heads * head_dim;
    let point_ids: Vec<u64> = model.points.keys().copied().collect();
    let mut sums = vec![0.0f64; point_ids.len() * dim];
    let mut observations = vec![0u32; point_ids.len()];
    let mut prototype = vec![0.0f64; dim];
    let total = model.images.len();
    progress(0, total);
    for (done, image) in model.images.values().enumerate() {
        let path = sfm_dir.join("images").join(&image.name);
        let rgb = image::open(&path)
            .map_err(|source| FeatureError::Image {
                path: path.clone(),
                source,
            })?
            .to_rgb8();
        // Observations are in the camera's pixel frame; rescale if the file differs.
        let (sx, sy) = match model.cameras.get(&image.camera_id) {
            Some(cam) if cam.width > 0 && cam.height > 0 => (
                f64::from(rgb.width()) / cam.width as f64,
                f64::from(rgb.height()) / cam.height as f64,
            ),
            _ => (1.0, 1.0),
        };
        let map = backend.extract(&rgb)?;
        if map.dim() != dim {
            return Err(FeatureError::Input(format!(
                "backend {} produced {}-d features, expected {dim}",
                backend.name(),
                map.dim()
            )));
        }
        for (p, v) in prototype.iter_mut().zip(&map.prototype) {
            *p += f64::from(*v);
        }
        for obs in &image.points2d {
            let Some(id) = obs.point3d_id else { continue };
            let Ok(i) = point_ids.binary_search(&id) else {
                continue;
            };
            let f = map.sample(obs.xy[0] * sx, obs.xy[1] * sy);
            for (s, v) in sums[i * dim..(i + 1) * dim].iter_mut().zip(&f) {
                *s += f64::from(*v);
            }
            observations[i] += 1;
        }
        drop(map);
        progress(done + 1, total);
    }
    let mut data: Vec<f32> = sums.iter().map(|s| *s as f32).collect();
    for row in data.chunks_exact_mut(dim.max(1)) {
        normalize_heads(row, heads);
    }
    let mut prototype: Vec<f32> = prototype.iter().map(|p| *p as f32).collect();
    normalize_heads(&mut prototype, heads);
    Ok(PointFeatures {
        point_ids,
        heads,
        head_dim,
        data,
        observations,
        prototype,
    })
}
