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
    /// A table-like or animal-like body on four or more thin legs, with open space under it.
    Legged,
    /// A figure (torso and head) on two thin legs.
    Biped,
    /// A top (a disc or a blob) on a thin stem over a flat foot.
    Pedestal,
    /// A lathed cup with a handle, whose opening shows the background through it.
    Handled,
    /// A seat on four straight legs an eighth to a sixth of its width across, the open space
    /// under it taking most of its height.
    Stool,
}

impl ShapeKind {
    pub const ALL: [ShapeKind; 9] = [
        Self::Blob,
        Self::Bottle,
        Self::Stack,
        Self::Knot,
        Self::Legged,
        Self::Biped,
        Self::Pedestal,
        Self::Handled,
        Self::Stool,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Blob => "blob",
            Self::Bottle => "bottle",
            Self::Stack => "stack",
            Self::Knot => "knot",
            Self::Legged => "legged",
            Self::Biped => "biped",
            Self::Pedestal => "pedestal",
            Self::Handled => "handled",
            Self::Stool => "stool",
        }
    }

    /// The kinds whose difficulty lies near the ground: thin legs, stems or feet.
    pub fn has_thin_lower_part(self) -> bool {
        matches!(
            self,
            Self::Legged | Self::Biped | Self::Pedestal | Self::Stool
        )
    }
}

impl std::str::FromStr for ShapeKind {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|kind| kind.as_str() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|k| k.as_str()).collect();
                format!("unknown shape {name:?}; one of {}", names.join(", "))
            })
    }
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
        normals: None,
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

/// A tube of radius `radius` along the open curve `c(t)`, t ∈ [0, 1], closed with a flat cap at
/// each end; `up_hint` as for [`tube`].
pub(crate) fn open_tube(
    n_along: usize,
    n_around: usize,
    radius: f64,
    c: impl Fn(f64) -> Vector3<f64>,
    up_hint: impl Fn(f64) -> Vector3<f64>,
) -> TriMesh {
    let mut m = TriMesh::default();
    let mut centres = Vec::new();
    for k in 0..=n_along {
        let t = k as f64 / n_along as f64;
        let h = 0.5 / n_along as f64;
        let tangent = (c((t + h).min(1.0)) - c((t - h).max(0.0))).normalize();
        let hint = up_hint(t);
        let n = (hint - tangent * hint.dot(&tangent)).normalize();
        let b = tangent.cross(&n);
        let p = c(t);
        centres.push(p);
        for i in 0..n_around {
            let a = TAU * i as f64 / n_around as f64;
            m.vertices.push(p + (n * a.cos() + b * a.sin()) * radius);
        }
    }
    let idx = |k: usize, i: usize| (k * n_around + i % n_around) as u32;
    for k in 0..n_along {
        for i in 0..n_around {
            let (a, b, c2, d) = (idx(k, i), idx(k + 1, i), idx(k + 1, i + 1), idx(k, i + 1));
            m.faces.push([a, b, c2]);
            m.faces.push([a, c2, d]);
        }
    }
    for (end, k) in [(0, 0), (1, n_along)] {
        let centre = m.vertices.len() as u32;
        m.vertices.push(centres[k]);
        for i in 0..n_around {
            let (a, b) = (idx(k, i), idx(k, i + 1));
            m.faces.push(if end == 0 {
                [centre, b, a]
            } else {
                [centre, a, b]
            });
        }
    }
    orient_outward(m)
}

/// A vertical rod of radius `r` from `z0` to `z1` at `(x, y)`, tapering to `taper · r` at the
/// bottom.
fn rod(x: f64, y: f64, r: f64, taper: f64, z0: f64, z1: f64) -> TriMesh {
    let mut m = lathe(&[(r * taper, z0), (r, z1)], 24, 1.0);
    for v in &mut m.vertices {
        v.x += x;
        v.y += y;
    }
    m
}

