//! Where a job's objects live in the artifact store; server and workers both follow it.

use autorecon_api::Stage;

/// Everything of a job sits under this prefix.
pub fn job_prefix(job_id: &str) -> String {
    format!("jobs/{job_id}/")
}

/// The uploaded video or zip, stored under `file_name`.
pub fn input_key(job_id: &str, file_name: &str) -> String {
    format!("jobs/{job_id}/input/{file_name}")
}

/// Known cameras uploaded with the job.
pub fn known_cameras_key(job_id: &str) -> String {
    format!("jobs/{job_id}/input/cameras.json")
}

/// Checkpoints a stage resumes from after a takeover; removed once the stage completes.
pub fn checkpoint_prefix(job_id: &str, stage: Stage) -> String {
    format!("jobs/{job_id}/checkpoints/{}", stage.as_str())
}

/// A stage's folder.
pub fn stage_prefix(job_id: &str, stage: Stage) -> String {
    format!("jobs/{job_id}/stages/{}", stage.as_str())
}
