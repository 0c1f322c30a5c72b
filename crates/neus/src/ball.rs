//! A ray-traced scene with exact ground truth, for tests and benchmarks: a coloured ball
//! resting on a checkered ground under a sky gradient, seen from an orbit.

use autorecon_geometry::{Intrinsics, Pose};
use nalgebra::Vector3;

use crate::scene::{Domain, View};
use crate::train::{PointPrior, Priors, TrainingImage};

pub const RADIUS: f64 = 0.25;

pub fn center() -> Vector3<f64> {
    Vector3::new(0.0, 0.0, RADIUS)
}

fn hit_ball(o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    let oc = o - center();
    let b = oc.dot(d);
    let c = oc.norm_squared() - RADIUS * RADIUS;
    let disc = b * b - c;
    (disc >= 0.0).then(|| -b - disc.sqrt()).filter(|t| *t > 0.0)
}

fn shade(o: &Vector3<f64>, d: &Vector3<f64>) -> ([f32; 3], bool) {
    if let Some(t) = hit_ball(o, d) {
        let n = (o + d * t - center()) / RADIUS;
        let stripes = ((n.z * 6.0).sin() * 0.5 + 0.5) as f32;
        return (
            [
                0.3 + 0.6 * stripes,
                0.2 + 0.4 * (n.x as f32 * 0.5 + 0.5),
                0.8 - 0.5 * stripes,
            ],
            true,
        );
    }
    if d.z < -1e-6 {
        let t = -o.z / d.z;
        let p = o + d * t;
        let checker = ((p.x / 0.1).floor() + (p.y / 0.1).floor()).rem_euclid(2.0);
        let v = if checker < 0.5 { 0.25 } else { 0.75 } as f32;
        return ([v, v * 0.9, v * 0.8], false);
    }
    let s = d.z.clamp(0.0, 1.0) as f32;
    ([0.6 + 0.3 * s, 0.7 + 0.2 * s, 0.9], false)
}

pub fn view(index: usize, count: usize, size: (u32, u32)) -> View {
    let angle = index as f64 / count as f64 * std::f64::consts::TAU;
    let eye = Vector3::new(1.4 * angle.cos(), 1.4 * angle.sin(), 0.7);
    let f = size.0 as f64 * 0.9;
    View {
        intrinsics: Intrinsics {
            width: size.0,
            height: size.1,
            fx: f,
            fy: f,
            cx: size.0 as f64 / 2.0,
            cy: size.1 as f64 / 2.0,
        },
        pose: Pose::look_at(&eye, &Vector3::new(0.0, 0.0, 0.2), &Vector3::z()),
    }
}

pub fn render_view(v: &View) -> (Vec<f32>, Vec<bool>) {
    let (w, h) = (v.intrinsics.width, v.intrinsics.height);
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    let mut mask = Vec::with_capacity((w * h) as usize);
    let o = v.pose.center();
    for y in 0..h {
        for x in 0..w {
            let d_cam = v.intrinsics.ray(f64::from(x) + 0.5, f64::from(y) + 0.5);
            let d = (v.pose.rotation.transpose() * d_cam).normalize();
            let (c, m) = shade(&o, &d);
            rgb.extend_from_slice(&c);
            mask.push(m);
        }
    }
    (rgb, mask)
}

pub fn domain() -> Domain {
    let r = RADIUS * 1.125;
    Domain::from_bounds(Vector3::new(-r, -r, 0.0), Vector3::new(r, r, 2.0 * r))
}

pub fn priors(domain: &Domain) -> Priors {
    let mut fg = Vec::new();
    let mut ground = Vec::new();
    let n = 200;
    for i in 0..n {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
        let phi = i as f64 * 2.399_963;
        let r = (1.0 - z * z).sqrt();
        let p = center() + Vector3::new(r * phi.cos(), r * phi.sin(), z) * RADIUS;
        fg.push(PointPrior {
            position: domain.to_normalized(&p),
            threshold: 0.03,
        });
        let g = Vector3::new(0.27 * phi.cos(), 0.27 * phi.sin(), 0.0)
            * (0.6 + 0.4 * (i % 5) as f64 / 4.0);
        if (g - Vector3::new(0.0, 0.0, 0.0)).norm() > 0.1 {
            ground.push(PointPrior {
                position: domain.to_normalized(&g),
                threshold: 0.03,
            });
        }
    }
    Priors {
        foreground: fg,
        ground,
        free_space: Vec::new(),
        object_box: None,
    }
}

/// `count` views evenly around the orbit with their images.
pub fn images(count: usize, size: (u32, u32)) -> Vec<TrainingImage> {
    (0..count)
        .map(|i| {
            let v = view(i, count, size);
            let (rgb, _) = render_view(&v);
            TrainingImage {
                view: v,
                width: size.0,
                height: size.1,
                rgb,
            }
        })
        .collect()
}
