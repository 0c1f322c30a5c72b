//! Triangle-mesh builders (spherical grids, lathes, tubes, boxes) and the procedural salient
//! objects made from them. All closed meshes have outward-facing, counter-clockwise faces.

use std::f64::consts::{PI, TAU};

use autorecon_geometry::{TriMesh, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// Which procedural shape a salient object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    /// A superellipsoid with low-frequency bumps.
    Blob,
    /// A lathed bottle or vase.
    Bottle,
    /// A rounded block with a second shape resting on it.
    Stack,
    /// A (p, q) torus knot tube standing upright.
    Knot,
}

/// A closed surface over (u, v) ∈ [0, 1)² × [0, 1] with single pole vertices at v = 0 and
/// v = 1, `f(u, v)`; `nu` columns and `nv` rows (nv ≥ 2). v = 0 is the bottom pole.
pub(crate) fn sphere_grid(nu: usize, nv: usize, f: impl Fn(f64, f64) -> Vector3<f64>) -> TriMesh {
    let mut vertices = vec![f(0.0, 0.0)];
    for j in 1..nv {
        let v = j as f64 / nv as f64;
        for i in 0..nu {
            vertices.push(f(i as f64 / nu as f64, v));
        }
    }
    vertices.push(f(0.0, 1.0));
    let top = (vertices.len() - 1) as u32;
    let idx = |i: usize, j: usize| (1 + (j - 1) * nu + i % nu) as u32;
    let mut faces = Vec::new();
    for i in 0..nu {
        faces.push([0, idx(i + 1, 1), idx(i, 1)]);
        faces.push([top, idx(i, nv - 1), idx(i + 1, nv - 1)]);
    }
    for j in 1..nv - 1 {
        for i in 0..nu {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            faces.push([a, b, c]);
            faces.push([a, c, d]);
        }
    }
    orient_outward(TriMesh {
        vertices,
        faces,
        colors: None,
    })
}

/// A surface of revolution of `profile` (radius, z) pairs from bottom to top, closed with flat
/// caps (separate rim vertices, so caps shade flat) where the end radius is non-zero.
pub(crate) fn lathe(profile: &[(f64, f64)], nu: usize, squash: f64) -> TriMesh {
    let ring = |r: f64, z: f64, i: usize| {
        let a = TAU * i as f64 / nu as f64;
        Vector3::new(r * a.cos(), r * squash * a.sin(), z)
    };
    let mut m = TriMesh::default();
    for &(r, z) in profile {
        for i in 0..nu {
            m.vertices.push(ring(r, z, i));
        }
    }
    let idx = |i: usize, j: usize| (j * nu + i % nu) as u32;
    for j in 0..profile.len() - 1 {
        for i in 0..nu {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            m.faces.push([a, b, c]);
            m.faces.push([a, c, d]);
        }
    }
    for (end, (r, z)) in [(0, profile[0]), (1, profile[profile.len() - 1])] {
        let centre = m.vertices.len() as u32;
        m.vertices.push(Vector3::new(0.0, 0.0, z));
        let first = m.vertices.len() as u32;
        for i in 0..nu {
            m.vertices.push(ring(r, z, i));
        }
        for i in 0..nu as u32 {
            let (a, b) = (first + i, first + (i + 1) % nu as u32);
            m.faces.push(if end == 0 {
                [centre, b, a]
            } else {
                [centre, a, b]
            });
        }
    }
    orient_outward(m)
}

/// A tube of radius `radius` around the closed curve `c(t)`, t ∈ [0, 1); `up_hint(t)` gives a
/// direction not parallel to the tangent, used to build a periodic frame.
pub(crate) fn tube(
    n_along: usize,
    n_around: usize,
    radius: f64,
    c: impl Fn(f64) -> Vector3<f64>,
    up_hint: impl Fn(f64) -> Vector3<f64>,
) -> TriMesh {
    let mut m = TriMesh::default();
    for k in 0..n_along {
        let t = k as f64 / n_along as f64;
        let h = 0.5 / n_along as f64;
        let tangent = (c(t + h) - c(t - h)).normalize();
        let hint = up_hint(t);
        let n = (hint - tangent * hint.dot(&tangent)).normalize();
        let b = tangent.cross(&n);
        let p = c(t);
        for i in 0..n_around {
            let a = TAU * i as f64 / n_around as f64;
            m.vertices.push(p + (n * a.cos() + b * a.sin()) * radius);
        }
    }
    let idx = |k: usize, i: usize| ((k % n_along) * n_around + i % n_around) as u32;
    for k in 0..n_along {
        for i in 0..n_around {
            let (a, b, c2, d) = (idx(k, i), idx(k + 1, i), idx(k + 1, i + 1), idx(k, i + 1));
            m.faces.push([a, b, c2]);
            m.faces.push([a, c2, d]);
        }
    }
    orient_outward(m)
}

