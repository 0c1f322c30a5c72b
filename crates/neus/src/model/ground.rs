//! The ground field's samples and their merge with the foreground's by depth.
//!
//! A ray that crosses the ground slab gets `ng` samples evenly spaced over its span in the
//! slab (up to where it leaves the domain); its foreground and ground samples are then put in
//! one row ordered by depth, with a mark on each foreground sample, so that the compositing
//! counts the SDF's opacity alone as the foreground's.

use std::sync::Arc;

use candle_core::Tensor;

use super::{RayBatch, SceneModel, interval_alpha, scatter_rows};
use crate::composite::ForegroundSamples;
use crate::field::{GroundField, SH_DIM};
use crate::scene::GroundSlab;

/// Where a batch's ground samples sit: each ray's foreground shift, and its row of `offsets`
/// (`stride` per ray) whose ground offsets start at `first_offset`.
pub(super) struct GroundSampling<'a> {
    pub(super) shifts: &'a [f32],
    pub(super) offsets: &'a [f32],
    pub(super) stride: usize,
    pub(super) first_offset: usize,
}

/// The ground samples of a batch: the rays that cross the slab, in order, and for each of them
/// `ng` depths, points in the slab's unit cube and interval lengths.
struct GroundSamples {
    rays: Vec<u32>,
    depths: Vec<f32>,
    unit_points: Vec<f32>,
    deltas: Vec<f32>,
}

/// Where the ground's samples of a batch go, as inputs for a renderer elsewhere (such as the
/// GPU's): per ray, `ng` sample points in the slab's unit
/// cube and their intervals' lengths (zeros for a ray that misses the slab, which `crosses`
/// marks 0), the column of its merged row of `nf + ng` that each of its `nf` foreground then
/// `ng` ground samples goes to, and which columns are the foreground's.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundLayout {
    pub crosses: Vec<f32>,
    pub unit_points: Vec<f32>,
    pub deltas: Vec<f32>,
    pub columns: Vec<u32>,
    pub foreground_columns: Vec<bool>,
}

impl SceneModel {
    /// The [`GroundLayout`] of `rays` sampled as `sampling` says; None without a ground
    /// field.
    pub(super) fn ground_layout(
        &self,
        rays: &RayBatch,
        sampling: &GroundSampling<'_>,
    ) -> Option<GroundLayout> {
        let (_, slab) = self.ground.as_ref()?;
        let (nf, ng) = (self.render.foreground_samples, self.render.ground_samples);
        let r = rays.len();
        let samples = ground_samples(rays, slab, sampling, ng);
        let (order, marks) = depth_order(rays, sampling.shifts, &samples, nf, ng);
        let mut layout = GroundLayout {
            crosses: vec![0.0; r],
            unit_points: vec![0.0; r * ng * 3],
            deltas: vec![0.0; r * ng],
            columns: vec![0; r * (nf + ng)],
            foreground_columns: marks,
        };
        for (g, &i) in samples.rays.iter().enumerate() {
            let i = i as usize;
            layout.crosses[i] = 1.0;
            layout.unit_points[i * ng * 3..(i + 1) * ng * 3]
                .copy_from_slice(&samples.unit_points[g * ng * 3..(g + 1) * ng * 3]);
            layout.deltas[i * ng..(i + 1) * ng]
                .copy_from_slice(&samples.deltas[g * ng..(g + 1) * ng]);
        }
        for (slot, &source) in order.iter().enumerate() {
            let (i, column) = (slot / (nf + ng), (slot % (nf + ng)) as u32);
            let source = source as usize;
            let sample = if source < r * nf {
                source - i * nf
            } else {
                nf + source - r * nf - i * ng
            };
            layout.columns[i * (nf + ng) + sample] = column;
        }
        Some(layout)
    }

    /// The ground field's samples of the rays that cross its slab, merged by depth with the
    /// foreground's: alpha `(r, nf + ng)`, colour `(r, nf + ng, 3)` and which samples are the
    /// foreground's. A ray that misses the slab keeps its foreground samples first, then
    /// empty ones. None without a ground field or when no ray crosses its slab.
    pub(super) fn merge_ground(
        &self,
        rays: &RayBatch,
        sampling: &GroundSampling<'_>,
        sh: &Tensor,
        fg_alpha: &Tensor,
        fg_rgb: &Tensor,
    ) -> candle_core::Result<Option<(Tensor, Tensor, ForegroundSamples)>> {
        let Some((field, slab)) = &self.ground else {
            return Ok(None);
        };
        let (nf, ng) = (self.render.foreground_samples, self.render.ground_samples);
        let samples = ground_samples(rays, slab, sampling, ng);
        if samples.rays.is_empty() {
            return Ok(None);
        }
        let (order, marks) = depth_order(rays, sampling.shifts, &samples, nf, ng);
        let (alpha, rgb) = self.ground_radiance(field, samples, sh, rays.len())?;
        let (alpha, rgb) = gather_in_order(order, fg_alpha, fg_rgb, &alpha, &rgb)?;
        Ok(Some((
            alpha,
            rgb,
            ForegroundSamples::Marked(Arc::new(marks)),
        )))
    }

