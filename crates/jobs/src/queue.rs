use std::time::Duration;

use autorecon_api as api;
use sqlx::Row;

use crate::deliveries::{enqueue_event, enqueue_stage_event};
use crate::records::{JOB_COLUMNS, insert_event, job_from_row};
use crate::{JobRecord, JobStore, Result, StoreError, duration_ms, now_ms};

/// A job a worker holds the lease on.
#[derive(Debug, Clone)]
pub struct ClaimedJob {
    pub job: JobRecord,
    /// 1 for the first run, higher when the job was taken over.
    pub attempt: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeartbeatOutcome {
    /// The lease was extended.
    Held { cancel_requested: bool },
    /// Another worker has the job now, or it was finished or removed.
    Lost,
}

/// How a job ends.
#[derive(Debug, Clone)]
pub enum Finish {
    Succeeded {
        message: String,
    },
    Failed {
        code: api::ErrorCode,
        message: String,
    },
    Canceled,
}

impl Finish {
    fn state(&self) -> api::JobState {
        match self {
            Finish::Succeeded { .. } => api::JobState::Succeeded,
            Finish::Failed { .. } => api::JobState::Failed,
            Finish::Canceled => api::JobState::Canceled,
        }
    }
}

/// An output file a stage publishes as a job artifact.
#[derive(Debug, Clone)]
pub struct NewArtifact {
    pub name: String,
    pub object_key: String,
    pub size: u64,
    pub content_type: String,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CancelOutcome {
    /// The job was queued and is canceled now.
    Canceled(JobRecord),
    /// A worker runs the job and will stop at its next check.
    Requested(JobRecord),
    /// The job had already finished.
    AlreadyFinished(JobRecord),
    NotFound,
}

/// Completed runs of one stage: how many and how long they took, for metrics.
#[derive(Debug, Clone)]
pub struct StageDuration {
    pub stage: String,
    pub count: u64,
    pub sum_ms: u64,
    /// Runs at or under each bound of [`JobStore::STAGE_BUCKETS_MS`], cumulative.
    pub buckets: Vec<u64>,
}

impl PartialEq for JobRecord {
    fn eq(&self, other: &Self) -> bool {
        self.id == other.id && self.updated_at == other.updated_at && self.state == other.state
    }
}
impl Eq for JobRecord {}

impl JobStore {
    pub const STAGE_BUCKETS_MS: [u64; 10] = [
        1_000, 5_000, 15_000, 30_000, 60_000, 120_000, 300_000, 600_000, 1_800_000, 3_600_000,
    ];

