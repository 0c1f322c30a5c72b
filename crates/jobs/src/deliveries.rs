use std::time::Duration;

use autorecon_api as api;
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::records::format_time;
use crate::{JobRecord, JobStore, Result, StoreError, duration_ms, now_ms};

pub use api::DeliveryState;

/// One webhook message; its id is the `webhook-id` of every attempt.
#[derive(Debug, Clone)]
pub struct Delivery {
    pub id: String,
    pub job_id: String,
    pub key_id: String,
    pub url: String,
    pub event_type: String,
    pub payload: String,
    pub state: DeliveryState,
    pub attempts: u32,
    pub next_attempt_at: i64,
    pub created_at: i64,
}

/// What one attempt gave.
#[derive(Debug, Clone)]
pub struct DeliveryAttempt {
    pub at: i64,
    pub status_code: Option<u16>,
    pub error: Option<String>,
    pub duration: Duration,
}

/// What to do with a delivery after an attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeliveryResult {
    Delivered,
    Gone,
    RetryAt(i64),
    GiveUp,
}

const DELIVERY_COLUMNS: &str = "id, job_id, key_id, url, event_type, payload, state, attempts, \
                                next_attempt_at, created_at";

fn delivery_from_row(row: &AnyRow) -> Result<Delivery> {
    let state: String = row.try_get("state")?;
    Ok(Delivery {
        id: row.try_get("id")?,
        job_id: row.try_get("job_id")?,
        key_id: row.try_get("key_id")?,
        url: row.try_get("url")?,
        event_type: row.try_get("event_type")?,
        payload: row.try_get("payload")?,
        state: DeliveryState::parse(&state)
            .ok_or_else(|| StoreError::Corrupt(format!("delivery state {state:?}")))?,
        attempts: row.try_get::<i64, _>("attempts")?.max(0) as u32,
        next_attempt_at: row.try_get("next_attempt_at")?,
        created_at: row.try_get("created_at")?,
    })
}

/// Queues the terminal event of a job that has a webhook; a no-op otherwise.
pub(crate) async fn enqueue_event(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job: &JobRecord,
    now: i64,
) -> Result<()> {
    match api::EventType::for_state(job.state) {
        Some(event_type) => enqueue(tx, job, event_type, None, now).await,
        None => Ok(()),
    }
}

/// Queues `job.stage_completed` for `stage` when the job's webhook asks for it.
pub(crate) async fn enqueue_stage_event(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job: &JobRecord,
    stage: api::Stage,
    now: i64,
) -> Result<()> {
    let event_type = api::EventType::JobStageCompleted;
    if !job.options.webhook_events.contains(&event_type) {
        return Ok(());
    }
    enqueue(tx, job, event_type, Some(stage), now).await
}

