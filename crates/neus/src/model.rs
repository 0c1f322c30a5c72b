//! The decomposed scene model and its volume renderer.
//!
//! A ray's foreground samples are `N + 1` points evenly spaced over its occupied span inside
//! the domain; the `N` intervals between them get NeuS's discrete opacity
//! `α = max((Φ(sᵢ) − Φ(sᵢ₊₁)) / Φ(sᵢ), 0)` with `Φ` the logistic of inverse scale `inv_s`
//! (no normals needed). Ground samples, when the model has a ground field, are evenly spaced
//! over the ray's span in the ground slab and merged with the foreground's by depth.
//! Background samples start where the ray leaves the domain, evenly spaced in inverse
//! distance, in contracted coordinates.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::composite::{ForegroundSamples, MIN_TRANSMITTANCE, composite_with};
use crate::field::{
    BackgroundField, FieldConfig, ForegroundField, GroundField, SH_DIM, init_rng,
    spherical_harmonics,
};
use crate::hashgrid::HashGrid;
use crate::scene::{Domain, GroundSlab, OccupancyGrid};

mod ground;

pub use ground::GroundLayout;
use ground::GroundSampling;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderConfig {
    /// Foreground intervals per ray.
    pub foreground_samples: usize,
    /// Background samples per ray.
    pub background_samples: usize,
    /// Background samples reach `1 / near_fraction` times the exit distance.
    pub background_near_fraction: f32,
    /// Ground samples per ray that crosses the ground slab.
    #[serde(default = "default_ground_samples")]
    pub ground_samples: usize,
    /// The occupancy grid marks only the bands around the surface, not the inside, so that
    /// foreground samples skip the object's interior (off in models written before it).
    #[serde(default)]
    pub hollow_occupancy: bool,
}

fn default_ground_samples() -> usize {
    16
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            foreground_samples: 64,
            background_samples: 24,
            background_near_fraction: 1e-3,
            ground_samples: default_ground_samples(),
            hollow_occupancy: true,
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
    /// The occupied stretches of every ray, one after the other; ray `i`'s are
    /// `runs[run_start[i]..run_start[i + 1]]` (`run_start` has one entry more than rays).
    runs: Vec<(f32, f32)>,
    run_start: Vec<u32>,
    /// Total length of each ray's runs.
    occupied: Vec<f32>,
}

impl RayBatch {
    pub fn len(&self) -> usize {
        self.origins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.origins.is_empty()
    }

    /// Adds a ray that meets the domain; its foreground samples go to the occupied cells
    /// along it (a ray that meets none gets a zero-length span at its exit, so its
    /// foreground is empty).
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
        if self.run_start.is_empty() {
            self.run_start.push(0);
        }
        let mut runs = occupancy.runs(origin, direction, enter, exit);
        if runs.is_empty() {
            runs.push((exit, exit));
        }
        self.origins.push(origin);
        self.directions.push(direction);
        self.near.push(runs[0].0);
        self.far.push(runs[runs.len() - 1].1);
        self.exit.push(exit);
        self.occupied.push(runs.iter().map(|(a, b)| b - a).sum());
        self.runs.extend(runs);
        self.run_start.push(self.runs.len() as u32);
        true
    }

    /// Depth of ray `i` at `x` foreground steps from the start of its first run, of `samples`
    /// steps over all of its runs: the gaps between runs take no steps. Before the first
    /// run and after the last the depth goes on at the same rate.
    pub fn foreground_depth(&self, i: usize, x: f32, samples: usize) -> f32 {
        let runs = &self.runs[self.run_start[i] as usize..self.run_start[i + 1] as usize];
        let mut u = x * self.occupied[i] / samples as f32;
        if u <= 0.0 {
            return runs[0].0 + u;
        }
        for &(a, b) in runs {
            if u <= b - a {
                return a + u;
            }
            u -= b - a;
        }
        runs[runs.len() - 1].1 + u
    }
}

/// `foreground` for rows of `front` samples followed by `extra` that are not the foreground's.
fn widen(
    foreground: ForegroundSamples,
    rays: usize,
    front: usize,
    extra: usize,
) -> ForegroundSamples {
    match foreground {
        ForegroundSamples::Marked(marks) if extra > 0 => {
            let mut wide = Vec::with_capacity(rays * (front + extra));
            for row in marks.chunks(front) {
                wide.extend_from_slice(row);
                wide.extend(std::iter::repeat_n(false, extra));
            }
            ForegroundSamples::Marked(Arc::new(wide))
        }
        other => other,
    }
}

