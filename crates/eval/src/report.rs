//! Scoring a result folder against a benchmark scene, and the summary table.

use std::path::{Path, PathBuf};

use autorecon_geometry::sim3::Sim3;
use autorecon_geometry::{BoxFile, CamerasFile, OrientedBox, TriMesh, Vector3, ply};
use serde::Serialize;

use autorecon_asset::Placement;

use crate::EvalError;
use crate::boxes::{average_precision, box_iou};
use crate::labels::{LabelScores, label_scores};
use crate::masks::{Mask, boundary_iou, gap_iou, mask_iou, polygon_mask, read_png, windowed_iou};
use crate::mesh::{ChamferResult, chamfer};
use crate::pose::{Alignment, PoseErrors, align_cameras, errors_with};

/// Surface samples per mesh for Chamfer.
pub const CHAMFER_SAMPLES: usize = 100_000;
/// Seed of the Chamfer sampling.
pub const CHAMFER_SEED: u64 = 0;
/// Boundary IoU band: 2 % of the image diagonal.
pub const BOUNDARY_DILATION_RATIO: f64 = 0.02;
/// Point-label tolerance: 2 % of the ground-truth box diagonal.
pub const LABEL_TOLERANCE: f64 = 0.02;

/// Everything measured for one scene; `None` where the result lacks the input.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneScores {
    pub scene: String,
    pub pose: Option<PoseErrors>,
    pub box_iou: Option<f64>,
    /// Mean over the result's masks.
    pub mask_iou: Option<f64>,
    /// Mean over the result's masks.
    pub boundary_iou: Option<f64>,
    /// Mask IoU where only the ground-truth box's lower half can show (inside its image and
    /// outside the upper half's: legs, stems, feet and the space between them), mean over
    /// the masks.
    pub lower_mask_iou: Option<f64>,
    /// IoU of the gaps of the ground-truth silhouettes (background inside their convex hull)
    /// with the result's background there ([`crate::masks::gap_iou`]), mean over the frames
    /// that have gaps; None when none has.
    pub gap_iou: Option<f64>,
    pub chamfer: Option<ChamferResult>,
    pub labels: Option<LabelScores>,
    /// Chamfer of the exported model's geometry (`mesh.glb`, simplified to the job's face
    /// budget), as `chamfer` is of `mesh.ply`.
    pub export_chamfer: Option<ChamferResult>,
    pub export_faces: Option<usize>,
    /// Size of `mesh.glb` in bytes.
    pub export_bytes: Option<u64>,
    /// The exports at the frames left out of the texture ([`crate::score_texture`]).
    pub texture: Option<crate::TextureScores>,
    /// Result files that were absent (or unusable), so their scores are `None`.
    pub missing: Vec<String>,
}

