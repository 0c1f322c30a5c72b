//! The decomposed scene model and its volume renderer.
//!
//! A ray's foreground samples are `N + 1` points evenly spaced over its occupied span inside
//! the domain; the `N` intervals between them get NeuS's discrete opacity
//! `α = max((Φ(sᵢ) − Φ(sᵢ₊₁)) / Φ(sᵢ), 0)` with `Φ` the logistic of inverse scale `inv_s`
//! (no normals needed). Background samples start where the ray leaves the domain, evenly
//! spaced in inverse distance, in contracted coordinates.

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::composite::{FOREGROUND_OPACITY, composite};
use crate::field::{
    BackgroundField, FieldConfig, ForegroundField, SH_DIM, init_rng, spherical_harmonics,
};
use crate::scene::{Domain, OccupancyGrid};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderConfig {
    /// Foreground intervals per ray.
    pub foreground_samples: usize,
    /// Background samples per ray.
    pub background_samples: usize,
    /// Background samples reach `1 / near_fraction` times the exit distance.
    pub background_near_fraction: f32,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            foreground_samples: 64,
            background_samples: 24,
            background_near_fraction: 1e-3,
        }
    }
}

/// Rays in normalised coordinates, with their spans.
#[derive(Debug, Clone, Default)]
pub struct RayBatch {
    pub origins: Vec<[f32; 3]>,
    pub directions: Vec<[f32; 3]>,
    /// Where foreground sampling starts and ends (the occupied span).
    pub near: Vec<f32>,
    pub far: Vec<f32>,
    /// Where the ray leaves the domain: background sampling starts here.
    pub exit: Vec<f32>,
}

impl RayBatch {
    pub fn len(&self) -> usize {
        self.origins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.origins.is_empty()
    }

    /// Adds a ray that meets the domain; its span is narrowed to the occupied cells (a ray
    /// that meets none gets a zero-length span at its exit, so its foreground is empty).
    pub fn push(
        &mut self,
        domain: &Domain,
        occupancy: &OccupancyGrid,
        origin: [f32; 3],
        direction: [f32; 3],
    ) -> bool {
        let Some((enter, exit)) = domain.intersect(origin, direction) else {
            return false;
        };
        let (near, far) = occupancy
            .span(origin, direction, enter, exit)
            .unwrap_or((exit, exit));
        self.origins.push(origin);
        self.directions.push(direction);
        self.near.push(near);
        self.far.push(far);
        self.exit.push(exit);
        true
    }
}

/// What rendering a batch gives: `(rays, 5)` as the composite op, and for training the SDF at
/// every foreground sample.
pub struct Rendered {
    pub composite: Tensor,
}

pub struct SceneModel {
    pub varmap: VarMap,
    pub foreground: ForegroundField,
    pub background: BackgroundField,
    pub domain: Domain,
    pub render: RenderConfig,
    pub device: Device,
}

impl SceneModel {
    pub fn new(
        field: &FieldConfig,
        render: RenderConfig,
        domain: Domain,
        device: &Device,
        seed: u64,
    ) -> candle_core::Result<Self> {
        let varmap = VarMap::new();
        let mut rng = init_rng(seed);
        let foreground = ForegroundField::new(field, &varmap, device, &mut rng)?;
        let background = BackgroundField::new(field, &varmap, device, &mut rng)?;
        Ok(Self {
            varmap,
            foreground,
            background,
            domain,
            render,
            device: device.clone(),
        })
    }

