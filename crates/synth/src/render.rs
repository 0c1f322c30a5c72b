//! The scene as one triangle soup with per-object materials, the room around it, lighting, and
//! the per-frame renderer: a 1-sample ID pass for the mask, a supersampled ID + depth pass for
//! colour, then deferred shading of each sample from its exact surface point.

use std::path::Path;

use autorecon_geometry::{Intrinsics, Pose, TriMesh, Vector3};
use image::ImageEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use rand::Rng;
use serde::Serialize;

use crate::SynthError;
use crate::raster::{NONE, Target, Xform, to_camera};
use crate::shapes::grid_quad;
use crate::texture::{Material, Rgb};

/// Per-triangle data for deferred shading.
struct TriGeo {
    a: [f64; 3],
    e1: [f64; 3],
    e2: [f64; 3],
    /// Unnormalised face normal e1 × e2 and 1 / |n|².
    n: [f64; 3],
    inv_nn: f64,
}

struct Object {
    material: Material,
    smooth: bool,
}

/// All scene triangles; object 0 is the salient object.
pub(crate) struct World {
    verts: Vec<[f64; 3]>,
    normals: Vec<[f64; 3]>,
    tris: Vec<[u32; 3]>,
    tri_obj: Vec<u32>,
    geo: Vec<TriGeo>,
    objects: Vec<Object>,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn arr(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

impl World {
    pub(crate) fn new() -> Self {
        Self {
            verts: Vec::new(),
            normals: Vec::new(),
            tris: Vec::new(),
            tri_obj: Vec::new(),
            geo: Vec::new(),
            objects: Vec::new(),
        }
    }

    /// Adds an object; `smooth` interpolates vertex normals, otherwise faces shade flat.
    pub(crate) fn add(&mut self, mesh: &TriMesh, material: Material, smooth: bool) {
        let obj = self.objects.len() as u32;
        let off = self.verts.len() as u32;
        self.verts.extend(mesh.vertices.iter().map(arr));
        self.normals
            .extend(mesh.face_normals_at_vertices().iter().map(arr));
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| arr(&mesh.vertices[i as usize]));
            let e1 = sub(b, a);
            let e2 = sub(c, a);
            let n = cross(e1, e2);
            let nn = dot(n, n);
            self.geo.push(TriGeo {
                a,
                e1,
                e2,
                n,
                inv_nn: if nn > 0.0 { 1.0 / nn } else { 0.0 },
            });
            self.tris.push(f.map(|i| i + off));
            self.tri_obj.push(obj);
        }
        self.objects.push(Object { material, smooth });
    }
}

/// Provenance of the room, for `scene.json`.
#[derive(Debug, Serialize)]
pub(crate) struct RoomInfo {
    pub ground: serde_json::Value,
    pub walls: Vec<serde_json::Value>,
}

/// A tiled floor (hue drawn from `ground_hues`) and four textured walls around the origin.
pub(crate) fn add_room(rng: &mut impl Rng, world: &mut World, ground_hues: (f64, f64)) -> RoomInfo {
    let half = rng.random_range(3.6..4.3);
    let yaw = rng.random_range(0.0..std::f64::consts::FRAC_PI_2);
    let height = rng.random_range(2.6..3.2);
    let g = half * 1.5;
    let ground_mat = Material::ground(rng, ground_hues);
    world.add(
        &grid_quad(
            Vector3::new(-g, -g, 0.0),
            Vector3::new(2.0 * g, 0.0, 0.0),
            Vector3::new(0.0, 2.0 * g, 0.0),
            16,
            16,
        ),
        ground_mat.clone(),
        false,
    );
    let mut walls = Vec::new();
    for side in 0..4 {
        let a = yaw + f64::from(side) * std::f64::consts::FRAC_PI_2;
        let inward = Vector3::new(-a.cos(), -a.sin(), 0.0);
        let along = Vector3::new(-a.sin(), a.cos(), 0.0);
        let origin = -inward * half - along * half;
        let mat = Material::wall(rng, arr(&along));
        world.add(
            &grid_quad(origin, along * (2.0 * half), Vector3::z() * height, 8, 4),
            mat.clone(),
            false,
        );
        walls.push(serde_json::json!({
            "azimuth_deg": (a.to_degrees() * 100.0).round() / 100.0,
            "distance_m": (half * 1e3).round() / 1e3,
            "width_m": (2.0 * half * 1e3).round() / 1e3,
            "height_m": (height * 1e3).round() / 1e3,
            "material": mat,
        }));
    }
    RoomInfo {
        ground: serde_json::json!({ "half_size_m": (g * 1e3).round() / 1e3, "material": ground_mat }),
        walls,
    }
}