fn ply_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Ply {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn read_mesh(path: &Path) -> Result<TriMesh, EvalError> {
    ply::read_mesh(path).map_err(|e| ply_err(path, e))
}

/// The result box in the ground-truth frame: centre through the similarity, rotation
/// `R_align · R_box`, half extents times its scale.
pub fn map_box(sim3: &Sim3, b: &OrientedBox) -> OrientedBox {
    OrientedBox {
        center: sim3.apply(&b.center),
        rotation: sim3.rotation * b.rotation,
        half_extents: b.half_extents * sim3.scale,
    }
}

fn map_points(sim3: Option<&Sim3>, points: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
    match sim3 {
        Some(s) => points.iter().map(|p| s.apply(p)).collect(),
        None => points.to_vec(),
    }
}

fn stem_number(file: &str) -> Option<u64> {
    Path::new(file).file_stem()?.to_str()?.parse().ok()
}

/// A scene mask, the result's mask of the same frame, and the scene frame's index.
struct MaskPair {
    scene: PathBuf,
    result: PathBuf,
    index: u64,
}

/// Pairs of (scene mask, result mask) paths that both exist.
fn mask_pairs(
    scene_dir: &Path,
    scene_cams: &CamerasFile,
    result_dir: &Path,
    result_cams: Option<&CamerasFile>,
) -> Vec<MaskPair> {
    // Scene frame index → scene mask path; a scene's frame i is images/NNN.png, NNN = i.
    let scene_mask = |index: u64| -> PathBuf {
        let entry = scene_cams
            .frames
            .iter()
            .find(|f| f.source_index == Some(index) || stem_number(&f.file) == Some(index))
            .and_then(|f| f.mask.clone());
        scene_dir.join(entry.unwrap_or_else(|| format!("masks/{index:03}.png")))
    };
    let mut pairs = Vec::new();
    let mut seen = std::collections::HashSet::new();
    // Masks the result's cameras.json points at, or masks/<image stem>.png, by source index.
    if let Some(cams) = result_cams {
        for f in &cams.frames {
            let Some(index) = f.source_index.or_else(|| stem_number(&f.file)) else {
                continue;
            };
            let rel = f.mask.clone().unwrap_or_else(|| {
                let stem = Path::new(&f.file)
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .unwrap_or("");
                format!("masks/{stem}.png")
            });
            let r = result_dir.join(rel);
            let s = scene_mask(index);
            if r.is_file() && s.is_file() && seen.insert(index) {
                pairs.push(MaskPair {
                    scene: s,
                    result: r,
                    index,
                });
            }
        }
    }
    // Otherwise masks/NNN.png with NNN the scene frame index.
    if pairs.is_empty()
        && let Ok(entries) = std::fs::read_dir(result_dir.join("masks"))
    {
        let mut files: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        files.sort();
        for r in files {
            let Some(index) = r.to_str().and_then(stem_number) else {
                continue;
            };
            let s = scene_mask(index);
            if r.extension().is_some_and(|e| e == "png") && s.is_file() && seen.insert(index) {
                pairs.push(MaskPair {
                    scene: s,
                    result: r,
                    index,
                });
            }
        }
    }
    pairs
}

/// Mean mask scores over the pairs.
struct MaskScores {
    iou: f64,
    boundary_iou: f64,
    lower_iou: Option<f64>,
    gap_iou: Option<f64>,
}

/// The pixels of a `width × height` image of scene frame `index` where only the lower half
/// of `gt_box` can show: inside the image of the box's lower half and outside that of its
/// upper half, so that the body above cannot stand in for legs. None when the frame is
/// unknown or a corner is behind its camera.
fn lower_half_window(
    scene_cams: &CamerasFile,
    index: u64,
    gt_box: &OrientedBox,
    width: usize,
    height: usize,
) -> Option<Mask> {
    let frame = scene_cams
        .frames
        .iter()
        .enumerate()
        .find(|(i, f)| f.source_index.unwrap_or(*i as u64) == index)?
        .1;
    let k = scene_cams.intrinsics().scaled(width as u32, height as u32);
    let pose = autorecon_geometry::Pose::from_rows(&frame.world_to_camera);
    let up = gt_box.rotation.column(2).into_owned();
    let half = |sign: f64| OrientedBox {
        center: gt_box.center + up * (sign * gt_box.half_extents.z / 2.0),
        half_extents: Vector3::new(
            gt_box.half_extents.x,
            gt_box.half_extents.y,
            gt_box.half_extents.z / 2.0,
        ),
        rotation: gt_box.rotation,
    };
    let image_of = |b: OrientedBox| -> Option<Mask> {
        let mut corners = Vec::with_capacity(8);
        for c in b.corners() {
            let (u, v) = k.project(&pose.transform(&c))?;
            corners.push(autorecon_geometry::Vector2::new(u, v));
        }
        Some(polygon_mask(
            width,
            height,
            &autorecon_geometry::convex_hull_2d(&corners),
        ))
    };
    Some(image_of(half(-1.0))?.minus(&image_of(half(1.0))?))
}

fn score_masks(
    pairs: &[MaskPair],
    scene_cams: &CamerasFile,
    gt_box: &OrientedBox,
) -> Result<MaskScores, EvalError> {
    let (mut iou, mut biou) = (0.0, 0.0);
    let (mut lower, mut gaps) = (Vec::new(), Vec::new());
    for pair in pairs {
        let gt: Mask = read_png(&pair.scene)?;
        let pred = read_png(&pair.result)?.resized(gt.width, gt.height);
        iou += mask_iou(&gt, &pred);
        biou += boundary_iou(&gt, &pred, BOUNDARY_DILATION_RATIO);
        if let Some(window) = lower_half_window(scene_cams, pair.index, gt_box, gt.width, gt.height)
        {
            lower.extend(windowed_iou(&gt, &pred, &window));
        }
        gaps.extend(gap_iou(&gt, &pred));
    }
    let n = pairs.len() as f64;
    let average = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    Ok(MaskScores {
        iou: iou / n,
        boundary_iou: biou / n,
        lower_iou: average(&lower),
        gap_iou: average(&gaps),
    })
}

/// Scores whatever `result_dir` holds against the scene in `scene_dir` (`data/FORMAT.md`):
///
/// - `cameras.json`: pose errors ([`crate::pose_errors`]); the result's frames carry
///   `source_index` = the scene frame index. The similarity found here maps every other
///   result file from the result's world (after SfM, an arbitrary similarity of the scene's)
///   into the scene's; without `cameras.json` the result is taken to be in the scene frame.
/// - `box.json`: box IoU after mapping the box ([`map_box`]).
/// - `masks/NNN.png`: mean Mask IoU and Boundary IoU over the result's masks that have a
///   scene mask of the same frame (result frames' `mask` entries, or `masks/<image stem>.png`,
///   by `source_index`; else `masks/NNN.png` with NNN the scene frame index). Masks of another
///   resolution are resampled to the scene's (nearest, pixel centres).
/// - `mesh.ply`: Chamfer against `object.ply` ([`chamfer`], 100k samples, seed 0).
/// - `points.ply` with a `label` scalar: label scores ([`label_scores`]), label > 0 being
///   foreground, tolerance 2 % of the box diagonal.
///
/// Absent inputs are listed in `missing`; unreadable ones are errors.
pub fn score_result(scene_dir: &Path, result_dir: &Path) -> Result<SceneScores, EvalError> {
    let scene = scene_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let scene_cams = CamerasFile::read(&scene_dir.join("cameras.json"))?;
    let gt_box = BoxFile::read(&scene_dir.join("box.json"))?.to_box();
    let mut out = SceneScores {
        scene,
        pose: None,
        box_iou: None,
        mask_iou: None,
        boundary_iou: None,
        lower_mask_iou: None,
        gap_iou: None,
        chamfer: None,
        labels: None,
        export_chamfer: None,
        export_faces: None,
        export_bytes: None,
        texture: None,
        missing: Vec::new(),
    };

    let cams_path = result_dir.join("cameras.json");
    let result_cams = if cams_path.is_file() {
        Some(CamerasFile::read(&cams_path)?)
    } else {
        out.missing.push("cameras.json".into());
        None
    };
    let alignment: Option<Alignment> = match &result_cams {
        Some(c) => Some(align_cameras(&scene_cams, c)?),
        None => None,
    };
    if let (Some(c), Some(a)) = (&result_cams, &alignment) {
        out.pose = Some(errors_with(&scene_cams, c, a));
    }
    let sim3 = alignment.as_ref().map(|a| &a.sim3);

    let box_path = result_dir.join("box.json");
    if box_path.is_file() {
        let b = BoxFile::read(&box_path)?.to_box();
        let b = sim3.map_or(b, |s| map_box(s, &b));
        out.box_iou = Some(box_iou(&gt_box, &b));
    } else {
        out.missing.push("box.json".into());
    }

    let pairs = mask_pairs(scene_dir, &scene_cams, result_dir, result_cams.as_ref());
    if pairs.is_empty() {
        out.missing.push("masks".into());
    } else {
        let scores = score_masks(&pairs, &scene_cams, &gt_box)?;
        out.mask_iou = Some(scores.iou);
        out.boundary_iou = Some(scores.boundary_iou);
        out.lower_mask_iou = scores.lower_iou;
        out.gap_iou = scores.gap_iou;
    }

    let mesh_path = result_dir.join("mesh.ply");
    let points_path = result_dir.join("points.ply");
    let mut gt_mesh: Option<TriMesh> = None;
    if mesh_path.is_file() {
        let gt = read_mesh(&scene_dir.join("object.ply"))?;
        let mut pred = read_mesh(&mesh_path)?;
        pred.vertices = map_points(sim3, &pred.vertices);
        out.chamfer = Some(chamfer(&gt, &pred, &gt_box, CHAMFER_SAMPLES, CHAMFER_SEED));
        gt_mesh = Some(gt);
    } else {
        out.missing.push("mesh.ply".into());
    }

    let glb_path = result_dir.join("mesh.glb");
    if glb_path.is_file() && box_path.is_file() {
        let placement = Placement::on_footprint(&BoxFile::read(&box_path)?.to_box(), 1.0);
        let model = crate::read_glb(&glb_path, &placement)?;
        let exported = TriMesh {
            vertices: map_points(sim3, &model.positions),
            faces: model.faces,
            colors: None,
            normals: None,
        };
        let gt = match &gt_mesh {
            Some(m) => m.clone(),
            None => read_mesh(&scene_dir.join("object.ply"))?,
        };
        out.export_faces = Some(exported.faces.len());
        out.export_bytes = std::fs::metadata(&glb_path).ok().map(|m| m.len());
        out.export_chamfer = Some(chamfer(
            &gt,
            &exported,
            &gt_box,
            CHAMFER_SAMPLES,
            CHAMFER_SEED,
        ));
        out.texture = crate::score_texture(scene_dir, result_dir)?;
    } else {
        out.missing.push("mesh.glb".into());
    }

    if points_path.is_file() {
        let cloud = ply::read_points(&points_path).map_err(|e| ply_err(&points_path, e))?;
        match cloud.scalar("label") {
            Some(labels) => {
                let fg: Vec<bool> = labels.iter().map(|&l| l > 0.0).collect();
                let gt = match gt_mesh.take() {
                    Some(m) => m,
                    None => read_mesh(&scene_dir.join("object.ply"))?,
                };
                let points = map_points(sim3, &cloud.positions);
                out.labels = Some(label_scores(&points, &fg, &gt, &gt_box, LABEL_TOLERANCE));
            }
            None => out.missing.push("points.ply label".into()),
        }
    } else {
        out.missing.push("points.ply".into());
    }
    Ok(out)
}

fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = values.flatten().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn cell(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.decimals$}"))
}

