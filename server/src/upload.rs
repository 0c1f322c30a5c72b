//! `POST /v1/jobs`: stream the multipart body to a spool file, check it, store it, queue
//! the job. Nothing is kept when any step fails.

use std::path::Path;

use axum::Json;
use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use utoipa::ToSchema;

use autorecon_api::{ErrorCode, InputKind, Job, JobOptions};
use autorecon_geometry::CamerasFile;
use autorecon_jobs::{NewJob, layout};
use autorecon_media as media;

use crate::AppState;
use crate::auth::Caller;
use crate::error::ApiError;

const MAX_OPTIONS_BYTES: usize = 64 * 1024;
const MAX_CAMERAS_BYTES: usize = 16 * 1024 * 1024;
const MAX_IDEMPOTENCY_KEY: usize = 255;

/// Body of `POST /v1/jobs`: one file part and optional options.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct UploadForm {
    /// A video in a container ffmpeg reads (mp4, mov, mkv, webm, avi).
    #[schema(value_type = Option<String>, format = Binary)]
    video: Option<Vec<u8>>,
    /// A zip of JPEG or PNG frames, instead of a video.
    #[schema(value_type = Option<String>, format = Binary)]
    images: Option<Vec<u8>>,
    /// JSON of `JobOptions`.
    options: Option<autorecon_api::JobOptions>,
    /// Optional `cameras.json` with known intrinsics and poses of the video's frames: points
    /// are then triangulated with them instead of estimating poses.
    #[schema(value_type = Option<String>, format = Binary)]
    cameras: Option<Vec<u8>>,
}

/// The file part of an upload, spooled to local disk; the file is removed on drop.
struct Spooled {
    kind: InputKind,
    path: tempfile::TempPath,
    size: u64,
    /// SHA-256 of the file, when the request needs its fingerprint.
    digest: Option<[u8; 32]>,
}

#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    request_body(content = UploadForm, content_type = "multipart/form-data"),
    params(("Idempotency-Key" = Option<String>, Header, description = "a retried upload with the same key returns the first job")),
    responses(
        (status = 201, description = "job queued", body = Job),
        (status = 400, description = "malformed request", body = autorecon_api::ErrorBody),
        (status = 401, description = "missing or wrong api key", body = autorecon_api::ErrorBody),
        (status = 413, description = "upload over the size limit", body = autorecon_api::ErrorBody),
        (status = 415, description = "not multipart/form-data", body = autorecon_api::ErrorBody),
        (status = 422, description = "the upload or options cannot be used", body = autorecon_api::ErrorBody),
        (status = 429, description = "rate or concurrent-job limit", body = autorecon_api::ErrorBody),
    ),
    security(("bearer" = []))
)]
pub async fn create_job(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    request: Request,
) -> Result<Response, ApiError> {
    let idempotency_key = idempotency_key(&headers)?;
    let earlier = match &idempotency_key {
        Some(idem) => state.store.idempotency_record(&caller.key.id, idem).await?,
        None => None,
    };
    let earlier = earlier
        .map(autorecon_jobs::IdempotencyRecord::into_created)
        .transpose()?;
    let limit = state.config.max_upload_bytes;
    if let Some(length) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
        && length > limit + 1024 * 1024
    {
        return Err(ApiError::too_large(limit));
    }
    if earlier.is_none() {
        check_active_jobs(&state, &caller).await?;
    }

    let mut multipart = Multipart::from_request(request, &state)
        .await
        .map_err(multipart_rejection)?;
    let digest = idempotency_key.is_some();
    let (options, cameras, spooled) = match read_parts(&state, &mut multipart, limit, digest).await
    {
        Ok(parts) => parts,
        Err(err) => {
            drain(&mut multipart).await;
            return Err(err);
        }
    };
    let spooled = spooled.ok_or_else(|| {
        ApiError::bad_request(
            "missing file part: send the clip as a part named video, or a zip of frames as images",
        )
    })?;
    if spooled.size == 0 {
        return Err(ApiError::bad_request("the uploaded file is empty"));
    }
    let options = options.unwrap_or_default();
    let fingerprint = spooled
        .digest
        .map(|file| fingerprint(spooled.kind, &file, &options, cameras.as_deref()));
    if let Some(earlier) = earlier {
        return replay(&state, earlier, fingerprint.as_deref()).await;
    }
    options.validate().map_err(ApiError::unprocessable)?;
    if let Some(url) = &options.webhook_url {
        let parsed = state
            .policy
            .check_syntax(url)
            .map_err(|e| ApiError::unprocessable(format!("webhook_url: {e}")))?;
        state
            .policy
            .resolve(&parsed)
            .await
            .map_err(|e| ApiError::unprocessable(format!("webhook_url: {e}")))?;
    }
    let extension = check_media(&state, &spooled).await?;

    let job_id = uuid::Uuid::now_v7().to_string();
    let input_key = layout::input_key(&job_id, &extension);
    let size = spooled.size;
    let kind = spooled.kind;
    let path = spooled
        .path
        .keep()
        .map_err(|e| ApiError::storage("keeping the spooled upload", e))?;
    if let Err(err) = state.artifacts.adopt_file(&input_key, &path).await {
        let _ = tokio::fs::remove_file(&path).await;
        return Err(ApiError::storage("storing the upload", err));
    }
    let cameras_key = layout::known_cameras_key(&job_id);
    if let Some(bytes) = cameras
        && let Err(err) = state.artifacts.put_bytes(&cameras_key, bytes.into()).await
    {
        let _ = state.artifacts.delete(&input_key).await;
        return Err(ApiError::storage("storing the cameras", err));
    }
    let created_job = state
        .store
        .create_job(NewJob {
            id: job_id.clone(),
            key_id: caller.key.id.clone(),
            input_kind: kind,
            input_key: input_key.clone(),
            options,
            max_attempts: state.config.max_attempts,
            idempotency_key,
            fingerprint: fingerprint.clone(),
        })
        .await;
    let created_job = match created_job {
        Ok(created) => created,
        Err(err) => {
            let _ = state.artifacts.delete(&input_key).await;
            let _ = state.artifacts.delete(&cameras_key).await;
            return Err(err.into());
        }
    };
    if created_job.existing {
        // A concurrent request with the same idempotency key won: drop this copy.
        let _ = state.artifacts.delete(&input_key).await;
        let _ = state.artifacts.delete(&cameras_key).await;
        return replay(&state, created_job, fingerprint.as_deref()).await;
    }
    state.metrics.record_upload(size);
    tracing::info!(job_id = %job_id, key = %caller.key.name, bytes = size, input = kind.as_str(), "job created");
    created(&state, created_job.job, false).await
}

