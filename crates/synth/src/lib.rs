//! Procedural object-centric test scenes with exact ground truth.
//!
//! [`generate`] writes a scene folder in the layout of `data/FORMAT.md`: a salient object
//! resting on a tiled floor at the origin, a few clutter objects around it, walls further away,
//! and a hand-held camera orbit around the object. Frames are drawn by a CPU rasteriser with
//! solid (position-based) procedural textures and Lambert shading, so the texture is exact and
//! view-consistent; masks are the visible silhouette of the object at pixel centres, and
//! `object.ply` is exactly the rendered surface. Everything is deterministic in the seed.

mod obj;
mod orbit;
mod phone;
mod raster;
mod render;
mod shapes;
mod texture;

use std::path::{Path, PathBuf};
use std::process::Command;

use autorecon_geometry::obb::tight_upright_box;
use autorecon_geometry::plane::Plane;
use autorecon_geometry::{
    BoxFile, CamerasFile, FormatError, FrameEntry, Intrinsics, Pose, TriMesh, Vector3,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;
use serde_json::json;

pub use obj::parse_obj;
pub use phone::PhoneCamera;
pub use raster::silhouette;
pub use shapes::ShapeKind;

use crate::render::World;
use crate::texture::Material;

/// Where the salient object comes from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectSource {
    /// A random procedural shape ([`generate_object_mesh`]).
    Procedural,
    /// A procedural shape of this kind.
    Shape(ShapeKind),
    /// A PLY or OBJ mesh, +z up; it is yawed randomly, scaled so its longest side is
    /// 0.3–0.6 m, centred on the origin and set on the ground.
    Mesh(PathBuf),
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneSpec {
    pub seed: u64,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub object: ObjectSource,
    /// Clutter objects around the salient one (at most 5; fewer are placed when no free spot
    /// is found).
    pub clutter: usize,
    /// Horizontal field of view in degrees.
    pub hfov_deg: f64,
    /// Whether to encode `video.mp4` with ffmpeg.
    pub video: bool,
    /// Colour samples per pixel along each axis (1–4); masks always use one sample per pixel.
    pub supersample: u32,
    /// Range of the floor's hue in turns (`lo < hi`, within 0–1); the default keeps to warm
    /// beiges and browns, `(0.0, 1.0)` allows any.
    pub ground_hues: (f64, f64),
    /// Whether the object's lower third is dark and nearly untextured.
    pub dark_base: bool,
    /// Whether a quarter of the orbit comes so close that the object crosses the frame's edge.
    pub edge_views: bool,
    /// Record the orbit as this phone camera would, `frames` frames at its frame rate: then
    /// only `video.mp4` and the masks are written, no `images/` (frame i of cameras.json is
    /// the video's frame i), and `supersample` is replaced by the shutter's blur samples.
    pub phone: Option<PhoneCamera>,
}

impl Default for SceneSpec {
    fn default() -> Self {
        Self {
            seed: 0,
            frames: 48,
            width: 320,
            height: 240,
            object: ObjectSource::Procedural,
            clutter: 3,
            hfov_deg: 55.0,
            video: true,
            supersample: 2,
            ground_hues: (0.05, 0.15),
            dark_base: false,
            edge_views: false,
            phone: None,
        }
    }
}

/// What [`generate`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSummary {
    pub frames: usize,
    pub object_triangles: usize,
    /// Foreground pixels of each frame's mask.
    pub mask_pixels: Vec<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("invalid scene spec: {0}")]
    Spec(String),
    #[error("cannot read mesh {path}: {message}")]
    Mesh { path: String, message: String },
    #[error("cannot write {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot encode {path}: {source}")]
    Image {
        path: String,
        source: image::ImageError,
    },
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("cannot write {path}: {message}")]
    Ply { path: String, message: String },
    #[error(
        "ffmpeg was not found on PATH; install the debian package ffmpeg (apt-get install ffmpeg) or set video to false"
    )]
    FfmpegMissing,
    #[error("ffmpeg failed: {0}")]
    Ffmpeg(String),
    #[error("the object does not fit in view of frame {0}")]
    Fit(usize),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The fixed set of hard captures beside the dev scenes, by name: thin legs and stems, a
