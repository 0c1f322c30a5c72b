//! What a trained model gives: a foreground mask per view and the object's mesh.

use autorecon_geometry::TriMesh;
use autorecon_geometry::mcubes::{largest_component, marching_cubes};
use nalgebra::Vector3;

use crate::model::{RayBatch, SceneModel};
use crate::scene::{OccupancyGrid, View};

/// Rays rendered per batch.
const RAY_BATCH: usize = 4096;

/// The foreground opacity of each ray of a batch, as [`SceneModel::foreground_opacity`]
/// gives it.
pub type RayOpacity<'a> = dyn FnMut(&RayBatch) -> candle_core::Result<Vec<f32>> + 'a;

fn opacities(
    model: &SceneModel,
    occupancy: &OccupancyGrid,
    view: &View,
    pixels: &[(f64, f64)],
    ray_opacity: &mut RayOpacity<'_>,
) -> candle_core::Result<Vec<f32>> {
    let mut out = vec![0f32; pixels.len()];
    let mut rays = RayBatch::default();
    let mut slots = Vec::with_capacity(RAY_BATCH);
    let mut flush =
        |rays: &mut RayBatch, slots: &mut Vec<usize>, out: &mut [f32]| -> candle_core::Result<()> {
            let o = ray_opacity(rays)?;
            for (slot, v) in slots.iter().zip(o) {
                out[*slot] = v;
            }
            *rays = RayBatch::default();
            slots.clear();
            Ok(())
        };
    for (i, &(x, y)) in pixels.iter().enumerate() {
        let (o, d) = view.ray(&model.domain, x, y);
        if rays.push(&model.domain, occupancy, o, d) {
            slots.push(i);
            if rays.len() == RAY_BATCH {
                flush(&mut rays, &mut slots, &mut out)?;
            }
        }
    }
    if !rays.is_empty() {
        flush(&mut rays, &mut slots, &mut out)?;
    }
    Ok(out)
}

/// The foreground mask of `view` (accumulated foreground opacity > 0.5), row-major, at the
/// view's intrinsics' resolution; see [`render_opacity`].
pub fn render_mask(
    model: &SceneModel,
    occupancy: &OccupancyGrid,
    view: &View,
    block: usize,
) -> candle_core::Result<Vec<bool>> {
    Ok(render_opacity(model, occupancy, view, block)?
        .into_iter()
        .map(|o| o > 0.5)
        .collect())
}

/// The foreground opacity of every pixel of `view`, row-major, at the view's intrinsics'
/// resolution. Rendered coarse to fine: one ray per `block × block` tile first, then every
/// pixel of the tiles whose neighbourhood does not agree on which side of 0.5 it is; the
/// other tiles are 0 or 1.
pub fn render_opacity(
    model: &SceneModel,
    occupancy: &OccupancyGrid,
    view: &View,
    block: usize,
) -> candle_core::Result<Vec<f32>> {
    render_opacity_with(model, occupancy, view, block, &mut |rays| {
        model.foreground_opacity(rays)
    })
}

/// [`render_opacity`] with each batch's opacities from `ray_opacity` (for example on a GPU).
pub fn render_opacity_with(
    model: &SceneModel,
    occupancy: &OccupancyGrid,
    view: &View,
    block: usize,
    ray_opacity: &mut RayOpacity<'_>,
) -> candle_core::Result<Vec<f32>> {
    let (w, h) = (
        view.intrinsics.width as usize,
        view.intrinsics.height as usize,
    );
    let b = block.max(1);
    let (bw, bh) = (w.div_ceil(b), h.div_ceil(b));
    let centers: Vec<(f64, f64)> = (0..bh)
        .flat_map(|by| {
            (0..bw).map(move |bx| {
                let x = ((bx * b + b / 2).min(w - 1)) as f64;
                let y = ((by * b + b / 2).min(h - 1)) as f64;
                (x, y)
            })
        })
        .collect();
    let coarse: Vec<bool> = opacities(model, occupancy, view, &centers, ray_opacity)?
        .into_iter()
        .map(|o| o > 0.5)
        .collect();
    let mut opacity = vec![0f32; w * h];
    let mut refine = Vec::new();
    for by in 0..bh {
        for bx in 0..bw {
            let v = coarse[by * bw + bx];
            let mut uniform = true;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (bx as i64 + dx, by as i64 + dy);
                    if nx >= 0 && ny >= 0 && (nx as usize) < bw && (ny as usize) < bh {
                        uniform &= coarse[ny as usize * bw + nx as usize] == v;
                    }
                }
            }
            for y in by * b..((by + 1) * b).min(h) {
                for x in bx * b..((bx + 1) * b).min(w) {
                    if uniform {
                        opacity[y * w + x] = if v { 1.0 } else { 0.0 };
                    } else {
                        refine.push((x, y));
                    }
                }
            }
        }
    }
    let pixels: Vec<(f64, f64)> = refine.iter().map(|&(x, y)| (x as f64, y as f64)).collect();
    let fine = opacities(model, occupancy, view, &pixels, ray_opacity)?;
    for (&(x, y), o) in refine.iter().zip(fine) {
        opacity[y * w + x] = o.clamp(0.0, 1.0);
    }
    Ok(opacity)
}