    /// Renders a batch. `jitter` (training) shifts each ray's samples by a random fraction of a
    /// step; without it samples sit at fixed positions.
    pub fn render(
        &self,
        rays: &RayBatch,
        jitter: Option<&mut dyn rand::RngCore>,
        with_background: bool,
    ) -> candle_core::Result<Rendered> {
        let r = rays.len();
        let nf = self.render.foreground_samples;
        let nb = if with_background {
            self.render.background_samples
        } else {
            0
        };
        let mut offsets = vec![0.5f32; r * (1 + nb)];
        if let Some(rng) = jitter {
            for o in &mut offsets {
                *o = rng.random_range(0.0..1.0);
            }
        }
        let mut fg_points = Vec::with_capacity(r * (nf + 1) * 3);
        let mut bg_points = Vec::with_capacity(r * nb * 3);
        let mut bg_deltas = Vec::with_capacity(r * nb);
        let dirs_sh = spherical_harmonics(&rays.directions);
        for i in 0..r {
            let (o, d) = (rays.origins[i], rays.directions[i]);
            let step = (rays.far[i] - rays.near[i]) / nf as f32;
            let shift = offsets[i * (1 + nb)] - 0.5;
            for k in 0..=nf {
                let t = rays.near[i] + step * (k as f32 + shift);
                fg_points.extend_from_slice(&[o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]);
            }
            if nb > 0 {
                let exit = rays.exit[i].max(1e-3);
                let span = 1.0 - self.render.background_near_fraction;
                let ts: Vec<f32> = (0..nb)
                    .map(|k| {
                        let u = (k as f32 + offsets[i * (1 + nb) + 1 + k]) / nb as f32 * span;
                        exit / (1.0 - u)
                    })
                    .collect();
                for (k, &t) in ts.iter().enumerate() {
                    let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                    bg_points.extend_from_slice(&self.domain.contract(p));
                    let delta = if k + 1 < nb { ts[k + 1] - t } else { 1e4 };
                    bg_deltas.push(delta);
                }
            }
        }
        let device = &self.device;
        let fg_points = Tensor::from_vec(fg_points, (r * (nf + 1), 3), device)?;
        let (sdf, feature) = self.foreground.geometry(&fg_points)?;
        let sdf = sdf.reshape((r, nf + 1))?;
        let inv_s = self.foreground.inv_s()?;
        let cdf = candle_nn::ops::sigmoid(&sdf.broadcast_mul(&inv_s)?)?;
        let prev = cdf.narrow(1, 0, nf)?;
        let next = cdf.narrow(1, 1, nf)?;
        let fg_alpha = ((&prev - &next)? / (&prev + 1e-5)?)?.clamp(0.0, 1.0)?;
        let features = feature.dim(1)?;
        let fg_feature = feature
            .reshape((r, nf + 1, features))?
            .narrow(1, 0, nf)?
            .reshape((r * nf, features))?;
        let sh = Tensor::from_vec(dirs_sh, (r, 1, SH_DIM), device)?;
        let fg_sh = sh
            .broadcast_as((r, nf, SH_DIM))?
            .reshape((r * nf, SH_DIM))?;
        let fg_rgb = self
            .foreground
            .color(&fg_feature, &fg_sh)?
            .reshape((r, nf, 3))?;
        let (alpha, rgb) = if nb > 0 {
            let bg_points = Tensor::from_vec(bg_points, (r * nb, 3), device)?;
            let bg_sh = sh
                .broadcast_as((r, nb, SH_DIM))?
                .reshape((r * nb, SH_DIM))?;
            let (density, bg_rgb) = self.background.forward(&bg_points, &bg_sh)?;
            let deltas = Tensor::from_vec(bg_deltas, r * nb, device)?;
            let bg_alpha = (1.0 - (density * deltas)?.neg()?.exp()?)?.reshape((r, nb))?;
            (
                Tensor::cat(&[&fg_alpha, &bg_alpha], 1)?,
                Tensor::cat(&[&fg_rgb, &bg_rgb.reshape((r, nb, 3))?], 1)?,
            )
        } else {
            (fg_alpha, fg_rgb)
        };
        Ok(Rendered {
            composite: composite(&alpha, &rgb, nf)?,
        })
    }

    /// Foreground opacity of each ray, without gradients.
    pub fn foreground_opacity(&self, rays: &RayBatch) -> candle_core::Result<Vec<f32>> {
        if rays.is_empty() {
            return Ok(Vec::new());
        }
        let rendered = self.render(rays, None, false)?;
        rendered
            .composite
            .narrow(1, FOREGROUND_OPACITY, 1)?
            .squeeze(1)?
            .detach()
            .to_vec1()
    }

    /// The SDF at normalised points, without gradients, in batches.
    pub fn sdf_values(&self, points: &[[f32; 3]], batch: usize) -> candle_core::Result<Vec<f32>> {
        let mut out = Vec::with_capacity(points.len());
        for chunk in points.chunks(batch.max(1)) {
            let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
            let t = Tensor::from_vec(flat, (chunk.len(), 3), &self.device)?;
            out.extend(self.foreground.sdf(&t)?.detach().to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Colours of the foreground at normalised points seen from `directions`, no gradients.
    pub fn colors(
        &self,
        points: &[[f32; 3]],
        directions: &[[f32; 3]],
        batch: usize,
    ) -> candle_core::Result<Vec<[f32; 3]>> {
        let mut out = Vec::with_capacity(points.len());
        for (p, d) in points
            .chunks(batch.max(1))
            .zip(directions.chunks(batch.max(1)))
        {
            let flat: Vec<f32> = p.iter().flatten().copied().collect();
            let t = Tensor::from_vec(flat, (p.len(), 3), &self.device)?;
            let (_, feature) = self.foreground.geometry(&t)?;
            let sh = Tensor::from_vec(spherical_harmonics(d), (d.len(), SH_DIM), &self.device)?;
            let c: Vec<Vec<f32>> = self.foreground.color(&feature, &sh)?.detach().to_vec2()?;
            out.extend(c.into_iter().map(|v| [v[0], v[1], v[2]]));
        }
        Ok(out)
    }
}