/// A plain-text table in the spirit of the paper's: one row per scene and a mean row (each
/// column averaged over the scenes that have it; AP over the scenes with a box IoU, so a
/// scene without a box counts neither way). '-' marks a missing value.
pub fn format_table(rows: &[SceneScores]) -> String {
    let header = [
        "scene",
        "frames reg.",
        "rot° med",
        "trans% med",
        "box IoU",
        "AP@0.5",
        "AP@0.7",
        "mask IoU",
        "boundary IoU",
        "lower IoU",
        "gap IoU",
        "chamfer %",
        "F@1%",
        "label IoU",
    ];
    let ap = |iou: Option<f64>, t: f64| iou.map(|v| average_precision(&[v], t));
    let values = |r: &SceneScores| -> [Option<f64>; 12] {
        [
            r.pose.as_ref().map(|p| p.median_rotation_deg),
            r.pose.as_ref().map(|p| p.median_translation_pct),
            r.box_iou,
            ap(r.box_iou, 0.5),
            ap(r.box_iou, 0.7),
            r.mask_iou,
            r.boundary_iou,
            r.lower_mask_iou,
            r.gap_iou,
            r.chamfer.as_ref().map(|c| c.chamfer_l2_pct),
            r.chamfer.as_ref().map(|c| c.fscore_1pct),
            r.labels.as_ref().map(|l| l.iou),
        ]
    };
    const DECIMALS: [usize; 12] = [2, 2, 3, 2, 2, 3, 3, 3, 3, 3, 3, 3];
    let format_values = |v: [Option<f64>; 12]| -> Vec<String> {
        v.iter().zip(DECIMALS).map(|(&x, d)| cell(x, d)).collect()
    };
    let mut table: Vec<Vec<String>> = vec![header.iter().map(|h| h.to_string()).collect()];
    for r in rows {
        let mut line = vec![
            r.scene.clone(),
            r.pose.as_ref().map_or_else(
                || "-".to_string(),
                |p| format!("{}/{}", p.frames_registered, p.frames_total),
            ),
        ];
        line.extend(format_values(values(r)));
        table.push(line);
    }
    if !rows.is_empty() {
        let all: Vec<[Option<f64>; 12]> = rows.iter().map(values).collect();
        let means: [Option<f64>; 12] = std::array::from_fn(|k| mean(all.iter().map(|v| v[k])));
        let reg: Vec<&PoseErrors> = rows.iter().filter_map(|r| r.pose.as_ref()).collect();
        let frames = if reg.is_empty() {
            "-".to_string()
        } else {
            let (a, b) = reg.iter().fold((0, 0), |(a, b), p| {
                (a + p.frames_registered, b + p.frames_total)
            });
            format!("{a}/{b}")
        };
        let mut line = vec!["mean".to_string(), frames];
        line.extend(format_values(means));
        table.push(line);
    }
    let rules = if rows.is_empty() {
        vec![0]
    } else {
        vec![0, rows.len()]
    };
    layout(&table, &rules)
}

