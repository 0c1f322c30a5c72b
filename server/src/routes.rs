//! Job status, listing, cancel, delete, artifact download and health.

use std::any::Any;

use axum::Json;
use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use futures::TryStreamExt;
use serde::Deserialize;

use autorecon_api::{ErrorCode, Health, Job, JobList, JobState};
use autorecon_jobs::CancelOutcome;

use crate::AppState;
use crate::auth::Caller;
use crate::error::ApiError;
use crate::extract::{Path, Query};

const DEFAULT_PAGE: u32 = 20;
const MAX_PAGE: u32 = 100;

fn validate_job_id(id: &str) -> Result<(), ApiError> {
    uuid::Uuid::parse_str(id)
        .map(|_| ())
        .map_err(|_| ApiError::not_found("job"))
}

#[utoipa::path(
    get, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses((status = 200, body = Job), (status = 404, body = autorecon_api::ErrorBody)),
    security(("bearer" = []))
)]
pub async fn get_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    validate_job_id(&id)?;
    let job = state
        .store
        .get_job_for_key(&caller.key.id, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("job"))?;
    let artifacts = state.store.artifacts(&id).await?;
    Ok(Json(state.api_job(&job, &artifacts).await))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListQuery {
    /// Only jobs in this state.
    state: Option<String>,
    /// Page size, 1 to 100 (default 20).
    limit: Option<u32>,
    /// `next_cursor` of the previous page.
    cursor: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/jobs", tag = "jobs",
    params(ListQuery),
    responses((status = 200, body = JobList), (status = 400, body = autorecon_api::ErrorBody)),
    security(("bearer" = []))
)]
pub async fn list_jobs(
    State(state): State<AppState>,
    caller: Caller,
    Query(query): Query<ListQuery>,
) -> Result<Json<JobList>, ApiError> {
    let filter = match query.state.as_deref() {
        None | Some("") => None,
        Some(s) => Some(JobState::parse(s).ok_or_else(|| {
            ApiError::bad_request(format!(
                "unknown state {s:?}: use queued, running, succeeded, failed or canceled"
            ))
        })?),
    };
    let limit = query.limit.unwrap_or(DEFAULT_PAGE);
    if !(1..=MAX_PAGE).contains(&limit) {
        return Err(ApiError::bad_request(format!(
            "limit must be between 1 and {MAX_PAGE}"
        )));
    }
    let before = match query.cursor.as_deref() {
        None | Some("") => None,
        Some(cursor) => Some(decode_cursor(cursor)?),
    };
    let mut jobs = state
        .store
        .list_jobs(&caller.key.id, filter, before.as_deref(), limit + 1)
        .await?;
    let next_cursor = if jobs.len() > limit as usize {
        jobs.truncate(limit as usize);
        jobs.last()
            .map(|job| URL_SAFE_NO_PAD.encode(job.id.as_bytes()))
    } else {
        None
    };
    let ids: Vec<String> = jobs.iter().map(|job| job.id.clone()).collect();
    let artifacts = state.store.artifacts_of_jobs(&ids).await?;
    let mut out = Vec::with_capacity(jobs.len());
    for job in &jobs {
        let listed = artifacts.get(&job.id).map_or(&[][..], Vec::as_slice);
        out.push(state.api_job(job, listed).await);
    }
    Ok(Json(JobList {
        jobs: out,
        next_cursor,
    }))
}

fn decode_cursor(cursor: &str) -> Result<String, ApiError> {
    URL_SAFE_NO_PAD
        .decode(cursor)
        .ok()
        .and_then(|bytes| String::from_utf8(bytes).ok())
        .filter(|id| uuid::Uuid::parse_str(id).is_ok())
        .ok_or_else(|| ApiError::bad_request("invalid cursor: pass next_cursor as it was returned"))
}

#[utoipa::path(
    post, path = "/v1/jobs/{id}/cancel", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses(
        (status = 202, description = "canceled, or the worker was asked to stop", body = Job),
        (status = 404, body = autorecon_api::ErrorBody),
        (status = 409, description = "the job already finished", body = autorecon_api::ErrorBody)
    ),
    security(("bearer" = []))
)]
pub async fn cancel_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    validate_job_id(&id)?;
    let job = match state.store.request_cancel(&caller.key.id, &id).await? {
        CancelOutcome::Canceled(job) | CancelOutcome::Requested(job) => job,
        CancelOutcome::AlreadyFinished(job) => {
            return Err(ApiError::conflict(format!(
                "the job already finished ({}): there is nothing to cancel",
                job.state.as_str()
            )));
        }
        CancelOutcome::NotFound => return Err(ApiError::not_found("job")),
    };
    let artifacts = state.store.artifacts(&id).await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(state.api_job(&job, &artifacts).await),
    )
        .into_response())
}

