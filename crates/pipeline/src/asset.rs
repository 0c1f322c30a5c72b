//! The extract stage's content-ready files: the mesh simplified to the job's face budget,
//! unwrapped, its base colour baked from the frames, written y-up on its footprint as
//! `mesh.glb`, `mesh.obj` (with `mesh.mtl`, `mesh.png` and all three in `mesh.obj.zip`) and
//! `mesh.usdz`. `mesh.ply` stays the full-resolution mesh in the object frame.

use std::path::Path;
use std::time::Instant;

use autorecon_api::{JobOptions, KnownSide};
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
pub const MESH_OBJ_ZIP: &str = "mesh.obj.zip";
pub const MESH_USDZ: &str = "mesh.usdz";
/// The textured model from four sides with its box.
pub const PREVIEW_FILE: &str = "preview.png";
/// The texture beside `mesh.obj`, by format.
pub const MESH_PNG: &str = "mesh.png";
pub const MESH_JPG: &str = "mesh.jpg";

/// Every file [`write_assets`] may write, whatever the options.
pub const ALL_ASSET_FILES: &[&str] = &[
    MESH_GLB,
    MESH_OBJ,
    MESH_MTL,
    MESH_PNG,
    MESH_JPG,
    MESH_OBJ_ZIP,
    MESH_USDZ,
    PREVIEW_FILE,
];

/// Faces of the exported meshes unless the job asks otherwise.
pub const DEFAULT_TARGET_FACES: usize = 100_000;
/// The texture's width (its height is at most that).
pub const TEXTURE_SIZE: u32 = 2048;
/// The quality of a JPEG texture.
pub const JPEG_QUALITY: u8 = 90;
/// Texels between the atlas's charts, and how far their colours are grown outwards.
const CHART_PADDING: u32 = 4;
const GROWN_PADDING: u32 = 16;

/// How the exports are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportOptions {
    /// Most faces of the exported models.
    pub target_faces: usize,
    pub texture_format: autorecon_api::TextureFormat,
    /// The object's real size, when the job gives one: the exports (and, in the `package`
    /// stage, every other geometric file) come out in metres.
    pub known_size: Option<KnownSide>,
    /// For measuring: every n-th registered frame (the first, the (n+1)-th, ...) is left
    /// out of the texture, so that it can be compared with frames it was not baked from;
    /// 0 leaves none out.
    pub hold_out_every: usize,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            target_faces: DEFAULT_TARGET_FACES,
            texture_format: autorecon_api::TextureFormat::Png,
            known_size: None,
            hold_out_every: 0,
        }
    }
}

impl ExportOptions {
    /// A job's export settings; its options were validated when the job was created.
    pub fn for_job(options: &JobOptions) -> Result<Self, StageError> {
        let known_size = options
            .scale
            .map(|size| size.side())
            .transpose()
            .map_err(|message| StageError::Input {
                code: autorecon_api::ErrorCode::InvalidInput,
                message,
            })?;
        Ok(ExportOptions {
            target_faces: options
                .target_faces
                .map_or(DEFAULT_TARGET_FACES, |n| n as usize),
            texture_format: options.texture_format,
            known_size,
            hold_out_every: 0,
        })
    }

    fn texture(&self) -> TextureFormat {
        match self.texture_format {
            autorecon_api::TextureFormat::Png => TextureFormat::Png,
            autorecon_api::TextureFormat::Jpeg => TextureFormat::Jpeg(JPEG_QUALITY),
        }
    }

    /// The files [`write_assets`] writes with these options (the preview only when a
    /// graphics adapter drew it).
    pub fn files(&self) -> [&'static str; 6] {
        let texture = self.texture_file();
        [
            MESH_GLB,
            MESH_OBJ,
            MESH_MTL,
            texture,
            MESH_OBJ_ZIP,
            MESH_USDZ,
        ]
    }

    /// The texture's file beside `mesh.obj`.
    pub fn texture_file(&self) -> &'static str {
        match self.texture_format {
            autorecon_api::TextureFormat::Png => MESH_PNG,
            autorecon_api::TextureFormat::Jpeg => MESH_JPG,
        }
    }

    /// Whether the registered frame at `index` (in `cameras.json`'s order) is left out of
    /// the texture.
    pub fn holds_out(&self, index: usize) -> bool {
        self.hold_out_every > 0 && index.is_multiple_of(self.hold_out_every)
    }
}

/// The units of the geometric files.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Units {
    /// Structure from motion's: the object's size is not known.
    #[default]
    Arbitrary,
    Metres,
}