/// A sun and a sky/ground hemisphere ambient.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Light {
    /// Unit direction towards the sun.
    pub sun_dir: [f64; 3],
    pub sun: Rgb,
    pub sky: Rgb,
    pub bounce: Rgb,
}

impl Light {
    pub(crate) fn random(rng: &mut impl Rng) -> Self {
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let el = rng.random_range(35.0..65.0f64).to_radians();
        let s = rng.random_range(0.6..0.75);
        let a = rng.random_range(0.38..0.48);
        let r3 = |x: f64| (x * 1e4).round() / 1e4;
        Light {
            sun_dir: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()].map(r3),
            sun: [s, s * 0.97, s * 0.9].map(r3),
            sky: [a * 0.92, a * 0.97, a].map(r3),
            bounce: [a * 0.55, a * 0.5, a * 0.45].map(r3),
        }
    }
}

/// One rendered frame: RGB bytes and mask bytes (0 / 255), row-major.
pub(crate) struct Frame {
    pub rgb: Vec<u8>,
    pub mask: Vec<u8>,
}

fn shade(world: &World, light: &Light, id: u32, p: [f64; 3], dir: [f64; 3]) -> Rgb {
    if id == NONE {
        // Sky: brighter towards the horizon.
        let t = dir[2].clamp(0.0, 1.0);
        return [0.75 - 0.3 * t, 0.82 - 0.25 * t, 0.92 - 0.1 * t];
    }
    let t = id as usize;
    let g = &world.geo[t];
    let obj = &world.objects[world.tri_obj[t] as usize];
    let mut n = if obj.smooth {
        let ap = sub(p, g.a);
        let s = dot(g.n, cross(ap, g.e2)) * g.inv_nn;
        let u = dot(g.n, cross(g.e1, ap)) * g.inv_nn;
        let r = 1.0 - s - u;
        let [ia, ib, ic] = world.tris[t].map(|i| world.normals[i as usize]);
        let v = [
            r * ia[0] + s * ib[0] + u * ic[0],
            r * ia[1] + s * ib[1] + u * ic[1],
            r * ia[2] + s * ib[2] + u * ic[2],
        ];
        let l = dot(v, v).sqrt();
        if l > 1e-12 {
            v.map(|x| x / l)
        } else {
            g.n.map(|x| x * g.inv_nn.sqrt())
        }
    } else {
        g.n.map(|x| x * g.inv_nn.sqrt())
    };
    // Two-sided: face the viewer.
    if dot(n, dir) > 0.0 {
        n = n.map(|x| -x);
    }
    let albedo = obj.material.albedo(p);
    let diff = dot(n, light.sun_dir).max(0.0);
    let up = 0.5 + 0.5 * n[2];
    let mut c = [0.0; 3];
    for k in 0..3 {
        let amb = light.sky[k] * up + light.bounce[k] * (1.0 - up);
        c[k] = albedo[k] * (amb + light.sun[k] * diff);
    }
    c
}

/// Renders a frame: mask from a 1-sample pass, colour from `ss × ss` samples per pixel.
pub(crate) fn render_frame(
    world: &World,
    light: &Light,
    k: &Intrinsics,
    pose: &Pose,
    ss: u32,
) -> Frame {
    let cam = to_camera(&Xform::new(pose), &world.verts);
    let mut base = Target::new(k.width as usize, k.height as usize);
    base.draw(k, &cam, &world.tris, 0);
    let mask = object_mask(world, &base);
    let colour = if ss == 1 {
        shade_target(world, light, k, pose, &base, 1)
    } else {
        let ks = k.scaled(k.width * ss, k.height * ss);
        let mut target = Target::new(ks.width as usize, ks.height as usize);
        target.draw(&ks, &cam, &world.tris, 0);
        shade_target(world, light, k, pose, &target, ss)
    };
    let rgb = colour
        .iter()
        .map(|&c| (c * 255.0).round().clamp(0.0, 255.0) as u8)
        .collect();
    Frame { rgb, mask }
}

