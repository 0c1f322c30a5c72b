//! `GET /v1/jobs/{id}/events`: a job's progress as Server-Sent Events, read from the job store
//! so that it follows a job run by any worker process. However many pages watch a job, one
//! task per job polls the store and hands each change to all of them.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::Stream;
use tokio::sync::watch;

use autorecon_api as api;

use crate::AppState;
use crate::auth::Caller;
use crate::error::ApiError;
use crate::extract::Path;

/// How often an idle stream sends a comment, so that proxies keep it open.
const HEARTBEAT: Duration = Duration::from_secs(15);

/// How often a watched job is read: one query per job, however many streams follow it.
const WATCH_PERIOD: Duration = Duration::from_millis(250);

/// What the job's watcher last read.
#[derive(Debug, Clone)]
enum Snapshot {
    /// Nothing read yet.
    Unread,
    /// The job as the API shows it, and its `updated_at` (ms).
    Job(Arc<api::Job>, i64),
    /// The job was deleted.
    Gone,
}

/// What a change is: the parts of a job a page shows while it runs.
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

/// The running watchers, one per job that has streams open.
#[derive(Default)]
pub struct JobWatchers {
    running: Mutex<HashMap<String, watch::Sender<Snapshot>>>,
}

impl JobWatchers {
    /// A receiver of `job_id`'s snapshots, starting its watcher when none runs.
    fn subscribe(&self, state: &AppState, job_id: &str) -> watch::Receiver<Snapshot> {
        let mut running = self.running.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(sender) = running.get(job_id)
            && !sender.is_closed()
        {
            return sender.subscribe();
        }
        let (sender, receiver) = watch::channel(Snapshot::Unread);
        running.insert(job_id.to_string(), sender.clone());
        tokio::spawn(watch_job(state.clone(), job_id.to_string(), sender));
        receiver
    }

    fn remove(&self, job_id: &str, sender: &watch::Sender<Snapshot>) {
        let mut running = self.running.lock().unwrap_or_else(|e| e.into_inner());
        if running.get(job_id).is_some_and(|s| s.same_channel(sender)) {
            running.remove(job_id);
        }
    }
}

/// Polls the job while anyone listens, and publishes each change; ends after the job's last
/// state or its deletion.
async fn watch_job(state: AppState, job_id: String, sender: watch::Sender<Snapshot>) {
    let mut ticker = tokio::time::interval(WATCH_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut seen: Option<Seen> = None;
    loop {
        ticker.tick().await;
        if sender.receiver_count() == 0 {
            break;
        }
        let record = match state.store.get_job(&job_id).await {
            Ok(record) => record,
            Err(err) => {
                tracing::warn!(job_id = %job_id, error = %err, "cannot read a job for its events");
                continue;
            }
        };
        let Some(record) = record else {
            sender.send_replace(Snapshot::Gone);
            break;
        };
        let artifacts = match state.store.artifacts(&job_id).await {
            Ok(artifacts) => artifacts,
            Err(err) => {
                tracing::warn!(job_id = %job_id, error = %err, "cannot read a job's artifacts for its events");
                continue;
            }
        };
        let job = state.api_job(&record, &artifacts);
        let now = Seen::of(&job);
        let terminal = job.state.is_terminal();
        if seen.as_ref() != Some(&now) {
            seen = Some(now);
            sender.send_replace(Snapshot::Job(Arc::new(job), record.updated_at));
        }
        if terminal {
            break;
        }
    }
    state.watchers.remove(&job_id, &sender);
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

/// One stream's place in its job's snapshots.
struct ClientStream {
    receiver: watch::Receiver<Snapshot>,
    /// The `updated_at` of the last event this client has (its `Last-Event-ID`).
    last_sent: Option<i64>,
    done: bool,
}

impl ClientStream {
    /// The next event for this client; None once the last one has been sent.
    async fn next_event(&mut self) -> Option<Event> {
        while !self.done {
            let snapshot = self.receiver.borrow_and_update().clone();
            match snapshot {
                Snapshot::Unread => {}
                Snapshot::Gone => {
                    self.done = true;
                    return Some(Event::default().event("gone").data("{}"));
                }
                Snapshot::Job(job, updated) => {
                    self.done = job.state.is_terminal();
                    let known = self.last_sent.is_some_and(|last| updated <= last);
                    if self.done || !known {
                        self.last_sent = Some(updated);
                        return Some(event_of(&job, updated));
                    }
                }
            }
            if self.receiver.changed().await.is_err() {
                // The watcher ended without a last word (a store error at the very end):
                // the client reconnects and a new watcher takes over.
                return None;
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
        (status = 404, description = "no such job for this key", body = api::ErrorBody)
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
    let last_sent: Option<i64> = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse().ok());
    let stream = ClientStream {
        receiver: state.watchers.subscribe(&state, &id),
        last_sent,
        done: false,
    };
    let events = futures::stream::unfold(stream, |mut stream| async move {
        let event = stream.next_event().await?;
        Some((Ok(event), stream))
    });
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(HEARTBEAT)))
}