/// What the exports hold, in `report.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AssetReport {
    pub faces: usize,
    pub vertices: usize,
    /// The texture's file beside `mesh.obj` (also inside `mesh.glb` and `mesh.usdz`).
    #[serde(default)]
    pub texture_file: String,
    pub texture_width: u32,
    pub texture_height: u32,
    /// The share of the charts' texels that a frame saw (the rest have the mesh's colours).
    pub texels_seen: f64,
    /// Object units to the files' units (1 unless the real size is known).
    pub scale: f64,
    #[serde(default)]
    pub units: Units,
    /// Source indices of the frames left out of the texture, for measuring it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub held_out_frames: Vec<u64>,
    /// The graphics adapter that drew `preview.png`, or why there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preview_adapter: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preview_error: Option<String>,
    pub seconds: f64,
}

/// Object units to metres for an object whose box is `obox`.
pub fn scale_to(obox: &OrientedBox, known: Option<KnownSide>) -> Result<f64, StageError> {
    let size = obox.half_extents * 2.0;
    let (side, length, metres) = match known {
        None => return Ok(1.0),
        Some(KnownSide::Height(m)) => ("height", size.z, m),
        Some(KnownSide::LongestSide(m)) => ("longest side", size.max(), m),
    };
    if !(length.is_finite() && length > 1e-9) {
        return Err(StageError::Input {
            code: autorecon_api::ErrorCode::InvalidInput,
            message: format!(
                "the object's box has no {side} to scale to {metres} m; leave out options.scale"
            ),
        });
    }
    Ok(metres / length)
}

