//! The foreground domain and its normalised frame, rays, the contraction and the occupancy grid.

use autorecon_geometry::{Intrinsics, Pose};
use nalgebra::Vector3;

/// The foreground domain: an axis-aligned box of the object frame (the region, its floor
/// raised to the ground). Normalised coordinates are `(x − centre) / scale` with `scale` the
/// largest half extent, so the domain fits `[-1, 1]³` without changing distances' ratios.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Domain {
    pub center: Vector3<f64>,
    pub half_extents: Vector3<f64>,
    pub scale: f64,
}

impl Domain {
    pub fn from_bounds(min: Vector3<f64>, max: Vector3<f64>) -> Self {
        let center = (min + max) * 0.5;
        let half_extents = (max - min) * 0.5;
        let scale = half_extents.max().max(1e-9);
        Self {
            center,
            half_extents,
            scale,
        }
    }

    /// Same box up to rounding (as after a round trip through a file).
    pub fn approx_eq(&self, other: &Domain) -> bool {
        let tol = 1e-9 * self.scale.max(other.scale);
        (self.center - other.center).amax() <= tol
            && (self.half_extents - other.half_extents).amax() <= tol
    }

    pub fn to_normalized(&self, p: &Vector3<f64>) -> [f32; 3] {
        let q = (p - self.center) / self.scale;
        [q.x as f32, q.y as f32, q.z as f32]
    }

    pub fn from_normalized(&self, p: [f32; 3]) -> Vector3<f64> {
        self.center + Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) * self.scale
    }

    /// Half extents in normalised units (the largest is 1).
    pub fn normalized_half(&self) -> [f32; 3] {
        let h = self.half_extents / self.scale;
        [h.x as f32, h.y as f32, h.z as f32]
    }

    /// Entry and exit distances of a normalised ray through the domain, entry clamped at 0.
    pub fn intersect(&self, origin: [f32; 3], direction: [f32; 3]) -> Option<(f32, f32)> {
        let half = self.normalized_half();
        intersect_box(half.map(|h| -h), half, origin, direction)
    }

    /// The bottom `fraction` of the domain (its floor is the ground) over its footprint.
    pub fn ground_slab(&self, fraction: f32) -> GroundSlab {
        let half = self.normalized_half();
        let mut max = half;
        max[2] = -half[2] + 2.0 * half[2] * fraction.clamp(0.0, 1.0);
        GroundSlab {
            min: half.map(|h| -h),
            max,
        }
    }

    /// The foreground-aware L∞ contraction: identity inside the domain (scaled to `[-1, 1]³`
    /// per axis), `(2 − 1/‖q‖∞) q/‖q‖∞` outside, so everything lands in `[-2, 2]³`.
    pub fn contract(&self, p: [f32; 3]) -> [f32; 3] {
        let half = self.normalized_half();
        let q = [p[0] / half[0], p[1] / half[1], p[2] / half[2]];
        let m = q[0].abs().max(q[1].abs()).max(q[2].abs());
        if m <= 1.0 || !m.is_finite() {
            return if m.is_finite() { q } else { [0.0; 3] };
        }
        let s = (2.0 - 1.0 / m) / m;
        [q[0] * s, q[1] * s, q[2] * s]
    }
}

/// The ground slab: the bottom `fraction` of the domain's height over its whole footprint, in
/// normalised coordinates, where the ground field lives beside the foreground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundSlab {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl GroundSlab {
    /// Entry and exit distances of a normalised ray through the slab, entry clamped at 0.
    pub fn intersect(&self, origin: [f32; 3], direction: [f32; 3]) -> Option<(f32, f32)> {
        intersect_box(self.min, self.max, origin, direction)
    }

    /// Where `p` lies in the slab, `[0, 1]³` inside.
    pub fn to_unit(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|a| (p[a] - self.min[a]) / (self.max[a] - self.min[a]))
    }

    pub fn height(&self) -> f32 {
        self.max[2] - self.min[2]
    }
}

