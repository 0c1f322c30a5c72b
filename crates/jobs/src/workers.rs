//! The workers that run jobs, each with the device it trains on: registered at start,
//! seen again while it polls, listed for `/metrics`.

use std::time::Duration;

use sqlx::Row;

use crate::{JobStore, Result, now_ms};

/// A worker and the device it trains on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerDevice {
    pub worker: String,
    /// `cpu` or `gpu`.
    pub device: String,
    pub adapter: Option<String>,
    pub backend: Option<String>,
    pub device_type: Option<String>,
}

/// How often a worker, idle or busy, marks itself as seen.
pub const WORKER_SEEN_INTERVAL: Duration = Duration::from_secs(30);

/// A worker not seen for this long is forgotten at the next registration.
const FORGET_AFTER_MS: i64 = 7 * 24 * 3600 * 1000;

impl JobStore {
    /// Records a worker at its start (again, if it restarts under the same name).
    pub async fn register_worker(&self, worker: &WorkerDevice) -> Result<()> {
        let now = now_ms();
        sqlx::query("DELETE FROM workers WHERE seen_at < $1")
            .bind(now - FORGET_AFTER_MS)
            .execute(&self.pool)
            .await?;
        sqlx::query(
            "INSERT INTO workers (id, device, adapter, backend, device_type, started_at, seen_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $6) \
             ON CONFLICT (id) DO UPDATE SET device = excluded.device, adapter = excluded.adapter, \
             backend = excluded.backend, device_type = excluded.device_type, \
             started_at = excluded.started_at, seen_at = excluded.seen_at",
        )
        .bind(&worker.worker)
        .bind(&worker.device)
        .bind(worker.adapter.as_deref())
        .bind(worker.backend.as_deref())
        .bind(worker.device_type.as_deref())
        .bind(now)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Marks the worker as alive now.
    pub async fn worker_seen(&self, worker: &str) -> Result<()> {
        sqlx::query("UPDATE workers SET seen_at = $1 WHERE id = $2")
            .bind(now_ms())
            .bind(worker)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The workers seen within three of their [`WORKER_SEEN_INTERVAL`]s.
    pub async fn live_workers(&self) -> Result<Vec<WorkerDevice>> {
        let window = 3 * WORKER_SEEN_INTERVAL.as_millis() as i64;
        self.workers_seen_since(now_ms() - window).await
    }

    /// The workers seen at or after `since` (ms since the epoch), by name.
    pub async fn workers_seen_since(&self, since: i64) -> Result<Vec<WorkerDevice>> {
        let rows = sqlx::query(
            "SELECT id, device, adapter, backend, device_type FROM workers \
             WHERE seen_at >= $1 ORDER BY id",
        )
        .bind(since)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(WorkerDevice {
                    worker: row.try_get("id")?,
                    device: row.try_get("device")?,
                    adapter: row.try_get("adapter")?,
                    backend: row.try_get("backend")?,
                    device_type: row.try_get("device_type")?,
                })
            })
            .collect()
    }
}