/// A boxy superellipsoid of half extents `half` centred at `(0, 0, zc)` (exponent 0.3, so its
/// bottom is flat over most of its footprint).
fn rounded_box(half: Vector3<f64>, zc: f64) -> TriMesh {
    sphere_grid(96, 48, |u, v| {
        let theta = TAU * u;
        let phi = PI * v - PI / 2.0;
        Vector3::new(
            half.x * spe(phi.cos(), 0.3) * spe(theta.cos(), 0.3),
            half.y * spe(phi.cos(), 0.3) * spe(theta.sin(), 0.3),
            half.z * spe(phi.sin(), 0.3) + zc,
        )
    })
}

/// A body on four or six thin legs that take 40–60 % of its height: a table-like slab or a
/// rounded animal-like block, sometimes with a head.
fn legged(rng: &mut StdRng) -> TriMesh {
    let leg_h = rng.random_range(0.4..0.6);
    let w = rng.random_range(0.45..0.6);
    let d = w * rng.random_range(0.55..0.9);
    let slab = rng.random_bool(0.5);
    let body_half_h = if slab {
        rng.random_range(0.04..0.07)
    } else {
        rng.random_range(0.12..0.2)
    };
    let mut m = rounded_box(Vector3::new(w, d, body_half_h), leg_h + body_half_h);
    let pairs = if !slab && rng.random_bool(0.3) { 3 } else { 2 };
    let r = rng.random_range(0.02..0.04);
    let taper = rng.random_range(0.6..1.0);
    let inset = rng.random_range(0.72..0.85);
    let top = leg_h + body_half_h * 0.3;
    for k in 0..pairs {
        let x = -w * inset + 2.0 * w * inset * k as f64 / (pairs - 1) as f64;
        for y in [-d * inset, d * inset] {
            merge(&mut m, rod(x, y, r, taper, 0.0, top));
        }
    }
    if !slab && rng.random_bool(0.6) {
        let hr = body_half_h * rng.random_range(0.9..1.3);
        let mut head = sphere_grid(48, 24, |u, v| {
            let (t, p) = (TAU * u, PI * v - PI / 2.0);
            Vector3::new(p.cos() * t.cos(), p.cos() * t.sin(), p.sin()) * hr
        });
        for v in &mut head.vertices {
            v.x += w * 0.95 + hr * 0.6;
            v.z += leg_h + body_half_h * 1.6;
        }
        merge(&mut m, head);
    }
    m
}

/// A seat on four legs 12–16 % of its width across that take 75–90 % of its height: legs
/// that span several pixels at a test capture's size.
fn stool(rng: &mut StdRng) -> TriMesh {
    let w = rng.random_range(0.4..0.5);
    let d = w * rng.random_range(0.8..1.0);
    let seat_half_h = rng.random_range(0.05..0.08);
    let leg_h = rng.random_range(0.5..0.7);
    let r = w * rng.random_range(0.12..0.16);
    let inset = rng.random_range(0.7..0.78);
    let mut m = rounded_box(Vector3::new(w, d, seat_half_h), leg_h + seat_half_h);
    for x in [-w * inset, w * inset] {
        for y in [-d * inset, d * inset] {
            merge(&mut m, rod(x, y, r, 0.9, 0.0, leg_h + seat_half_h));
        }
    }
    m
}