    /// Takes the oldest queued job, or a running one whose lease has expired, and leases it
    /// to `worker` for `lease`.
    pub async fn claim(&self, worker: &str, lease: Duration) -> Result<Option<ClaimedJob>> {
        let now = now_ms();
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET state = 'running', lease_owner = $1, lease_expires_at = $2, \
             attempts = attempts + 1, started_at = COALESCE(started_at, $3), updated_at = $3, \
             message = CASE WHEN attempts = 0 THEN 'starting' ELSE 'resuming after an interrupted run' END \
             WHERE id = (SELECT id FROM jobs WHERE deleted_at IS NULL AND cancel_requested = 0 \
               AND attempts < max_attempts \
               AND (state = 'queued' OR (state = 'running' AND lease_expires_at < $3)) \
               ORDER BY created_at, id LIMIT 1 {}) \
             RETURNING {JOB_COLUMNS}",
            self.skip_locked()
        )))
        .bind(worker)
        .bind(now + duration_ms(lease))
        .bind(now)
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let job = job_from_row(&row)?;
        let mut tx = self.pool.begin().await?;
        insert_event(
            &mut tx,
            &job.id,
            now,
            api::JobState::Running,
            None,
            &format!("claimed by {worker} (attempt {})", job.attempts),
            Some(worker),
        )
        .await?;
        close_open_stage_runs(&mut tx, &job.id, now, "interrupted", Some(job.attempts)).await?;
        tx.commit().await?;
        Ok(Some(ClaimedJob {
            attempt: job.attempts,
            job,
        }))
    }

    /// Extends the lease and reports whether cancellation was asked for.
    pub async fn heartbeat(
        &self,
        job_id: &str,
        worker: &str,
        lease: Duration,
    ) -> Result<HeartbeatOutcome> {
        let now = now_ms();
        let row = sqlx::query(
            "UPDATE jobs SET lease_expires_at = $1 WHERE id = $2 AND lease_owner = $3 \
             AND state = 'running' RETURNING cancel_requested",
        )
        .bind(now + duration_ms(lease))
        .bind(job_id)
        .bind(worker)
        .fetch_optional(&self.pool)
        .await?;
        Ok(match row {
            Some(row) => HeartbeatOutcome::Held {
                cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
            },
            None => HeartbeatOutcome::Lost,
        })
    }

    /// Records progress of the job as a whole.
    pub async fn set_progress(
        &self,
        job_id: &str,
        worker: &str,
        stage: api::Stage,
        progress: f64,
        message: &str,
    ) -> Result<()> {
        let done = sqlx::query(
            "UPDATE jobs SET stage = $1, progress = $2, message = $3, updated_at = $4 \
             WHERE id = $5 AND lease_owner = $6 AND state = 'running'",
        )
        .bind(stage.as_str())
        .bind(progress.clamp(0.0, 1.0))
        .bind(message)
        .bind(now_ms())
        .bind(job_id)
        .bind(worker)
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 0 {
            return Err(StoreError::LeaseLost(job_id.to_string()));
        }
        Ok(())
    }

    /// Stages of the job whose outputs are stored, in the order they completed.
    pub async fn completed_stages(&self, job_id: &str) -> Result<Vec<api::Stage>> {
        let names: Vec<String> = sqlx::query_scalar(
            "SELECT stage FROM stage_runs WHERE job_id = $1 AND outcome = 'succeeded' \
             ORDER BY finished_at",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        Ok(names.iter().filter_map(|s| api::Stage::parse(s)).collect())
    }

    /// Wall time of each completed stage of a job, in completion order.
    pub async fn stage_timings(&self, job_id: &str) -> Result<Vec<(api::Stage, Duration)>> {
        let rows = sqlx::query(
            "SELECT stage, finished_at - started_at AS ms FROM stage_runs \
             WHERE job_id = $1 AND outcome = 'succeeded' ORDER BY finished_at",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for row in rows {
            let stage: String = row.try_get("stage")?;
            let ms: i64 = row.try_get("ms")?;
            if let Some(stage) = api::Stage::parse(&stage) {
                out.push((stage, Duration::from_millis(ms.max(0) as u64)));
            }
        }
        Ok(out)
    }

    /// Every stage run of a job, in order of start: stage, attempt and outcome (`None`
    /// while it runs).
    pub async fn stage_runs(&self, job_id: &str) -> Result<Vec<(api::Stage, u32, Option<String>)>> {
        let rows = sqlx::query(
            "SELECT stage, attempt, outcome FROM stage_runs WHERE job_id = $1 \
             ORDER BY started_at, attempt",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let stage: String = row.try_get("stage")?;
                let attempt: i64 = row.try_get("attempt")?;
                let stage = api::Stage::parse(&stage)
                    .ok_or_else(|| StoreError::Corrupt(format!("unknown stage {stage}")))?;
                Ok((stage, attempt as u32, row.try_get("outcome")?))
            })
            .collect()
    }

    /// Marks the start of a stage run.
    pub async fn begin_stage(
        &self,
        job_id: &str,
        worker: &str,
        attempt: u32,
        stage: api::Stage,
        progress: f64,
    ) -> Result<()> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let held = sqlx::query(
            "UPDATE jobs SET stage = $1, progress = $2, message = $3, updated_at = $4 \
             WHERE id = $5 AND lease_owner = $6 AND state = 'running'",
        )
        .bind(stage.as_str())
        .bind(progress)
        .bind(format!("{}: starting", stage.as_str()))
        .bind(now)
        .bind(job_id)
        .bind(worker)
        .execute(&mut *tx)
        .await?;
        if held.rows_affected() == 0 {
            return Err(StoreError::LeaseLost(job_id.to_string()));
        }
        sqlx::query(
            "INSERT INTO stage_runs (job_id, stage, attempt, worker, started_at) \
             VALUES ($1, $2, $3, $4, $5) ON CONFLICT (job_id, stage, attempt) \
             DO UPDATE SET worker = $4, started_at = $5, finished_at = NULL, outcome = NULL",
        )
        .bind(job_id)
        .bind(stage.as_str())
        .bind(i64::from(attempt))
        .bind(worker)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        insert_event(
            &mut tx,
            job_id,
            now,
            api::JobState::Running,
            Some(stage),
            "stage started",
            Some(worker),
        )
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Marks a stage done and publishes its artifacts, in one transaction: either the stage
    /// counts as complete with all its artifacts listed, or neither.
    pub async fn complete_stage(
        &self,
        job_id: &str,
        worker: &str,
        attempt: u32,
        stage: api::Stage,
        artifacts: &[NewArtifact],
    ) -> Result<()> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        touch_held(&mut tx, job_id, worker, now).await?;
        insert_artifacts(&mut tx, job_id, stage, artifacts).await?;
        sqlx::query(
            "UPDATE stage_runs SET finished_at = $1, outcome = 'succeeded' \
             WHERE job_id = $2 AND stage = $3 AND attempt = $4",
        )
        .bind(now)
        .bind(job_id)
        .bind(stage.as_str())
        .bind(i64::from(attempt))
        .execute(&mut *tx)
        .await?;
        insert_event(
            &mut tx,
            job_id,
            now,
            api::JobState::Running,
            Some(stage),
            "stage completed",
            Some(worker),
        )
        .await?;
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"
        )))
        .bind(job_id)
        .fetch_one(&mut *tx)
        .await?;
        enqueue_stage_event(&mut tx, &job_from_row(&row)?, stage, now).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Lists files of a stage that did not complete (its tools' logs) as artifacts of the
    /// job the worker holds.
    pub async fn add_artifacts(
        &self,
        job_id: &str,
        worker: &str,
        stage: api::Stage,
        artifacts: &[NewArtifact],
    ) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        touch_held(&mut tx, job_id, worker, now_ms()).await?;
        insert_artifacts(&mut tx, job_id, stage, artifacts).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Ends a job the worker holds and, when the job has a webhook, queues its event in the
    /// same transaction.
    pub async fn finish_job(
        &self,
        job_id: &str,
        worker: &str,
        finish: Finish,
    ) -> Result<JobRecord> {
        let now = now_ms();
        let state = finish.state();
        let (code, error_message, message) = match &finish {
            Finish::Succeeded { message } => (None, None, message.clone()),
            Finish::Failed { code, message } => (
                Some(code.as_str()),
                Some(message.clone()),
                format!("failed: {message}"),
            ),
            Finish::Canceled => (None, None, "canceled".to_string()),
        };
        let progress_sql = if state == api::JobState::Succeeded {
            "1"
        } else {
            "progress"
        };
        let mut tx = self.pool.begin().await?;
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET state = $1, progress = {progress_sql}, message = $2, error_code = $3, \
             error_message = $4, finished_at = $5, updated_at = $5, lease_owner = NULL, \
             lease_expires_at = NULL WHERE id = $6 AND lease_owner = $7 AND state = 'running' \
             RETURNING {JOB_COLUMNS}"
        )))
        .bind(state.as_str())
        .bind(&message)
        .bind(code)
        .bind(error_message)
        .bind(now)
        .bind(job_id)
        .bind(worker)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Err(StoreError::LeaseLost(job_id.to_string()));
        };
        let job = job_from_row(&row)?;
        insert_event(
            &mut tx,
            job_id,
            now,
            state,
            job.stage,
            &message,
            Some(worker),
        )
        .await?;
        close_open_stage_runs(&mut tx, job_id, now, state.as_str(), None).await?;
        enqueue_event(&mut tx, &job, now).await?;
        tx.commit().await?;
        Ok(job)
    }

    /// Hands a job back to the queue without counting the run as an attempt, for a worker
    /// that shuts down gracefully.
    pub async fn release(&self, job_id: &str, worker: &str) -> Result<()> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let done = sqlx::query(
            "UPDATE jobs SET state = 'queued', lease_owner = NULL, lease_expires_at = NULL, \
             attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END, updated_at = $1, \
             message = 'waiting for a worker (the previous one shut down)' \
             WHERE id = $2 AND lease_owner = $3 AND state = 'running'",
        )
        .bind(now)
        .bind(job_id)
        .bind(worker)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() > 0 {
            insert_event(
                &mut tx,
                job_id,
                now,
                api::JobState::Queued,
                None,
                "released by a worker shutting down",
                Some(worker),
            )
            .await?;
            close_open_stage_runs(&mut tx, job_id, now, "released", None).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Cancels a queued job at once, or asks the worker running it to stop.
    pub async fn request_cancel(&self, key_id: &str, job_id: &str) -> Result<CancelOutcome> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let canceled = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET state = 'canceled', message = 'canceled', finished_at = $1, \
             updated_at = $1 WHERE id = $2 AND key_id = $3 AND deleted_at IS NULL \
             AND state = 'queued' RETURNING {JOB_COLUMNS}"
        )))
        .bind(now)
        .bind(job_id)
        .bind(key_id)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(row) = canceled {
            let job = job_from_row(&row)?;
            insert_event(
                &mut tx,
                job_id,
                now,
                api::JobState::Canceled,
                None,
                "canceled",
                None,
            )
            .await?;
            enqueue_event(&mut tx, &job, now).await?;
            tx.commit().await?;
            return Ok(CancelOutcome::Canceled(job));
        }
        let requested = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET cancel_requested = 1, message = 'cancel requested', updated_at = $1 \
             WHERE id = $2 AND key_id = $3 AND deleted_at IS NULL AND state = 'running' \
             RETURNING {JOB_COLUMNS}"
        )))
        .bind(now)
        .bind(job_id)
        .bind(key_id)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        if let Some(row) = requested {
            return Ok(CancelOutcome::Requested(job_from_row(&row)?));
        }
        Ok(match self.get_job_for_key(key_id, job_id).await? {
            Some(job) => CancelOutcome::AlreadyFinished(job),
            None => CancelOutcome::NotFound,
        })
    }

    /// Settles running jobs whose worker vanished: those asked to cancel become canceled,
    /// those out of attempts fail. Returns how many jobs it settled.
    pub async fn sweep_expired(&self) -> Result<usize> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET \
               state = CASE WHEN cancel_requested = 1 THEN 'canceled' ELSE 'failed' END, \
               error_code = CASE WHEN cancel_requested = 1 THEN NULL ELSE 'internal' END, \
               error_message = CASE WHEN cancel_requested = 1 THEN NULL ELSE \
                 'the job was interrupted on every attempt: try again, and report it if it keeps happening' END, \
               message = CASE WHEN cancel_requested = 1 THEN 'canceled' ELSE 'failed: workers stopped' END, \
               finished_at = $1, updated_at = $1, lease_owner = NULL, lease_expires_at = NULL \
             WHERE state = 'running' AND lease_expires_at < $1 \
               AND (cancel_requested = 1 OR attempts >= max_attempts) \
             RETURNING {JOB_COLUMNS}"
        )))
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let jobs = rows.iter().map(job_from_row).collect::<Result<Vec<_>>>()?;
        for job in &jobs {
            insert_event(
                &mut tx,
                &job.id,
                now,
                job.state,
                job.stage,
                &job.message,
                None,
            )
            .await?;
            if job.deleted_at.is_none() {
                enqueue_event(&mut tx, job, now).await?;
            }
            close_open_stage_runs(&mut tx, &job.id, now, "interrupted", None).await?;
        }
        tx.commit().await?;
        Ok(jobs.len())
    }

    /// Durations of completed stage runs, per stage, with cumulative buckets.
    pub async fn stage_durations(&self) -> Result<Vec<StageDuration>> {
        let mut bucket_sql = String::new();
        for (i, bound) in Self::STAGE_BUCKETS_MS.iter().enumerate() {
            bucket_sql.push_str(&format!(
                ", CAST(SUM(CASE WHEN finished_at - started_at <= {bound} THEN 1 ELSE 0 END) AS BIGINT) AS b{i}"
            ));
        }
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT stage, COUNT(*) AS n, CAST(SUM(finished_at - started_at) AS BIGINT) AS total{bucket_sql} \
             FROM stage_runs WHERE outcome = 'succeeded' GROUP BY stage ORDER BY stage"
        )))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let mut buckets = Vec::with_capacity(Self::STAGE_BUCKETS_MS.len());
                for i in 0..Self::STAGE_BUCKETS_MS.len() {
                    buckets.push(int_column(row, &format!("b{i}"))?);
                }
                Ok(StageDuration {
                    stage: row.try_get("stage")?,
                    count: int_column(row, "n")?,
                    sum_ms: int_column(row, "total")?,
                    buckets,
                })
            })
            .collect()
    }
}