#[utoipa::path(
    delete, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses((status = 204, description = "deleted with its artifacts"), (status = 404, body = autorecon_api::ErrorBody)),
    security(("bearer" = []))
)]
pub async fn delete_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    validate_job_id(&id)?;
    let job = state
        .store
        .mark_deleted(&caller.key.id, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("job"))?;
    if job.state != JobState::Running {
        crate::background::purge(&state, &id).await?;
    }
    tracing::info!(job_id = %id, "job deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// The query of a signed artifact link.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct LinkQuery {
    /// Unix time the link expires at.
    expires: Option<String>,
    /// HMAC of the job, the artifact and `expires`, as given in the job's artifact `url`.
    signature: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/jobs/{id}/artifacts/{name}", tag = "jobs",
    params(
        ("id" = String, Path, description = "job id"),
        ("name" = String, Path, description = "artifact name, may contain /"),
        LinkQuery,
        ("Range" = Option<String>, Header, description = "bytes=START-END"),
        ("If-None-Match" = Option<String>, Header, description = "the ETag of a copy the caller has")
    ),
    responses(
        (status = 200, description = "the file", content_type = "application/octet-stream"),
        (status = 206, description = "the requested range"),
        (status = 304, description = "the caller's copy is current"),
        (status = 403, description = "a signed link that is tampered with or expired", body = autorecon_api::ErrorBody),
        (status = 404, body = autorecon_api::ErrorBody),
        (status = 416, description = "range outside the file", body = autorecon_api::ErrorBody)
    ),
    security((), ("bearer" = []))
)]
pub async fn download_artifact(
    State(state): State<AppState>,
    caller: Result<Caller, ApiError>,
    Path((id, name)): Path<(String, String)>,
    Query(link): Query<LinkQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    validate_job_id(&id)?;
    let now = crate::links::unix_now();
    let (job, link_expires) = match (&link.expires, &link.signature) {
        (Some(expires), Some(signature)) => {
            let expires = state
                .links
                .verify(&id, &name, expires, signature, now)
                .map_err(link_refused)?;
            let job = state.store.get_job(&id).await?;
            (job, Some(expires))
        }
        (None, None) => (
            state.store.get_job_for_key(&caller?.key.id, &id).await?,
            None,
        ),
        _ => {
            return Err(link_refused(crate::links::LinkError::Invalid));
        }
    };
    let job = job.ok_or_else(|| ApiError::not_found("job"))?;
    let artifact = state
        .store
        .artifact(&id, &name)
        .await?
        .ok_or_else(|| ApiError::not_found("artifact"))?;
    let cache_control = match link_expires {
        // Artifacts do not change once their job has finished.
        Some(expires) if job.state.is_terminal() => format!(
            "private, max-age={}, immutable",
            expires.saturating_sub(now)
        ),
        None if job.state.is_terminal() => "private, max-age=86400, immutable".to_string(),
        _ => "private, no-cache".to_string(),
    };
    let mut caching = HeaderMap::new();
    if let Ok(value) = HeaderValue::from_str(&cache_control) {
        caching.insert(header::CACHE_CONTROL, value);
    }
    if let Some(tags) = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
    {
        let info = state
            .artifacts
            .head(&artifact.object_key)
            .await
            .map_err(|e| ApiError::internal("reading an artifact", e))?
            .ok_or_else(|| ApiError::not_found("artifact"))?;
        let tag = entity_tag(&info);
        if matches_entity_tag(tags, &tag) {
            let mut response = StatusCode::NOT_MODIFIED.into_response();
            response.headers_mut().extend(caching);
            insert_header(response.headers_mut(), header::ETAG, &tag);
            return Ok(response);
        }
    }
    let size = artifact.size;
    let range = match headers.get(header::RANGE).and_then(|v| v.to_str().ok()) {
        Some(spec) => match parse_range(spec, size) {
            Ok(range) => range,
            Err(Unsatisfiable) => return Ok(unsatisfiable_response(spec, size)),
        },
        None => None,
    };
    let (info, stream) = state
        .artifacts
        .get_stream(&artifact.object_key, range.clone())
        .await
        .map_err(|e| ApiError::internal("reading an artifact", e))?;
    let body = Body::from_stream(stream.map_err(std::io::Error::other));
    let mut response = Response::new(body);
    let h = response.headers_mut();
    h.extend(caching);
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_str(&artifact.content_type)
            .unwrap_or(HeaderValue::from_static("application/octet-stream")),
    );
    h.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    insert_header(h, header::ETAG, &entity_tag(&info));
    insert_header(
        h,
        header::CONTENT_DISPOSITION,
        &content_disposition(&artifact.name, &artifact.content_type),
    );
    match range {
        Some(r) => {
            *response.status_mut() = StatusCode::PARTIAL_CONTENT;
            let h = response.headers_mut();
            h.insert(header::CONTENT_LENGTH, HeaderValue::from(r.end - r.start));
            insert_header(
                h,
                header::CONTENT_RANGE,
                &format!("bytes {}-{}/{size}", r.start, r.end - 1),
            );
        }
        None => {
            response
                .headers_mut()
                .insert(header::CONTENT_LENGTH, HeaderValue::from(size));
        }
    }
    Ok(response)
}

