//! `package`: the job's final artifacts: the result folder's files from the `extract` folder
//! (`box.json`, `cameras.json`, `points.ply`, and `mesh.ply` when the job gives a known
//! size: all four scaled to metres then), `masks.zip` (holding `masks/NNN.png`) and
//! `report.json` (stages, timings, settings, feature backend, axes, units, warnings).

use std::io::Write;
use std::path::Path;

use autorecon_api::Stage;
use autorecon_geometry::{BoxFile, CamerasFile, ply};
use serde::{Deserialize, Serialize};

use crate::asset::{MESH_GLB, MESH_OBJ, MESH_USDZ, Units};
use crate::decompose::BOX_FILE;
use crate::files::{DECOMPOSE_REPORT_FILE, REPORT_FILE, SFM_REPORT_FILE, link_or_copy};
use crate::reconstruct::{MASKS_DIR, MESH_PLY, ReconstructReport};
use crate::{Published, STAGES, StageContext, StageError, StageOutput, StageProgress};

pub const MASKS_ZIP: &str = "masks.zip";

/// Files of the extract folder that the package folder publishes again, as the job's final
/// versions (earlier stages published coarser ones under the same names).
const FINAL_FILES: &[&str] = &[BOX_FILE, "cameras.json", "points.ply"];

/// Which files are in which frame, in `report.json`.
#[derive(Debug, Serialize)]
struct Axes {
    /// The object frame: z up, the ground at z = 0, x along the box's long side.
    z_up: &'static [&'static str],
    /// The exports' frame: y up, standing on y = 0, the footprint centred on the origin and
    /// the box's sides along x and z.
    y_up: &'static [&'static str],
}

const AXES: Axes = Axes {
    z_up: &[MESH_PLY, BOX_FILE, "cameras.json", "points.ply"],
    y_up: &[MESH_GLB, MESH_OBJ, MESH_USDZ],
};

/// Wall time of one completed stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    pub stage: Stage,
    pub seconds: f64,
}

#[derive(Debug, Serialize)]
struct Report<'a> {
    job_id: &'a str,
    stages_run: Vec<Stage>,
    timings: &'a [StageTiming],
    total_seconds: f64,
    options: &'a autorecon_api::JobOptions,
    input: autorecon_api::InputKind,
    /// The feature backend the decomposition used (`color` or `dinov2`).
    feature_backend: Option<String>,
    ingest: Option<serde_json::Value>,
    sfm: Option<serde_json::Value>,
    /// The decompose stage's report: feature backend, method, point counts, box.
    #[serde(skip_serializing_if = "Option::is_none")]
    decompose: Option<serde_json::Value>,
    /// The reconstruct and extract stages' report: preset, steps, PSNR, masks and mesh sizes.
    #[serde(skip_serializing_if = "Option::is_none")]
    reconstruct: Option<serde_json::Value>,
    /// The graphics adapter that rendered `preview.png`.
    #[serde(skip_serializing_if = "Option::is_none")]
    preview_adapter: Option<String>,
    axes: Axes,
    /// `metres` when the job gave a known size, else `arbitrary`.
    units: Units,
    artifacts: Vec<String>,
    warnings: Vec<String>,
}

/// Zips `masks/*.png` of `dir` (stored: PNGs do not compress further) into `zip_path`,
/// entries named `masks/NNN.png`; returns how many.
fn zip_masks(dir: &Path, zip_path: &Path) -> Result<usize, StageError> {
    let masks = dir.join(MASKS_DIR);
    let mut names: Vec<String> = std::fs::read_dir(&masks)?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .collect();
    names.sort();
    let partial = zip_path.with_extension("zip.partial");
    let file = std::fs::File::create(&partial)?;
    let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let zip_error = |e: zip::result::ZipError| StageError::internal(MASKS_ZIP, e);
    for name in &names {
        zip.start_file(format!("{MASKS_DIR}/{name}"), options)
            .map_err(zip_error)?;
        zip.write_all(&std::fs::read(masks.join(name))?)?;
    }
    let mut inner = zip.finish().map_err(zip_error)?;
    inner.flush()?;
    drop(inner);
    std::fs::rename(&partial, zip_path)?;
    Ok(names.len())
}