/// stool's thicker legs, a handle, a dark low-texture base and views where the object leaves
/// the frame, each at the dev scenes' size (48 frames of 480 × 360), and a phone's capture
/// ([`phone_capture`]).
pub fn hard_scenes() -> Vec<(&'static str, SceneSpec)> {
    let spec = |seed: u64, kind: ShapeKind| SceneSpec {
        seed,
        frames: 48,
        width: 480,
        height: 360,
        object: ObjectSource::Shape(kind),
        ..SceneSpec::default()
    };
    vec![
        ("legs-table", spec(101, ShapeKind::Legged)),
        ("legs-animal", spec(104, ShapeKind::Legged)),
        ("legs-stool", spec(109, ShapeKind::Stool)),
        ("biped", spec(102, ShapeKind::Biped)),
        ("pedestal", spec(103, ShapeKind::Pedestal)),
        ("handle", spec(105, ShapeKind::Handled)),
        (
            "dark-base",
            SceneSpec {
                dark_base: true,
                ..spec(106, ShapeKind::Legged)
            },
        ),
        (
            "edge-views",
            SceneSpec {
                edge_views: true,
                ..spec(107, ShapeKind::Stack)
            },
        ),
        ("phone", phone_capture(108)),
    ]
}

/// A capture as a phone films it: 30 s of 1080p at 30 fps around a random procedural object,
/// with motion blur, sensor noise, exposure and white-balance drift, H.264 at 16 Mbit/s.
pub fn phone_capture(seed: u64) -> SceneSpec {
    SceneSpec {
        seed,
        frames: 900,
        width: 1920,
        height: 1080,
        hfov_deg: 65.0,
        phone: Some(PhoneCamera::default()),
        ..SceneSpec::default()
    }
}

/// A random procedural salient object (see [`ShapeKind`]): 0.3–0.6 m tall (longest side at
/// most 0.7 m), footprint centred on the origin, resting on z = 0, vertices exactly
/// representable as f32. The same seed gives the object [`generate`] uses for that seed.
pub fn generate_object_mesh(seed: u64) -> TriMesh {
    shapes::procedural_object(seed, None).0
}

/// Reads a PLY (`.ply`) or OBJ (anything else) mesh, dropping unused vertices.
pub fn load_mesh(path: &Path) -> Result<TriMesh, SynthError> {
    let err = |message: String| SynthError::Mesh {
        path: path.display().to_string(),
        message,
    };
    let is_ply = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"));
    let mut m = if is_ply {
        autorecon_geometry::ply::read_mesh(path).map_err(|e| err(e.to_string()))?
    } else {
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        parse_obj(&text).map_err(err)?
    };
    obj::compact(&mut m);
    if m.faces.is_empty() || m.vertices.iter().any(|v| !v.iter().all(|x| x.is_finite())) {
        return Err(err("no usable triangles".into()));
    }
    Ok(m)
}

/// Per-frame timing-free provenance of one clutter object, for `scene.json`.
#[derive(Debug, Clone, Serialize)]
struct ClutterInfo {
    shape: &'static str,
    position: [f64; 3],
    distance_m: f64,
    size_m: [f64; 3],
    yaw_deg: f64,
    min_camera_distance_m: f64,
    near_occluding_frames: usize,
    material: Material,
    attempts: u32,
}

fn r4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