fn int_column(row: &sqlx::any::AnyRow, name: &str) -> Result<u64> {
    let value: Option<i64> = row.try_get(name)?;
    Ok(value.unwrap_or(0).max(0) as u64)
}

/// Gives the job's stage runs that never ended an outcome (`interrupted` for a worker that
/// died or stopped, else the job's end): those of attempts before `before_attempt`, or all.
async fn close_open_stage_runs(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job_id: &str,
    now: i64,
    outcome: &str,
    before_attempt: Option<u32>,
) -> Result<()> {
    sqlx::query(
        "UPDATE stage_runs SET finished_at = $1, outcome = $2 \
         WHERE job_id = $3 AND outcome IS NULL AND attempt < $4",
    )
    .bind(now)
    .bind(outcome)
    .bind(job_id)
    .bind(before_attempt.map_or(i64::MAX, i64::from))
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// Touches the job the worker holds (the write that starts the transaction), or
/// [`StoreError::LeaseLost`].
async fn touch_held(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job_id: &str,
    worker: &str,
    now: i64,
) -> Result<()> {
    let held = sqlx::query(
        "UPDATE jobs SET updated_at = $1 WHERE id = $2 AND lease_owner = $3 AND state = 'running'",
    )
    .bind(now)
    .bind(job_id)
    .bind(worker)
    .execute(&mut **tx)
    .await?;
    if held.rows_affected() == 0 {
        return Err(StoreError::LeaseLost(job_id.to_string()));
    }
    Ok(())
}

async fn insert_artifacts(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job_id: &str,
    stage: api::Stage,
    artifacts: &[NewArtifact],
) -> Result<()> {
    for artifact in artifacts {
        sqlx::query(
            "INSERT INTO artifacts (job_id, name, object_key, size, content_type, stage) \
             VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (job_id, name) DO UPDATE SET \
             object_key = $3, size = $4, content_type = $5, stage = $6",
        )
        .bind(job_id)
        .bind(&artifact.name)
        .bind(&artifact.object_key)
        .bind(i64::try_from(artifact.size).unwrap_or(i64::MAX))
        .bind(&artifact.content_type)
        .bind(stage.as_str())
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}
