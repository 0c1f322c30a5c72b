//! A hand-held orbit around the object: one full turn, smoothly varying elevation, radius,
//! aim point and roll, scaled out until the object is fully in view in every frame.

use std::f64::consts::TAU;

use autorecon_geometry::{Intrinsics, Matrix3, Pose, TriMesh, Vector3};
use rand::Rng;
use serde::Serialize;

use crate::raster::NEAR;

/// A smooth random signal in about [-1, 1]: a sum of three sinusoids.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Wobble {
    terms: [(f64, f64, f64); 3],
}

impl Wobble {
    pub(crate) fn new(rng: &mut impl Rng, max_cycles: f64) -> Self {
        let mut terms = [(0.0, 0.0, 0.0); 3];
        let mut norm = 0.0;
        for t in &mut terms {
            *t = (
                rng.random_range(0.3..1.0),
                rng.random_range(0.5..max_cycles),
                rng.random_range(0.0..TAU),
            );
            norm += t.0;
        }
        for t in &mut terms {
            t.0 /= norm;
        }
        Self { terms }
    }

    /// Value at `s` ∈ [0, 1] (fraction of the sequence).
    pub(crate) fn at(&self, s: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, f, p)| a * (TAU * f * s + p).sin())
            .sum()
    }
}

/// Trajectory parameters and ranges, for `scene.json`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct OrbitInfo {
    pub azimuth_start_deg: f64,
    pub direction: i32,
    pub radius_mean: f64,
    pub radius_range: [f64; 2],
    pub elevation_range_deg: [f64; 2],
    pub roll_range_deg: [f64; 2],
    pub aim_jitter_m: f64,
    pub fit_adjustments: u32,
    pub margin_px: f64,
}

/// Whether every vertex projects inside the image with `margin` pixels to spare.
pub(crate) fn fits(k: &Intrinsics, pose: &Pose, mesh: &TriMesh, margin: f64) -> bool {
    let (w, h) = (f64::from(k.width), f64::from(k.height));
    mesh.vertices.iter().all(|v| {
        let p = pose.transform(v);
        if p.z < NEAR * 10.0 {
            return false;
        }
        let (u, vv) = (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy);
        u >= margin && vv >= margin && u <= w - margin && vv <= h - margin
    })
}

/// A hand-held orbit as a function of the capture's progress `s` in `[0, 1)`: one turn
/// around the object with wobbling radius, elevation, roll and aim.
#[derive(Debug, Clone)]
pub(crate) struct Orbit {
    centre: Vector3<f64>,
    az0: f64,
    dir: f64,
    /// Frames of the capture it was fitted for (the azimuth's wobble shrinks with it).
    n: usize,
    el_mean: f64,
    el_amp: f64,
    radius_mean: f64,
    /// How far the fit moved the camera out, a factor of `radius_mean`.
    scale: f64,
    roll_amp: f64,
    aim_jitter: f64,
    w_el: Wobble,
    w_r: Wobble,
    w_az: Wobble,
    w_roll: Wobble,
    w_aim: [Wobble; 3],
}

impl Orbit {
    /// The camera at progress `s`, with its radius, elevation and roll in degrees.
    fn sample(&self, s: f64) -> (Pose, f64, f64, f64) {
        let n = self.n.max(1) as f64;
        let az = self.az0 + self.dir * TAU * (s + 0.15 / n * self.w_az.at(s));
        let el = (self.el_mean + self.el_amp * self.w_el.at(s)).clamp(20.0, 45.0);
        let r = self.radius_mean * self.scale * (1.0 + 0.07 * self.w_r.at(s));
        let roll = self.roll_amp * self.w_roll.at(s);
        let aim = self.centre
            + Vector3::new(
                self.w_aim[0].at(s),
                self.w_aim[1].at(s),
                self.w_aim[2].at(s),
            ) * self.aim_jitter;
        let (se, ce) = el.to_radians().sin_cos();
        let eye = aim + Vector3::new(ce * az.cos(), ce * az.sin(), se) * r;
        let look = Pose::look_at(&eye, &aim, &Vector3::z());
        let (sr, cr) = roll.to_radians().sin_cos();
        let rz = Matrix3::new(cr, -sr, 0.0, sr, cr, 0.0, 0.0, 0.0, 1.0);
        let pose = Pose {
            rotation: rz * look.rotation,
            translation: rz * look.translation,
        };
        (pose, r, el, roll)
    }

    /// The camera at progress `s` in `[0, 1)`.
    pub(crate) fn pose(&self, s: f64) -> Pose {
        self.sample(s).0
    }

