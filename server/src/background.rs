//! Work the server does besides answering requests: delivering webhooks from the outbox,
//! settling jobs whose worker vanished, removing deleted and expired jobs, and watching that
//! the database can still be trusted with writes.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::Semaphore;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use autorecon_jobs::{Delivery, DeliveryAttempt, DeliveryResult, now_ms};
use autorecon_webhooks::{Deliverer, DeliveryRequest, UrlPolicy};

use crate::AppState;
use crate::error::ApiError;

const CONCURRENT_DELIVERIES: usize = 8;

pub fn spawn(state: AppState, shutdown: CancellationToken) -> Vec<JoinHandle<()>> {
    vec![
        tokio::spawn(deliver_webhooks(state.clone(), shutdown.clone())),
        tokio::spawn(maintain(state.clone(), shutdown.clone())),
        tokio::spawn(watch_database(state, shutdown)),
    ]
}

/// How often the database's health is checked.
const HEALTH_PERIOD: Duration = Duration::from_secs(1);

/// Keeps [`AppState::database_fault`] current, so that writes are refused while the
/// database cannot be trusted with them.
async fn watch_database(state: AppState, shutdown: CancellationToken) {
    loop {
        let fault = state
            .store
            .check_health()
            .await
            .err()
            .map(|e| e.to_string());
        let previous = state.set_database_fault(fault.clone());
        match (&previous, &fault) {
            (None, Some(fault)) => {
                tracing::error!(fault = %fault, "database unhealthy: refusing writes")
            }
            (Some(_), None) => tracing::info!("database healthy again"),
            _ => {}
        }
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = tokio::time::sleep(HEALTH_PERIOD) => {}
        }
    }
}

/// Removes a job's objects, then its rows.
pub async fn purge(state: &AppState, job_id: &str) -> Result<(), ApiError> {
    state
        .artifacts
        .delete_prefix(&autorecon_jobs::layout::job_prefix(job_id))
        .await
        .map_err(|e| ApiError::internal("deleting artifacts", e))?;
    state.store.purge_job(job_id).await?;
    Ok(())
}

async fn deliver_webhooks(state: AppState, shutdown: CancellationToken) {
    let owner = format!("dispatcher-{}", uuid::Uuid::new_v4().simple());
    let policy = match UrlPolicy::new(&state.config.webhook_allow) {
        Ok(policy) => policy,
        Err(err) => {
            tracing::error!(error = %err, "webhook delivery disabled: invalid allow list");
            return;
        }
    };
    let deliverer = Arc::new(Deliverer::new(
        policy,
        state.config.webhook_timeout,
        concat!("autorecon-webhooks/", env!("CARGO_PKG_VERSION")),
    ));
    let permits = Arc::new(Semaphore::new(CONCURRENT_DELIVERIES));
    let lease = state.config.webhook_timeout * 2 + Duration::from_secs(5);
    loop {
        let permit = tokio::select! {
            _ = shutdown.cancelled() => break,
            permit = permits.clone().acquire_owned() => match permit {
                Ok(permit) => permit,
                Err(_) => break,
            },
        };
        let claimed = match state.store.claim_delivery(&owner, lease).await {
            Ok(claimed) => claimed,
            Err(err) => {
                tracing::warn!(error = %err, "cannot read the webhook outbox");
                None
            }
        };
        let Some(delivery) = claimed else {
            drop(permit);
            tokio::select! {
                _ = shutdown.cancelled() => break,
                _ = tokio::time::sleep(state.config.poll_interval) => continue,
            }
        };
        let state = state.clone();
        let deliverer = deliverer.clone();
        let owner = owner.clone();
        tokio::spawn(async move {
            attempt(&state, &deliverer, &owner, delivery).await;
            drop(permit);
        });
    }
    // Let attempts in flight record their outcome.
    let _ = tokio::time::timeout(
        state.config.webhook_timeout + Duration::from_secs(1),
        permits.acquire_many(CONCURRENT_DELIVERIES as u32),
    )
    .await;
}

async fn attempt(state: &AppState, deliverer: &Deliverer, owner: &str, delivery: Delivery) {
    let key = match state.store.get_key(&delivery.key_id).await {
        Ok(key) => key,
        Err(err) => {
            tracing::warn!(error = %err, delivery = %delivery.id, "cannot read the key of a webhook");
            return;
        }
    };
    let at = now_ms();
    let made = delivery.attempts + 1;
    let body = with_fresh_links(state, &delivery.payload);
    let (outcome, result) = match key {
        Some(key) => {
            let secrets = key.signing_secrets(at);
            let outcome = deliverer
                .deliver(DeliveryRequest {
                    url: &delivery.url,
                    msg_id: &delivery.id,
                    secrets: &secrets,
                    body: body.as_bytes(),
                })
                .await;
            let result = if outcome.is_success() {
                DeliveryResult::Delivered
            } else if outcome.is_gone() {
                DeliveryResult::Gone
            } else {
                match state
                    .config
                    .webhook_backoff
                    .next_delay(made, outcome.retry_after)
                {
                    Some(delay) => DeliveryResult::RetryAt(now_ms() + delay.as_millis() as i64),
                    None => DeliveryResult::GiveUp,
                }
            };
            (
                DeliveryAttempt {
                    at,
                    status_code: outcome.status,
                    error: outcome.error.clone(),
                    duration: outcome.duration,
                },
                result,
            )
        }
        None => (
            DeliveryAttempt {
                at,
                status_code: None,
                error: Some("the api key of the job no longer exists".into()),
                duration: Duration::ZERO,
            },
            DeliveryResult::GiveUp,
        ),
    };
    tracing::info!(
        delivery = %delivery.id,
        job_id = %delivery.job_id,
        event = %delivery.event_type,
        attempt = made,
        status = ?outcome.status_code,
        error = ?outcome.error,
        result = ?result,
        "webhook attempt"
    );
    if let Err(err) = state
        .store
        .record_attempt(&delivery.id, owner, &outcome, result)
        .await
    {
        tracing::warn!(error = %err, delivery = %delivery.id, "cannot record a webhook attempt");
    }
}

/// The stored event with its artifacts' links signed now, so that each attempt carries links
/// that work for the whole lifetime from then.
fn with_fresh_links(state: &AppState, payload: &str) -> String {
    let Ok(mut event) = serde_json::from_str::<autorecon_api::WebhookEvent>(payload) else {
        return payload.to_string();
    };
    state.links.sign_job(&mut event.data);
    serde_json::to_string(&event).unwrap_or_else(|_| payload.to_string())
}

async fn maintain(state: AppState, shutdown: CancellationToken) {
    let period = (state.config.poll_interval * 4).max(Duration::from_secs(1));
    loop {
        if let Err(err) = maintain_once(&state).await {
            tracing::warn!(error = %err.message, "maintenance pass failed");
        }
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = tokio::time::sleep(period) => {}
        }
    }
}

async fn maintain_once(state: &AppState) -> Result<(), ApiError> {
    let settled = state.store.sweep_expired().await?;
    if settled > 0 {
        tracing::info!(jobs = settled, "settled jobs whose workers stopped");
    }
    let retention_ms = i64::try_from(state.config.retention.as_millis()).unwrap_or(i64::MAX);
    let cutoff = now_ms().saturating_sub(retention_ms);
    for id in state.store.purgeable_jobs(cutoff, 50).await? {
        purge(state, &id).await?;
        tracing::info!(job_id = %id, "job removed");
    }
    state.store.purge_deliveries(cutoff).await?;
    crate::upload::remove_stale_spool_files(&state.config.spool_dir, state.config.stale_spool_age)
        .await;
    Ok(())
}
