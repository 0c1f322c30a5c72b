use autorecon_api as api;
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::{JobStore, Result, StoreError, now_ms};

/// A job row as stored.
#[derive(Debug, Clone)]
pub struct JobRecord {
    pub id: String,
    pub key_id: String,
    pub state: api::JobState,
    pub stage: Option<api::Stage>,
    pub progress: f64,
    pub message: String,
    pub input_kind: api::InputKind,
    /// Object key of the uploaded input in the artifact store.
    pub input_key: String,
    pub options: api::JobOptions,
    pub attempts: u32,
    pub max_attempts: u32,
    pub lease_owner: Option<String>,
    pub lease_expires_at: Option<i64>,
    pub cancel_requested: bool,
    pub deleted_at: Option<i64>,
    pub error: Option<api::ErrorInfo>,
    pub created_at: i64,
    pub updated_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
}

#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    pub key_id: String,
    pub input_kind: api::InputKind,
    pub input_key: String,
    pub options: api::JobOptions,
    pub max_attempts: u32,
    pub idempotency_key: Option<String>,
    /// What the request that brings the idempotency key looks like (a digest of its parts),
    /// so that the same key with another request is told apart from a retry.
    pub fingerprint: Option<String>,
}

/// What an idempotency key was first used for.
#[derive(Debug, Clone)]
pub struct IdempotencyRecord {
    /// None when that job has been deleted.
    pub job: Option<JobRecord>,
    pub fingerprint: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArtifactRecord {
    pub name: String,
    pub object_key: String,
    pub size: u64,
    pub content_type: String,
    pub stage: String,
}

/// One entry of a job's state history.
#[derive(Debug, Clone)]
pub struct JobEvent {
    /// Increases with every entry of the store, so that a reader can ask for what came after.
    pub id: i64,
    pub at: i64,
    pub state: api::JobState,
    pub stage: Option<api::Stage>,
    pub message: String,
    pub worker: Option<String>,
}

pub(crate) const JOB_COLUMNS: &str = "id, key_id, state, stage, progress, message, input_kind, \
    input_key, options, attempts, max_attempts, lease_owner, lease_expires_at, cancel_requested, \
    deleted_at, error_code, error_message, created_at, updated_at, started_at, finished_at";

pub(crate) fn job_from_row(row: &AnyRow) -> Result<JobRecord> {
    let state: String = row.try_get("state")?;
    let stage: Option<String> = row.try_get("stage")?;
    let input_kind: String = row.try_get("input_kind")?;
    let options: String = row.try_get("options")?;
    let error_code: Option<String> = row.try_get("error_code")?;
    let error_message: Option<String> = row.try_get("error_message")?;
    let corrupt = |what: &str, value: &str| StoreError::Corrupt(format!("{what} {value:?}"));
    Ok(JobRecord {
        id: row.try_get("id")?,
        key_id: row.try_get("key_id")?,
        state: api::JobState::parse(&state).ok_or_else(|| corrupt("job state", &state))?,
        stage: stage
            .map(|s| api::Stage::parse(&s).ok_or_else(|| corrupt("stage", &s)))
            .transpose()?,
        progress: row.try_get("progress")?,
        message: row.try_get("message")?,
        input_kind: api::InputKind::parse(&input_kind)
            .ok_or_else(|| corrupt("input kind", &input_kind))?,
        input_key: row.try_get("input_key")?,
        options: serde_json::from_str(&options).map_err(|e| corrupt("options", &e.to_string()))?,
        attempts: row.try_get::<i64, _>("attempts")?.max(0) as u32,
        max_attempts: row.try_get::<i64, _>("max_attempts")?.max(0) as u32,
        lease_owner: row.try_get("lease_owner")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
        cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
        deleted_at: row.try_get("deleted_at")?,
        error: match (error_code, error_message) {
            (Some(code), message) => Some(api::ErrorInfo {
                code: api::ErrorCode::parse(&code).unwrap_or(api::ErrorCode::Internal),
                message: message.unwrap_or_default(),
                request_id: None,
            }),
            (None, _) => None,
        },
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
        started_at: row.try_get("started_at")?,
        finished_at: row.try_get("finished_at")?,
    })
}

pub(crate) fn artifact_from_row(row: &AnyRow) -> Result<ArtifactRecord> {
    Ok(ArtifactRecord {
        name: row.try_get("name")?,
        object_key: row.try_get("object_key")?,
        size: row.try_get::<i64, _>("size")?.max(0) as u64,
        content_type: row.try_get("content_type")?,
        stage: row.try_get("stage")?,
    })
}

/// RFC 3339 with milliseconds, in UTC.
pub fn format_time(ms: i64) -> String {
    chrono::DateTime::from_timestamp_millis(ms)
        .unwrap_or_default()
        .to_rfc3339_opts(chrono::SecondsFormat::Millis, true)
}

/// Percent-encodes what a path segment cannot hold, keeping `/` between segments.
fn artifact_path(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    for byte in name.bytes() {
        match byte {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' | b'/' => {
                out.push(byte as char)
            }
            _ => out.push_str(&format!("%{byte:02X}")),
        }
    }
    out
}