    /// The cameras of `n` frames evenly spread over the turn.
    pub(crate) fn poses(&self, n: usize) -> Vec<Pose> {
        (0..n)
            .map(|i| self.pose(i as f64 / n.max(1) as f64))
            .collect()
    }
}

/// Plans an orbit of `n` frames that keeps `mesh` in view of every frame with a margin,
/// moving the camera out until it does (at most 60 times), and describes it.
pub(crate) fn plan(
    rng: &mut impl Rng,
    n: usize,
    k: &Intrinsics,
    mesh: &TriMesh,
) -> (Orbit, OrbitInfo) {
    let (lo, hi) = mesh
        .bounds()
        .unwrap_or((Vector3::zeros(), Vector3::zeros()));
    let centre = (lo + hi) * 0.5;
    let bound_r = mesh
        .vertices
        .iter()
        .map(|v| (v - centre).norm())
        .fold(0.0, f64::max)
        .max(1e-3);
    let half_fov = (f64::from(k.width) / (2.0 * k.fx))
        .atan()
        .min((f64::from(k.height) / (2.0 * k.fy)).atan());
    let fill = bound_r / half_fov.sin();
    let radius_mean = fill * rng.random_range(1.2..1.5);
    let az0 = rng.random_range(0.0..TAU);
    let dir = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let el_mean = rng.random_range(28.0..37.0f64);
    let el_amp = rng.random_range(7.0..12.0f64);
    let w_el = Wobble::new(rng, 2.5);
    let w_r = Wobble::new(rng, 3.0);
    let w_az = Wobble::new(rng, 4.0);
    let w_roll = Wobble::new(rng, 3.0);
    let w_aim = [
        Wobble::new(rng, 4.0),
        Wobble::new(rng, 4.0),
        Wobble::new(rng, 4.0),
    ];
    let roll_amp = rng.random_range(2.5..5.0f64);
    let aim_jitter = (0.06 * bound_r).min(0.03);
    let margin = 6.0 * f64::from(k.width) / 320.0;

    let mut orbit = Orbit {
        centre,
        az0,
        dir,
        n,
        el_mean,
        el_amp,
        radius_mean,
        scale: 1.0,
        roll_amp,
        aim_jitter,
        w_el,
        w_r,
        w_az,
        w_roll,
        w_aim,
    };
    let mut adjustments = 0;
    loop {
        let samples: Vec<(Pose, f64, f64, f64)> = (0..n)
            .map(|i| orbit.sample(i as f64 / n.max(1) as f64))
            .collect();
        if adjustments >= 60 || samples.iter().all(|(p, ..)| fits(k, p, mesh, margin)) {
            let r4 = |x: f64| (x * 1e4).round() / 1e4;
            let range = |f: fn(&(Pose, f64, f64, f64)) -> f64| {
                samples
                    .iter()
                    .map(f)
                    .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], x| {
                        [lo.min(x), hi.max(x)]
                    })
            };
            let info = OrbitInfo {
                azimuth_start_deg: r4(az0.to_degrees()),
                direction: dir as i32,
                radius_mean: r4(orbit.radius_mean * orbit.scale),
                radius_range: range(|s| s.1).map(r4),
                elevation_range_deg: range(|s| s.2).map(r4),
                roll_range_deg: range(|s| s.3).map(r4),
                aim_jitter_m: r4(aim_jitter),
                fit_adjustments: adjustments,
                margin_px: margin,
            };
            return (orbit, info);
        }
        orbit.scale *= 1.04;
        adjustments += 1;
    }
}

/// Brings a quarter of the orbit (a random stretch of consecutive frames) closer to the
/// object, so that it crosses the frame's edge there, easing in and out; returns those frames.
pub(crate) fn close_in(
    rng: &mut impl Rng,
    poses: &mut [Pose],
    mesh: &TriMesh,
) -> std::ops::Range<usize> {
    let n = poses.len();
    let len = n / 4;
    if len < 2 {
        return 0..0;
    }
    let (lo, hi) = mesh
        .bounds()
        .unwrap_or((Vector3::zeros(), Vector3::zeros()));
    let centre = (lo + hi) * 0.5;
    let start = rng.random_range(0..n - len);
    let closest = rng.random_range(0.55..0.65);
    for (j, pose) in poses[start..start + len].iter_mut().enumerate() {
        let s = (j as f64 + 0.5) / len as f64;
        let k = 1.0 - (1.0 - closest) * (std::f64::consts::PI * s).sin();
        let eye = centre + (pose.center() - centre) * k;
        pose.translation = -(pose.rotation * eye);
    }
    start..start + len
}
