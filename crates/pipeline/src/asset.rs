//! The extract stage's content-ready files: the mesh simplified to the job's face budget,
//! unwrapped, its base colour baked from the frames, written y-up on its footprint as
//! `mesh.glb`, `mesh.obj` (with `mesh.mtl`, `mesh.png` and all three in `mesh.obj.zip`) and
//! `mesh.usdz`. `mesh.ply` stays the full-resolution mesh in the object frame.

use std::path::Path;
use std::time::Instant;

use autorecon_asset::{
    BakeOptions, BakeView, Placement, TextureFormat, TexturedMesh, bake, simplify, unwrap,
    write_whole,
};
use autorecon_geometry::{CamerasFile, OrientedBox, Pose, TriMesh};
use serde::{Deserialize, Serialize};

use crate::{StageError, StageProgress};

pub const MESH_GLB: &str = "mesh.glb";
pub const MESH_OBJ: &str = "mesh.obj";
pub const MESH_MTL: &str = "mesh.mtl";
pub const MESH_TEXTURE: &str = "mesh.png";
pub const MESH_OBJ_ZIP: &str = "mesh.obj.zip";
pub const MESH_USDZ: &str = "mesh.usdz";

/// Every file [`write_assets`] writes.
pub const ASSET_FILES: &[&str] = &[
    MESH_GLB,
    MESH_OBJ,
    MESH_MTL,
    MESH_TEXTURE,
    MESH_OBJ_ZIP,
    MESH_USDZ,
];

/// Faces of the exported meshes unless the job asks otherwise.
pub const DEFAULT_TARGET_FACES: usize = 100_000;
/// The texture's width (its height is at most that).
pub const TEXTURE_SIZE: u32 = 2048;
/// Texels between the atlas's charts, and how far their colours are grown outwards.
const CHART_PADDING: u32 = 4;
const GROWN_PADDING: u32 = 16;

/// What the exports hold, in `report.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AssetReport {
    pub faces: usize,
    pub vertices: usize,
    pub texture_width: u32,
    pub texture_height: u32,
    /// The share of the charts' texels that a frame saw (the rest have the mesh's colours).
    pub texels_seen: f64,
    /// Object units to the files' units (1 unless the real size is known).
    pub scale: f64,
    pub seconds: f64,
}

/// Writes the exports of `mesh` (object frame) into `out_dir`, the texture baked from the
/// frames of `frames_dir` that `cameras` lists, placed on `obox`'s footprint. Progress goes
/// from `span.0` to `span.1` of the stage.
#[allow(clippy::too_many_arguments)]
pub fn write_assets(
    frames_dir: &Path,
    out_dir: &Path,
    cameras: &CamerasFile,
    mesh: &TriMesh,
    obox: &OrientedBox,
    target_faces: usize,
    progress: &mut dyn StageProgress,
    span: (f64, f64),
) -> Result<AssetReport, StageError> {
    let at = |done: f64| span.0 + (span.1 - span.0) * done;
    let started = Instant::now();
    let internal = |what: &str, e: autorecon_asset::AssetError| match e {
        autorecon_asset::AssetError::Stopped => StageError::Stopped,
        e => StageError::internal(what, e),
    };
    progress.report(at(0.0), "extract: simplifying the mesh");
    let simplified = simplify(mesh, target_faces);
    progress.report(at(0.05), "extract: unwrapping the mesh");
    let uv = unwrap(&simplified, TEXTURE_SIZE, CHART_PADDING, &|| true)
        .map_err(|e| internal("the uv atlas", e))?;
    if progress.should_stop() {
        return Err(StageError::Stopped);
    }
    let images = load_frames(frames_dir, cameras, progress)?;
    let k = cameras.intrinsics();
    let views: Vec<BakeView<'_>> = images
        .iter()
        .map(|(pose, image)| BakeView {
            intrinsics: k,
            pose: *pose,
            image,
        })
        .collect();
    let (texture, baked) = bake(
        &uv,
        &views,
        &BakeOptions {
            padding: GROWN_PADDING,
        },
        &mut |done| {
            progress.report(at(0.3 + 0.6 * done), "extract: baking the texture");
            !progress.should_stop()
        },
    )
    .map_err(|e| internal("the texture", e))?;
    drop(images);
    let textured = TexturedMesh {
        positions: uv.positions,
        normals: uv.normals,
        uvs: uv.uvs,
        faces: uv.faces,
        texture,
    };
    let scale = 1.0;
    let placement = Placement::on_footprint(obox, scale);
    progress.report(at(0.9), "extract: writing the model files");
    let glb = autorecon_asset::glb_bytes(&textured, &placement, TextureFormat::Png)
        .map_err(|e| internal(MESH_GLB, e))?;
    write_whole(&out_dir.join(MESH_GLB), &glb).map_err(|e| internal(MESH_GLB, e))?;
    autorecon_asset::write_obj(out_dir, "mesh", &textured, &placement, TextureFormat::Png)
        .map_err(|e| internal(MESH_OBJ, e))?;
    let usdz = autorecon_asset::usdz_bytes(&textured, &placement, TextureFormat::Png)
        .map_err(|e| internal(MESH_USDZ, e))?;
    write_whole(&out_dir.join(MESH_USDZ), &usdz).map_err(|e| internal(MESH_USDZ, e))?;
    progress.report(at(1.0), "extract: model files written");
    Ok(AssetReport {
        faces: textured.faces.len(),
        vertices: textured.positions.len(),
        texture_width: textured.texture.width(),
        texture_height: textured.texture.height(),
        texels_seen: baked.seen as f64 / baked.texels.max(1) as f64,
        scale,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The registered frames with their poses, as read from `dir`.
fn load_frames(
    dir: &Path,
    cameras: &CamerasFile,
    progress: &mut dyn StageProgress,
) -> Result<Vec<(Pose, image::RgbImage)>, StageError> {
    let mut frames = Vec::with_capacity(cameras.frames.len());
    for frame in &cameras.frames {
        if progress.should_stop() {
            return Err(StageError::Stopped);
        }
        let path = dir.join(&frame.file);
        let image = image::open(&path)
            .map_err(|e| StageError::internal(&frame.file, e))?
            .to_rgb8();
        frames.push((Pose::from_rows(&frame.world_to_camera), image));
    }
    Ok(frames)
}
