//! A job's webhook delivery log and redelivery.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;

use autorecon_api as api;
use autorecon_jobs::format_time;

use crate::AppState;
use crate::auth::Caller;
use crate::error::ApiError;
use crate::extract::Path;

async fn owned_job(state: &AppState, caller: &Caller, id: &str) -> Result<(), ApiError> {
    uuid::Uuid::parse_str(id).map_err(|_| ApiError::not_found("job"))?;
    state
        .store
        .get_job_for_key(&caller.key.id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("job"))?;
    Ok(())
}

async fn api_delivery(
    state: &AppState,
    delivery: autorecon_jobs::Delivery,
) -> Result<api::Delivery, ApiError> {
    let attempts = state.store.delivery_attempts(&delivery.id).await?;
    Ok(api::Delivery {
        next_attempt_at: (delivery.state == api::DeliveryState::Pending)
            .then(|| format_time(delivery.next_attempt_at)),
        created_at: format_time(delivery.created_at),
        attempts: attempts
            .into_iter()
            .zip(1..)
            .map(|(attempt, number)| api::DeliveryAttempt {
                attempt: number,
                at: format_time(attempt.at),
                status_code: attempt.status_code,
                duration_ms: u64::try_from(attempt.duration.as_millis()).unwrap_or(u64::MAX),
                error: attempt.error,
            })
            .collect(),
        id: delivery.id,
        event_type: delivery.event_type,
        url: delivery.url,
        state: delivery.state,
    })
}

#[utoipa::path(
    get, path = "/v1/jobs/{id}/deliveries", tag = "webhooks",
    params(("id" = String, Path, description = "job id")),
    responses((status = 200, body = api::DeliveryList), (status = 404, body = api::ErrorBody)),
    security(("bearer" = []))
)]
pub async fn list_deliveries(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<api::DeliveryList>, ApiError> {
    owned_job(&state, &caller, &id).await?;
    let mut deliveries = Vec::new();
    for delivery in state.store.deliveries_for_job(&id).await? {
        deliveries.push(api_delivery(&state, delivery).await?);
    }
    Ok(Json(api::DeliveryList { deliveries }))
}

#[utoipa::path(
    post, path = "/v1/jobs/{id}/deliveries/{delivery_id}/redeliver", tag = "webhooks",
    params(
        ("id" = String, Path, description = "job id"),
        ("delivery_id" = String, Path, description = "the delivery's id, its webhook-id")
    ),
    responses(
        (status = 202, description = "one more attempt is queued now", body = api::Delivery),
        (status = 404, body = api::ErrorBody),
        (status = 409, description = "an attempt is in flight", body = api::ErrorBody)
    ),
    security(("bearer" = []))
)]
pub async fn redeliver(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, delivery_id)): Path<(String, String)>,
) -> Result<(StatusCode, Json<api::Delivery>), ApiError> {
    owned_job(&state, &caller, &id).await?;
    let delivery = state
        .store
        .redeliver(&id, &delivery_id)
        .await?
        .ok_or_else(|| ApiError::not_found("delivery"))?;
    tracing::info!(job_id = %id, delivery = %delivery_id, "webhook redelivery queued");
    Ok((
        StatusCode::ACCEPTED,
        Json(api_delivery(&state, delivery).await?),
    ))
}