/// Writes `name` of `from` into `to`, every length multiplied by `scale` (linked as it is
/// when `scale` is 1).
fn write_scaled(from: &Path, to: &Path, name: &str, scale: f64) -> Result<(), StageError> {
    let (src, dst) = (from.join(name), to.join(name));
    if scale == 1.0 {
        return link_or_copy(&src, &dst).map_err(StageError::from);
    }
    let failed = |e: autorecon_geometry::FormatError| StageError::internal(name, e);
    let failed_ply = |e: ply::PlyError| StageError::internal(name, e);
    match name {
        BOX_FILE => BoxFile::read(&src)
            .map_err(failed)?
            .scaled(scale)
            .write(&dst)
            .map_err(failed),
        "cameras.json" => {
            let mut cameras = CamerasFile::read(&src).map_err(failed)?;
            cameras.scale(scale);
            cameras.write(&dst).map_err(failed)
        }
        "points.ply" => {
            let mut cloud = ply::read_points(&src).map_err(failed_ply)?;
            cloud.scale(scale);
            ply::write_points(&dst, &cloud, true).map_err(failed_ply)
        }
        MESH_PLY => {
            let mut mesh = ply::read_mesh(&src).map_err(failed_ply)?;
            mesh.scale(scale);
            ply::write_mesh(&dst, &mesh, true).map_err(failed_ply)
        }
        _ => Err(StageError::unexpected(format!("{name} cannot be scaled"))),
    }
}

pub(crate) fn run(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let previous = crate::previous_stage(Stage::Package)
        .map(|stage| ctx.stage_dir(stage))
        .ok_or_else(|| StageError::unexpected("package has no stage before it"))?;
    let read = |name: &str| {
        std::fs::read(previous.join(name))
            .ok()
            .and_then(|bytes| serde_json::from_slice::<serde_json::Value>(&bytes).ok())
    };
    let publish = |name: &str| Published {
        name: name.into(),
        file: name.into(),
        content_type: crate::content_type_for(name).into(),
    };
    let mut published = Vec::new();
    let mut warnings = Vec::new();
    let reconstruct = read(REPORT_FILE);
    let asset = reconstruct
        .clone()
        .and_then(|r| serde_json::from_value::<ReconstructReport>(r).ok())
        .and_then(|r| r.asset)
        .unwrap_or_default();
    let scale = if asset.units == Units::Metres {
        asset.scale
    } else {
        1.0
    };
    let scaled: &[&str] = if scale == 1.0 { &[] } else { &[MESH_PLY] };
    for name in FINAL_FILES.iter().chain(scaled) {
        if previous.join(name).is_file() {
            write_scaled(&previous, dir, name, scale)?;
            published.push(publish(name));
        } else {
            warnings.push(format!("{name} is missing from the extract stage"));
        }
    }
    progress.report(0.1, "package: zipping the masks");
    let masks = zip_masks(&previous, &dir.join(MASKS_ZIP))?;
    published.push(publish(MASKS_ZIP));
    if let Ok(cameras) = CamerasFile::read(&previous.join("cameras.json"))
        && cameras.frames.iter().any(|f| f.mask.is_none())
    {
        warnings.push("some registered frames have no mask".into());
    }
    progress.report(0.5, &format!("package: {masks} masks zipped"));
    if let Some(error) = &asset.preview_error {
        warnings.push(format!("no {}: {error}", crate::asset::PREVIEW_FILE));
    }
    let ingest = read(crate::ingest::INGEST_FILE);
    let sfm = read(SFM_REPORT_FILE);
    let decompose = read(DECOMPOSE_REPORT_FILE);
    if ingest.is_none() {
        warnings.push("ingest.json is missing from the stage before package".to_string());
    }
    let feature_backend = decompose
        .as_ref()
        .and_then(|d| d.get("backend"))
        .and_then(|b| b.as_str())
        .map(str::to_string);
    let mut artifacts: Vec<String> = published.iter().map(|p| p.name.clone()).collect();
    artifacts.push(REPORT_FILE.into());
    let report = Report {
        job_id: ctx.job_id,
        stages_run: STAGES.to_vec(),
        timings: ctx.timings,
        total_seconds: ctx.timings.iter().map(|t| t.seconds).sum(),
        options: ctx.options,
        input: ctx.input_kind,
        feature_backend,
        ingest,
        sfm,
        decompose,
        reconstruct,
        preview_adapter: asset.preview_adapter.clone(),
        axes: AXES,
        units: asset.units,
        artifacts,
        warnings,
    };
    let json = serde_json::to_vec_pretty(&report)
        .map_err(|e| StageError::internal("cannot encode the report", e))?;
    std::fs::write(dir.join(REPORT_FILE), json)?;
    published.push(publish(REPORT_FILE));
    progress.report(1.0, "package: report written");
    Ok(StageOutput { published })
}