/// The mesh of the SDF's zero level inside the domain, `resolution` cells along its longest
/// side, closed where it meets the domain's faces, largest connected component only, in the object frame, with vertex colours from the
/// colour field seen along each vertex's inward normal.
pub fn extract_mesh(model: &SceneModel, resolution: usize) -> candle_core::Result<TriMesh> {
    extract_mesh_with(model, resolution, |points| model.sdf_values(points, 65_536))
}

/// [`extract_mesh`] with the SDF grid's values from `sdf_values` (normalised points in, one
/// value each out): another device's evaluation of the same field.
pub fn extract_mesh_with(
    model: &SceneModel,
    resolution: usize,
    sdf_values: impl FnOnce(&[[f32; 3]]) -> candle_core::Result<Vec<f32>>,
) -> candle_core::Result<TriMesh> {
    let half = model.domain.normalized_half();
    let cell = 2.0 / resolution.max(2) as f32;
    let dims: [usize; 3] =
        std::array::from_fn(|a| ((2.0 * half[a] / cell).ceil() as usize).max(1) + 1);
    let origin = [-half[0], -half[1], -half[2]];
    let spacing: [f32; 3] = std::array::from_fn(|a| 2.0 * half[a] / (dims[a] - 1) as f32);
    let mut points = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                points.push([
                    origin[0] + i as f32 * spacing[0],
                    origin[1] + j as f32 * spacing[1],
                    origin[2] + k as f32 * spacing[2],
                ]);
            }
        }
    }
    let values = sdf_values(&points)?;
    if values.len() != points.len() {
        candle_core::bail!(
            "the sdf grid has {} values for {} points",
            values.len(),
            points.len()
        )
    }
    // One layer of "outside" around the grid closes the surface where the object meets the
    // domain's faces (its floor: the ground it stands on).
    let padded_dims = [dims[0] + 2, dims[1] + 2, dims[2] + 2];
    let mut padded = vec![spacing[0].max(spacing[1]).max(spacing[2]); padded_dims.iter().product()];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            let src = &values[dims[0] * (j + dims[1] * k)..][..dims[0]];
            let at = 1 + padded_dims[0] * ((j + 1) + padded_dims[1] * (k + 1));
            padded[at..at + dims[0]].copy_from_slice(src);
        }
    }
    let normalized = marching_cubes(
        &padded,
        padded_dims,
        Vector3::new(
            (origin[0] - spacing[0]) as f64,
            (origin[1] - spacing[1]) as f64,
            (origin[2] - spacing[2]) as f64,
        ),
        Vector3::new(spacing[0] as f64, spacing[1] as f64, spacing[2] as f64),
        0.0,
    );
    let mut mesh = largest_component(&normalized);
    if mesh.vertices.is_empty() {
        return Ok(mesh);
    }
    let vertex_points = mesh.vertices_f32();
    let faceted = mesh.face_normals_at_vertices();
    let normals: Vec<Vector3<f64>> = sdf_normals(model, &vertex_points, cell)?
        .into_iter()
        .zip(faceted)
        .map(|(smooth, faceted)| smooth.unwrap_or(faceted))
        .collect();
    let directions: Vec<[f32; 3]> = normals
        .iter()
        .map(|n| [-n.x as f32, -n.y as f32, -n.z as f32])
        .collect();
    let colors = model.colors(&vertex_points, &directions, 65_536)?;
    mesh.colors = Some(
        colors
            .iter()
            .map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
            .collect(),
    );
    mesh.normals = Some(normals);
    for v in &mut mesh.vertices {
        *v = model
            .domain
            .from_normalized([v.x as f32, v.y as f32, v.z as f32]);
    }
    Ok(mesh)
}

/// The SDF's unit normals at normalised points: its gradient by central differences of step
/// `h`, normalised (the object frame is the normalised one scaled and moved, so directions
/// carry over); None where the gradient vanishes.
fn sdf_normals(
    model: &SceneModel,
    points: &[[f32; 3]],
    h: f32,
) -> candle_core::Result<Vec<Option<Vector3<f64>>>> {
    let mut probes = Vec::with_capacity(points.len() * 6);
    for p in points {
        for axis in 0..3 {
            for sign in [1.0, -1.0] {
                let mut q = *p;
                q[axis] += sign * h;
                probes.push(q);
            }
        }
    }
    let values = model.sdf_values(&probes, 65_536)?;
    Ok(values
        .chunks_exact(6)
        .map(|v| {
            Vector3::new(
                f64::from(v[0] - v[1]),
                f64::from(v[2] - v[3]),
                f64::from(v[4] - v[5]),
            )
            .try_normalize(1e-12)
        })
        .collect())
}