/// `count` sample offsets in [0, 1): drawn from `jitter`, else all 0.5.
fn sample_offsets(count: usize, jitter: Option<&mut dyn rand::RngCore>) -> Vec<f32> {
    let mut offsets = vec![0.5f32; count];
    if let Some(rng) = jitter {
        for o in &mut offsets {
            *o = rng.random_range(0.0..1.0);
        }
    }
    offsets
}

/// The foreground samples in front of a transmittance of [`MIN_TRANSMITTANCE`], as indices
/// into the flattened `(rays, nf)` alpha, and the rays whose transmittance is still above it
/// behind their foreground.
fn visible_samples(
    fg_alpha: &Tensor,
    rays: usize,
    nf: usize,
) -> candle_core::Result<(Vec<u32>, Vec<u32>)> {
    let alpha_values: Vec<f32> = fg_alpha.detach().flatten_all()?.to_vec1()?;
    let mut kept_samples: Vec<u32> = Vec::with_capacity(rays * nf);
    let mut open_rays: Vec<u32> = Vec::with_capacity(rays);
    for i in 0..rays {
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
    Ok((kept_samples, open_rays))
}

/// The opacity `1 − exp(−σ δ)` of intervals of lengths `deltas` in a field of `density`.
fn interval_alpha(density: Tensor, deltas: Tensor) -> candle_core::Result<Tensor> {
    1.0 - (density * deltas)?.neg()?.exp()?
}

/// `values` of shape `(n, ...)` put at rows `idx` of zeros of shape `(rows, ...)`.
fn scatter_rows(values: &Tensor, idx: &Tensor, rows: usize) -> candle_core::Result<Tensor> {
    let mut shape = values.dims().to_vec();
    shape[0] = rows;
    Tensor::zeros(shape, values.dtype(), values.device())?.index_add(idx, values, 0)
}

/// Where [`SceneModel::sample_layout`] puts a batch's samples: each ray's `nf + 1` foreground
/// sample ends (flat, normalised), its `nb` contracted background points and their intervals'
/// lengths, and with a ground field its ground samples.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleLayout {
    pub foreground_points: Vec<f32>,
    pub background_points: Vec<f32>,
    pub background_deltas: Vec<f32>,
    pub ground: Option<GroundLayout>,
}

/// What rendering a batch gives: `(rays, 5)` as the composite op's output, and the SDF at
/// the extra points given to [`SceneModel::render_with`].
pub struct Rendered {
    pub composite: Tensor,
    pub extra_sdf: Option<Tensor>,
}