    /// The ground field's alpha `(r, ng)` and colour `(r, ng, 3)` at `samples`, zero for the
    /// rays that miss the slab; `sh` holds the spherical harmonics `(r, 1, SH_DIM)` of every
    /// ray's direction.
    fn ground_radiance(
        &self,
        field: &GroundField,
        samples: GroundSamples,
        sh: &Tensor,
        r: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let ng = self.render.ground_samples;
        let device = &self.device;
        let gr = samples.rays.len();
        let idx = Tensor::from_vec(samples.rays, gr, device)?;
        let points = Tensor::from_vec(samples.unit_points, (gr * ng, 3), device)?;
        let g_sh = sh
            .index_select(&idx, 0)?
            .broadcast_as((gr, ng, SH_DIM))?
            .reshape((gr * ng, SH_DIM))?;
        let (density, rgb) = field.forward(&points, &g_sh)?;
        let deltas = Tensor::from_vec(samples.deltas, gr * ng, device)?;
        let alpha = interval_alpha(density, deltas)?.reshape((gr, ng))?;
        let rgb = rgb.reshape((gr, ng, 3))?;
        if gr == r {
            Ok((alpha, rgb))
        } else {
            Ok((scatter_rows(&alpha, &idx, r)?, scatter_rows(&rgb, &idx, r)?))
        }
    }
}

/// `ng` samples of every ray of the batch that crosses `slab` before it leaves the domain,
/// evenly spaced over its span in the slab and shifted by its ground offsets.
fn ground_samples(
    rays: &RayBatch,
    slab: &GroundSlab,
    sampling: &GroundSampling<'_>,
    ng: usize,
) -> GroundSamples {
    let mut samples = GroundSamples {
        rays: Vec::new(),
        depths: Vec::new(),
        unit_points: Vec::new(),
        deltas: Vec::new(),
    };
    for i in 0..rays.len() {
        let (o, d) = (rays.origins[i], rays.directions[i]);
        let Some((enter, leave)) = slab.intersect(o, d) else {
            continue;
        };
        let leave = leave.min(rays.exit[i]);
        if leave <= enter {
            continue;
        }
        let step = (leave - enter) / ng as f32;
        samples.rays.push(i as u32);
        for j in 0..ng {
            let u = sampling.offsets[i * sampling.stride + sampling.first_offset + j];
            let t = enter + step * (j as f32 + u);
            samples.depths.push(t);
            samples.unit_points.extend_from_slice(&slab.to_unit([
                o[0] + t * d[0],
                o[1] + t * d[1],
                o[2] + t * d[2],
            ]));
            samples.deltas.push(step);
        }
    }
    samples
}

/// The order in which to gather `[foreground (r·nf) | ground (r·ng)]` so that every row is
/// sorted by depth, and which of the gathered samples are the foreground's. A ray that misses
/// the slab keeps its foreground samples first; `shifts` are the foreground's, per ray.
fn depth_order(
    rays: &RayBatch,
    shifts: &[f32],
    samples: &GroundSamples,
    nf: usize,
    ng: usize,
) -> (Vec<u32>, Vec<bool>) {
    let r = rays.len();
    let mut order: Vec<u32> = Vec::with_capacity(r * (nf + ng));
    let mut marks: Vec<bool> = Vec::with_capacity(r * (nf + ng));
    let mut next_ground = 0usize;
    for (i, &shift) in shifts.iter().enumerate().take(r) {
        let fg_index = |k: usize| (i * nf + k) as u32;
        let ground_index = |j: usize| (r * nf + i * ng + j) as u32;
        let crosses = samples.rays.get(next_ground) == Some(&(i as u32));
        if !crosses {
            order.extend((0..nf).map(fg_index));
            order.extend((0..ng).map(ground_index));
            marks.extend((0..nf + ng).map(|p| p < nf));
            continue;
        }
        let ground_depths = &samples.depths[next_ground * ng..(next_ground + 1) * ng];
        next_ground += 1;
        let fg_depth = |k: usize| rays.foreground_depth(i, k as f32 + 0.5 + shift, nf);
        let (mut k, mut j) = (0, 0);
        while k < nf || j < ng {
            if j == ng || (k < nf && fg_depth(k) <= ground_depths[j]) {
                order.push(fg_index(k));
                marks.push(true);
                k += 1;
            } else {
                order.push(ground_index(j));
                marks.push(false);
                j += 1;
            }
        }
    }
    (order, marks)
}

/// The foreground's alpha `(r, nf)` and colour `(r, nf, 3)` and the ground's `(r, ng)` and
/// `(r, ng, 3)` gathered in `order` into rows of `nf + ng`.
fn gather_in_order(
    order: Vec<u32>,
    fg_alpha: &Tensor,
    fg_rgb: &Tensor,
    ground_alpha: &Tensor,
    ground_rgb: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let (r, nf) = fg_alpha.dims2()?;
    let ng = ground_alpha.dim(1)?;
    let order = Tensor::from_vec(order, r * (nf + ng), fg_alpha.device())?;
    let alpha = Tensor::cat(
        &[fg_alpha.reshape(r * nf)?, ground_alpha.reshape(r * ng)?],
        0,
    )?
    .index_select(&order, 0)?
    .reshape((r, nf + ng))?;
    let rgb = Tensor::cat(
        &[
            fg_rgb.reshape((r * nf, 3))?,
            ground_rgb.reshape((r * ng, 3))?,
        ],
        0,
    )?
    .index_select(&order, 0)?
    .reshape((r, nf + ng, 3))?;
    Ok((alpha, rgb))
}
