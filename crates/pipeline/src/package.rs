//! `package`: the job's `report.json`, saying which stages ran, how long each took and with
//! which settings.

use std::path::Path;

use autorecon_api::Stage;
use serde::{Deserialize, Serialize};

use crate::{Published, STAGES, StageContext, StageError, StageOutput, StageProgress};

pub const REPORT_FILE: &str = "report.json";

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
    stages_not_in_this_build: Vec<Stage>,
    timings: &'a [StageTiming],
    options: &'a autorecon_api::JobOptions,
    input: autorecon_api::InputKind,
    ingest: Option<serde_json::Value>,
    sfm: Option<serde_json::Value>,
    /// The decompose stage's report: feature backend, method, point counts, box.
    #[serde(skip_serializing_if = "Option::is_none")]
    decompose: Option<serde_json::Value>,
    /// The reconstruct and extract stages' report: preset, steps, PSNR, masks and mesh sizes.
    #[serde(skip_serializing_if = "Option::is_none")]
    reconstruct: Option<serde_json::Value>,
    warnings: Vec<String>,
}

pub(crate) fn run(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let previous = crate::previous_stage(Stage::Package)
        .map(|stage| ctx.stage_dir(stage))
        .ok_or_else(|| StageError::Internal("package has no stage before it".into()))?;
    let read = |name: &str| {
        std::fs::read(previous.join(name))
            .ok()
            .and_then(|bytes| serde_json::from_slice::<serde_json::Value>(&bytes).ok())
    };
    let ingest = read(crate::ingest::INGEST_FILE);
    let sfm = read(crate::decompose::SFM_REPORT_FILE);
    let decompose = read(crate::reconstruct::DECOMPOSE_REPORT_FILE);
    let reconstruct = read(REPORT_FILE);
    let mut warnings = Vec::new();
    if ingest.is_none() {
        warnings.push("ingest.json is missing from the stage before package".to_string());
    }
    let report = Report {
        job_id: ctx.job_id,
        stages_run: STAGES.to_vec(),
        stages_not_in_this_build: Stage::ALL
            .into_iter()
            .filter(|s| !STAGES.contains(s))
            .collect(),
        timings: ctx.timings,
        options: ctx.options,
        input: ctx.input_kind,
        ingest,
        sfm,
        decompose,
        reconstruct,
        warnings,
    };
    let json = serde_json::to_vec_pretty(&report)
        .map_err(|e| StageError::Internal(format!("cannot encode the report: {e}")))?;
    std::fs::write(dir.join(REPORT_FILE), json)?;
    progress.report(1.0, "package: report written");
    Ok(StageOutput {
        published: vec![Published {
            name: REPORT_FILE.into(),
            file: REPORT_FILE.into(),
            content_type: "application/json".into(),
        }],
    })
}