/// The object's visible silhouette at pixel centres: 255 where the first hit is the object.
pub(crate) fn render_mask(world: &World, k: &Intrinsics, pose: &Pose) -> Vec<u8> {
    let cam = to_camera(&Xform::new(pose), &world.verts);
    let mut base = Target::new(k.width as usize, k.height as usize);
    base.draw(k, &cam, &world.tris, 0);
    object_mask(world, &base)
}

/// Colour at pixel centres, one sample per pixel, `width × height × 3` values in `[0, 1]`
/// (brighter where the light allows), unquantised.
pub(crate) fn render_colour(world: &World, light: &Light, k: &Intrinsics, pose: &Pose) -> Vec<f64> {
    let cam = to_camera(&Xform::new(pose), &world.verts);
    let mut base = Target::new(k.width as usize, k.height as usize);
    base.draw(k, &cam, &world.tris, 0);
    shade_target(world, light, k, pose, &base, 1)
}

fn object_mask(world: &World, target: &Target) -> Vec<u8> {
    target
        .id
        .iter()
        .map(|&id| {
            if id != NONE && world.tri_obj[id as usize] == 0 {
                255
            } else {
                0
            }
        })
        .collect()
}

/// The mean colour of each pixel of `k`'s image over the `ss × ss` samples of `target` (drawn
/// with `k` scaled by `ss`), `width × height × 3` values.
fn shade_target(
    world: &World,
    light: &Light,
    k: &Intrinsics,
    pose: &Pose,
    target: &Target,
    ss: u32,
) -> Vec<f64> {
    let x = Xform::new(pose);
    let ks = k.scaled(k.width * ss, k.height * ss);
    let (w, h) = (k.width as usize, k.height as usize);
    let c = arr(&pose.center());
    let ss = ss as usize;
    let ws = w * ss;
    let norm = 1.0 / (ss * ss) as f64;
    let mut colour = vec![0.0f64; w * h * 3];
    let mut row_acc = vec![[0.0f64; 3]; w];
    for j in 0..h {
        row_acc.iter_mut().for_each(|a| *a = [0.0; 3]);
        for sj in 0..ss {
            let y = j * ss + sj;
            let dy = (y as f64 + 0.5 - ks.cy) / ks.fy;
            for xs in 0..ws {
                let idx = y * ws + xs;
                let dx = (xs as f64 + 0.5 - ks.cx) / ks.fx;
                let d = x.dir_to_world(&[dx, dy, 1.0]);
                let id = target.id[idx];
                let p = if id == NONE {
                    c
                } else {
                    let z = 1.0 / target.inv_depth[idx];
                    [c[0] + z * d[0], c[1] + z * d[1], c[2] + z * d[2]]
                };
                let col = shade(world, light, id, p, d);
                let acc = &mut row_acc[xs / ss];
                acc[0] += col[0];
                acc[1] += col[1];
                acc[2] += col[2];
            }
        }
        for (i, acc) in row_acc.iter().enumerate() {
            for ch in 0..3 {
                colour[(j * w + i) * 3 + ch] = acc[ch] * norm;
            }
        }
    }
    colour
}

/// Writes an 8-bit RGB (`color`) or grey PNG.
pub(crate) fn write_png(
    path: &Path,
    data: &[u8],
    width: u32,
    height: u32,
    color: bool,
) -> Result<(), SynthError> {
    let file = std::fs::File::create(path).map_err(|source| SynthError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let enc = PngEncoder::new_with_quality(
        std::io::BufWriter::new(file),
        CompressionType::Fast,
        FilterType::Adaptive,
    );
    let ty = if color {
        image::ExtendedColorType::Rgb8
    } else {
        image::ExtendedColorType::L8
    };
    enc.write_image(data, width, height, ty)
        .map_err(|source| SynthError::Image {
            path: path.display().to_string(),
            source,
        })
}
