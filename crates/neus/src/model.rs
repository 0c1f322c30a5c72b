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

use crate::composite::composite;
use crate::field::{
    BackgroundField, FieldConfig, ForegroundField, SH_DIM, init_rng, spherical_harmonics,
};
use crate::scene::{Domain, OccupancyGrid};

/// Transmittance below which the rest of a ray is not evaluated.
const MIN_TRANSMITTANCE: f32 = 1e-3;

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

/// What rendering a batch gives: `(rays, 5)` as the composite op's output.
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

    /// Foreground sample points of each ray (`nf + 1` per ray), shifted by `shifts` of a step.
    fn foreground_points(&self, rays: &RayBatch, shifts: &[f32]) -> Vec<f32> {
        let nf = self.render.foreground_samples;
        let mut points = Vec::with_capacity(rays.len() * (nf + 1) * 3);
        for (i, shift) in shifts.iter().enumerate().take(rays.len()) {
            let (o, d) = (rays.origins[i], rays.directions[i]);
            let step = (rays.far[i] - rays.near[i]) / nf as f32;
            for k in 0..=nf {
                let t = rays.near[i] + step * (k as f32 + shift);
                points.extend_from_slice(&[o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]);
            }
        }
        points
    }

    /// NeuS's discrete opacity of the `nf` intervals of each ray from the SDF at their ends.
    fn foreground_alpha(&self, sdf: &Tensor, rays: usize) -> candle_core::Result<Tensor> {
        let nf = self.render.foreground_samples;
        let sdf = sdf.reshape((rays, nf + 1))?;
        let inv_s = self.foreground.inv_s()?;
        let cdf = candle_nn::ops::sigmoid(&sdf.broadcast_mul(&inv_s)?)?;
        let prev = cdf.narrow(1, 0, nf)?;
        let next = cdf.narrow(1, 1, nf)?;
        ((&prev - &next)? / (&prev + 1e-5)?)?.clamp(0.0, 1.0)
    }

    /// Renders a batch. `jitter` (training) shifts each ray's samples by a random fraction of a
    /// step; without it samples sit at fixed positions. Samples behind an opaque foreground
    /// change neither the colour nor any gradient, so their colour is not evaluated, nor the
    /// background of a ray the foreground saturates.
    pub fn render(
        &self,
        rays: &RayBatch,
        jitter: Option<&mut dyn rand::RngCore>,
    ) -> candle_core::Result<Rendered> {
        let r = rays.len();
        let nf = self.render.foreground_samples;
        let nb = self.render.background_samples;
        let mut offsets = vec![0.5f32; r * (1 + nb)];
        if let Some(rng) = jitter {
            for o in &mut offsets {
                *o = rng.random_range(0.0..1.0);
            }
        }
        let shifts: Vec<f32> = (0..r).map(|i| offsets[i * (1 + nb)] - 0.5).collect();
        let device = &self.device;
        let fg_points = Tensor::from_vec(
            self.foreground_points(rays, &shifts),
            (r * (nf + 1), 3),
            device,
        )?;
        let (sdf, feature) = self.foreground.geometry(&fg_points)?;
        let fg_alpha = self.foreground_alpha(&sdf, r)?;

        let alpha_values: Vec<f32> = fg_alpha.detach().flatten_all()?.to_vec1()?;
        let mut kept_samples: Vec<u32> = Vec::with_capacity(r * nf);
        let mut open_rays: Vec<u32> = Vec::with_capacity(r);
        for i in 0..r {
            let mut t = 1.0f32;
            for k in 0..nf {
                if t < MIN_TRANSMITTANCE {
                    break;
                }
                kept_samples.push((i * nf + k) as u32);
                t *= 1.0 - alpha_values[i * nf + k];
            }
            if t >= MIN_TRANSMITTANCE {
                open_rays.push(i as u32);
            }
        }

        let features = feature.dim(1)?;
        let fg_feature = feature
            .reshape((r, nf + 1, features))?
            .narrow(1, 0, nf)?
            .reshape((r * nf, features))?;
        let sh = Tensor::from_vec(
            spherical_harmonics(&rays.directions),
            (r, 1, SH_DIM),
            device,
        )?;
        let fg_sh = sh
            .broadcast_as((r, nf, SH_DIM))?
            .reshape((r * nf, SH_DIM))?;
        let fg_rgb = if kept_samples.len() == r * nf {
            self.foreground.color(&fg_feature, &fg_sh)?
        } else {
            let idx = Tensor::from_vec(kept_samples.clone(), kept_samples.len(), device)?;
            let colors = self.foreground.color(
                &fg_feature.index_select(&idx, 0)?,
                &fg_sh.index_select(&idx, 0)?,
            )?;
            Tensor::zeros((r * nf, 3), colors.dtype(), device)?.index_add(&idx, &colors, 0)?
        }
        .reshape((r, nf, 3))?;

        if nb == 0 || open_rays.is_empty() {
            let (alpha, rgb) = if nb == 0 {
                (fg_alpha, fg_rgb)
            } else {
                (
                    Tensor::cat(
                        &[
                            &fg_alpha,
                            &Tensor::zeros((r, nb), fg_alpha.dtype(), device)?,
                        ],
                        1,
                    )?,
                    Tensor::cat(
                        &[&fg_rgb, &Tensor::zeros((r, nb, 3), fg_rgb.dtype(), device)?],
                        1,
                    )?,
                )
            };
            return Ok(Rendered {
                composite: composite(&alpha, &rgb, nf)?,
            });
        }

        let open = open_rays.len();
        let mut bg_points = Vec::with_capacity(open * nb * 3);
        let mut bg_deltas = Vec::with_capacity(open * nb);
        let mut bg_dirs = Vec::with_capacity(open);
        let span = 1.0 - self.render.background_near_fraction;
        for &i in &open_rays {
            let i = i as usize;
            let (o, d) = (rays.origins[i], rays.directions[i]);
            bg_dirs.push(d);
            let exit = rays.exit[i].max(1e-3);
            let ts: Vec<f32> = (0..nb)
                .map(|k| {
                    let u = (k as f32 + offsets[i * (1 + nb) + 1 + k]) / nb as f32 * span;
                    exit / (1.0 - u)
                })
                .collect();
            for (k, &t) in ts.iter().enumerate() {
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                bg_points.extend_from_slice(&self.domain.contract(p));
                bg_deltas.push(if k + 1 < nb { ts[k + 1] - t } else { 1e4 });
            }
        }
        let bg_points = Tensor::from_vec(bg_points, (open * nb, 3), device)?;
        let bg_sh = Tensor::from_vec(spherical_harmonics(&bg_dirs), (open, 1, SH_DIM), device)?
            .broadcast_as((open, nb, SH_DIM))?
            .reshape((open * nb, SH_DIM))?;
        let (density, bg_rgb) = self.background.forward(&bg_points, &bg_sh)?;
        let deltas = Tensor::from_vec(bg_deltas, open * nb, device)?;
        let bg_alpha = (1.0 - (density * deltas)?.neg()?.exp()?)?.reshape((open, nb))?;
        let bg_rgb = bg_rgb.reshape((open, nb, 3))?;
        let (bg_alpha, bg_rgb) = if open == r {
            (bg_alpha, bg_rgb)
        } else {
            let idx = Tensor::from_vec(open_rays, open, device)?;
            (
                Tensor::zeros((r, nb), bg_alpha.dtype(), device)?.index_add(&idx, &bg_alpha, 0)?,
                Tensor::zeros((r, nb, 3), bg_rgb.dtype(), device)?.index_add(&idx, &bg_rgb, 0)?,
            )
        };
        Ok(Rendered {
            composite: composite(
                &Tensor::cat(&[&fg_alpha, &bg_alpha], 1)?,
                &Tensor::cat(&[&fg_rgb, &bg_rgb], 1)?,
                nf,
            )?,
        })
    }

    /// Foreground opacity of each ray, without gradients: the SDF network alone.
    pub fn foreground_opacity(&self, rays: &RayBatch) -> candle_core::Result<Vec<f32>> {
        if rays.is_empty() {
            return Ok(Vec::new());
        }
        let r = rays.len();
        let nf = self.render.foreground_samples;
        let points = Tensor::from_vec(
            self.foreground_points(rays, &vec![0.0; r]),
            (r * (nf + 1), 3),
            &self.device,
        )?;
        let sdf = self.foreground.sdf(&points)?.detach();
        let alpha: Vec<f32> = self.foreground_alpha(&sdf, r)?.flatten_all()?.to_vec1()?;
        Ok(alpha
            .chunks(nf)
            .map(|a| 1.0 - a.iter().fold(1.0f32, |t, a| t * (1.0 - a)))
            .collect())
    }

    /// Re-marks `grid` from the current SDF: cells within a cell diagonal (or four inverse
    /// scales, whichever is wider) of the surface, or inside it.
    pub fn mark_occupancy(&self, grid: &mut OccupancyGrid) -> candle_core::Result<()> {
        let sdf = self.sdf_values(&grid.cell_centers(), 65_536)?;
        let inv_s = self.foreground.inv_s()?.to_vec1::<f32>()?[0];
        let threshold = grid.cell_diagonal().max(4.0 / inv_s);
        grid.update(&sdf, threshold);
        Ok(())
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