impl JobRecord {
    /// The job as the API shows it.
    pub fn to_api(&self, artifacts: &[ArtifactRecord]) -> api::Job {
        api::Job {
            id: self.id.clone(),
            state: self.state,
            stage: self.stage,
            progress: self.progress,
            message: self.message.clone(),
            input: self.input_kind,
            options: self.options.clone(),
            created_at: format_time(self.created_at),
            updated_at: format_time(self.updated_at),
            started_at: self.started_at.map(format_time),
            finished_at: self.finished_at.map(format_time),
            attempts: self.attempts,
            error: self.error.clone(),
            artifacts: artifacts
                .iter()
                .map(|a| api::Artifact {
                    name: a.name.clone(),
                    size: a.size,
                    content_type: a.content_type.clone(),
                    url: format!("/v1/jobs/{}/artifacts/{}", self.id, artifact_path(&a.name)),
                })
                .collect(),
        }
    }
}

/// Result of [`JobStore::create_job`].
#[derive(Debug, Clone)]
pub struct Created {
    pub job: JobRecord,
    /// True when an earlier request with the same idempotency key created the job.
    pub existing: bool,
    /// That earlier request's fingerprint.
    pub earlier_fingerprint: Option<String>,
}

impl IdempotencyRecord {
    /// The answer to a request that brings this key again: the earlier job, or a conflict
    /// when it was deleted.
    pub fn into_created(self) -> Result<Created> {
        let job = self.job.ok_or_else(|| {
            StoreError::Conflict(
                "the job created with this Idempotency-Key was deleted: send a new key to create another job"
                    .into(),
            )
        })?;
        Ok(Created {
            job,
            existing: true,
            earlier_fingerprint: self.fingerprint,
        })
    }
}