/// Writes the exports of `mesh` (object frame) into `out_dir`, the texture baked from the
/// frames of `frames_dir` that `cameras` lists, placed on `obox`'s footprint, and
/// `preview.png` of the textured model. Progress goes from `span.0` to `span.1` of the stage.
#[allow(clippy::too_many_arguments)]
pub fn write_assets(
    frames_dir: &Path,
    out_dir: &Path,
    cameras: &CamerasFile,
    mesh: &TriMesh,
    obox: &OrientedBox,
    options: &ExportOptions,
    progress: &mut dyn StageProgress,
    span: (f64, f64),
) -> Result<AssetReport, StageError> {
    let at = |done: f64| span.0 + (span.1 - span.0) * done;
    let started = Instant::now();
    let internal = |what: &str, e: autorecon_asset::AssetError| match e {
        autorecon_asset::AssetError::Stopped => StageError::Stopped,
        e => StageError::internal(what, e),
    };
    let scale = scale_to(obox, options.known_size)?;
    for name in ALL_ASSET_FILES {
        let stale = out_dir.join(name);
        if stale.is_file() {
            std::fs::remove_file(&stale)?;
        }
    }
    progress.report(at(0.0), "extract: simplifying the mesh");
    let simplified = simplify(mesh, options.target_faces);
    progress.report(at(0.05), "extract: unwrapping the mesh");
    let uv = unwrap(&simplified, TEXTURE_SIZE, CHART_PADDING, &|| true)
        .map_err(|e| internal("the uv atlas", e))?;
    if progress.should_stop() {
        return Err(StageError::Stopped);
    }
    let (images, held_out_frames) = load_frames(frames_dir, cameras, options, progress)?;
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
            progress.report(at(0.3 + 0.55 * done), "extract: baking the texture");
            !progress.should_stop()
        },
    )
    .map_err(|e| internal("the texture", e))?;
    drop(views);
    drop(images);
    let textured = TexturedMesh {
        positions: uv.positions,
        normals: uv.normals,
        uvs: uv.uvs,
        faces: uv.faces,
        texture,
    };
    let placement = Placement::on_footprint(obox, scale);
    let format = options.texture();
    progress.report(at(0.85), "extract: writing the model files");
    let glb = autorecon_asset::glb_bytes(&textured, &placement, format)
        .map_err(|e| internal(MESH_GLB, e))?;
    write_whole(&out_dir.join(MESH_GLB), &glb).map_err(|e| internal(MESH_GLB, e))?;
    autorecon_asset::write_obj(out_dir, "mesh", &textured, &placement, format)
        .map_err(|e| internal(MESH_OBJ, e))?;
    let usdz = autorecon_asset::usdz_bytes(&textured, &placement, format)
        .map_err(|e| internal(MESH_USDZ, e))?;
    write_whole(&out_dir.join(MESH_USDZ), &usdz).map_err(|e| internal(MESH_USDZ, e))?;
    progress.report(at(0.95), "extract: rendering the preview");
    let (preview_adapter, preview_error) = match write_preview(out_dir, &textured, obox) {
        Ok(adapter) => (Some(adapter), None),
        Err(error) => {
            tracing::warn!(error = %error, "no preview rendered");
            (None, Some(error))
        }
    };
    progress.report(at(1.0), "extract: model files written");
    Ok(AssetReport {
        faces: textured.faces.len(),
        vertices: textured.positions.len(),
        texture_file: options.texture_file().into(),
        texture_width: textured.texture.width(),
        texture_height: textured.texture.height(),
        texels_seen: baked.seen as f64 / baked.texels.max(1) as f64,
        scale,
        units: if options.known_size.is_some() {
            Units::Metres
        } else {
            Units::Arbitrary
        },
        held_out_frames,
        preview_adapter,
        preview_error,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Renders `preview.png` of the textured model (object frame) and its box into `out_dir`;
/// returns the adapter's name.
fn write_preview(
    out_dir: &Path,
    model: &TexturedMesh,
    obox: &OrientedBox,
) -> Result<String, String> {
    let mesh = TriMesh {
        vertices: model.positions.clone(),
        faces: model.faces.clone(),
        colors: None,
        normals: Some(model.normals.clone()),
    };
    let renderer = autorecon_render::Renderer::new().map_err(|e| e.to_string())?;
    let surface = autorecon_render::Surface::Textured {
        mesh: &mesh,
        uvs: &model.uvs,
        texture: &model.texture,
    };
    let image = renderer
        .preview(
            surface,
            Some(obox),
            &autorecon_render::PreviewOptions::default(),
        )
        .map_err(|e| e.to_string())?;
    let mut bytes = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|e| format!("{PREVIEW_FILE}: {e}"))?;
    write_whole(&out_dir.join(PREVIEW_FILE), bytes.get_ref())
        .map_err(|e| format!("{PREVIEW_FILE}: {e}"))?;
    Ok(renderer.adapter().to_string())
}

/// The registered frames the texture is baked from, with their poses, as read from `dir`,
/// and the source indices of those left out.
#[allow(clippy::type_complexity)]
fn load_frames(
    dir: &Path,
    cameras: &CamerasFile,
    options: &ExportOptions,
    progress: &mut dyn StageProgress,
) -> Result<(Vec<(Pose, image::RgbImage)>, Vec<u64>), StageError> {
    let mut frames = Vec::with_capacity(cameras.frames.len());
    let mut held_out = Vec::new();
    for (i, frame) in cameras.frames.iter().enumerate() {
        if progress.should_stop() {
            return Err(StageError::Stopped);
        }
        if options.holds_out(i) {
            held_out.push(frame.source_index.unwrap_or(i as u64));
            continue;
        }
        let path = dir.join(&frame.file);
        let image = image::open(&path)
            .map_err(|e| StageError::internal(&frame.file, e))?
            .to_rgb8();
        frames.push((Pose::from_rows(&frame.world_to_camera), image));
    }
    Ok((frames, held_out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use autorecon_api::KnownSize;
    use autorecon_geometry::Vector3;

    #[test]
    fn a_known_side_gives_metres_per_object_unit() {
        let obox =
            OrientedBox::axis_aligned(Vector3::new(-2.0, -1.0, 0.0), Vector3::new(2.0, 1.0, 0.5));
        assert_eq!(scale_to(&obox, None).unwrap(), 1.0);
        assert_eq!(scale_to(&obox, Some(KnownSide::Height(0.25))).unwrap(), 0.5);
        assert_eq!(
            scale_to(&obox, Some(KnownSide::LongestSide(2.0))).unwrap(),
            0.5
        );
        let flat = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::new(1.0, 1.0, 0.0));
        let err = scale_to(&flat, Some(KnownSide::Height(0.3))).unwrap_err();
        assert!(err.to_string().contains("no height"), "{err}");
    }

    #[test]
    fn a_job_s_options_name_the_files_and_the_frames_left_out() {
        let options = JobOptions {
            texture_format: autorecon_api::TextureFormat::Jpeg,
            scale: Some(KnownSize {
                height_m: Some(0.3),
                longest_side_m: None,
            }),
            target_faces: Some(5000),
            ..Default::default()
        };
        let export = ExportOptions::for_job(&options).unwrap();
        assert_eq!(export.target_faces, 5000);
        assert_eq!(export.known_size, Some(KnownSide::Height(0.3)));
        assert!(export.files().contains(&MESH_JPG) && !export.files().contains(&MESH_PNG));
        assert!(export.files().iter().all(|f| ALL_ASSET_FILES.contains(f)));
        assert!((0..12).all(|i| !export.holds_out(i)));
        let measured = ExportOptions {
            hold_out_every: 6,
            ..export
        };
        let held: Vec<usize> = (0..13).filter(|&i| measured.holds_out(i)).collect();
        assert_eq!(held, [0, 6, 12]);
        let bad = JobOptions {
            scale: Some(KnownSize::default()),
            ..Default::default()
        };
        assert!(ExportOptions::for_job(&bad).is_err());
    }
}