/// Places up to `count` clutter objects around the object (0.6–2.0 m from its centre), clear
/// of the object, each other and the camera path, and hiding the object in few frames.
fn place_clutter(
    rng: &mut StdRng,
    count: usize,
    poses: &[Pose],
    object: &TriMesh,
) -> Vec<(TriMesh, ClutterInfo)> {
    let (lo, hi) = object.bounds().unwrap_or_default();
    let centre = (lo + hi) * 0.5;
    let obj_r = object
        .vertices
        .iter()
        .map(|v| (v - centre).norm())
        .fold(0.0, f64::max);
    let obj_foot = object
        .vertices
        .iter()
        .map(|v| v.xy().norm())
        .fold(0.0, f64::max);
    let cams: Vec<Vector3<f64>> = poses.iter().map(Pose::center).collect();
    let mut placed: Vec<(TriMesh, ClutterInfo)> = Vec::new();
    let mut footprints: Vec<(Vector3<f64>, f64)> = Vec::new();
    for _ in 0..count {
        for attempt in 1..=400u32 {
            let shape = ["box", "cylinder", "sphere"][rng.random_range(0..3)];
            let size: [f64; 3] = match shape {
                "box" => [
                    rng.random_range(0.06..0.3),
                    rng.random_range(0.06..0.3),
                    rng.random_range(0.05..0.3),
                ],
                "cylinder" => {
                    let r = rng.random_range(0.03..0.12);
                    [2.0 * r, 2.0 * r, rng.random_range(0.06..0.35)]
                }
                _ => {
                    let r = rng.random_range(0.04..0.14);
                    [2.0 * r, 2.0 * r, 2.0 * r]
                }
            };
            let foot = 0.5 * size[0].hypot(size[1]);
            let bound = foot.hypot(size[2] * 0.5);
            let dist = rng.random_range(0.6..2.0);
            let az = rng.random_range(0.0..std::f64::consts::TAU);
            let pos = Vector3::new(dist * az.cos(), dist * az.sin(), 0.0);
            let sphere_c = pos + Vector3::new(0.0, 0.0, size[2] * 0.5);
            if dist - foot - obj_foot < 0.08 {
                continue;
            }
            if footprints
                .iter()
                .any(|(p, f)| (p - pos).norm() < f + foot + 0.05)
            {
                continue;
            }
            let cam_dist = cams
                .iter()
                .map(|c| (c - sphere_c).norm() - bound)
                .fold(f64::INFINITY, f64::min);
            if cam_dist < 0.2 {
                continue;
            }
            let occluding = cams
                .iter()
                .filter(|c| {
                    let to_o = centre - *c;
                    let to_c = sphere_c - *c;
                    let (d_o, d_c) = (to_o.norm(), to_c.norm());
                    d_c - bound < d_o
                        && to_o.angle(&to_c)
                            < (bound / d_c).min(1.0).asin() + (obj_r / d_o).min(1.0).asin()
                })
                .count();
            if occluding * 8 > poses.len() {
                continue;
            }
            let yaw = rng.random_range(0.0..std::f64::consts::PI);
            let mut mesh = match shape {
                "box" => shapes::cuboid(
                    Vector3::new(-size[0] / 2.0, -size[1] / 2.0, 0.0),
                    Vector3::new(size[0] / 2.0, size[1] / 2.0, size[2]),
                ),
                "cylinder" => {
                    shapes::lathe(&[(size[0] / 2.0, 0.0), (size[0] / 2.0, size[2])], 48, 1.0)
                }
                _ => {
                    let r = size[0] / 2.0;
                    shapes::sphere_grid(48, 24, |u, v| {
                        let (t, p) = (std::f64::consts::TAU * u, std::f64::consts::PI * (v - 0.5));
                        Vector3::new(
                            r * p.cos() * t.cos(),
                            r * p.cos() * t.sin(),
                            r + r * p.sin(),
                        )
                    })
                }
            };
            let (s, c) = yaw.sin_cos();
            for v in &mut mesh.vertices {
                *v = Vector3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z) + pos;
            }
            let material = Material::clutter(rng, size.iter().copied().fold(0.0, f64::max));
            footprints.push((pos, foot));
            placed.push((
                mesh,
                ClutterInfo {
                    shape,
                    position: [r4(pos.x), r4(pos.y), 0.0],
                    distance_m: r4(dist),
                    size_m: size.map(r4),
                    yaw_deg: r4(yaw.to_degrees()),
                    min_camera_distance_m: r4(cam_dist),
                    near_occluding_frames: occluding,
                    material,
                    attempts: attempt,
                },
            ));
            break;
        }
    }
    placed
}

fn validate(spec: &SceneSpec) -> Result<(), SynthError> {
    let bad = |m: &str| Err(SynthError::Spec(m.into()));
    if spec.frames == 0 || spec.frames > 1000 {
        return bad("frames must be 1 to 1000");
    }
    if !(16..=8192).contains(&spec.width) || !(16..=8192).contains(&spec.height) {
        return bad("width and height must be 16 to 8192");
    }
    if spec.clutter > 5 {
        return bad("at most 5 clutter objects");
    }
    if !(10.0..=120.0).contains(&spec.hfov_deg) {
        return bad("hfov_deg must be 10 to 120");
    }
    if !(1..=4).contains(&spec.supersample) {
        return bad("supersample must be 1 to 4");
    }
    let (lo, hi) = spec.ground_hues;
    if !(0.0 <= lo && lo < hi && hi <= 1.0) {
        return bad("ground_hues must be a range within 0 to 1");
    }
    if let Some(phone) = &spec.phone {
        phone.validate()?;
        if spec.edge_views {
            return bad("edge views are not recorded as a phone capture");
        }
    }
    Ok(())
}

