//! `sfm`: calibrated cameras and a sparse point cloud from the ingested frames, on COLMAP.

use std::path::Path;

use autorecon_api::{ErrorCode, Stage};
use autorecon_geometry::{CamerasFile, FrameEntry};
use autorecon_media::IngestReport;
use autorecon_sfm::{self as sfm, SfmError};

use crate::ingest::INGEST_FILE;
use crate::{Published, StageContext, StageError, StageOutput, StageProgress};

struct Adapter<'a>(&'a mut dyn StageProgress);

impl sfm::SfmProgress for Adapter<'_> {
    fn report(&mut self, fraction: f64, message: &str) {
        self.0.report(fraction, &format!("sfm: {message}"));
    }

    fn should_stop(&self) -> bool {
        self.0.should_stop()
    }
}

/// Reads the ingest stage's frame list.
pub fn read_ingest(ingest_dir: &Path) -> Result<IngestReport, StageError> {
    let path = ingest_dir.join(INGEST_FILE);
    let bytes = std::fs::read(&path)
        .map_err(|e| StageError::internal(format!("cannot read {}", path.display()), e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| StageError::internal(format!("invalid {}", path.display()), e))
}

/// Known cameras given for the source video, restricted to the ingested frames and scaled
/// to the working resolution; frames are matched by source index (the known file's
/// `source_index`, else its position).
pub fn known_for_frames(
    known: &CamerasFile,
    ingest: &IngestReport,
) -> Result<CamerasFile, StageError> {
    let input = |message: String| StageError::Input {
        code: ErrorCode::InvalidInput,
        message,
    };
    let intrinsics = known.intrinsics();
    if intrinsics.width != ingest.source_width || intrinsics.height != ingest.source_height {
        return Err(input(format!(
            "the known cameras are for {}x{} images but the input is {}x{}",
            intrinsics.width, intrinsics.height, ingest.source_width, ingest.source_height
        )));
    }
    let scaled = intrinsics.scaled(ingest.width, ingest.height);
    let mut frames = Vec::with_capacity(ingest.frames.len());
    for frame in &ingest.frames {
        let entry = known
            .frames
            .iter()
            .enumerate()
            .find(|(i, f)| f.source_index.unwrap_or(*i as u64) == frame.source_index)
            .map(|(_, f)| f)
            .ok_or_else(|| {
                input(format!(
                    "the known cameras have no pose for frame {} of the input",
                    frame.source_index
                ))
            })?;
        frames.push(FrameEntry {
            file: frame.file.clone(),
            mask: None,
            world_to_camera: entry.world_to_camera,
            source_index: Some(frame.source_index),
        });
    }
    Ok(CamerasFile::new(&scaled, frames))
}

/// Runs SfM on an ingest folder, writing the sfm stage folder `dir`.
pub fn run_on_ingest(
    ingest_dir: &Path,
    known: Option<&CamerasFile>,
    dir: &Path,
    opts: &sfm::SfmOptions,
    progress: &mut dyn StageProgress,
) -> Result<sfm::SfmReport, StageError> {
    let ingest = read_ingest(ingest_dir)?;
    let known = known.map(|k| known_for_frames(k, &ingest)).transpose()?;
    let source_indices: Vec<u64> = ingest.frames.iter().map(|f| f.source_index).collect();
    let mut adapter = Adapter(progress);
    let report = sfm::run_sfm(
        &ingest_dir.join("images"),
        &source_indices,
        known.as_ref(),
        dir,
        opts,
        &mut adapter,
    )
    .map_err(stage_error)?;
    // Later stages read only this folder: carry the frame list along.
    std::fs::copy(ingest_dir.join(INGEST_FILE), dir.join(INGEST_FILE))?;
    Ok(report)
}

pub(crate) fn run(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let known = match ctx.known_cameras {
        Some(path) => Some(CamerasFile::read(path).map_err(|e| StageError::Input {
            code: ErrorCode::InvalidInput,
            message: format!("the cameras part is not a valid cameras.json: {e}"),
        })?),
        None => None,
    };
    let opts = sfm::SfmOptions {
        timeout: ctx.limits.tool_timeout,
        ..Default::default()
    };
    let report = run_on_ingest(
        &ctx.stage_dir(Stage::Ingest),
        known.as_ref(),
        dir,
        &opts,
        progress,
    )?;
    progress.report(
        1.0,
        &format!(
            "sfm: {}/{} frames registered, {} points",
            report.frames_registered, report.frames_total, report.points
        ),
    );
    Ok(StageOutput {
        published: vec![
            Published {
                name: "cameras.json".into(),
                file: "cameras.json".into(),
                content_type: "application/json".into(),
            },
            Published {
                name: "points.ply".into(),
                file: "points.ply".into(),
                content_type: "application/x-ply".into(),
            },
        ],
    })
}

fn stage_error(err: SfmError) -> StageError {
    match err {
        SfmError::Failed { message, .. } => StageError::Input {
            code: ErrorCode::SfmFailed,
            message,
        },
        SfmError::TooFewFrames { found, needed } => StageError::Input {
            code: ErrorCode::TooFewFrames,
            message: format!(
                "only {found} frames reached the sfm stage, at least {needed} are needed: film a longer walk around the object"
            ),
        },
        SfmError::Input(message) => StageError::Input {
            code: ErrorCode::InvalidInput,
            message,
        },
        err @ SfmError::Exited { .. } => StageError::Input {
            code: ErrorCode::SfmFailed,
            message: format!(
                "structure from motion failed: {err}: film a slower walk around the object with \
                 more overlap and texture, or report it if the clip is good"
            ),
        },
        SfmError::Timeout { step, seconds } => StageError::Input {
            code: ErrorCode::TimedOut,
            message: format!(
                "structure from motion took too long: colmap {step} ran past its limit of {seconds} s: upload fewer frames or a shorter clip"
            ),
        },
        SfmError::Canceled => StageError::Stopped,
        other => StageError::internal("sfm", other),
    }
}