/// The answer to a retry: the first job, unless the key came with a different request.
async fn replay(
    state: &AppState,
    earlier: autorecon_jobs::Created,
    fingerprint: Option<&str>,
) -> Result<Response, ApiError> {
    if let (Some(first), Some(now)) = (earlier.earlier_fingerprint.as_deref(), fingerprint)
        && first != now
    {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            ErrorCode::IdempotencyKeyReused,
            "this Idempotency-Key was used for a different request (another file, options or cameras): send a new key for a new job",
        ));
    }
    created(state, earlier.job, true).await
}

/// A digest of what a request asks for: its file, its options as understood and its cameras.
fn fingerprint(
    kind: InputKind,
    file: &[u8; 32],
    options: &JobOptions,
    cameras: Option<&[u8]>,
) -> String {
    let mut hasher = Sha256::new();
    hasher.update(b"autorecon upload v1\n");
    hasher.update(kind.as_str().as_bytes());
    hasher.update(b"\n");
    hasher.update(file);
    hasher.update(serde_json::to_vec(options).unwrap_or_default());
    hasher.update(b"\ncameras\n");
    match cameras {
        Some(bytes) => hasher.update(Sha256::digest(bytes)),
        None => hasher.update(b"none"),
    }
    hex::encode(hasher.finalize())
}

async fn created(
    state: &AppState,
    job: autorecon_jobs::JobRecord,
    replayed: bool,
) -> Result<Response, ApiError> {
    let artifacts = state.store.artifacts(&job.id).await?;
    let location = format!("/v1/jobs/{}", job.id);
    let mut response = (
        StatusCode::CREATED,
        Json(state.api_job(&job, &artifacts).await),
    )
        .into_response();
    if let Ok(value) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, value);
    }
    if replayed {
        response
            .headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(response)
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let value = value
        .to_str()
        .map_err(|_| ApiError::bad_request("the Idempotency-Key header must be printable text"))?
        .trim();
    if value.is_empty() || value.len() > MAX_IDEMPOTENCY_KEY {
        return Err(ApiError::bad_request(format!(
            "the Idempotency-Key header must have 1 to {MAX_IDEMPOTENCY_KEY} characters"
        )));
    }
    Ok(Some(value.to_string()))
}

async fn check_active_jobs(state: &AppState, caller: &Caller) -> Result<(), ApiError> {
    let limit = caller.key.limits.max_active_jobs;
    if limit == 0 {
        return Ok(());
    }
    let active = state.store.count_active_jobs(&caller.key.id).await?;
    if active >= u64::from(limit) {
        return Err(ApiError::rate_limited(
            format!(
                "this key already has {active} jobs queued or running, its limit is {limit}: wait for one to finish"
            ),
            30,
        ));
    }
    Ok(())
}