/// A torso and a head on two thin legs that take about half the figure's height, with small
/// feet.
fn biped(rng: &mut StdRng) -> TriMesh {
    let leg_h = rng.random_range(0.45..0.6);
    let torso = Vector3::new(
        rng.random_range(0.16..0.22),
        rng.random_range(0.1..0.15),
        rng.random_range(0.2..0.28),
    );
    let mut m = blob(rng, torso, 0.05);
    for v in &mut m.vertices {
        v.z += leg_h + torso.z * 0.9;
    }
    let hr = rng.random_range(0.09..0.13);
    let mut head = sphere_grid(48, 24, |u, v| {
        let (t, p) = (TAU * u, PI * v - PI / 2.0);
        Vector3::new(p.cos() * t.cos(), p.cos() * t.sin(), p.sin()) * hr
    });
    for v in &mut head.vertices {
        v.z += leg_h + torso.z * 1.8 + hr * 0.8;
    }
    merge(&mut m, head);
    let r = rng.random_range(0.028..0.04);
    let spread = torso.x * rng.random_range(0.45..0.65);
    for x in [-spread, spread] {
        merge(&mut m, rod(x, 0.0, r, 0.8, 0.03, leg_h + torso.z * 0.5));
        let foot = cuboid(
            Vector3::new(x - r * 1.6, -r * 1.6, 0.0),
            Vector3::new(x + r * 1.6, r * 3.5, 0.035),
        );
        merge(&mut m, foot);
    }
    m
}

/// A top (a disc or a blob) on a thin stem over a flat round foot, like a side table or a lamp.
fn pedestal(rng: &mut StdRng) -> TriMesh {
    let stem_h = rng.random_range(0.5..0.7);
    let foot_r = rng.random_range(0.18..0.26);
    let mut m = lathe(
        &[(foot_r, 0.0), (foot_r, 0.02), (foot_r * 0.8, 0.035)],
        64,
        1.0,
    );
    let stem_r = rng.random_range(0.02..0.035);
    merge(&mut m, rod(0.0, 0.0, stem_r, 1.0, 0.03, stem_h + 0.01));
    let top = if rng.random_bool(0.5) {
        let r = rng.random_range(0.3..0.42);
        let t = rng.random_range(0.03..0.06);
        lathe(&[(r * 0.95, 0.0), (r, t * 0.5), (r * 0.97, t)], 96, 1.0)
    } else {
        let r = rng.random_range(0.2..0.3);
        let mut b = blob(rng, Vector3::new(r, r * 0.9, r * 0.8), 0.08);
        for v in &mut b.vertices {
            v.z += r * 0.8;
        }
        b
    };
    let mut top = top;
    for v in &mut top.vertices {
        v.z += stem_h;
    }
    merge(&mut m, top);
    m
}