fn intersect_box(
    min: [f32; 3],
    max: [f32; 3],
    origin: [f32; 3],
    direction: [f32; 3],
) -> Option<(f32, f32)> {
    let mut near = 0f32;
    let mut far = f32::INFINITY;
    for a in 0..3 {
        if direction[a].abs() < 1e-12 {
            if origin[a] < min[a] || origin[a] > max[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / direction[a];
        let t0 = (min[a] - origin[a]) * inv;
        let t1 = (max[a] - origin[a]) * inv;
        near = near.max(t0.min(t1));
        far = far.min(t0.max(t1));
    }
    (far > near).then_some((near, far))
}

/// One training or rendering view, in the object frame.
#[derive(Debug, Clone)]
pub struct View {
    pub intrinsics: Intrinsics,
    /// World (object frame) to camera.
    pub pose: Pose,
}

impl View {
    /// Normalised origin and unit direction of the ray through pixel centre `(x + ½, y + ½)`
    /// of an image of the view's intrinsics.
    pub fn ray(&self, domain: &Domain, x: f64, y: f64) -> ([f32; 3], [f32; 3]) {
        let d_cam = self.intrinsics.ray(x + 0.5, y + 0.5);
        let d = (self.pose.rotation.transpose() * d_cam).normalize();
        let o = domain.to_normalized(&self.pose.center());
        (o, [d.x as f32, d.y as f32, d.z as f32])
    }
}

/// A coarse occupancy grid over the domain's bounding cube: cells where the SDF may be close
/// to or below zero. A ray's foreground samples go to its occupied stretches only.
#[derive(Debug, Clone)]
pub struct OccupancyGrid {
    pub resolution: usize,
    occupied: Vec<bool>,
    half: [f32; 3],
}

impl OccupancyGrid {
    /// Everything occupied.
    pub fn full(resolution: usize, domain: &Domain) -> Self {
        Self {
            resolution,
            occupied: vec![true; resolution.pow(3)],
            half: domain.normalized_half(),
        }
    }

    /// Normalised centre of cell `(i, j, k)`.
    pub fn cell_center(&self, i: usize, j: usize, k: usize) -> [f32; 3] {
        let r = self.resolution as f32;
        let c = |idx: usize, a: usize| ((idx as f32 + 0.5) / r * 2.0 - 1.0) * self.half[a];
        [c(i, 0), c(j, 1), c(k, 2)]
    }

    /// Every cell centre, `x` fastest.
    pub fn cell_centers(&self) -> Vec<[f32; 3]> {
        let r = self.resolution;
        let mut out = Vec::with_capacity(r * r * r);
        for k in 0..r {
            for j in 0..r {
                for i in 0..r {
                    out.push(self.cell_center(i, j, k));
                }
            }
        }
        out
    }

    /// Length of a cell's diagonal, normalised units.
    pub fn cell_diagonal(&self) -> f32 {
        let r = self.resolution as f32;
        let s = |a: usize| 2.0 * self.half[a] / r;
        (s(0).powi(2) + s(1).powi(2) + s(2).powi(2)).sqrt()
    }

    /// Marks the cells whose centre SDF is below `threshold`, or with `hollow` only those
    /// within `threshold` of zero, then grows them by one cell so that a surface between two
    /// centres is never cut away. Hollow, the inside of the object stays empty: a ray's
    /// samples go to the bands around its surface crossings, not through the object.
    pub fn update(&mut self, sdf_at_centers: &[f32], threshold: f32, hollow: bool) {
        let r = self.resolution;
        // NaN counts as occupied.
        let seed: Vec<bool> = sdf_at_centers
            .iter()
            .map(|&s| s.is_nan() || s < threshold && (!hollow || s > -threshold))
            .collect();
        let mut grown = seed.clone();
        for k in 0..r {
            for j in 0..r {
                for i in 0..r {
                    if !seed[i + r * (j + r * k)] {
                        continue;
                    }
                    for dk in -1i64..=1 {
                        for dj in -1i64..=1 {
                            for di in -1i64..=1 {
                                let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                                let inside = |v: i64| (0..r as i64).contains(&v);
                                if inside(a) && inside(b) && inside(c) {
                                    grown[a as usize + r * (b as usize + r * c as usize)] = true;
                                }
                            }
                        }
                    }
                }
            }
        }
        self.occupied = grown;
    }

    pub fn occupied_fraction(&self) -> f64 {
        self.occupied.iter().filter(|o| **o).count() as f64 / self.occupied.len() as f64
    }

    fn is_occupied(&self, p: [f32; 3]) -> bool {
        let r = self.resolution;
        let mut idx = [0usize; 3];
        for a in 0..3 {
            let u = (p[a] / self.half[a] + 1.0) * 0.5 * r as f32;
            if !(0.0..r as f32).contains(&u) {
                return false;
            }
            idx[a] = (u as usize).min(r - 1);
        }
        self.occupied[idx[0] + r * (idx[1] + r * idx[2])]
    }

    /// The part of `[near, far]` between the first and last occupied cells along the ray;
    /// None when the ray meets no occupied cell.
    pub fn span(
        &self,
        origin: [f32; 3],
        direction: [f32; 3],
        near: f32,
        far: f32,
    ) -> Option<(f32, f32)> {
        let runs = self.runs(origin, direction, near, far);
        Some((runs.first()?.0, runs.last()?.1))
    }

    /// The occupied stretches of `[near, far]` along the ray, in order and disjoint, each
    /// reaching half a cell beyond its first and last occupied sample; empty when the ray
    /// meets no occupied cell. A stretch longer than the grid's diagonal (a direction that is
    /// not a unit vector, or distances from a degenerate camera) is walked only as far as a
    /// unit ray could cross the grid, so the walk is bounded whatever the input.
    pub fn runs(
        &self,
        origin: [f32; 3],
        direction: [f32; 3],
        near: f32,
        far: f32,
    ) -> Vec<(f32, f32)> {
        let step = self.cell_diagonal() / 3.0_f32.sqrt() * 0.5;
        let mut runs: Vec<(f32, f32)> = Vec::new();
        let mut open: Option<(f32, f32)> = None;
        let samples = ((far - near) / step).floor();
        if samples.is_nan() || samples < 0.0 {
            return runs;
        }
        let most = 4 * self.resolution + 4;
        for i in 0..=(samples as usize).min(most) {
            let t = near + i as f32 * step;
            let p = [
                origin[0] + t * direction[0],
                origin[1] + t * direction[1],
                origin[2] + t * direction[2],
            ];
            if self.is_occupied(p) {
                let (a, _) = open.unwrap_or((t, t));
                open = Some((a, t));
            } else if let Some(run) = open.take() {
                runs.push(run);
            }
        }
        runs.extend(open);
        let mut merged: Vec<(f32, f32)> = Vec::with_capacity(runs.len());
        for (a, b) in runs {
            let (a, b) = ((a - step).max(near), (b + step).min(far));
            match merged.last_mut() {
                Some(last) if a <= last.1 => last.1 = last.1.max(b),
                _ => merged.push((a, b)),
            }
        }
        merged
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn domain() -> Domain {
        Domain::from_bounds(Vector3::new(-2.0, -1.0, 0.0), Vector3::new(2.0, 1.0, 2.0))
    }

    #[test]
    fn normalisation_round_trips_and_keeps_ratios() {
        let d = domain();
        let p = Vector3::new(1.0, 0.5, 1.5);
        let n = d.to_normalized(&p);
        assert!((d.from_normalized(n) - p).norm() < 1e-6);
        assert_eq!(d.normalized_half(), [1.0, 0.5, 0.5]);
    }

    #[test]
    fn rays_enter_and_leave_the_domain() {
        let d = domain();
        let (near, far) = d.intersect([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
        assert!((near - 2.0).abs() < 1e-6 && (far - 4.0).abs() < 1e-6);
        assert!(d.intersect([-3.0, 0.9, 0.0], [1.0, 0.0, 0.0]).is_none());
        assert!(d.intersect([-3.0, 0.0, 0.0], [-1.0, 0.0, 0.0]).is_none());
    }

    #[test]
    fn the_ground_slab_is_the_bottom_of_the_domain() {
        let d = domain();
        let slab = d.ground_slab(0.3);
        assert_eq!(slab.min, [-1.0, -0.5, -0.5]);
        assert!((slab.max[2] + 0.2).abs() < 1e-6 && slab.max[0] == 1.0);
        assert!((slab.height() - 0.3).abs() < 1e-6);
        // Straight down through the middle: enters at the slab's top, leaves at the floor.
        let (near, far) = slab.intersect([0.0, 0.0, 2.0], [0.0, 0.0, -1.0]).unwrap();
        assert!(
            (near - 2.2).abs() < 1e-5 && (far - 2.5).abs() < 1e-5,
            "{near} {far}"
        );
        assert!(slab.intersect([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]).is_none());
        assert_eq!(slab.to_unit(slab.min), [0.0; 3]);
    }

    #[test]
    fn contraction_is_identity_inside_and_bounded_outside() {
        let d = domain();
        assert_eq!(d.contract([0.5, 0.25, -0.25]), [0.5, 0.5, -0.5]);
        let far = d.contract([1e6, 0.0, 0.0]);
        assert!(far[0] < 2.0 && far[0] > 1.99);
        let edge = d.contract([1.0, 0.0, 0.0]);
        assert!((edge[0] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn occupancy_span_covers_the_occupied_cells_only() {
        let d = Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
        let mut grid = OccupancyGrid::full(16, &d);
        let sdf: Vec<f32> = grid
            .cell_centers()
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.3)
            .collect();
        grid.update(&sdf, grid.cell_diagonal(), false);
        assert!(grid.occupied_fraction() < 0.2);
        let (near, far) = d.intersect([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
        let (a, b) = grid
            .span([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], near, far)
            .unwrap();
        assert!(a < 3.0 - 0.3 && a > 2.0, "{a}");
        assert!(b > 3.0 + 0.3 && b < 4.0, "{b}");
        assert!(
            grid.span([-3.0, 0.9, 0.9], [1.0, 0.0, 0.0], near, far)
                .is_none()
        );
    }

    #[test]
    fn occupancy_runs_are_the_bands_around_the_surface() {
        let d = Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
        let mut grid = OccupancyGrid::full(32, &d);
        let sdf: Vec<f32> = grid
            .cell_centers()
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.6)
            .collect();
        let mut solid = grid.clone();
        solid.update(&sdf, grid.cell_diagonal(), false);
        let (near, far) = d.intersect([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
        assert_eq!(
            solid
                .runs([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], near, far)
                .len(),
            1
        );
        grid.update(&sdf, grid.cell_diagonal(), true);
        let runs = grid.runs([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], near, far);
        // In through the sphere's front band, out through its back band; its middle is empty.
        assert_eq!(runs.len(), 2, "{runs:?}");
        let (front, back) = (runs[0], runs[1]);
        assert!(front.0 < 3.0 - 0.6 && front.1 > 3.0 - 0.6, "{runs:?}");
        assert!(back.0 < 3.0 + 0.6 && back.1 > 3.0 + 0.6, "{runs:?}");
        assert!(front.1 < 3.0 - 0.2 && back.0 > 3.0 + 0.2, "{runs:?}");
        let occupied: f32 = runs.iter().map(|(a, b)| b - a).sum();
        assert!(occupied < 0.6 * (back.1 - front.0), "{runs:?}");
        assert_eq!(
            grid.span([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], near, far),
            Some((front.0, back.1))
        );
        // A ray that only grazes the band gets one run; one that misses, none.
        assert_eq!(
            grid.runs([-3.0, 0.6, 0.0], [1.0, 0.0, 0.0], near, far)
                .len(),
            1
        );
        assert!(
            grid.runs([-3.0, 0.95, 0.95], [1.0, 0.0, 0.0], near, far)
                .is_empty()
        );
    }

    #[test]
    fn a_degenerate_stretch_is_walked_a_bounded_number_of_steps() {
        let d = Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
        let grid = OccupancyGrid::full(16, &d);
        // A tiny direction puts the far end at 10^30: each step would not move t at all.
        let far = grid.runs([0.0; 3], [1e-30, 0.0, 0.0], 0.0, 1e30);
        assert_eq!(far.len(), 1);
        assert!(far[0].1 < 5.0, "{far:?}");
        assert!(
            grid.runs([0.0; 3], [1.0, 0.0, 0.0], f32::NAN, 1.0)
                .is_empty()
        );
        assert!(grid.runs([0.0; 3], [1.0, 0.0, 0.0], 1.0, 0.5).is_empty());
    }
}