fn multipart_rejection(rejection: MultipartRejection) -> ApiError {
    ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        autorecon_api::ErrorCode::UnsupportedMediaType,
        format!(
            "the body must be multipart/form-data with a video or images part: {}",
            rejection.body_text().to_lowercase()
        ),
    )
}

fn multipart_error(err: MultipartError, limit: u64) -> ApiError {
    if err.status() == StatusCode::PAYLOAD_TOO_LARGE {
        return ApiError::too_large(limit);
    }
    if let Some(slow) = crate::body_rate::too_slow(&err) {
        return ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            ErrorCode::InvalidInput,
            format!("{slow}: upload over a faster connection"),
        );
    }
    ApiError::bad_request(format!(
        "the multipart body could not be read: {}",
        err.body_text().to_lowercase()
    ))
}

/// The parts of an upload: options, cameras, the spooled file.
type Parts = (Option<JobOptions>, Option<Vec<u8>>, Option<Spooled>);

async fn read_parts(
    state: &AppState,
    multipart: &mut Multipart,
    limit: u64,
    digest: bool,
) -> Result<Parts, ApiError> {
    let mut options: Option<JobOptions> = None;
    let mut cameras: Option<Vec<u8>> = None;
    let mut spooled: Option<Spooled> = None;
    while let Some(field) = multipart
        .next_field()
        .await
        .map_err(|e| multipart_error(e, limit))?
    {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "options" => {
                if options.is_some() {
                    return Err(ApiError::bad_request("the options part appears twice"));
                }
                options = Some(parse_options(field, limit).await?);
            }
            "cameras" => {
                if cameras.is_some() {
                    return Err(ApiError::bad_request("the cameras part appears twice"));
                }
                cameras = Some(parse_cameras(field, limit).await?);
            }
            "video" | "images" => {
                if spooled.is_some() {
                    return Err(ApiError::bad_request(
                        "send exactly one file part, video or images",
                    ));
                }
                let kind = if name == "video" {
                    InputKind::Video
                } else {
                    InputKind::Images
                };
                spooled = Some(spool(state, field, kind, digest).await?);
            }
            other => {
                return Err(ApiError::bad_request(format!(
                    "unknown part {other:?}: expected video, images, options or cameras"
                )));
            }
        }
    }
    Ok((options, cameras, spooled))
}

/// Reads what is left of a refused upload's body, so that the client, still sending, gets the
/// error response instead of a reset connection. Stops at the first error (the body limit
/// included), so it never reads more than an accepted upload could be.
async fn drain(multipart: &mut Multipart) {
    while let Ok(Some(mut field)) = multipart.next_field().await {
        while let Ok(Some(_)) = field.chunk().await {}
    }
}

async fn parse_options(mut field: Field<'_>, limit: u64) -> Result<JobOptions, ApiError> {
    let mut bytes = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, limit))? {
        bytes.extend_from_slice(&chunk);
        if bytes.len() > MAX_OPTIONS_BYTES {
            return Err(ApiError::bad_request(format!(
                "the options part is larger than {MAX_OPTIONS_BYTES} bytes"
            )));
        }
    }
    let mut deserializer = serde_json::Deserializer::from_slice(&bytes);
    let options: JobOptions =
        serde_path_to_error::deserialize(&mut deserializer).map_err(|err| {
            let path = err.path().to_string();
            let inner = err.into_inner();
            if inner.is_data() {
                let field = if path == "." {
                    String::new()
                } else {
                    format!(".{path}")
                };
                ApiError::unprocessable(format!("options{field}: {inner}"))
            } else {
                ApiError::bad_request(format!(
                    "options: {inner}: the options part must be a JSON object"
                ))
            }
        })?;
    deserializer.end().map_err(|err| {
        ApiError::bad_request(format!(
            "options: {err}: the options part must be one JSON object"
        ))
    })?;
    Ok(options)
}

/// The optional `cameras` part: a `cameras.json` with known intrinsics and poses of the
/// source video's frames.
async fn parse_cameras(mut field: Field<'_>, limit: u64) -> Result<Vec<u8>, ApiError> {
    let mut bytes = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, limit))? {
        bytes.extend_from_slice(&chunk);
        if bytes.len() > MAX_CAMERAS_BYTES {
            return Err(ApiError::bad_request(format!(
                "the cameras part is larger than {MAX_CAMERAS_BYTES} bytes"
            )));
        }
    }
    let cameras: CamerasFile = serde_json::from_slice(&bytes).map_err(|e| {
        ApiError::unprocessable(format!("cameras: {e}: send a cameras.json as in FORMAT.md"))
    })?;
    if cameras.frames.len() < 3 {
        return Err(ApiError::unprocessable(
            "cameras: at least 3 frames with poses are needed",
        ));
    }
    cameras
        .validate()
        .map_err(|why| ApiError::unprocessable(format!("cameras: {why}")))?;
    Ok(bytes)
}