fn insert_header(headers: &mut HeaderMap, name: header::HeaderName, value: &str) {
    if let Ok(value) = HeaderValue::from_str(value) {
        headers.insert(name, value);
    }
}

fn link_refused(err: crate::links::LinkError) -> ApiError {
    let code = match err {
        crate::links::LinkError::Invalid => ErrorCode::LinkInvalid,
        crate::links::LinkError::Expired => ErrorCode::LinkExpired,
    };
    ApiError::new(StatusCode::FORBIDDEN, code, err.to_string())
}

/// A strong entity tag of a stored object: its key, size and time of writing.
fn entity_tag(info: &autorecon_artifacts::ObjectInfo) -> String {
    use sha2::{Digest, Sha256};
    let digest = Sha256::digest(format!(
        "{}\n{}\n{}",
        info.key, info.size, info.last_modified
    ));
    format!("\"{}\"", hex::encode(&digest[..16]))
}

/// Whether an `If-None-Match` list names `tag` (weak comparison, RFC 9110 §13.1.2).
fn matches_entity_tag(list: &str, tag: &str) -> bool {
    list.split(',')
        .map(str::trim)
        .any(|candidate| candidate == "*" || candidate.trim_start_matches("W/") == tag)
}

/// Images open in the browser; models and data download under their own file name.
pub(crate) fn content_disposition(name: &str, content_type: &str) -> String {
    let file: String = name
        .rsplit('/')
        .next()
        .unwrap_or(name)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_') {
                c
            } else {
                '_'
            }
        })
        .collect();
    let kind = if content_type.starts_with("image/") {
        "inline"
    } else {
        "attachment"
    };
    format!("{kind}; filename=\"{file}\"")
}

/// One `bytes=` range as a half-open interval; None means the whole file.
fn parse_range(spec: &str, size: u64) -> Result<Option<std::ops::Range<u64>>, Unsatisfiable> {
    // A header that does not parse is ignored (RFC 9110 §14.2): the whole file is sent.
    let Some(ranges) = spec.trim().strip_prefix("bytes=") else {
        return Ok(None);
    };
    if ranges.contains(',') {
        // Several ranges would need multipart/byteranges; the whole file is a valid answer.
        return Ok(None);
    }
    let Some((start, end)) = ranges.split_once('-') else {
        return Ok(None);
    };
    let (start, end) = (start.trim(), end.trim());
    let number = |text: &str| text.parse::<u64>().ok();
    let range = if start.is_empty() {
        let Some(suffix) = number(end) else {
            return Ok(None);
        };
        if suffix == 0 {
            return Err(Unsatisfiable);
        }
        size.saturating_sub(suffix)..size
    } else {
        let Some(start) = number(start) else {
            return Ok(None);
        };
        let end = if end.is_empty() {
            size.saturating_sub(1)
        } else {
            let Some(end) = number(end) else {
                return Ok(None);
            };
            if end < start {
                return Ok(None);
            }
            end.min(size.saturating_sub(1))
        };
        if start >= size {
            return Err(Unsatisfiable);
        }
        start..end + 1
    };
    Ok(Some(range))
}

/// A valid range that the file cannot satisfy.
#[derive(Debug, PartialEq, Eq)]
struct Unsatisfiable;

/// 416 with the file's size in `Content-Range`, as RFC 9110 §15.5.17 asks.
fn unsatisfiable_response(spec: &str, size: u64) -> Response {
    let mut err = ApiError::new(
        StatusCode::RANGE_NOT_SATISFIABLE,
        ErrorCode::InvalidInput,
        format!("the range {spec:?} is outside the file of {size} bytes"),
    );
    err.retry_after = None;
    let mut response = err.into_response();
    if let Ok(value) = HeaderValue::from_str(&format!("bytes */{size}")) {
        response.headers_mut().insert(header::CONTENT_RANGE, value);
    }
    response
}