async fn enqueue(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job: &JobRecord,
    event_type: api::EventType,
    stage: Option<api::Stage>,
    now: i64,
) -> Result<()> {
    let Some(url) = job.options.webhook_url.as_deref() else {
        return Ok(());
    };
    let rows = sqlx::query(
        "SELECT name, object_key, size, content_type, stage FROM artifacts WHERE job_id = $1 \
         ORDER BY name",
    )
    .bind(&job.id)
    .fetch_all(&mut **tx)
    .await?;
    let artifacts = rows
        .iter()
        .map(crate::records::artifact_from_row)
        .collect::<Result<Vec<_>>>()?;
    let event = api::WebhookEvent {
        event_type,
        timestamp: format_time(now),
        stage,
        data: job.to_api(&artifacts),
    };
    let payload = serde_json::to_string(&event)
        .map_err(|e| StoreError::Corrupt(format!("webhook payload: {e}")))?;
    sqlx::query(
        "INSERT INTO webhook_deliveries (id, job_id, key_id, url, event_type, payload, state, \
         attempts, next_attempt_at, created_at, updated_at) \
         VALUES ($1, $2, $3, $4, $5, $6, 'pending', 0, $7, $7, $7)",
    )
    .bind(format!("msg_{}", uuid::Uuid::now_v7().simple()))
    .bind(&job.id)
    .bind(&job.key_id)
    .bind(url)
    .bind(event_type.as_str())
    .bind(payload)
    .bind(now)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

impl JobStore {
    /// Leases the most overdue pending delivery, so that only one dispatcher attempts it.
    pub async fn claim_delivery(&self, owner: &str, lease: Duration) -> Result<Option<Delivery>> {
        let now = now_ms();
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE webhook_deliveries SET lease_owner = $1, lease_expires_at = $2, updated_at = $3 \
             WHERE id = (SELECT id FROM webhook_deliveries WHERE state = 'pending' \
               AND next_attempt_at <= $3 AND (lease_expires_at IS NULL OR lease_expires_at < $3) \
               ORDER BY next_attempt_at, id LIMIT 1 {}) \
             RETURNING {DELIVERY_COLUMNS}",
            self.skip_locked()
        )))
        .bind(owner)
        .bind(now + duration_ms(lease))
        .bind(now)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(delivery_from_row).transpose()
    }

    /// Records an attempt and moves the delivery on.
    pub async fn record_attempt(
        &self,
        delivery_id: &str,
        owner: &str,
        attempt: &DeliveryAttempt,
        result: DeliveryResult,
    ) -> Result<()> {
        let now = now_ms();
        let (state, next) = match result {
            DeliveryResult::Delivered => (DeliveryState::Delivered, now),
            DeliveryResult::Gone => (DeliveryState::Gone, now),
            DeliveryResult::RetryAt(at) => (DeliveryState::Pending, at),
            DeliveryResult::GiveUp => (DeliveryState::Failed, now),
        };
        let mut tx = self.pool.begin().await?;
        let row = sqlx::query(
            "UPDATE webhook_deliveries SET attempts = attempts + 1, state = $1, \
             next_attempt_at = $2, lease_owner = NULL, lease_expires_at = NULL, updated_at = $3 \
             WHERE id = $4 AND lease_owner = $5 RETURNING attempts",
        )
        .bind(state.as_str())
        .bind(next)
        .bind(now)
        .bind(delivery_id)
        .bind(owner)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Err(StoreError::Conflict(format!(
                "delivery {delivery_id} is no longer leased by {owner}"
            )));
        };
        let number: i64 = row.try_get("attempts")?;
        sqlx::query(
            "INSERT INTO webhook_attempts (delivery_id, attempt, at, status_code, error, duration_ms) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(delivery_id)
        .bind(number)
        .bind(attempt.at)
        .bind(attempt.status_code.map(i64::from))
        .bind(attempt.error.as_deref())
        .bind(duration_ms(attempt.duration))
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Queues one more attempt of a delivery of `job_id` now, whatever its state. None when
    /// the job has no such delivery; a conflict while an attempt is in flight.
    pub async fn redeliver(&self, job_id: &str, delivery_id: &str) -> Result<Option<Delivery>> {
        let now = now_ms();
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE webhook_deliveries SET state = 'pending', next_attempt_at = $1, updated_at = $1 \
             WHERE id = $2 AND job_id = $3 AND (lease_expires_at IS NULL OR lease_expires_at < $1) \
             RETURNING {DELIVERY_COLUMNS}"
        )))
        .bind(now)
        .bind(delivery_id)
        .bind(job_id)
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = row {
            return delivery_from_row(&row).map(Some);
        }
        let exists = sqlx::query("SELECT id FROM webhook_deliveries WHERE id = $1 AND job_id = $2")
            .bind(delivery_id)
            .bind(job_id)
            .fetch_optional(&self.pool)
            .await?
            .is_some();
        if exists {
            return Err(StoreError::Conflict(
                "an attempt of this delivery is in flight: ask again when it has ended".into(),
            ));
        }
        Ok(None)
    }

    /// A job's webhook deliveries, oldest first.
    pub async fn deliveries_for_job(&self, job_id: &str) -> Result<Vec<Delivery>> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {DELIVERY_COLUMNS} FROM webhook_deliveries WHERE job_id = $1 ORDER BY id"
        )))
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(delivery_from_row).collect()
    }

    /// Every attempt of a delivery, in order.
    pub async fn delivery_attempts(&self, delivery_id: &str) -> Result<Vec<DeliveryAttempt>> {
        let rows = sqlx::query(
            "SELECT at, status_code, error, duration_ms FROM webhook_attempts \
             WHERE delivery_id = $1 ORDER BY attempt",
        )
        .bind(delivery_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let status: Option<i64> = row.try_get("status_code")?;
                let ms: i64 = row.try_get("duration_ms")?;
                Ok(DeliveryAttempt {
                    at: row.try_get("at")?,
                    status_code: status.and_then(|s| u16::try_from(s).ok()),
                    error: row.try_get("error")?,
                    duration: Duration::from_millis(ms.max(0) as u64),
                })
            })
            .collect()
    }

    /// Deletes finished deliveries created before `before`, with their attempts.
    pub async fn purge_deliveries(&self, before: i64) -> Result<u64> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "DELETE FROM webhook_attempts WHERE delivery_id IN (SELECT id FROM webhook_deliveries \
             WHERE state <> 'pending' AND created_at < $1)",
        )
        .bind(before)
        .execute(&mut *tx)
        .await?;
        let deliveries = sqlx::query(
            "DELETE FROM webhook_deliveries WHERE state <> 'pending' AND created_at < $1",
        )
        .bind(before)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(deliveries.rows_affected())
    }
}