impl JobStore {
    /// Inserts a queued job. With an idempotency key already used by the same API key,
    /// returns the job created the first time and inserts nothing; a conflict when that job
    /// was deleted or its request is still being processed.
    pub async fn create_job(&self, new: NewJob) -> Result<Created> {
        if let Some(idem) = &new.idempotency_key
            && let Some(earlier) = self.idempotency_record(&new.key_id, idem).await?
        {
            return earlier.into_created();
        }
        let now = now_ms();
        let options = serde_json::to_string(&new.options)
            .map_err(|e| StoreError::Corrupt(format!("options: {e}")))?;
        let mut tx = self.pool.begin().await?;
        if let Some(idem) = &new.idempotency_key {
            let claimed = sqlx::query(
                "INSERT INTO idempotency (key_id, idem_key, job_id, created_at, fingerprint) \
                 VALUES ($1, $2, $3, $4, $5) ON CONFLICT (key_id, idem_key) DO NOTHING",
            )
            .bind(&new.key_id)
            .bind(idem)
            .bind(&new.id)
            .bind(now)
            .bind(&new.fingerprint)
            .execute(&mut *tx)
            .await?;
            if claimed.rows_affected() == 0 {
                tx.rollback().await?;
                let earlier = self
                    .idempotency_record(&new.key_id, idem)
                    .await?
                    .ok_or_else(|| {
                        StoreError::Conflict(
                            "a request with this idempotency key is still being processed".into(),
                        )
                    })?;
                return earlier.into_created();
            }
        }
        // The row as inserted, not re-read after commit: a worker may claim it at once.
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "INSERT INTO jobs (id, key_id, state, progress, message, input_kind, input_key, \
             options, attempts, max_attempts, cancel_requested, created_at, updated_at) \
             VALUES ($1, $2, 'queued', 0, 'waiting for a worker', $3, $4, $5, 0, $6, 0, $7, $7) \
             RETURNING {JOB_COLUMNS}"
        )))
        .bind(&new.id)
        .bind(&new.key_id)
        .bind(new.input_kind.as_str())
        .bind(&new.input_key)
        .bind(&options)
        .bind(i64::from(new.max_attempts))
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        let job = job_from_row(&row)?;
        insert_event(
            &mut tx,
            &new.id,
            now,
            api::JobState::Queued,
            None,
            "job created",
            None,
        )
        .await?;
        tx.commit().await?;
        Ok(Created {
            job,
            existing: false,
            earlier_fingerprint: None,
        })
    }

    /// What an earlier request with this idempotency key created, if any.
    pub async fn idempotency_record(
        &self,
        key_id: &str,
        idem: &str,
    ) -> Result<Option<IdempotencyRecord>> {
        let row = sqlx::query(
            "SELECT job_id, fingerprint FROM idempotency WHERE key_id = $1 AND idem_key = $2",
        )
        .bind(key_id)
        .bind(idem)
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let job_id: String = row.try_get("job_id")?;
        Ok(Some(IdempotencyRecord {
            job: self.get_job(&job_id).await?,
            fingerprint: row.try_get("fingerprint")?,
        }))
    }

    /// A job that has not been deleted, whoever owns it.
    pub async fn get_job(&self, id: &str) -> Result<Option<JobRecord>> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1 AND deleted_at IS NULL"
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// A job as its owner sees it: another key's job does not exist.
    pub async fn get_job_for_key(&self, key_id: &str, id: &str) -> Result<Option<JobRecord>> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1 AND key_id = $2 AND deleted_at IS NULL"
        )))
        .bind(id)
        .bind(key_id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// A key's jobs, newest first. `before` is the id of the last job of the previous page
    /// (job ids are UUIDv7, so they sort by creation time).
    pub async fn list_jobs(
        &self,
        key_id: &str,
        state: Option<api::JobState>,
        before: Option<&str>,
        limit: u32,
    ) -> Result<Vec<JobRecord>> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE key_id = $1 AND deleted_at IS NULL \
             AND ($2 = '' OR state = $2) AND ($3 = '' OR id < $3) ORDER BY id DESC LIMIT $4"
        )))
        .bind(key_id)
        .bind(state.map(|s| s.as_str()).unwrap_or(""))
        .bind(before.unwrap_or(""))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(job_from_row).collect()
    }

    pub async fn artifacts(&self, job_id: &str) -> Result<Vec<ArtifactRecord>> {
        let rows = sqlx::query(
            "SELECT name, object_key, size, content_type, stage FROM artifacts \
             WHERE job_id = $1 ORDER BY name",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(artifact_from_row).collect()
    }

    /// Artifacts of several jobs in one query, grouped by job id.
    pub async fn artifacts_of_jobs(
        &self,
        job_ids: &[String],
    ) -> Result<std::collections::HashMap<String, Vec<ArtifactRecord>>> {
        let mut grouped: std::collections::HashMap<String, Vec<ArtifactRecord>> =
            std::collections::HashMap::new();
        if job_ids.is_empty() {
            return Ok(grouped);
        }
        let placeholders: Vec<String> = (1..=job_ids.len()).map(|i| format!("${i}")).collect();
        let sql = format!(
            "SELECT job_id, name, object_key, size, content_type, stage FROM artifacts \
             WHERE job_id IN ({}) ORDER BY job_id, name",
            placeholders.join(", ")
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for id in job_ids {
            query = query.bind(id);
        }
        for row in query.fetch_all(&self.pool).await? {
            let job_id: String = row.try_get("job_id")?;
            grouped
                .entry(job_id)
                .or_default()
                .push(artifact_from_row(&row)?);
        }
        Ok(grouped)
    }

    pub async fn artifact(&self, job_id: &str, name: &str) -> Result<Option<ArtifactRecord>> {
        let row = sqlx::query(
            "SELECT name, object_key, size, content_type, stage FROM artifacts \
             WHERE job_id = $1 AND name = $2",
        )
        .bind(job_id)
        .bind(name)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(artifact_from_row).transpose()
    }

    /// Jobs of a key that are queued or running.
    pub async fn count_active_jobs(&self, key_id: &str) -> Result<u64> {
        let count: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE key_id = $1 AND deleted_at IS NULL \
             AND state IN ('queued', 'running')",
        )
        .bind(key_id)
        .fetch_one(&self.pool)
        .await?;
        Ok(count.max(0) as u64)
    }

    /// The state history of a job, oldest first.
    pub async fn events(&self, job_id: &str) -> Result<Vec<JobEvent>> {
        self.events_after(job_id, 0).await
    }

    /// The entries of a job's state history after the one with id `after`, oldest first.
    pub async fn events_after(&self, job_id: &str, after: i64) -> Result<Vec<JobEvent>> {
        let rows = sqlx::query(
            "SELECT id, at, state, stage, message, worker FROM job_events \
             WHERE job_id = $1 AND id > $2 ORDER BY id",
        )
        .bind(job_id)
        .bind(after)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let state: String = row.try_get("state")?;
                let stage: Option<String> = row.try_get("stage")?;
                Ok(JobEvent {
                    id: row.try_get("id")?,
                    at: row.try_get("at")?,
                    state: api::JobState::parse(&state)
                        .ok_or_else(|| StoreError::Corrupt(format!("job state {state:?}")))?,
                    stage: stage.as_deref().and_then(api::Stage::parse),
                    message: row.try_get("message")?,
                    worker: row.try_get("worker")?,
                })
            })
            .collect()
    }

    /// Hides a job from the API at once. A job no worker holds is ready for
    /// [`JobStore::purge_job`]; a running one is asked to cancel and is purged once it stops.
    /// Returns the job as it was, or None when the key has no such job.
    pub async fn mark_deleted(&self, key_id: &str, id: &str) -> Result<Option<JobRecord>> {
        let now = now_ms();
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET deleted_at = $1, cancel_requested = 1, updated_at = $1 \
             WHERE id = $2 AND key_id = $3 AND deleted_at IS NULL RETURNING {JOB_COLUMNS}"
        )))
        .bind(now)
        .bind(id)
        .bind(key_id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// Jobs to purge: deleted ones no worker holds, and finished ones older than `finished_before`.
    pub async fn purgeable_jobs(&self, finished_before: i64, limit: u32) -> Result<Vec<String>> {
        let now = now_ms();
        let ids: Vec<String> = sqlx::query_scalar(
            "SELECT id FROM jobs WHERE \
             (deleted_at IS NOT NULL AND (state <> 'running' OR lease_expires_at < $1)) \
             OR (finished_at IS NOT NULL AND finished_at < $2) ORDER BY id LIMIT $3",
        )
        .bind(now)
        .bind(finished_before)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(ids)
    }

    /// Removes every row of a job. Its objects must be removed from the artifact store first.
    pub async fn purge_job(&self, id: &str) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        sqlx::query("DELETE FROM jobs WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        for table in ["artifacts", "job_events", "stage_runs", "idempotency"] {
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "DELETE FROM {table} WHERE job_id = $1"
            )))
            .bind(id)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Number of jobs in each state (deleted jobs not counted).
    pub async fn count_by_state(&self) -> Result<Vec<(api::JobState, u64)>> {
        let rows = sqlx::query(
            "SELECT state, COUNT(*) AS n FROM jobs WHERE deleted_at IS NULL GROUP BY state",
        )
        .fetch_all(&self.pool)
        .await?;
        let mut counts: Vec<(api::JobState, u64)> =
            api::JobState::ALL.iter().map(|s| (*s, 0)).collect();
        for row in rows {
            let state: String = row.try_get("state")?;
            let n: i64 = row.try_get("n")?;
            if let Some(entry) = counts.iter_mut().find(|(s, _)| s.as_str() == state) {
                entry.1 = n.max(0) as u64;
            }
        }
        Ok(counts)
    }
}

pub(crate) async fn insert_event(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job_id: &str,
    at: i64,
    state: api::JobState,
    stage: Option<api::Stage>,
    message: &str,
    worker: Option<&str>,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO job_events (job_id, at, state, stage, message, worker) \
         VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(job_id)
    .bind(at)
    .bind(state.as_str())
    .bind(stage.map(|s| s.as_str()))
    .bind(message)
    .bind(worker)
    .execute(&mut **tx)
    .await?;
    Ok(())
}