/// A spool file untouched for this long belongs to no upload still running (an upload
/// writes its file at least every buffer's worth of bytes, 1 MiB).
pub(crate) const STALE_SPOOL_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Removes the spool files that uploads cut short by a stopped server left behind: those not
/// modified for `older_than` (at start-up and by the maintenance pass).
pub(crate) async fn remove_stale_spool_files(
    dir: &std::path::Path,
    older_than: std::time::Duration,
) {
    let Ok(mut entries) = tokio::fs::read_dir(dir).await else {
        return;
    };
    let mut removed = 0usize;
    while let Ok(Some(entry)) = entries.next_entry().await {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if !(name.starts_with("upload-") && name.ends_with(".part")) {
            continue;
        }
        let age = entry
            .metadata()
            .await
            .ok()
            .and_then(|m| m.modified().ok())
            .and_then(|t| t.elapsed().ok());
        if age.is_none_or(|age| age < older_than) {
            continue;
        }
        match tokio::fs::remove_file(entry.path()).await {
            Ok(()) => removed += 1,
            Err(err) => tracing::warn!(
                file = %entry.path().display(),
                error = %err,
                "cannot remove a stale spool file"
            ),
        }
    }
    if removed > 0 {
        tracing::info!(removed, dir = %dir.display(), "removed stale spool files");
    }
}

async fn spool(
    state: &AppState,
    mut field: Field<'_>,
    kind: InputKind,
    digest: bool,
) -> Result<Spooled, ApiError> {
    let limit = state.config.max_upload_bytes;
    let temp = tempfile::Builder::new()
        .prefix("upload-")
        .suffix(".part")
        .tempfile_in(&state.config.spool_dir)
        .map_err(|e| ApiError::storage("creating the spool file", e))?;
    let (file, path) = temp.into_parts();
    let mut file = tokio::io::BufWriter::with_capacity(1 << 20, tokio::fs::File::from_std(file));
    let mut size: u64 = 0;
    let mut hasher = digest.then(Sha256::new);
    while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, limit))? {
        size += chunk.len() as u64;
        if size > limit {
            return Err(ApiError::too_large(limit));
        }
        if let Some(hasher) = &mut hasher {
            hasher.update(&chunk);
        }
        file.write_all(&chunk)
            .await
            .map_err(|e| ApiError::storage("writing the spool file", e))?;
    }
    file.flush()
        .await
        .map_err(|e| ApiError::storage("writing the spool file", e))?;
    Ok(Spooled {
        kind,
        path,
        size,
        digest: hasher.map(|hasher| hasher.finalize().into()),
    })
}

/// Probes the spooled file; returns the file name it is stored under.
async fn check_media(state: &AppState, spooled: &Spooled) -> Result<String, ApiError> {
    let path: &Path = &spooled.path;
    let path = path.to_path_buf();
    let config = state.config.clone();
    let kind = spooled.kind;
    let checked = tokio::task::spawn_blocking(move || match kind {
        InputKind::Video => {
            let limits = media::ProbeLimits {
                max_duration_s: config.max_video_seconds,
                max_width: config.max_video_side,
                max_height: config.max_video_side,
                timeout: config.probe_timeout,
                ..Default::default()
            };
            media::probe_video(&path, &limits).map(|info| video_file_name(&info.container))
        }
        InputKind::Images => media::inspect_zip(&path, &media::ZipLimits::default())
            .map(|_| "images.zip".to_string()),
    })
    .await
    .map_err(|e| ApiError::internal("checking the upload", e))?;
    checked.map_err(|err| {
        if err.is_user_error() {
            ApiError::unprocessable(err.to_string())
        } else {
            ApiError::internal("checking the upload", err)
        }
    })
}

fn video_file_name(container: &str) -> String {
    let ext = if container.contains("mp4") || container.contains("mov") {
        "mp4"
    } else if container.contains("matroska") || container.contains("webm") {
        "mkv"
    } else if container.contains("avi") {
        "avi"
    } else {
        "bin"
    };
    format!("video.{ext}")
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, SystemTime};

    use super::*;

    #[tokio::test]
    async fn only_spool_files_left_untouched_past_the_age_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, age: Duration| {
            let path = dir.path().join(name);
            let file = std::fs::File::create(&path).unwrap();
            file.set_modified(SystemTime::now() - age).unwrap();
            path
        };
        let stale = write("upload-abc.part", Duration::from_secs(7200));
        let running = write("upload-def.part", Duration::from_secs(5));
        let other = write("notes.txt", Duration::from_secs(7200));
        remove_stale_spool_files(dir.path(), STALE_SPOOL_AGE).await;
        assert!(!stale.exists());
        assert!(running.exists() && other.exists());
        remove_stale_spool_files(dir.path(), Duration::ZERO).await;
        assert!(!running.exists() && other.exists());
    }
}