/// The table's cells in aligned columns (the first left-aligned, the rest right-aligned),
/// with a rule under each row numbered in `rules`.
fn layout(table: &[Vec<String>], rules: &[usize]) -> String {
    let columns = table.first().map_or(0, Vec::len);
    let widths: Vec<usize> = (0..columns)
        .map(|c| {
            table
                .iter()
                .map(|r| r[c].chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut s = String::new();
    for (i, r) in table.iter().enumerate() {
        let cells: Vec<String> = r
            .iter()
            .zip(&widths)
            .enumerate()
            .map(|(c, (v, &w))| {
                let pad = w - v.chars().count();
                if c == 0 {
                    format!("{v}{}", " ".repeat(pad))
                } else {
                    format!("{}{v}", " ".repeat(pad))
                }
            })
            .collect();
        s.push_str(cells.join("  ").trim_end());
        s.push('\n');
        if rules.contains(&i) {
            let total = widths.iter().sum::<usize>() + 2 * (widths.len().max(1) - 1);
            s.push_str(&"-".repeat(total));
            s.push('\n');
        }
    }
    s
}

/// The exports' table: the model's size and shape against `mesh.ply`'s, and the textured
/// model against the vertex-coloured one at the held-out frames. Empty when no row has
/// exports.
pub fn format_export_table(rows: &[SceneScores]) -> String {
    if rows.iter().all(|r| r.export_chamfer.is_none()) {
        return String::new();
    }
    let header = [
        "scene",
        "glb faces",
        "glb MB",
        "chamfer % ply",
        "chamfer % glb",
        "delta",
        "held out",
        "PSNR tex",
        "PSNR vtx",
        "dB gain",
        "SSIM tex",
        "SSIM vtx",
        "missed",
        "covered: PSNR tex",
        "PSNR vtx",
    ];
    let mut table: Vec<Vec<String>> = vec![header.iter().map(|h| h.to_string()).collect()];
    for r in rows {
        let full = r.chamfer.as_ref().map(|c| c.chamfer_l2_pct);
        let export = r.export_chamfer.as_ref().map(|c| c.chamfer_l2_pct);
        let delta = full.zip(export).map(|(a, b)| b - a);
        let t = r.texture.as_ref();
        let gain = t.and_then(|t| t.vertex_psnr.map(|v| t.textured_psnr - v));
        let cells = [
            r.scene.clone(),
            r.export_faces.map_or("-".into(), |f| f.to_string()),
            cell(r.export_bytes.map(|b| b as f64 / 1e6), 2),
            cell(full, 3),
            cell(export, 3),
            cell(delta, 3),
            t.map_or("-".into(), |t| t.frames.to_string()),
            cell(t.map(|t| t.textured_psnr), 2),
            cell(t.and_then(|t| t.vertex_psnr), 2),
            cell(gain, 2),
            cell(t.map(|t| t.textured_ssim), 3),
            cell(t.and_then(|t| t.vertex_ssim), 3),
            cell(t.map(|t| t.uncovered), 3),
            cell(t.map(|t| t.textured_psnr_covered), 2),
            cell(t.and_then(|t| t.vertex_psnr_covered), 2),
        ];
        table.push(cells.to_vec());
    }
    layout(&table, &[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::tests::{orbit, transformed};
    use crate::sampling::tests::cuboid;
    use autorecon_geometry::Matrix3;
    use autorecon_geometry::ply::PointCloud;

    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            let p = std::env::temp_dir().join(format!(
                "autorecon-eval-{name}-{}-{:?}",
                std::process::id(),
                std::thread::current().id()
            ));
            std::fs::remove_dir_all(&p).ok();
            std::fs::create_dir_all(p.join("masks")).unwrap();
            Self(p)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            std::fs::remove_dir_all(&self.0).ok();
        }
    }

    fn write_mask(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> bool) {
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([if f(x, y) { 255 } else { 0 }]))
            .save(path)
            .unwrap();
    }

    /// A scene: a 0.4 × 0.3 × 0.5 box on the ground, 12 orbit cameras, disc masks.
    fn write_scene(dir: &Path) -> (CamerasFile, OrientedBox, TriMesh) {
        let cams = orbit(12);
        cams.write(&dir.join("cameras.json")).unwrap();
        let (lo, hi) = (Vector3::new(-0.2, -0.15, 0.0), Vector3::new(0.2, 0.15, 0.5));
        let b = OrientedBox::axis_aligned(lo, hi);
        BoxFile::from_box(&b, Some([0.0, 0.0, 1.0, 0.0]))
            .write(&dir.join("box.json"))
            .unwrap();
        let mesh = cuboid(lo, hi);
        ply::write_mesh(&dir.join("object.ply"), &mesh, true).unwrap();
        for i in 0..12 {
            write_mask(&dir.join(format!("masks/{i:03}.png")), 64, 48, |x, y| {
                let (dx, dy) = (x as f64 - 32.0 - i as f64, y as f64 - 24.0);
                dx * dx + dy * dy < 100.0
            });
        }
        (cams, b, mesh)
    }

    fn rot_x(deg: f64) -> Matrix3<f64> {
        let (s, c) = deg.to_radians().sin_cos();
        Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    }

    #[test]
    fn a_perfect_result_in_another_frame_scores_perfectly() {
        let scene = TempDir::new("scene");
        let result = TempDir::new("result");
        let (cams, b, mesh) = write_scene(&scene.0);
        // The result's world: x_res = s R x_gt + t, every third frame dropped, frames
        // renumbered, source_index kept, masks at twice the resolution.
        let (s, r, t) = (0.5, rot_x(30.0), Vector3::new(0.2, -1.0, 3.0));
        let to_res = |p: &Vector3<f64>| s * (r * p) + t;
        let mut res = transformed(&cams, s, r, t);
        res.frames = res
            .frames
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % 3 != 2)
            .enumerate()
            .map(|(k, (i, mut f))| {
                f.file = format!("images/{k:03}.png");
                f.mask = Some(format!("masks/{k:03}.png"));
                f.source_index = Some(i as u64);
                let dx = i as f64;
                write_mask(
                    &result.0.join(format!("masks/{k:03}.png")),
                    128,
                    96,
                    |x, y| {
                        let (ddx, ddy) = ((x / 2) as f64 - 32.0 - dx, (y / 2) as f64 - 24.0);
                        ddx * ddx + ddy * ddy < 100.0
                    },
                );
                f
            })
            .collect();
        res.write(&result.0.join("cameras.json")).unwrap();
        let rb = OrientedBox {
            center: to_res(&b.center),
            rotation: r * b.rotation,
            half_extents: b.half_extents * s,
        };
        BoxFile::from_box(&rb, None)
            .write(&result.0.join("box.json"))
            .unwrap();
        let res_mesh = TriMesh {
            vertices: mesh.vertices.iter().map(to_res).collect(),
            ..mesh.clone()
        };
        ply::write_mesh(&result.0.join("mesh.ply"), &res_mesh, true).unwrap();
        let exported = autorecon_asset::TexturedMesh {
            positions: res_mesh.vertices.clone(),
            normals: res_mesh.face_normals_at_vertices(),
            uvs: vec![[0.5, 0.5]; res_mesh.vertices.len()],
            faces: res_mesh.faces.clone(),
            texture: image::RgbImage::new(2, 2),
        };
        let glb = autorecon_asset::glb_bytes(
            &exported,
            &Placement::on_footprint(&rb, 1.0),
            autorecon_asset::TextureFormat::Png,
        )
        .unwrap();
        std::fs::write(result.0.join("mesh.glb"), glb).unwrap();
        let pts = [
            Vector3::new(0.0, 0.0, 0.5),
            Vector3::new(0.2, 0.0, 0.25),
            Vector3::new(1.0, 1.0, 0.0),
            Vector3::new(-1.0, 0.5, 0.0),
        ];
        let cloud = PointCloud::new(pts.iter().map(to_res).collect())
            .with_scalar("label", vec![1.0, 2.0, 0.0, 0.0]);
        ply::write_points(&result.0.join("points.ply"), &cloud, true).unwrap();

        let sc = score_result(&scene.0, &result.0).unwrap();
        assert!(sc.missing.is_empty(), "{:?}", sc.missing);
        let p = sc.pose.as_ref().unwrap();
        assert_eq!((p.frames_total, p.frames_registered), (12, 8));
        assert!(
            p.max_rotation_deg < 1e-6 && p.max_translation_pct < 1e-6,
            "{p:?}"
        );
        assert!((sc.box_iou.unwrap() - 1.0).abs() < 1e-6, "{:?}", sc.box_iou);
        assert_eq!((sc.mask_iou, sc.boundary_iou), (Some(1.0), Some(1.0)));
        let c = sc.chamfer.as_ref().unwrap();
        // PLY stores float32 vertices: near zero, not zero.
        assert!(c.chamfer_l2_pct < 1e-3 && c.fscore_1pct == 1.0, "{c:?}");
        // mesh.glb, read back out of its y-up frame on the box's footprint, is the same mesh.
        let e = sc.export_chamfer.as_ref().unwrap();
        assert!(e.chamfer_l2_pct < 1e-3 && e.fscore_1pct == 1.0, "{e:?}");
        assert_eq!(sc.export_faces, Some(res_mesh.faces.len()));
        assert!(sc.texture.is_none(), "no frames were held out");
        let exports = format_export_table(std::slice::from_ref(&sc));
        assert!(
            exports.lines().count() == 3 && exports.contains("glb faces"),
            "{exports}"
        );
        let l = sc.labels.as_ref().unwrap();
        assert_eq!((l.precision, l.recall, l.iou), (1.0, 1.0, 1.0));

        let table = format_table(&[sc.clone(), sc]);
        assert!(table.contains("8/12") && table.contains("16/24"), "{table}");
        assert!(table.lines().any(|l| l.starts_with("mean")), "{table}");
    }

    #[test]
    fn missing_files_are_listed() {
        let scene = TempDir::new("scene-missing");
        let result = TempDir::new("result-missing");
        let (_, b, _) = write_scene(&scene.0);
        // Only a box, in the scene frame (no cameras: identity), shifted by half its width.
        let shifted = OrientedBox {
            center: b.center + Vector3::new(0.2, 0.0, 0.0),
            ..b
        };
        BoxFile::from_box(&shifted, None)
            .write(&result.0.join("box.json"))
            .unwrap();
        let sc = score_result(&scene.0, &result.0).unwrap();
        assert_eq!(
            sc.missing,
            vec![
                "cameras.json",
                "masks",
                "mesh.ply",
                "mesh.glb",
                "points.ply"
            ]
        );
        assert!((sc.box_iou.unwrap() - 1.0 / 3.0).abs() < 1e-9);
        assert!(sc.pose.is_none() && sc.chamfer.is_none() && sc.labels.is_none());
        let table = format_table(std::slice::from_ref(&sc));
        let row = table.lines().nth(2).unwrap();
        assert!(
            row.starts_with("scene-missing") || row.contains('-'),
            "{table}"
        );
        assert!(row.contains("0.333"), "{table}");
        // AP@0.5 and AP@0.7 of a 1/3 IoU are 0.
        assert!(row.contains("0.00"), "{table}");
    }
}