#[utoipa::path(get, path = "/healthz", tag = "service", responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

#[utoipa::path(
    get, path = "/readyz", tag = "service",
    responses((status = 200, body = Health), (status = 503, body = autorecon_api::ErrorBody))
)]
pub async fn readyz(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    let health = state.store.check_health().await;
    state.set_database_fault(health.as_ref().err().map(ToString::to_string));
    health.map_err(|err| ApiError::unavailable(err.to_string()))?;
    state
        .artifacts
        .head(READINESS_PROBE_KEY)
        .await
        .map_err(|err| {
            ApiError::unavailable(format!("the artifact store does not answer: {err}"))
        })?;
    Ok(Json(Health {
        status: "ready".into(),
    }))
}

/// A key no artifact has: asking for it shows that the store answers.
const READINESS_PROBE_KEY: &str = "readiness-probe";

/// Answers 503 to requests that would write while the database cannot be trusted with
/// writes: its file is not the one opened (checked on each write) or the watch found it
/// unreadable. Reads go on.
pub async fn refuse_writes_when_unhealthy(
    State(state): State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let reads = matches!(
        *request.method(),
        axum::http::Method::GET | axum::http::Method::HEAD | axum::http::Method::OPTIONS
    );
    if !reads {
        let fault = state
            .store
            .check_file()
            .err()
            .map(|err| err.to_string())
            .or_else(|| state.database_fault());
        if let Some(fault) = fault {
            return ApiError::unavailable(format!("writes are refused: {fault}")).into_response();
        }
    }
    next.run(request).await
}

pub async fn not_found() -> ApiError {
    ApiError::not_found("route")
}

pub async fn method_not_allowed(method: axum::http::Method) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        ErrorCode::InvalidInput,
        format!("method {method} is not allowed on this route"),
    )
}

pub fn panic_response(_err: Box<dyn Any + Send + 'static>) -> Response {
    tracing::error!("a request handler panicked");
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        ErrorCode::Internal,
        "internal error: try again later",
    )
    .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges() {
        assert_eq!(parse_range("bytes=0-9", 100).unwrap(), Some(0..10));
        assert_eq!(parse_range("bytes=90-", 100).unwrap(), Some(90..100));
        assert_eq!(parse_range("bytes=-5", 100).unwrap(), Some(95..100));
        assert_eq!(parse_range("bytes=10-1000", 100).unwrap(), Some(10..100));
        assert_eq!(parse_range("bytes=100-", 100), Err(Unsatisfiable));
        assert_eq!(parse_range("bytes=-0", 100), Err(Unsatisfiable));
        assert_eq!(parse_range("bytes=0-1,5-6", 100).unwrap(), None);
        assert_eq!(parse_range("items=0-1", 100).unwrap(), None);
        // Syntax that does not parse is ignored, not refused.
        for spec in ["bytes=abc", "bytes=5-2", "bytes=1-x", "bytes=-y", "bytes=7"] {
            assert_eq!(parse_range(spec, 100).unwrap(), None, "{spec}");
        }
        let response = unsatisfiable_response("bytes=200-", 100);
        assert_eq!(response.status(), StatusCode::RANGE_NOT_SATISFIABLE);
        assert_eq!(response.headers()[header::CONTENT_RANGE], "bytes */100");
    }

    #[test]
    fn entity_tags_match_as_if_none_match_lists_them() {
        let info = autorecon_artifacts::ObjectInfo {
            key: "jobs/a/mesh.glb".into(),
            size: 10,
            last_modified: 1,
        };
        let tag = entity_tag(&info);
        assert!(
            tag.starts_with('"') && tag.ends_with('"') && tag.len() == 34,
            "{tag}"
        );
        assert_ne!(
            tag,
            entity_tag(&autorecon_artifacts::ObjectInfo {
                size: 11,
                ..info.clone()
            })
        );
        assert!(matches_entity_tag(&tag, &tag));
        assert!(matches_entity_tag(&format!("\"x\", W/{tag}"), &tag));
        assert!(matches_entity_tag("*", &tag));
        assert!(!matches_entity_tag("\"other\"", &tag));
    }

    #[test]
    fn images_open_inline_and_the_rest_downloads_under_a_safe_name() {
        assert_eq!(
            content_disposition("masks/007.png", "image/png"),
            "inline; filename=\"007.png\""
        );
        assert_eq!(
            content_disposition("mesh.glb", "model/gltf-binary"),
            "attachment; filename=\"mesh.glb\""
        );
        assert_eq!(
            content_disposition("we\"ird name.json", "application/json"),
            "attachment; filename=\"we_ird_name.json\""
        );
    }
}
