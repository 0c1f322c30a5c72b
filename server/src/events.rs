//! `GET /v1/jobs/{id}/events`: a job's progress as Server-Sent Events, read from the job store
//! so that it follows a job run by any worker process.

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::Stream;

use autorecon_api as api;

use crate::AppState;
use crate::auth::Caller;
use crate::error::ApiError;
use crate::extract::Path;

/// How often an idle stream sends a comment, so that proxies keep it open.
const HEARTBEAT: Duration = Duration::from_secs(15);

/// What the stream last said about the job.
#[derive(Debug, Clone, PartialEq)]
struct Seen {
    state: api::JobState,
    stage: Option<api::Stage>,
    progress: f64,
    message: String,
}

impl Seen {
    fn of(job: &api::Job) -> Self {
        Self {
            state: job.state,
            stage: job.stage,
            progress: job.progress,
            message: job.message.clone(),
        }
    }
}

/// An event id: the job's `updated_at` in milliseconds, so that a client that reconnects
/// with `Last-Event-ID` is not told again what it already knows.
fn event_of(job: &api::Job, updated_ms: i64) -> Event {
    let name = if job.state.is_terminal() {
        "end"
    } else {
        "job"
    };
    Event::default()
        .event(name)
        .id(updated_ms.to_string())
        .json_data(job)
        .unwrap_or_else(|_| Event::default().event(name).data("{}"))
}

/// One stream's view of a job.
struct Watch {
    state: AppState,
    key_id: String,
    id: String,
    resume_after: Option<i64>,
    seen: Option<Seen>,
    ticker: tokio::time::Interval,
    done: bool,
}

impl Watch {
    /// Waits for the next thing to say: a change, the end, or that the job is gone; None
    /// once the last event has been sent.
    async fn next_event(&mut self) -> Option<Event> {
        while !self.done {
            self.ticker.tick().await;
            let record = match self
                .state
                .store
                .get_job_for_key(&self.key_id, &self.id)
                .await
            {
                Ok(record) => record,
                Err(err) => {
                    tracing::warn!(job_id = %self.id, error = %err, "cannot read a job for its events");
                    continue;
                }
            };
            let Some(record) = record else {
                self.done = true;
                return Some(Event::default().event("gone").data("{}"));
            };
            let artifacts = match self.state.store.artifacts(&self.id).await {
                Ok(artifacts) => artifacts,
                Err(err) => {
                    tracing::warn!(job_id = %self.id, error = %err, "cannot read a job's artifacts for its events");
                    continue;
                }
            };
            let job = self.state.api_job(&record, &artifacts);
            let now = Seen::of(&job);
            let first = self.seen.is_none();
            let already_known = first
                && !job.state.is_terminal()
                && self
                    .resume_after
                    .is_some_and(|after| record.updated_at <= after);
            let changed = self.seen.as_ref() != Some(&now);
            self.seen = Some(now);
            self.done = job.state.is_terminal();
            if changed && !already_known {
                return Some(event_of(&job, record.updated_at));
            }
        }
        None
    }
}

#[utoipa::path(
    get, path = "/v1/jobs/{id}/events", tag = "jobs",
    params(
        ("id" = String, Path, description = "job id"),
        ("Last-Event-ID" = Option<String>, Header, description = "the id of the last event received, to resume")
    ),
    responses(
        (status = 200, description = "text/event-stream: an event `job` (data: the job) whenever its state, stage, progress or message changes, and a last event `end` once it has finished (or `gone` when it is deleted); comments as heartbeats", content_type = "text/event-stream"),
        (status = 404, body = api::ErrorBody)
    ),
    security(("bearer" = []))
)]
pub async fn job_events(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    uuid::Uuid::parse_str(&id).map_err(|_| ApiError::not_found("job"))?;
    state
        .store
        .get_job_for_key(&caller.key.id, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("job"))?;
    let resume_after: Option<i64> = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse().ok());
    let poll = state
        .config
        .poll_interval
        .clamp(Duration::from_millis(100), Duration::from_secs(2));
    let watch = Watch {
        state,
        key_id: caller.key.id.clone(),
        id,
        resume_after,
        seen: None,
        ticker: tokio::time::interval(poll),
        done: false,
    };
    let stream = futures::stream::unfold(watch, |mut watch| async move {
        let event = watch.next_event().await?;
        Some((Ok(event), watch))
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(HEARTBEAT)))
}
