//! How well the exported model shows the object: `mesh.glb` (the textured model, read back
//! from the file as a viewer reads it) and `mesh.ply` (vertex colours) rendered through the
//! cameras of the frames that were left out of the texture, against those frames inside the
//! ground-truth mask.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use autorecon_asset::{Placement, TexturedMesh, render_textured, render_vertex_colours};
use autorecon_geometry::{BoxFile, CamerasFile, Pose, read_mesh};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::images::{masked_psnr, masked_ssim};
use crate::masks::read_png;
use crate::pose::match_frames;
use crate::{EvalError, Mask};

/// The textured and the vertex-coloured model against the held-out frames (means over them),
/// inside the true mask (where a pixel the model misses counts as black), and inside the part
/// of it that both models cover (the colours alone, without the shape's errors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextureScores {
    pub frames: usize,
    pub textured_psnr: f64,
    pub textured_ssim: f64,
    /// None when the result has no `mesh.ply`.
    pub vertex_psnr: Option<f64>,
    pub vertex_ssim: Option<f64>,
    pub textured_psnr_covered: f64,
    pub vertex_psnr_covered: Option<f64>,
    /// The share of the true mask that the textured model does not cover.
    pub uncovered: f64,
}

/// A model read back from a binary glTF file into the object frame that `placement` put it
/// out of.
pub fn read_glb(path: &Path, placement: &Placement) -> Result<TexturedMesh, EvalError> {
    let invalid = |message: String| EvalError::Invalid(format!("{}: {message}", path.display()));
    let bytes = std::fs::read(path).map_err(|source| EvalError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let gltf = gltf::Gltf::from_slice(&bytes).map_err(|e| invalid(e.to_string()))?;
    let blob = gltf.blob.as_deref();
    let primitive = gltf
        .meshes()
        .flat_map(|m| m.primitives().collect::<Vec<_>>())
        .next()
        .ok_or_else(|| invalid("no mesh".into()))?;
    let reader = primitive.reader(|buffer| match buffer.source() {
        gltf::buffer::Source::Bin => blob,
        gltf::buffer::Source::Uri(_) => None,
    });
    let positions: Vec<[f32; 3]> = reader
        .read_positions()
        .ok_or_else(|| invalid("no POSITION".into()))?
        .collect();
    let normals: Vec<[f32; 3]> = reader
        .read_normals()
        .ok_or_else(|| invalid("no NORMAL".into()))?
        .collect();
    let uvs: Vec<[f32; 2]> = reader
        .read_tex_coords(0)
        .ok_or_else(|| invalid("no TEXCOORD_0".into()))?
        .into_f32()
        .collect();
    let indices: Vec<u32> = reader
        .read_indices()
        .ok_or_else(|| invalid("no indices".into()))?
        .into_u32()
        .collect();
    if indices.iter().any(|&i| i as usize >= positions.len())
        || uvs.len() != positions.len()
        || normals.len() != positions.len()
    {
        return Err(invalid(
            "indices, normals or texture coordinates do not match the vertices".into(),
        ));
    }
    let faces = indices
        .chunks_exact(3)
        .map(|f| [f[0], f[1], f[2]])
        .collect();
    let texture = primitive
        .material()
        .pbr_metallic_roughness()
        .base_color_texture()
        .ok_or_else(|| invalid("no base colour texture".into()))?
        .texture()
        .source()
        .source();
    let view = match texture {
        gltf::image::Source::View { view, .. } => view,
        gltf::image::Source::Uri { .. } => {
            return Err(invalid("the texture is not embedded".into()));
        }
    };
    let blob = blob.ok_or_else(|| invalid("no binary chunk".into()))?;
    let bytes = blob
        .get(view.offset()..view.offset() + view.length())
        .ok_or_else(|| invalid("the texture's buffer view is out of bounds".into()))?;
    let texture = image::load_from_memory(bytes)
        .map_err(|e| invalid(format!("the texture: {e}")))?
        .to_rgb8();
    Ok(TexturedMesh {
        positions: positions
            .iter()
            .map(|&q| placement.object_point(q))
            .collect(),
        normals: normals
            .iter()
            .map(|&n| placement.object_direction(n))
            .collect(),
        uvs,
        faces,
        texture,
    })
}

/// Scores the result's exports at its held-out frames (`report.json`'s
/// `asset.held_out_frames`, also under `reconstruct`); None when it held none out.
pub fn score_texture(
    scene_dir: &Path,
    result_dir: &Path,
) -> Result<Option<TextureScores>, EvalError> {
    let report: serde_json::Value = match std::fs::read(result_dir.join("report.json")) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map_err(|e| EvalError::Invalid(format!("report.json: {e}")))?,
        Err(_) => return Ok(None),
    };
    let asset = report
        .get("asset")
        .or_else(|| report.get("reconstruct").and_then(|r| r.get("asset")));
    let held_out: HashSet<u64> = asset
        .and_then(|a| a.get("held_out_frames"))
        .and_then(|h| h.as_array())
        .map(|h| h.iter().filter_map(|v| v.as_u64()).collect())
        .unwrap_or_default();
    if held_out.is_empty() {
        return Ok(None);
    }
    let scene_cams = CamerasFile::read(&scene_dir.join("cameras.json"))?;
    let cams = CamerasFile::read(&result_dir.join("cameras.json"))?;
    let obox = BoxFile::read(&result_dir.join("box.json"))?.to_box();
    let model = read_glb(
        &result_dir.join("mesh.glb"),
        &Placement::on_footprint(&obox, 1.0),
    )?;
    let coloured = read_mesh(&result_dir.join("mesh.ply")).ok();
    let gt_of: HashMap<usize, usize> = match_frames(&scene_cams, &cams)
        .into_iter()
        .map(|(gt, est)| (est, gt))
        .collect();
    let mut textured = Vec::new();
    let mut vertex = Vec::new();
    let mut uncovered = Vec::new();
    for (i, frame) in cams.frames.iter().enumerate() {
        if !held_out.contains(&frame.source_index.unwrap_or(i as u64)) {
            continue;
        }
        let Some(&g) = gt_of.get(&i) else { continue };
        let gt_frame = &scene_cams.frames[g];
        let real = read_rgb(&scene_dir.join(&gt_frame.file))?;
        let mask = match &gt_frame.mask {
            Some(m) => read_png(&scene_dir.join(m))?,
            None => continue,
        };
        if (mask.width, mask.height) != (real.width() as usize, real.height() as usize) {
            return Err(EvalError::Invalid(format!(
                "{}: mask and frame sizes differ",
                gt_frame.file
            )));
        }
        let k = cams.intrinsics().scaled(real.width(), real.height());
        let pose = Pose::from_rows(&frame.world_to_camera);
        let seen = render_textured(&model, &k, &pose);
        let coloured_seen = coloured
            .as_ref()
            .map(|mesh| render_vertex_colours(mesh, &k, &pose));
        let mut covered = mask.clone();
        for (i, inside) in covered.data.iter_mut().enumerate() {
            *inside =
                *inside && seen.covered[i] && coloured_seen.as_ref().is_none_or(|c| c.covered[i]);
        }
        let area = mask.data.iter().filter(|m| **m).count().max(1);
        let missed = mask
            .data
            .iter()
            .zip(&seen.covered)
            .filter(|(m, c)| **m && !**c)
            .count();
        uncovered.push(missed as f64 / area as f64);
        textured.push(scores(&seen.image, &real, &mask, &covered));
        if let Some(c) = &coloured_seen {
            vertex.push(scores(&c.image, &real, &mask, &covered));
        }
    }
    if textured.is_empty() {
        return Ok(None);
    }
    let mean =
        |v: &[Scores], pick: fn(&Scores) -> f64| v.iter().map(pick).sum::<f64>() / v.len() as f64;
    let vertex_mean = |pick: fn(&Scores) -> f64| (!vertex.is_empty()).then(|| mean(&vertex, pick));
    Ok(Some(TextureScores {
        frames: textured.len(),
        textured_psnr: mean(&textured, |s| s.psnr),
        textured_ssim: mean(&textured, |s| s.ssim),
        vertex_psnr: vertex_mean(|s| s.psnr),
        vertex_ssim: vertex_mean(|s| s.ssim),
        textured_psnr_covered: mean(&textured, |s| s.psnr_covered),
        vertex_psnr_covered: vertex_mean(|s| s.psnr_covered),
        uncovered: uncovered.iter().sum::<f64>() / uncovered.len() as f64,
    }))
}

struct Scores {
    psnr: f64,
    ssim: f64,
    psnr_covered: f64,
}

/// PSNR (capped at 100 dB) and SSIM of `rendered` against `real` inside `mask`, and PSNR
/// inside `covered`.
fn scores(rendered: &RgbImage, real: &RgbImage, mask: &Mask, covered: &Mask) -> Scores {
    let psnr = |m: &Mask| masked_psnr(rendered, real, m).unwrap_or(0.0).min(100.0);
    Scores {
        psnr: psnr(mask),
        ssim: masked_ssim(rendered, real, mask).unwrap_or(0.0),
        psnr_covered: psnr(covered),
    }
}

fn read_rgb(path: &Path) -> Result<RgbImage, EvalError> {
    image::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|e| EvalError::Image {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}