/// An axis-aligned box from `lo` to `hi`, 4 vertices per face (flat shading).
pub(crate) fn cuboid(lo: Vector3<f64>, hi: Vector3<f64>) -> TriMesh {
    let mut m = TriMesh::default();
    let corner = |s: [usize; 3]| {
        Vector3::new(
            if s[0] == 0 { lo.x } else { hi.x },
            if s[1] == 0 { lo.y } else { hi.y },
            if s[2] == 0 { lo.z } else { hi.z },
        )
    };
    // Each face: four corners counter-clockwise seen from outside.
    let quads: [[[usize; 3]; 4]; 6] = [
        [[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]],
        [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
        [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]],
        [[0, 1, 0], [0, 1, 1], [1, 1, 1], [1, 1, 0]],
        [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0]],
        [[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]],
    ];
    for q in quads {
        let b = m.vertices.len() as u32;
        m.vertices.extend(q.iter().map(|&s| corner(s)));
        m.faces.push([b, b + 1, b + 2]);
        m.faces.push([b, b + 2, b + 3]);
    }
    m
}

/// A flat rectangle `origin + s·a + t·b` (s, t ∈ [0, 1]) split into `ns × nt` cells, facing
/// `a × b`.
pub(crate) fn grid_quad(
    origin: Vector3<f64>,
    a: Vector3<f64>,
    b: Vector3<f64>,
    ns: usize,
    nt: usize,
) -> TriMesh {
    let mut m = TriMesh::default();
    for j in 0..=nt {
        for i in 0..=ns {
            m.vertices
                .push(origin + a * (i as f64 / ns as f64) + b * (j as f64 / nt as f64));
        }
    }
    let idx = |i: usize, j: usize| (j * (ns + 1) + i) as u32;
    for j in 0..nt {
        for i in 0..ns {
            m.faces.push([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)]);
            m.faces.push([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]);
        }
    }
    m
}

/// Appends `b`'s triangles to `a`.
pub(crate) fn merge(a: &mut TriMesh, b: TriMesh) {
    let off = a.vertices.len() as u32;
    a.vertices.extend(b.vertices);
    a.faces
        .extend(b.faces.into_iter().map(|f| f.map(|i| i + off)));
}

/// Flips all faces if the signed volume is negative (closed meshes only).
fn orient_outward(mut m: TriMesh) -> TriMesh {
    let vol: f64 = m
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| m.vertices[i as usize]);
            a.dot(&b.cross(&c))
        })
        .sum();
    if vol < 0.0 {
        for f in &mut m.faces {
            f.swap(1, 2);
        }
    }
    m
}

/// Area-weighted vertex normals (unit; zero for unused vertices).
pub(crate) fn vertex_normals(m: &TriMesh) -> Vec<Vector3<f64>> {
    let mut n = vec![Vector3::zeros(); m.vertices.len()];
    for f in &m.faces {
        let [a, b, c] = f.map(|i| m.vertices[i as usize]);
        let fnorm = (b - a).cross(&(c - a));
        for &i in f {
            n[i as usize] += fnorm;
        }
    }
    for v in &mut n {
        let l = v.norm();
        if l > 0.0 {
            *v /= l;
        }
    }
    n
}

fn spe(w: f64, m: f64) -> f64 {
    w.signum() * w.abs().powf(m)
}

/// A superellipsoid with bumps, centred at the origin, semi-axes `axes`.
fn blob(rng: &mut StdRng, axes: Vector3<f64>, bumps: f64) -> TriMesh {
    let e1 = rng.random_range(0.45..1.3);
    let e2 = rng.random_range(0.45..1.3);
    let terms: Vec<(f64, f64, f64, f64)> = (0..4)
        .map(|_| {
            (
                f64::from(rng.random_range(1..4u32)),
                f64::from(rng.random_range(1..4u32)),
                rng.random_range(0.0..TAU),
                rng.random_range(0.3..1.0),
            )
        })
        .collect();
    let norm: f64 = terms.iter().map(|t| t.3).sum();
    sphere_grid(112, 56, |u, v| {
        let theta = TAU * u;
        let phi = PI * v - PI / 2.0;
        let bump: f64 = terms
            .iter()
            .map(|&(ku, kv, ph, a)| a * (ku * theta + ph).sin() * (kv * (phi + PI / 2.0)).sin())
            .sum::<f64>()
            / norm;
        let s = 1.0 + bumps * bump;
        Vector3::new(
            axes.x * spe(phi.cos(), e1) * spe(theta.cos(), e2) * s,
            axes.y * spe(phi.cos(), e1) * spe(theta.sin(), e2) * s,
            axes.z * spe(phi.sin(), e1) * s,
        )
    })
}

