//! `ingest`: the upload becomes working-resolution frames `images/NNN.png` and `ingest.json`.

use std::path::Path;

use autorecon_api::{ErrorCode, InputKind};
use autorecon_media::{self as media, MediaError};

use crate::{Published, StageContext, StageError, StageOutput, StageProgress};

/// File in the stage folder that lists the frames and their source indices.
pub const INGEST_FILE: &str = "ingest.json";

struct Adapter<'a>(&'a mut dyn StageProgress);

impl media::Progress for Adapter<'_> {
    fn report(&mut self, fraction: f32, message: &str) {
        self.0
            .report(f64::from(fraction), &format!("ingest: {message}"));
    }

    fn canceled(&self) -> bool {
        self.0.should_stop()
    }
}

pub(crate) fn run(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let opts = media::IngestOptions {
        max_frames: ctx.options.max_frames() as usize,
        max_pixels: ctx.limits.working_pixels,
        timeout: ctx.limits.tool_timeout,
        probe: media::ProbeLimits {
            max_duration_s: ctx.limits.max_duration_s,
            max_width: ctx.limits.max_side,
            max_height: ctx.limits.max_side,
            ..Default::default()
        },
        log_dir: Some(dir.join("logs")),
        ..Default::default()
    };
    let mut adapter = Adapter(progress);
    let report = match ctx.input_kind {
        InputKind::Video => media::ingest_video(ctx.input, dir, &opts, &mut adapter),
        InputKind::Images => media::ingest_images_zip(ctx.input, dir, &opts, &mut adapter),
    }
    .map_err(stage_error)?;
    let mut published: Vec<Published> = report
        .frames
        .iter()
        .map(|frame| Published {
            name: format!("frames/{}", file_name(&frame.file)),
            file: frame.file.clone(),
            content_type: "image/png".into(),
        })
        .collect();
    published.push(Published {
        name: INGEST_FILE.into(),
        file: INGEST_FILE.into(),
        content_type: "application/json".into(),
    });
    progress.report(
        1.0,
        &format!(
            "ingest: kept {} of {} frames at {}x{}",
            report.frames.len(),
            report.source_frame_count,
            report.width,
            report.height
        ),
    );
    Ok(StageOutput { published })
}

fn file_name(path: &str) -> &str {
    path.rsplit('/').next().unwrap_or(path)
}

fn stage_error(err: MediaError) -> StageError {
    match err {
        MediaError::Invalid(message) => StageError::Input {
            code: ErrorCode::InvalidInput,
            message,
        },
        MediaError::TooFewFrames { found, needed } => StageError::Input {
            code: ErrorCode::TooFewFrames,
            message: format!(
                "only {found} usable frames, at least {needed} are needed: film a longer walk around the object"
            ),
        },
        MediaError::Canceled => StageError::Stopped,
        other => StageError::internal("ingest", other),
    }
}