pub struct SceneModel {
    pub varmap: VarMap,
    pub foreground: ForegroundField,
    pub background: BackgroundField,
    /// The ground field and the slab it covers.
    pub ground: Option<(GroundField, GroundSlab)>,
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
        let ground = match &field.ground {
            Some(config) if render.ground_samples > 0 => Some((
                GroundField::new(config, &varmap, device, &mut rng)?,
                domain.ground_slab(config.height_fraction),
            )),
            _ => None,
        };
        Ok(Self {
            varmap,
            foreground,
            background,
            ground,
            domain,
            render,
            device: device.clone(),
        })
    }

    /// The hash grids with the names of their tables' variables.
    pub(crate) fn hash_grids_mut(&mut self) -> Vec<(&'static str, &mut HashGrid)> {
        let mut grids = vec![
            ("fg.grid.table", self.foreground.grid_mut()),
            ("bg.grid.table", self.background.grid_mut()),
        ];
        if let Some((ground, _)) = &mut self.ground {
            grids.push(("ground.grid.table", ground.grid_mut()));
        }
        grids
    }

    /// Foreground sample points of each ray (`nf + 1` per ray), shifted by `shifts` of a step.
    fn foreground_points(&self, rays: &RayBatch, shifts: &[f32]) -> Vec<f32> {
        let nf = self.render.foreground_samples;
        let mut points = Vec::with_capacity(rays.len() * (nf + 1) * 3);
        for (i, shift) in shifts.iter().enumerate().take(rays.len()) {
            let (o, d) = (rays.origins[i], rays.directions[i]);
            for k in 0..=nf {
                let t = rays.foreground_depth(i, k as f32 + shift, nf);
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
        self.render_with(rays, jitter, None)
    }

    /// [`SceneModel::render`], also evaluating the SDF at `extra` points `(m, 3)` in the same
    /// pass over the foreground network: one pass, so one gradient of its tables and weights
    /// to accumulate in the backward instead of one per evaluation.
    pub fn render_with(
        &self,
        rays: &RayBatch,
        jitter: Option<&mut dyn rand::RngCore>,
        extra: Option<&Tensor>,
    ) -> candle_core::Result<Rendered> {
        let r = rays.len();
        let nf = self.render.foreground_samples;
        let nb = self.render.background_samples;
        let ng = if self.ground.is_some() {
            self.render.ground_samples
        } else {
            0
        };
        // Per ray: the foreground's shift, then the background's and the ground's offsets.
        let stride = 1 + nb + ng;
        let offsets = sample_offsets(r * stride, jitter);
        let shifts: Vec<f32> = (0..r).map(|i| offsets[i * stride] - 0.5).collect();
        let (sdf, feature, extra_sdf) = self.foreground_geometry(rays, &shifts, extra)?;
        let fg_alpha = self.foreground_alpha(&sdf, r)?;
        let (kept_samples, open_rays) = visible_samples(&fg_alpha, r, nf)?;
        let sh = Tensor::from_vec(
            spherical_harmonics(&rays.directions),
            (r, 1, SH_DIM),
            &self.device,
        )?;
        let fg_rgb = self.foreground_rgb(&feature, &sh, &kept_samples, r)?;

        let ground = GroundSampling {
            shifts: &shifts,
            offsets: &offsets,
            stride,
            first_offset: 1 + nb,
        };
        let (front_alpha, front_rgb, foreground) =
            match self.merge_ground(rays, &ground, &sh, &fg_alpha, &fg_rgb)? {
                Some(merged) => merged,
                None => (fg_alpha, fg_rgb, ForegroundSamples::Leading(nf)),
            };
        let front = front_alpha.dim(1)?;

        let (alpha, rgb) = if nb == 0 {
            (front_alpha, front_rgb)
        } else {
            let (bg_alpha, bg_rgb) = if open_rays.is_empty() {
                (
                    Tensor::zeros((r, nb), front_alpha.dtype(), &self.device)?,
                    Tensor::zeros((r, nb, 3), front_rgb.dtype(), &self.device)?,
                )
            } else {
                self.background(rays, open_rays, &offsets, stride)?
            };
            (
                Tensor::cat(&[&front_alpha, &bg_alpha], 1)?,
                Tensor::cat(&[&front_rgb, &bg_rgb], 1)?,
            )
        };
        Ok(Rendered {
            composite: composite_with(&alpha, &rgb, widen(foreground, r, front, nb))?,
            extra_sdf,
        })
    }

    /// The SDF and the geometry feature at the foreground samples of `rays` (shifted by
    /// `shifts` of a step), and the SDF at the `extra` points, all in one pass.
    fn foreground_geometry(
        &self,
        rays: &RayBatch,
        shifts: &[f32],
        extra: Option<&Tensor>,
    ) -> candle_core::Result<(Tensor, Tensor, Option<Tensor>)> {
        let nf = self.render.foreground_samples;
        let n_fg = rays.len() * (nf + 1);
        let fg_points = Tensor::from_vec(
            self.foreground_points(rays, shifts),
            (n_fg, 3),
            &self.device,
        )?;
        match extra {
            Some(extra) => {
                let m = extra.dim(0)?;
                let (sdf, feature) = self
                    .foreground
                    .geometry(&Tensor::cat(&[&fg_points, extra], 0)?)?;
                Ok((
                    sdf.narrow(0, 0, n_fg)?,
                    feature.narrow(0, 0, n_fg)?,
                    Some(sdf.narrow(0, n_fg, m)?),
                ))
            }
            None => {
                let (sdf, feature) = self.foreground.geometry(&fg_points)?;
                Ok((sdf, feature, None))
            }
        }
    }

    /// The foreground's colour `(r, nf, 3)` of its samples in `kept` (flat indices into
    /// `(r, nf)`), zero elsewhere, from the geometry feature at the samples and `sh`, the
    /// spherical harmonics `(r, 1, SH_DIM)` of each ray's direction.
    fn foreground_rgb(
        &self,
        feature: &Tensor,
        sh: &Tensor,
        kept: &[u32],
        r: usize,
    ) -> candle_core::Result<Tensor> {
        let nf = self.render.foreground_samples;
        let features = feature.dim(1)?;
        let fg_feature = feature
            .reshape((r, nf + 1, features))?
            .narrow(1, 0, nf)?
            .reshape((r * nf, features))?;
        let fg_sh = sh
            .broadcast_as((r, nf, SH_DIM))?
            .reshape((r * nf, SH_DIM))?;
        let rgb = if kept.len() == r * nf {
            self.foreground.color(&fg_feature, &fg_sh)?
        } else {
            let idx = Tensor::from_vec(kept.to_vec(), kept.len(), &self.device)?;
            let colors = self.foreground.color(
                &fg_feature.index_select(&idx, 0)?,
                &fg_sh.index_select(&idx, 0)?,
            )?;
            scatter_rows(&colors, &idx, r * nf)?
        };
        rgb.reshape((r, nf, 3))
    }

    /// The background's alpha `(r, nb)` and colour `(r, nb, 3)` of the rays in `open_rays`,
    /// zero for the others.
    fn background(
        &self,
        rays: &RayBatch,
        open_rays: Vec<u32>,
        offsets: &[f32],
        stride: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (r, nb) = (rays.len(), self.render.background_samples);
        let open = open_rays.len();
        let device = &self.device;
        let (bg_points, bg_deltas, bg_dirs) =
            self.background_samples(rays, &open_rays, offsets, stride);
        let bg_points = Tensor::from_vec(bg_points, (open * nb, 3), device)?;
        let bg_sh = Tensor::from_vec(spherical_harmonics(&bg_dirs), (open, 1, SH_DIM), device)?
            .broadcast_as((open, nb, SH_DIM))?
            .reshape((open * nb, SH_DIM))?;
        let (density, bg_rgb) = self.background.forward(&bg_points, &bg_sh)?;
        let deltas = Tensor::from_vec(bg_deltas, open * nb, device)?;
        let bg_alpha = interval_alpha(density, deltas)?.reshape((open, nb))?;
        let bg_rgb = bg_rgb.reshape((open, nb, 3))?;
        if open == r {
            Ok((bg_alpha, bg_rgb))
        } else {
            let idx = Tensor::from_vec(open_rays, open, device)?;
            Ok((
                scatter_rows(&bg_alpha, &idx, r)?,
                scatter_rows(&bg_rgb, &idx, r)?,
            ))
        }
    }

    /// The background samples of the rays in `open_rays`: from where each leaves the domain,
    /// evenly spaced in inverse distance (shifted by its offsets), as contracted points, the
    /// lengths of their intervals (the last one long) and one direction per ray.
    fn background_samples(
        &self,
        rays: &RayBatch,
        open_rays: &[u32],
        offsets: &[f32],
        stride: usize,
    ) -> (Vec<f32>, Vec<f32>, Vec<[f32; 3]>) {
        let nb = self.render.background_samples;
        let open = open_rays.len();
        let mut bg_points = Vec::with_capacity(open * nb * 3);
        let mut bg_deltas = Vec::with_capacity(open * nb);
        let mut bg_dirs = Vec::with_capacity(open);
        let span = 1.0 - self.render.background_near_fraction;
        for &i in open_rays {
            let i = i as usize;
            let (o, d) = (rays.origins[i], rays.directions[i]);
            bg_dirs.push(d);
            let exit = rays.exit[i].max(1e-3);
            let ts: Vec<f32> = (0..nb)
                .map(|k| {
                    let u = (k as f32 + offsets[i * stride + 1 + k]) / nb as f32 * span;
                    exit / (1.0 - u)
                })
                .collect();
            for (k, &t) in ts.iter().enumerate() {
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                bg_points.extend_from_slice(&self.domain.contract(p));
                bg_deltas.push(if k + 1 < nb { ts[k + 1] - t } else { 1e4 });
            }
        }
        (bg_points, bg_deltas, bg_dirs)
    }

    /// The ground field's opacity over one of its sample steps at normalised `points`, those
    /// outside its slab left out; None without a ground field or when none is inside.
    pub fn ground_opacity(&self, points: &[[f32; 3]]) -> candle_core::Result<Option<Tensor>> {
        let (Some((field, _)), Some((unit, step))) =
            (&self.ground, self.ground_unit_points(points))
        else {
            return Ok(None);
        };
        if unit.is_empty() {
            return Ok(None);
        }
        let n = unit.len() / 3;
        let density = field.density(&Tensor::from_vec(unit, (n, 3), &self.device)?)?;
        Ok(Some((1.0 - (density * f64::from(step))?.neg()?.exp()?)?))
    }

    /// The samples [`SceneModel::render`] places for `rays` with `jitter` (drawn in the same
    /// order, so that a renderer elsewhere given them renders what `render` renders with a
    /// generator in the same state), with the background's for every ray, open or not.
    pub fn sample_layout(
        &self,
        rays: &RayBatch,
        jitter: Option<&mut dyn rand::RngCore>,
    ) -> SampleLayout {
        let r = rays.len();
        let nb = self.render.background_samples;
        let ng = if self.ground.is_some() {
            self.render.ground_samples
        } else {
            0
        };
        let stride = 1 + nb + ng;
        let offsets = sample_offsets(r * stride, jitter);
        let shifts: Vec<f32> = (0..r).map(|i| offsets[i * stride] - 0.5).collect();
        let all: Vec<u32> = (0..r as u32).collect();
        let (background_points, background_deltas, _) =
            self.background_samples(rays, &all, &offsets, stride);
        let ground = self.ground_layout(
            rays,
            &GroundSampling {
                shifts: &shifts,
                offsets: &offsets,
                stride,
                first_offset: 1 + nb,
            },
        );
        SampleLayout {
            foreground_points: self.foreground_points(rays, &shifts),
            background_points,
            background_deltas,
            ground,
        }
    }

    /// The points [`SceneModel::foreground_opacity`] evaluates the SDF at: `nf + 1` per ray,
    /// front to back, flat (`foreground_samples` is `nf`).
    pub fn opacity_points(&self, rays: &RayBatch) -> Vec<f32> {
        self.foreground_points(rays, &vec![0.0; rays.len()])
    }

    /// The normalised `points` inside the ground's slab, in its unit cube (flat), as
    /// [`SceneModel::ground_opacity`] evaluates them, and the length of one of its sample
    /// steps; None without a ground field.
    pub fn ground_unit_points(&self, points: &[[f32; 3]]) -> Option<(Vec<f32>, f32)> {
        let (_, slab) = self.ground.as_ref()?;
        let unit = points
            .iter()
            .map(|p| slab.to_unit(*p))
            .filter(|u| u.iter().all(|v| (0.0..=1.0).contains(v)))
            .flatten()
            .collect();
        Some((
            unit,
            slab.height() / self.render.ground_samples.max(1) as f32,
        ))
    }

    /// Foreground opacity of each ray, without gradients: the SDF network alone.
    pub fn foreground_opacity(&self, rays: &RayBatch) -> candle_core::Result<Vec<f32>> {
        if rays.is_empty() {
            return Ok(Vec::new());
        }
        let r = rays.len();
        let nf = self.render.foreground_samples;
        let points = Tensor::from_vec(self.opacity_points(rays), (r * (nf + 1), 3), &self.device)?;
        let sdf = self.foreground.sdf(&points)?.detach();
        let alpha: Vec<f32> = self.foreground_alpha(&sdf, r)?.flatten_all()?.to_vec1()?;
        Ok(alpha
            .chunks(nf)
            .map(|a| 1.0 - a.iter().fold(1.0f32, |t, a| t * (1.0 - a)))
            .collect())
    }

    /// Re-marks `grid` from the current SDF: cells within a cell diagonal (or four inverse
    /// scales, whichever is wider) of the surface, and unless the occupancy is hollow those
    /// inside it.
    pub fn mark_occupancy(&self, grid: &mut OccupancyGrid) -> candle_core::Result<()> {
        let sdf = self.sdf_values(&grid.cell_centers(), 65_536)?;
        let inv_s = self.foreground.inv_s()?.to_vec1::<f32>()?[0];
        let threshold = grid.cell_diagonal().max(4.0 / inv_s);
        grid.update(&sdf, threshold, self.render.hollow_occupancy);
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

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::composite::{FOREGROUND_OPACITY, OPACITY};
    use crate::hashgrid::HashGridConfig;
    use crate::ops::tests::max_difference;

    fn small_field() -> FieldConfig {
        let grid = HashGridConfig {
            levels: 4,
            log2_table_size: 12,
            base_resolution: 8,
            finest_resolution: 64,
            ..HashGridConfig::default()
        };
        FieldConfig {
            grid: grid.clone(),
            background_grid: grid,
            ..FieldConfig::default()
        }
    }

    /// Rays from above the domain: half go straight through the middle (crossing the ground
    /// slab), half are aimed over the domain's top and miss the slab.
    fn rays(domain: &Domain, occupancy: &OccupancyGrid) -> RayBatch {
        let mut batch = RayBatch::default();
        for k in 0..8 {
            let x = -0.6 + 0.15 * k as f32;
            let down = [0.1 * x, 0.05, -1.0f32];
            let n = (down[0] * down[0] + down[1] * down[1] + down[2] * down[2]).sqrt();
            assert!(batch.push(domain, occupancy, [x, 0.0, 3.0], down.map(|v| v / n)));
            let across = [1.0f32, 0.0, 0.0];
            assert!(batch.push(domain, occupancy, [-3.0, 0.1 * x, 0.9], across));
        }
        batch
    }

    #[test]
    fn foreground_samples_skip_the_gaps_between_occupied_runs() {
        let domain =
            Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
        let mut occupancy = OccupancyGrid::full(32, &domain);
        let sdf: Vec<f32> = occupancy
            .cell_centers()
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.6)
            .collect();
        occupancy.update(&sdf, occupancy.cell_diagonal(), true);
        let mut batch = RayBatch::default();
        assert!(batch.push(&domain, &occupancy, [-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]));
        assert!(batch.push(&domain, &occupancy, [-3.0, 0.97, 0.97], [1.0, 0.0, 0.0]));
        let runs = occupancy.runs([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], 2.0, 4.0);
        assert_eq!(runs.len(), 2);
        let n = 16;
        let depths: Vec<f32> = (0..=n)
            .map(|k| batch.foreground_depth(0, k as f32, n))
            .collect();
        assert!((depths[0] - runs[0].0).abs() < 1e-5 && (depths[n] - runs[1].1).abs() < 1e-5);
        assert!(depths.windows(2).all(|w| w[1] >= w[0]), "{depths:?}");
        for t in &depths {
            assert!(
                runs.iter().any(|(a, b)| *t >= a - 1e-5 && *t <= b + 1e-5),
                "{t} {runs:?}"
            );
        }
        // Equal steps on either side of the gap, so the two bands share the samples by length.
        let inside = |t: f32| t >= runs[0].0 - 1e-5 && t <= runs[0].1 + 1e-5;
        let front = depths.iter().filter(|t| inside(**t)).count();
        let share = (runs[0].1 - runs[0].0) / batch.occupied[0];
        assert!(
            (front as f32 / (n + 1) as f32 - share).abs() < 0.1,
            "{front} {share}"
        );
        // Before the first run and after the last, depths go on at the same rate.
        let step = batch.occupied[0] / n as f32;
        assert!((batch.foreground_depth(0, -0.5, n) - (runs[0].0 - 0.5 * step)).abs() < 1e-5);
        assert!(
            (batch.foreground_depth(0, n as f32 + 0.5, n) - (runs[1].1 + 0.5 * step)).abs() < 1e-5
        );
        // A ray through no occupied cell samples nothing but its exit.
        assert_eq!(batch.near[1], batch.far[1]);
        assert_eq!(batch.foreground_depth(1, 3.0, n), batch.exit[1]);
    }

    #[test]
    fn the_ground_field_darkens_only_the_rays_through_its_slab() {
        let domain =
            Domain::from_bounds(Vector3::new(-1.0, -1.0, 0.0), Vector3::new(1.0, 1.0, 2.0));
        let render = RenderConfig {
            foreground_samples: 24,
            background_samples: 8,
            ..RenderConfig::default()
        };
        let with =
            SceneModel::new(&small_field(), render.clone(), domain, &Device::Cpu, 3).unwrap();
        let without_field = FieldConfig {
            ground: None,
            ..small_field()
        };
        let without = SceneModel::new(&without_field, render, domain, &Device::Cpu, 3).unwrap();
        assert!(with.ground.is_some() && without.ground.is_none());
        // The ground field starts nearly transparent; make it dense so that it shows.
        for (name, var) in with.varmap.data().lock().unwrap().iter() {
            if name == "ground.density.1.bias" {
                let mut bias = vec![0f32; var.dims1().unwrap()];
                bias[0] = 6.0;
                var.set(&Tensor::new(bias, &Device::Cpu).unwrap()).unwrap();
            }
        }
        let occupancy = OccupancyGrid::full(16, &domain);
        let batch = rays(&domain, &occupancy);
        let a: Vec<Vec<f32>> = with
            .render(&batch, None)
            .unwrap()
            .composite
            .to_vec2()
            .unwrap();
        let b: Vec<Vec<f32>> = without
            .render(&batch, None)
            .unwrap()
            .composite
            .to_vec2()
            .unwrap();
        for (i, (a, b)) in a.iter().zip(&b).enumerate() {
            if i % 2 == 1 {
                for k in 0..5 {
                    assert!(
                        (a[k] - b[k]).abs() < 1e-6,
                        "ray {i} misses the slab: {a:?} vs {b:?}"
                    );
                }
            } else {
                assert!(
                    a[FOREGROUND_OPACITY] <= b[FOREGROUND_OPACITY] + 1e-6,
                    "{a:?} vs {b:?}"
                );
                assert!(a[OPACITY] >= b[OPACITY] - 1e-6, "{a:?} vs {b:?}");
                assert!(a[OPACITY] > 0.99, "a dense ground stops the ray: {a:?}");
            }
        }
        assert!(
            a.iter()
                .zip(&b)
                .step_by(2)
                .any(|(a, b)| (a[0] - b[0]).abs() > 1e-3),
            "the ground's colour shows"
        );

        let loss = with
            .render(&batch, None)
            .unwrap()
            .composite
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let data = with.varmap.data().lock().unwrap();
        let table = grads.get(data["ground.grid.table"].as_tensor()).unwrap();
        let magnitude: f32 = table.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(magnitude > 0.0, "the ground's table learns");
    }

    #[test]
    fn extra_points_share_the_rendering_pass_and_change_nothing_else() {
        let domain =
            Domain::from_bounds(Vector3::new(-1.0, -1.0, 0.0), Vector3::new(1.0, 1.0, 2.0));
        let render = RenderConfig {
            foreground_samples: 24,
            background_samples: 8,
            ..RenderConfig::default()
        };
        let model = SceneModel::new(&small_field(), render, domain, &Device::Cpu, 5).unwrap();
        let occupancy = OccupancyGrid::full(16, &domain);
        let batch = rays(&domain, &occupancy);
        let extra = Tensor::new(
            &[
                [0.1f32, 0.2, -0.3],
                [0.5, -0.5, 0.4],
                [0.0, 0.0, 0.0],
                [-0.9, 0.7, 0.9],
            ],
            &Device::Cpu,
        )
        .unwrap();
        let plain = model.render(&batch, None).unwrap();
        assert!(plain.extra_sdf.is_none());
        let shared = model.render_with(&batch, None, Some(&extra)).unwrap();
        assert!(max_difference(&plain.composite, &shared.composite) < 1e-5);
        let sdf = shared.extra_sdf.unwrap();
        assert_eq!(sdf.dims(), [4]);
        let alone = model.foreground.sdf(&extra).unwrap();
        assert!(max_difference(&sdf, &alone) < 1e-5);
    }

    #[test]
    fn ground_opacity_is_only_evaluated_inside_the_slab() {
        let domain =
            Domain::from_bounds(Vector3::new(-1.0, -1.0, 0.0), Vector3::new(1.0, 1.0, 2.0));
        let model = SceneModel::new(
            &small_field(),
            RenderConfig::default(),
            domain,
            &Device::Cpu,
            1,
        )
        .unwrap();
        let above = [[0.0f32, 0.0, 0.5], [0.2, 0.1, 0.9]];
        assert!(model.ground_opacity(&above).unwrap().is_none());
        let mixed = [[0.0f32, 0.0, -0.97], [0.2, 0.1, 0.9], [0.5, -0.5, -0.93]];
        let opacity: Vec<f32> = model
            .ground_opacity(&mixed)
            .unwrap()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(opacity.len(), 2);
        assert!(
            opacity.iter().all(|o| (0.0..1.0).contains(o)),
            "{opacity:?}"
        );
    }
}