fn bottle(rng: &mut StdRng) -> TriMesh {
    let body_r = rng.random_range(0.3..0.45);
    let neck_r = body_r * rng.random_range(0.3..0.55);
    let shoulder = rng.random_range(0.45..0.65);
    let neck_start = shoulder + rng.random_range(0.12..0.2);
    let wave = rng.random_range(0.0..0.06);
    let waves = f64::from(rng.random_range(1..4u32));
    let n = 48;
    let profile: Vec<(f64, f64)> = (0..=n)
        .map(|k| {
            let z = k as f64 / n as f64;
            let r = if z < 0.04 {
                // Rounded foot.
                body_r * (0.85 + 0.15 * (z / 0.04))
            } else if z < shoulder {
                body_r * (1.0 + wave * (waves * PI * z / shoulder).sin())
            } else if z < neck_start {
                let t = (z - shoulder) / (neck_start - shoulder);
                let s = 0.5 - 0.5 * (PI * t).cos();
                body_r + (neck_r - body_r) * s
            } else if z > 0.96 {
                neck_r * 1.15
            } else {
                neck_r
            };
            (r, z)
        })
        .collect();
    lathe(&profile, 96, rng.random_range(0.75..1.0))
}

fn stack(rng: &mut StdRng) -> TriMesh {
    let w = rng.random_range(0.35..0.5);
    let d = w * rng.random_range(0.6..1.0);
    let h = rng.random_range(0.25..0.4);
    // Boxy superellipsoid base.
    let mut base = sphere_grid(96, 48, |u, v| {
        let theta = TAU * u;
        let phi = PI * v - PI / 2.0;
        Vector3::new(
            w * spe(phi.cos(), 0.3) * spe(theta.cos(), 0.3),
            d * spe(phi.cos(), 0.3) * spe(theta.sin(), 0.3),
            h * spe(phi.sin(), 0.3) + h,
        )
    });
    let top_r = rng.random_range(0.22..0.35);
    let mut top = if rng.random_bool(0.5) {
        blob(rng, Vector3::new(top_r, top_r * 0.9, top_r), 0.08)
    } else {
        lathe(
            &[
                (top_r * 0.8, -top_r),
                (top_r, -top_r * 0.6),
                (top_r, top_r * 0.6),
                (top_r * 0.6, top_r),
            ],
            64,
            1.0,
        )
    };
    let lo = top
        .vertices
        .iter()
        .map(|p| p.z)
        .fold(f64::INFINITY, f64::min);
    let dx = rng.random_range(-0.1..0.1) * w;
    for p in &mut top.vertices {
        p.z += 2.0 * h - lo - 0.02;
        p.x += dx;
    }
    merge(&mut base, top);
    base
}

fn knot(rng: &mut StdRng) -> TriMesh {
    let (p, q) = if rng.random_bool(0.5) {
        (2.0, 3.0)
    } else {
        (3.0, 2.0)
    };
    let big_r = 1.0;
    let small_r = rng.random_range(0.35..0.5);
    let tube_r = rng.random_range(0.2..0.28);
    let curve = move |t: f64| {
        let a = TAU * t;
        let r = big_r + small_r * (q * a).cos();
        Vector3::new(
            r * (p * a).cos(),
            r * (p * a).sin(),
            small_r * (q * a).sin(),
        )
    };
    let hint = move |t: f64| {
        let a = TAU * t;
        curve(t) - Vector3::new(big_r * (p * a).cos(), big_r * (p * a).sin(), 0.0)
    };
    let mut m = tube(320, 24, tube_r, curve, hint);
    // Stand it up, tilted a little.
    let tilt = rng.random_range(70.0f64..90.0).to_radians();
    let (s, c) = tilt.sin_cos();
    for v in &mut m.vertices {
        *v = Vector3::new(v.x, c * v.y - s * v.z, s * v.y + c * v.z);
    }
    m
}