/// Writes a scene to `out` (created if missing): `images/NNN.png`, `masks/NNN.png`,
/// `cameras.json`, `object.ply`, `box.json`, `scene.json` and, when `spec.video`,
/// `video.mp4`.
pub fn generate(spec: &SceneSpec, out: &Path) -> Result<SceneSummary, SynthError> {
    validate(spec)?;
    let mut rng = StdRng::seed_from_u64(spec.seed);

    // The salient object.
    let (object, object_json) = match &spec.object {
        ObjectSource::Procedural => {
            let (m, info) = shapes::procedural_object(spec.seed, None);
            (m, json!({ "source": "procedural", "shape": info }))
        }
        ObjectSource::Shape(kind) => {
            let (m, info) = shapes::procedural_object(spec.seed, Some(*kind));
            (m, json!({ "source": "procedural", "shape": info }))
        }
        ObjectSource::Mesh(path) => {
            let mut m = load_mesh(path)?;
            let side = rng.random_range(0.3..0.6);
            let yaw = rng.random_range(0.0..360.0f64);
            shapes::place(&mut m, yaw.to_radians(), side, false, side);
            (
                m,
                json!({ "source": "mesh", "file": path.display().to_string(),
                        "yaw_deg": r4(yaw), "longest_side_m": r4(side) }),
            )
        }
    };
    let (lo, hi) = object.bounds().unwrap_or_default();
    let mut object_material = Material::rich(&mut rng, (hi - lo).max());
    if spec.dark_base {
        object_material =
            Material::dark_base(&mut rng, object_material, lo.z + (hi.z - lo.z) / 3.0);
    }

    // Camera and trajectory.
    let fx = f64::from(spec.width) / 2.0 / (spec.hfov_deg.to_radians() / 2.0).tan();
    let k = Intrinsics {
        width: spec.width,
        height: spec.height,
        fx,
        fy: fx,
        cx: f64::from(spec.width) / 2.0,
        cy: f64::from(spec.height) / 2.0,
    };
    let (orbit, orbit_info) = orbit::plan(&mut rng, spec.frames, &k, &object);
    let mut poses = orbit.poses(spec.frames);
    let close = if spec.edge_views {
        orbit::close_in(&mut rng, &mut poses, &object)
    } else {
        0..0
    };
    if let Some(i) = (0..poses.len())
        .filter(|i| !close.contains(i))
        .find(|&i| !orbit::fits(&k, &poses[i], &object, 0.0))
    {
        return Err(SynthError::Fit(i));
    }

    // Clutter, room and light.
    let clutter = place_clutter(&mut rng, spec.clutter, &poses, &object);
    let mut world = World::new();
    world.add(&object, object_material.clone(), true);
    for (m, info) in &clutter {
        world.add(m, info.material.clone(), true);
    }
    let room = render::add_room(&mut rng, &mut world, spec.ground_hues);
    let light = render::Light::random(&mut rng);

    // Frames.
    let recording = match &spec.phone {
        Some(camera) => Some(phone::record(
            &world,
            &light,
            &k,
            &orbit,
            spec.frames,
            camera,
            spec.seed,
            out,
        )?),
        None => None,
    };
    let mask_pixels = match &recording {
        Some(recording) => recording.mask_pixels.clone(),
        None => render_frames(&world, &light, &k, &poses, spec, out)?,
    };

    // Ground truth files.
    let frames = poses
        .iter()
        .enumerate()
        .map(|(i, p)| FrameEntry {
            file: format!("images/{i:03}.png"),
            mask: Some(format!("masks/{i:03}.png")),
            world_to_camera: p.to_rows(),
            source_index: None,
        })
        .collect();
    let cameras = CamerasFile::new(&k, frames);
    cameras.write(&out.join("cameras.json"))?;
    let ply = out.join("object.ply");
    autorecon_geometry::ply::write_mesh(&ply, &object, true).map_err(|e| SynthError::Ply {
        path: ply.display().to_string(),
        message: e.to_string(),
    })?;
    let ground = Plane::z_up();
    let obb = tight_upright_box(&object.vertices, &ground);
    BoxFile::from_box(&obb, Some(ground.coefficients())).write(&out.join("box.json"))?;

    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut object_json = object_json;
    object_json["n_vertices"] = json!(object.vertices.len());
    object_json["n_triangles"] = json!(object.faces.len());
    object_json["longest_side_m"] = json!(r4((hi - lo).max()));
    object_json["height_m"] = json!(r4(hi.z - lo.z));
    object_json["material"] = json!(object_material);
    let scene = json!({
        "name": name,
        "seed": spec.seed,
        "split": "synthetic",
        "generator": {
            "crate": "autorecon-synth",
            "version": env!("CARGO_PKG_VERSION"),
            "renderer": "cpu rasteriser, solid procedural textures, lambert + hemisphere ambient",
        },
        "spec": spec,
        "object": object_json,
        "camera": {
            "model": "PINHOLE",
            "width": k.width, "height": k.height,
            "hfov_deg": spec.hfov_deg,
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "n_frames": spec.frames,
            "trajectory": orbit_info,
            "edge_frames": [close.start, close.end],
        },
        "ground": room.ground,
        "walls": room.walls,
        "distractors": clutter.iter().map(|(_, i)| i).collect::<Vec<_>>(),
        "lighting": light,
        "render": {
            "supersample": spec.supersample,
            "mask_pass": "1 sample at each pixel centre, visible silhouette (clutter occludes)",
        },
        "mask_pixels": mask_pixels,
        "phone": recording,
    });
    autorecon_geometry::format::write_json(&out.join("scene.json"), &scene)?;

    if spec.video && recording.is_none() {
        encode_video(out, spec.width, spec.height)?;
    }
    Ok(SceneSummary {
        frames: spec.frames,
        object_triangles: object.faces.len(),
        mask_pixels,
    })
}

