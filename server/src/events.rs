//! `GET /v1/jobs/{id}/events`: a job's progress and the steps of its history as Server-Sent
//! Events, read from the job store so that it follows a job run by any worker process.
//! However many pages watch a job, one task per job polls the store and hands each change to
//! all of them.

use std::collections::{HashMap, VecDeque};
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
    /// The job as the API shows it, its `updated_at` (ms), and its history so far.
    Job {
        job: Arc<api::Job>,
        updated_ms: i64,
        history: Arc<Vec<Step>>,
    },
    /// The job was deleted.
    Gone,
}

/// One entry of a job's history, with its time in ms (the id of its event).
#[derive(Debug, Clone, PartialEq)]
struct Step {
    at_ms: i64,
    transition: api::JobTransition,
}

impl Step {
    fn of(event: autorecon_jobs::JobEvent) -> Self {
        Self {
            at_ms: event.at,
            transition: api::JobTransition {
                at: autorecon_jobs::format_time(event.at),
                state: event.state,
                stage: event.stage,
                message: event.message,
            },
        }
    }

    fn event(&self) -> Event {
        Event::default()
            .event("transition")
            .id(self.at_ms.to_string())
            .json_data(&self.transition)
            .unwrap_or_else(|_| Event::default().event("transition").data("{}"))
    }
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
    fn of(job: &autorecon_jobs::JobRecord) -> Self {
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

/// Polls the job and the new entries of its history while anyone listens, and publishes
/// each change; ends after the job's last state or its deletion. The job is read before its
/// history, so that the history holds every step the job's state shows.
async fn watch_job(state: AppState, job_id: String, sender: watch::Sender<Snapshot>) {
    let mut ticker = tokio::time::interval(WATCH_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut seen: Option<Seen> = None;
    let mut history: Arc<Vec<Step>> = Arc::default();
    let mut last_entry = 0;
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
        let entries = match state.store.events_after(&job_id, last_entry).await {
            Ok(entries) => entries,
            Err(err) => {
                tracing::warn!(job_id = %job_id, error = %err, "cannot read a job's history for its events");
                continue;
            }
        };
        let now = Seen::of(&record);
        let terminal = record.state.is_terminal();
        if entries.is_empty() && seen.as_ref() == Some(&now) {
            if terminal {
                break;
            }
            continue;
        }
        // Something changed: only now are the artifacts read and the links signed.
        let artifacts = match state.store.artifacts(&job_id).await {
            Ok(artifacts) => artifacts,
            Err(err) => {
                tracing::warn!(job_id = %job_id, error = %err, "cannot read a job's artifacts for its events");
                continue;
            }
        };
        if let Some(last) = entries.last() {
            last_entry = last.id;
        }
        if !entries.is_empty() {
            Arc::make_mut(&mut history).extend(entries.into_iter().map(Step::of));
        }
        seen = Some(now);
        sender.send_replace(Snapshot::Job {
            job: Arc::new(state.api_job(&record, &artifacts).await),
            updated_ms: record.updated_at,
            history: history.clone(),
        });
        if terminal {
            break;
        }
    }
    state.watchers.remove(&job_id, &sender);
}

/// A job's event: its id is the job's `updated_at` in milliseconds, so that a client that
/// reconnects with `Last-Event-ID` is not told again what it already knows.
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

/// One stream's place in its job's snapshots and history.
struct ClientStream {
    receiver: watch::Receiver<Snapshot>,
    /// The client's `Last-Event-ID`: the steps after it are sent again.
    resume_after: Option<i64>,
    /// The `updated_at` of the last job event this client has.
    job_sent: Option<i64>,
    /// How many of the history's steps this client has had (or, on a fresh stream, had
    /// happened before it).
    steps_sent: Option<usize>,
    due: VecDeque<Due>,
    done: bool,
}

/// An event queued for a client.
#[derive(Debug, Clone, PartialEq)]
enum Due {
    Step(Step),
    Job(Arc<api::Job>, i64),
    Gone,
}

impl Due {
    fn event(&self) -> Event {
        match self {
            Due::Step(step) => step.event(),
            Due::Job(job, updated_ms) => event_of(job, *updated_ms),
            Due::Gone => Event::default().event("gone").data("{}"),
        }
    }
}

impl ClientStream {
    fn new(receiver: watch::Receiver<Snapshot>, last_event_id: Option<i64>) -> Self {
        Self {
            receiver,
            resume_after: last_event_id,
            job_sent: last_event_id,
            steps_sent: None,
            due: VecDeque::new(),
            done: false,
        }
    }

    /// The next event for this client; None once the last one has been sent.
    async fn next_event(&mut self) -> Option<Event> {
        loop {
            if let Some(due) = self.due.pop_front() {
                return Some(due.event());
            }
            if self.done {
                return None;
            }
            let snapshot = self.receiver.borrow_and_update().clone();
            match snapshot {
                Snapshot::Unread => {}
                Snapshot::Gone => {
                    self.done = true;
                    self.due.push_back(Due::Gone);
                    continue;
                }
                Snapshot::Job {
                    job,
                    updated_ms,
                    history,
                } => {
                    self.queue(&job, updated_ms, &history);
                    if !self.due.is_empty() {
                        continue;
                    }
                }
            }
            if self.receiver.changed().await.is_err() {
                // The watcher ended without a last word (a store error at the very end):
                // the client reconnects and a new watcher takes over.
                return None;
            }
        }
    }

    /// Queues, in time order, the steps this client has not had and the job's event when it
    /// is new to the client; the last state's event comes last of all.
    fn queue(&mut self, job: &Arc<api::Job>, updated_ms: i64, history: &[Step]) {
        let first_new = *self
            .steps_sent
            .get_or_insert_with(|| match self.resume_after {
                Some(after) => history
                    .iter()
                    .position(|step| step.at_ms > after)
                    .unwrap_or(history.len()),
                None => history.len(),
            });
        let steps = history.get(first_new..).unwrap_or_default();
        self.steps_sent = Some(history.len());
        let terminal = job.state.is_terminal();
        let job_is_new = terminal || self.job_sent.is_none_or(|sent| updated_ms > sent);
        let split = if terminal {
            steps.len()
        } else {
            steps.partition_point(|step| step.at_ms <= updated_ms)
        };
        self.due
            .extend(steps[..split].iter().cloned().map(Due::Step));
        if job_is_new {
            self.job_sent = Some(updated_ms);
            self.due.push_back(Due::Job(job.clone(), updated_ms));
        }
        self.due
            .extend(steps[split..].iter().cloned().map(Due::Step));
        self.done = terminal;
    }
}

#[utoipa::path(
    get, path = "/v1/jobs/{id}/events", tag = "jobs",
    params(
        ("id" = String, Path, description = "job id"),
        ("Last-Event-ID" = Option<String>, Header, description = "the id of the last event received, to resume after it; 0 replays the whole history")
    ),
    responses(
        (status = 200, description = "text/event-stream: an event `job` (data: the job) whenever its state, stage, progress or message changes, an event `transition` (data: a JobTransition) for every step of its history from the time the stream starts (with `Last-Event-ID`, every step after that event, so that a reconnect loses none), and a last event `end` once it has finished (or `gone` when it is deleted); event ids are times in milliseconds; comments as heartbeats", content_type = "text/event-stream"),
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
    let stream = ClientStream::new(state.watchers.subscribe(&state, &id), last_sent);
    let events = futures::stream::unfold(stream, |mut stream| async move {
        let event = stream.next_event().await?;
        Some((Ok(event), stream))
    });
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(HEARTBEAT)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(state: api::JobState, stage: Option<api::Stage>) -> Arc<api::Job> {
        Arc::new(api::Job {
            id: "j".into(),
            state,
            stage,
            progress: 0.5,
            message: String::new(),
            input: api::InputKind::Video,
            options: api::JobOptions::default(),
            created_at: String::new(),
            updated_at: String::new(),
            started_at: None,
            finished_at: None,
            attempts: 1,
            error: None,
            artifacts: Vec::new(),
        })
    }

    fn step(at_ms: i64, stage: api::Stage) -> Step {
        Step {
            at_ms,
            transition: api::JobTransition {
                at: autorecon_jobs::format_time(at_ms),
                state: api::JobState::Running,
                stage: Some(stage),
                message: "stage started".into(),
            },
        }
    }

    /// The kind and id of every event queued, in order.
    fn drain(stream: &mut ClientStream) -> Vec<String> {
        stream
            .due
            .drain(..)
            .map(|due| match due {
                Due::Step(step) => format!("transition@{}", step.at_ms),
                Due::Job(job, at) if job.state.is_terminal() => format!("end@{at}"),
                Due::Job(_, at) => format!("job@{at}"),
                Due::Gone => "gone".into(),
            })
            .collect()
    }

    fn stream(last_event_id: Option<i64>) -> ClientStream {
        let (_, receiver) = watch::channel(Snapshot::Unread);
        ClientStream::new(receiver, last_event_id)
    }

    #[test]
    fn a_fresh_stream_starts_with_the_job_and_then_gets_every_new_step_in_time_order() {
        let mut client = stream(None);
        let running = job(api::JobState::Running, Some(api::Stage::Sfm));
        let mut history = vec![step(10, api::Stage::Ingest), step(20, api::Stage::Sfm)];
        client.queue(&running, 25, &history);
        assert_eq!(
            drain(&mut client),
            ["job@25"],
            "no history before it started"
        );
        history.push(step(30, api::Stage::Features));
        history.push(step(40, api::Stage::Decompose));
        // The job was read at 35, the history after it: a step newer than the job comes after it.
        client.queue(&running, 35, &history);
        assert_eq!(
            drain(&mut client),
            ["transition@30", "job@35", "transition@40"]
        );
        client.queue(&running, 35, &history);
        assert!(drain(&mut client).is_empty(), "nothing twice");
        history.push(step(50, api::Stage::Package));
        let done = job(api::JobState::Succeeded, Some(api::Stage::Package));
        client.queue(&done, 50, &history);
        assert_eq!(drain(&mut client), ["transition@50", "end@50"]);
        assert!(client.done);
    }

    #[test]
    fn a_resumed_stream_gets_every_step_after_its_last_event_and_the_job_only_when_newer() {
        let history = vec![
            step(10, api::Stage::Ingest),
            step(20, api::Stage::Sfm),
            step(30, api::Stage::Features),
        ];
        let running = job(api::JobState::Running, Some(api::Stage::Features));
        let mut client = stream(Some(20));
        client.queue(&running, 30, &history);
        assert_eq!(drain(&mut client), ["transition@30", "job@30"]);

        let mut caught_up = stream(Some(30));
        caught_up.queue(&running, 30, &history);
        assert!(drain(&mut caught_up).is_empty(), "it has all of it");

        let mut from_start = stream(Some(0));
        from_start.queue(&running, 30, &history);
        assert_eq!(
            drain(&mut from_start),
            ["transition@10", "transition@20", "transition@30", "job@30"]
        );

        let done = job(api::JobState::Failed, None);
        let mut after_end = stream(Some(30));
        after_end.queue(&done, 30, &history);
        assert_eq!(drain(&mut after_end), ["end@30"], "the last state always");
    }
}