/// Places a mesh: random yaw about +z, scaled so its `measure` (height or longest side) is
/// `target` but its longest side at most `max_side`, footprint centred on the origin, resting
/// on z = 0; coordinates rounded to f32 so the written PLY is exactly the rendered surface.
pub(crate) fn place(m: &mut TriMesh, yaw: f64, target: f64, by_height: bool, max_side: f64) {
    let (s, c) = yaw.sin_cos();
    for v in &mut m.vertices {
        *v = Vector3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z);
    }
    let Some((lo, hi)) = m.bounds() else { return };
    let ext = hi - lo;
    let measure = if by_height { ext.z } else { ext.max() };
    let k = if measure > 0.0 {
        (target / measure).min(max_side / ext.max())
    } else {
        1.0
    };
    let centre = Vector3::new((lo.x + hi.x) * 0.5, (lo.y + hi.y) * 0.5, lo.z);
    for v in &mut m.vertices {
        *v = ((*v - centre) * k).map(|x| f64::from(x as f32));
    }
}

/// Details of a generated salient object, for `scene.json`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct ObjectInfo {
    pub kind: ShapeKind,
    pub height_m: f64,
    pub yaw_deg: f64,
}

pub(crate) fn procedural_object(seed: u64) -> (TriMesh, ObjectInfo) {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x6f62_6a65_6374);
    let kind = match rng.random_range(0..4) {
        0 => ShapeKind::Blob,
        1 => ShapeKind::Bottle,
        2 => ShapeKind::Stack,
        _ => ShapeKind::Knot,
    };
    let mut m = match kind {
        ShapeKind::Blob => {
            let a = Vector3::new(
                rng.random_range(0.6..1.0),
                rng.random_range(0.5..0.9),
                rng.random_range(0.7..1.2),
            );
            let bumps = rng.random_range(0.08..0.2);
            blob(&mut rng, a, bumps)
        }
        ShapeKind::Bottle => bottle(&mut rng),
        ShapeKind::Stack => stack(&mut rng),
        ShapeKind::Knot => knot(&mut rng),
    };
    let height = rng.random_range(0.3..0.6);
    let yaw = rng.random_range(0.0..360.0f64);
    place(&mut m, yaw.to_radians(), height, true, 0.7);
    let top = m.bounds().map_or(0.0, |(_, hi)| hi.z);
    let info = ObjectInfo {
        kind,
        height_m: (top * 1e4).round() / 1e4,
        yaw_deg: (yaw * 1e3).round() / 1e3,
    };
    (m, info)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    /// Every undirected edge is used by exactly two faces, once in each direction.
    fn assert_closed(m: &TriMesh) {
        let mut edges: HashMap<(u32, u32), i32> = HashMap::new();
        for f in &m.faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_default() += if a < b { 1 } else { -1 };
            }
        }
        assert!(
            edges.values().all(|&v| v == 0),
            "mesh has open or flipped edges"
        );
    }

    #[test]
    fn builders_make_closed_outward_meshes() {
        let s = sphere_grid(16, 8, |u, v| {
            let (t, p) = (TAU * u, PI * v - PI / 2.0);
            Vector3::new(p.cos() * t.cos(), p.cos() * t.sin(), p.sin())
        });
        assert_closed(&s);
        let vol: f64 = s
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| s.vertices[i as usize]);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum();
        assert!(vol > 3.0 && vol < 4.2);
        assert_closed(&tube(
            40,
            8,
            0.1,
            |t| Vector3::new((TAU * t).cos(), (TAU * t).sin(), 0.0),
            |_| Vector3::z(),
        ));
    }

    #[test]
    fn procedural_objects_rest_on_the_ground_at_the_origin() {
        let mut kinds = std::collections::HashSet::new();
        for seed in 0..16 {
            let (m, info) = procedural_object(seed);
            kinds.insert(info.kind);
            let (lo, hi) = m.bounds().unwrap();
            assert!(lo.z.abs() < 1e-9, "seed {seed}: bottom at {}", lo.z);
            assert!((0.2..0.61).contains(&hi.z), "seed {seed}: height {}", hi.z);
            assert!((hi - lo).max() < 0.7 + 1e-6);
            assert!((lo.x + hi.x).abs() < 1e-6 && (lo.y + hi.y).abs() < 1e-6);
            assert!(m.vertices.iter().all(|v| v.x == f64::from(v.x as f32)));
            assert!(m.faces.len() > 5000);
            if matches!(info.kind, ShapeKind::Blob | ShapeKind::Knot) {
                assert_closed(&m);
            }
        }
        assert!(kinds.len() >= 3, "{kinds:?}");
    }
}