/// Renders and writes `images/NNN.png` and `masks/NNN.png` of every pose; the mask pixels of
/// each frame.
fn render_frames(
    world: &World,
    light: &render::Light,
    k: &Intrinsics,
    poses: &[Pose],
    spec: &SceneSpec,
    out: &Path,
) -> Result<Vec<u64>, SynthError> {
    for dir in ["images", "masks"] {
        let d = out.join(dir);
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
    }
    poses
        .par_iter()
        .enumerate()
        .map(|(i, pose)| {
            let frame = render::render_frame(world, light, k, pose, spec.supersample);
            let img = out.join(format!("images/{i:03}.png"));
            render::write_png(&img, &frame.rgb, spec.width, spec.height, true)?;
            let mpath = out.join(format!("masks/{i:03}.png"));
            render::write_png(&mpath, &frame.mask, spec.width, spec.height, false)?;
            Ok(frame.mask.iter().filter(|&&m| m != 0).count() as u64)
        })
        .collect::<Result<Vec<u64>, SynthError>>()
}

/// H.264 needs even sides: pads an odd one by a pixel.
fn pad_to_even(cmd: &mut Command, width: u32, height: u32) {
    if width % 2 == 1 || height % 2 == 1 {
        cmd.args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"]);
    }
}

/// The error of an ffmpeg that could not be started.
fn ffmpeg_error(e: std::io::Error) -> SynthError {
    if e.kind() == std::io::ErrorKind::NotFound {
        SynthError::FfmpegMissing
    } else {
        SynthError::Ffmpeg(e.to_string())
    }
}

/// `video.mp4` from `images/%03d.png` at 10 fps (H.264, yuv420p, padded to even size).
fn encode_video(out: &Path, width: u32, height: u32) -> Result<(), SynthError> {
    let mut cmd = Command::new("ffmpeg");
    cmd.current_dir(out).args([
        "-v",
        "error",
        "-y",
        "-framerate",
        "10",
        "-i",
        "images/%03d.png",
    ]);
    pad_to_even(&mut cmd, width, height);
    cmd.args([
        "-c:v",
        "libx264",
        "-pix_fmt",
        "yuv420p",
        "-crf",
        "18",
        "video.mp4",
    ]);
    let output = cmd.output().map_err(ffmpeg_error)?;
    if !output.status.success() {
        return Err(SynthError::Ffmpeg(
            String::from_utf8_lossy(&output.stderr).trim().to_string(),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests;
