//! `GET /metrics` in the Prometheus text format. Job counts and stage durations come from
//! the job store, so every server instance reports the same fleet-wide numbers; upload
//! counters are this process's own. With a metrics token set, a scrape must bring it as a
//! bearer token.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use autorecon_jobs::JobStore;

use crate::AppState;
use crate::error::ApiError;

#[derive(Debug, Default)]
pub struct Counters {
    upload_bytes: AtomicU64,
    uploads: AtomicU64,
}

impl Counters {
    pub fn record_upload(&self, bytes: u64) {
        self.upload_bytes.fetch_add(bytes, Ordering::Relaxed);
        self.uploads.fetch_add(1, Ordering::Relaxed);
    }
}

pub async fn serve(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    if let Some(token) = &state.config.metrics_token {
        let given = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .unwrap_or_default();
        if !bool::from(given.as_bytes().ct_eq(token.as_bytes())) {
            return Err(ApiError::unauthorized(
                "/metrics needs the metrics token as a bearer token",
            ));
        }
    }
    let counts = state.store.count_by_state().await?;
    let stages = state.store.stage_durations().await?;
    let workers = state.store.live_workers().await?;
    let mut out = String::new();
    let _ = writeln!(out, "# HELP autorecon_jobs Jobs by state.");
    let _ = writeln!(out, "# TYPE autorecon_jobs gauge");
    let mut queued = 0;
    for (job_state, n) in &counts {
        let _ = writeln!(
            out,
            "autorecon_jobs{{state=\"{}\"}} {n}",
            job_state.as_str()
        );
        if *job_state == autorecon_api::JobState::Queued {
            queued = *n;
        }
    }
    let _ = writeln!(
        out,
        "# HELP autorecon_queue_depth Jobs waiting for a worker."
    );
    let _ = writeln!(out, "# TYPE autorecon_queue_depth gauge");
    let _ = writeln!(out, "autorecon_queue_depth {queued}");
    let _ = writeln!(
        out,
        "# HELP autorecon_stage_duration_seconds Wall time of completed stage runs."
    );
    let _ = writeln!(out, "# TYPE autorecon_stage_duration_seconds histogram");
    for stage in &stages {
        for (bound, count) in JobStore::STAGE_BUCKETS_MS.iter().zip(&stage.buckets) {
            let _ = writeln!(
                out,
                "autorecon_stage_duration_seconds_bucket{{stage=\"{}\",le=\"{}\"}} {count}",
                stage.stage,
                *bound as f64 / 1000.0
            );
        }
        let _ = writeln!(
            out,
            "autorecon_stage_duration_seconds_bucket{{stage=\"{}\",le=\"+Inf\"}} {}",
            stage.stage, stage.count
        );
        let _ = writeln!(
            out,
            "autorecon_stage_duration_seconds_sum{{stage=\"{}\"}} {}",
            stage.stage,
            stage.sum_ms as f64 / 1000.0
        );
        let _ = writeln!(
            out,
            "autorecon_stage_duration_seconds_count{{stage=\"{}\"}} {}",
            stage.stage, stage.count
        );
    }
    let _ = writeln!(
        out,
        "# HELP autorecon_worker_device Live workers (seen in the last 90 s), one series each, \
         labelled with the device it trains on."
    );
    let _ = writeln!(out, "# TYPE autorecon_worker_device gauge");
    for worker in &workers {
        let _ = writeln!(
            out,
            "autorecon_worker_device{{worker=\"{}\",device=\"{}\",adapter=\"{}\",backend=\"{}\",type=\"{}\"}} 1",
            label(&worker.worker),
            label(&worker.device),
            label(worker.adapter.as_deref().unwrap_or("")),
            label(worker.backend.as_deref().unwrap_or("")),
            label(worker.device_type.as_deref().unwrap_or("")),
        );
    }
    let _ = writeln!(
        out,
        "# HELP autorecon_upload_bytes_total Bytes of accepted uploads received by this process."
    );
    let _ = writeln!(out, "# TYPE autorecon_upload_bytes_total counter");
    let _ = writeln!(
        out,
        "autorecon_upload_bytes_total {}",
        state.metrics.upload_bytes.load(Ordering::Relaxed)
    );
    let _ = writeln!(
        out,
        "# HELP autorecon_uploads_total Accepted uploads received by this process."
    );
    let _ = writeln!(out, "# TYPE autorecon_uploads_total counter");
    let _ = writeln!(
        out,
        "autorecon_uploads_total {}",
        state.metrics.uploads.load(Ordering::Relaxed)
    );
    let mut response = out.into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    Ok(response)
}

/// A label value in the text format: backslash, double quote and line feed escaped.
fn label(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

#[cfg(test)]
mod tests {
    use super::label;

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(label(r#"a "b" \ c"#), r#"a \"b\" \\ c"#);
        assert_eq!(label("two\nlines"), "two\\nlines");
    }
}
