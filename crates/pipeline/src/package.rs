//! `package`: the job's final artifacts: the result folder's files from the `extract` folder
//! (`box.json`, `cameras.json`, `points.ply`), `masks.zip` (holding `masks/NNN.png`),
//! `preview.png` (the mesh from four sides with its box, rendered with wgpu) and
//! `report.json` (stages, timings, settings, feature backend, warnings).

use std::io::Write;
use std::path::Path;

use autorecon_api::Stage;
use autorecon_geometry::{BoxFile, CamerasFile, ply};
use serde::{Deserialize, Serialize};

use crate::decompose::BOX_FILE;
use crate::files::{DECOMPOSE_REPORT_FILE, REPORT_FILE, SFM_REPORT_FILE, link_or_copy};
use crate::reconstruct::{MASKS_DIR, MESH_PLY};
use crate::{Published, STAGES, StageContext, StageError, StageOutput, StageProgress};

pub const MASKS_ZIP: &str = "masks.zip";
pub const PREVIEW_FILE: &str = "preview.png";

/// Files of the extract folder that the package folder publishes again, as the job's final
/// versions (earlier stages published coarser ones under the same names).
const FINAL_FILES: &[&str] = &[BOX_FILE, "cameras.json", "points.ply"];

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

/// Renders `preview.png` of the mesh and box in `dir` into `out`; returns the adapter's name.
fn render_preview(dir: &Path, out: &Path) -> Result<String, String> {
    let mesh = ply::read_mesh(&dir.join(MESH_PLY)).map_err(|e| format!("{MESH_PLY}: {e}"))?;
    let obox = BoxFile::read(&dir.join(BOX_FILE))
        .map(|b| b.to_box())
        .map_err(|e| format!("{BOX_FILE}: {e}"))?;
    let renderer = autorecon_render::Renderer::new().map_err(|e| e.to_string())?;
    let image = renderer
        .preview(
            &mesh,
            Some(&obox),
            &autorecon_render::PreviewOptions::default(),
        )
        .map_err(|e| e.to_string())?;
    let partial = out.with_extension("png.partial");
    image
        .save_with_format(&partial, image::ImageFormat::Png)
        .map_err(|e| format!("{PREVIEW_FILE}: {e}"))?;
    std::fs::rename(&partial, out).map_err(|e| format!("{PREVIEW_FILE}: {e}"))?;
    Ok(renderer.adapter().to_string())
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
    for name in FINAL_FILES {
        let from = previous.join(name);
        if from.is_file() {
            link_or_copy(&from, &dir.join(name))?;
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
    progress.report(
        0.3,
        &format!("package: {masks} masks zipped, rendering the preview"),
    );
    let preview_adapter = match render_preview(&previous, &dir.join(PREVIEW_FILE)) {
        Ok(adapter) => {
            published.push(publish(PREVIEW_FILE));
            Some(adapter)
        }
        Err(err) => {
            tracing::warn!(job_id = ctx.job_id, error = %err, "no preview rendered");
            warnings.push(format!("no {PREVIEW_FILE}: {err}"));
            None
        }
    };
    let ingest = read(crate::ingest::INGEST_FILE);
    let sfm = read(SFM_REPORT_FILE);
    let decompose = read(DECOMPOSE_REPORT_FILE);
    let reconstruct = read(REPORT_FILE);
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
        preview_adapter,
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