/// A lathed cup with a D-shaped handle on its side; the handle's ends enter the wall.
fn handled(rng: &mut StdRng) -> TriMesh {
    let r = rng.random_range(0.22..0.3);
    let h = rng.random_range(0.5..0.7);
    let flare = rng.random_range(1.0..1.15);
    let mut m = lathe(
        &[
            (r * 0.9, 0.0),
            (r, 0.04),
            (r * (1.0 + flare) * 0.5, h * 0.5),
            (r * flare, h),
        ],
        96,
        1.0,
    );
    let reach = rng.random_range(0.16..0.24);
    let (z0, z1) = (h * 0.2, h * 0.8);
    let tube_r = rng.random_range(0.025..0.04);
    let wall = move |z: f64| r + (r * flare - r) * (z / h).clamp(0.0, 1.0);
    let curve = move |t: f64| {
        let a = PI * t;
        let z = (z0 + z1) * 0.5 - (z1 - z0) * 0.5 * a.cos();
        Vector3::new(
            wall(z) - tube_r * 1.5 + (reach + tube_r * 1.5) * a.sin(),
            0.0,
            z,
        )
    };
    merge(&mut m, open_tube(64, 16, tube_r, curve, |_| Vector3::y()));
    m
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

/// The salient object for `seed`: of kind `kind`, or of a random one of the four compact kinds.
pub(crate) fn procedural_object(seed: u64, kind: Option<ShapeKind>) -> (TriMesh, ObjectInfo) {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x6f62_6a65_6374);
    let random_kind = match rng.random_range(0..4) {
        0 => ShapeKind::Blob,
        1 => ShapeKind::Bottle,
        2 => ShapeKind::Stack,
        _ => ShapeKind::Knot,
    };
    let kind = kind.unwrap_or(random_kind);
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
        ShapeKind::Legged => legged(&mut rng),
        ShapeKind::Biped => biped(&mut rng),
        ShapeKind::Pedestal => pedestal(&mut rng),
        ShapeKind::Handled => handled(&mut rng),
        ShapeKind::Stool => stool(&mut rng),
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
            let (m, info) = procedural_object(seed, None);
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

    /// Separate pieces of the surface below `fraction` of the object's height: points every
    /// centimetre on every triangle, within 2 cm of each other in one piece.
    fn pieces_below(m: &TriMesh, fraction: f64) -> usize {
        let (_, hi) = m.bounds().unwrap();
        let spacing = 0.01;
        let mut low = Vec::new();
        for f in &m.faces {
            let [a, b, c] = f.map(|i| m.vertices[i as usize]);
            if a.z.min(b.z).min(c.z) >= fraction * hi.z {
                continue;
            }
            let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
            let n = (longest / spacing).ceil().max(1.0) as usize;
            for i in 0..=n {
                for j in 0..=n - i {
                    let (u, v) = (i as f64 / n as f64, j as f64 / n as f64);
                    let p = a + (b - a) * u + (c - a) * v;
                    if p.z < fraction * hi.z {
                        low.push(p);
                    }
                }
            }
        }
        autorecon_geometry::euclidean_clusters(&low, 2.0 * spacing).len()
    }

    #[test]
    fn the_hard_kinds_have_thin_lower_parts_or_a_handle() {
        for seed in 0..4 {
            for kind in [
                ShapeKind::Legged,
                ShapeKind::Biped,
                ShapeKind::Pedestal,
                ShapeKind::Handled,
                ShapeKind::Stool,
            ] {
                let (m, info) = procedural_object(seed, Some(kind));
                assert_eq!(info.kind, kind);
                let (lo, hi) = m.bounds().unwrap();
                assert!(
                    lo.z.abs() < 1e-9,
                    "{kind:?} seed {seed}: bottom at {}",
                    lo.z
                );
                assert!(
                    (0.2..0.61).contains(&hi.z),
                    "{kind:?} seed {seed}: {}",
                    hi.z
                );
                assert!((hi - lo).max() < 0.7 + 1e-6);
                let half_side = (hi - lo).xy().max() / 2.0;
                match kind {
                    ShapeKind::Legged => {
                        let legs = pieces_below(&m, 0.3);
                        assert!(legs >= 4, "{kind:?} seed {seed}: {legs} legs");
                    }
                    ShapeKind::Stool => {
                        let legs = pieces_below(&m, 0.5);
                        assert_eq!(legs, 4, "{kind:?} seed {seed}");
                    }
                    ShapeKind::Biped => {
                        let legs = pieces_below(&m, 0.3);
                        assert_eq!(legs, 2, "{kind:?} seed {seed}");
                    }
                    ShapeKind::Pedestal => {
                        // Between its foot and its top, only the stem.
                        let stem = m
                            .vertices
                            .iter()
                            .filter(|v| v.z > 0.15 * hi.z && v.z < 0.5 * hi.z)
                            .map(|v| v.xy().norm())
                            .fold(0.0, f64::max);
                        assert!(stem < 0.15 * half_side, "{kind:?} seed {seed}: stem {stem}");
                    }
                    _ => {
                        // The handle makes the footprint longer than the cup is wide.
                        let flat: Vec<_> = m.vertices.iter().map(|v| v.xy()).collect();
                        let (_, _, half) = autorecon_geometry::min_area_rect(&flat);
                        assert!(half.x > 1.1 * half.y, "{kind:?} seed {seed}: {half:?}");
                    }
                }
            }
        }
        for kind in ShapeKind::ALL {
            assert_eq!(kind.as_str().parse::<ShapeKind>(), Ok(kind));
        }
        assert!("table".parse::<ShapeKind>().is_err());
    }
}
