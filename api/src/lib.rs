//! Wire contract of the AutoRecon HTTP API v1: the request and response bodies, job states
//! and stages, the stable error codes, and the webhook event body.
//!
//! Everything here is plain data with serde and OpenAPI schemas; no I/O.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Lifecycle of a job: `queued` → `running` → `succeeded` | `failed` | `canceled`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl JobState {
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Canceled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Canceled => "canceled",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|state| state.as_str() == s)
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Canceled
        )
    }
}

/// Pipeline stages in execution order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Ingest,
    Sfm,
    Features,
    Decompose,
    Reconstruct,
    Extract,
    Package,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::Ingest,
        Stage::Sfm,
        Stage::Features,
        Stage::Decompose,
        Stage::Reconstruct,
        Stage::Extract,
        Stage::Package,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Ingest => "ingest",
            Stage::Sfm => "sfm",
            Stage::Features => "features",
            Stage::Decompose => "decompose",
            Stage::Reconstruct => "reconstruct",
            Stage::Extract => "extract",
            Stage::Package => "package",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|stage| stage.as_str() == s)
    }
}

/// Stable, machine-readable error codes. Job failures use the first group; HTTP errors
/// may use any.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    InvalidInput,
    TooFewFrames,
    SfmFailed,
    NoObjectFound,
    ReconstructionDiverged,
    /// A stage ran past the worker's time limit for one stage.
    TimedOut,
    Internal,
    /// The service's disk is full; nothing was stored.
    InsufficientStorage,
    Unauthorized,
    NotFound,
    Conflict,
    PayloadTooLarge,
    UnsupportedMediaType,
    RateLimited,
    Unavailable,
    /// An artifact link whose signature does not match its path and expiry.
    LinkInvalid,
    /// An artifact link past its expiry: fetch the job again for a fresh one.
    LinkExpired,
    /// An `Idempotency-Key` sent again with a different request.
    IdempotencyKeyReused,
}

impl ErrorCode {
    pub const ALL: [ErrorCode; 18] = [
        ErrorCode::InvalidInput,
        ErrorCode::TooFewFrames,
        ErrorCode::SfmFailed,
        ErrorCode::NoObjectFound,
        ErrorCode::ReconstructionDiverged,
        ErrorCode::TimedOut,
        ErrorCode::Internal,
        ErrorCode::InsufficientStorage,
        ErrorCode::Unauthorized,
        ErrorCode::NotFound,
        ErrorCode::Conflict,
        ErrorCode::PayloadTooLarge,
        ErrorCode::UnsupportedMediaType,
        ErrorCode::RateLimited,
        ErrorCode::Unavailable,
        ErrorCode::LinkInvalid,
        ErrorCode::LinkExpired,
        ErrorCode::IdempotencyKeyReused,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::InvalidInput => "invalid_input",
            ErrorCode::TooFewFrames => "too_few_frames",
            ErrorCode::SfmFailed => "sfm_failed",
            ErrorCode::NoObjectFound => "no_object_found",
            ErrorCode::ReconstructionDiverged => "reconstruction_diverged",
            ErrorCode::TimedOut => "timed_out",
            ErrorCode::Internal => "internal",
            ErrorCode::InsufficientStorage => "insufficient_storage",
            ErrorCode::Unauthorized => "unauthorized",
            ErrorCode::NotFound => "not_found",
            ErrorCode::Conflict => "conflict",
            ErrorCode::PayloadTooLarge => "payload_too_large",
            ErrorCode::UnsupportedMediaType => "unsupported_media_type",
            ErrorCode::RateLimited => "rate_limited",
            ErrorCode::Unavailable => "unavailable",
            ErrorCode::LinkInvalid => "link_invalid",
            ErrorCode::LinkExpired => "link_expired",
            ErrorCode::IdempotencyKeyReused => "idempotency_key_reused",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|code| code.as_str() == s)
    }
}

/// `{code, message}` of a failed job or a refused request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ErrorInfo {
    pub code: ErrorCode,
    pub message: String,
    /// The `X-Request-Id` of the refused request, to quote when asking about it; absent
    /// from a job's error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
}

/// Body of every error response: `{"error": {"code": ..., "message": ..., "request_id": ...}}`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorInfo,
}

/// Quality/speed trade-off of the reconstruction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    Preview,
    #[default]
    Standard,
    High,
}

impl Preset {
    pub fn as_str(self) -> &'static str {
        match self {
            Preset::Preview => "preview",
            Preset::Standard => "standard",
            Preset::High => "high",
        }
    }
}

/// Which 2D feature backend the decomposition uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum FeatureBackend {
    /// `dinov2` when its weights are in the models folder, else `color`.
    #[default]
    Auto,
    Dinov2,
    Color,
}

impl FeatureBackend {
    pub fn as_str(self) -> &'static str {
        match self {
            FeatureBackend::Auto => "auto",
            FeatureBackend::Dinov2 => "dinov2",
            FeatureBackend::Color => "color",
        }
    }
}

impl std::fmt::Display for FeatureBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

pub const DEFAULT_MAX_FRAMES: u32 = 120;
pub const MAX_MAX_FRAMES: u32 = 1000;
pub const MIN_MAX_FRAMES: u32 = 3;

/// The optional `options` part of `POST /v1/jobs`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobOptions {
    /// Where to POST `job.succeeded` / `job.failed` / `job.canceled`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub webhook_url: Option<String>,
    #[serde(default)]
    pub preset: Preset,
    /// Frames kept from the video (default 120, between 3 and 1000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_frames: Option<u32>,
    #[serde(default)]
    pub features: FeatureBackend,
    /// Training steps of the reconstruction instead of the preset's (between 1 and 200000):
    /// fewer for a quick look, more for a hard capture.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterations: Option<u32>,
    /// Most faces of the exported models (`mesh.glb`, `mesh.obj`, `mesh.usdz`; default
    /// 100000, between 1000 and 2000000); `mesh.ply` keeps every face.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_faces: Option<u32>,
    /// The image format of the exported models' texture (`mesh.png` or `mesh.jpg`).
    #[serde(default)]
    pub texture_format: TextureFormat,
    /// One known dimension of the object; every geometric artifact (meshes, box, cameras,
    /// points) then comes out in metres. Without it the units are arbitrary (SfM's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<KnownSize>,
    /// Events sent to `webhook_url` besides the terminal ones, which always are:
    /// `job.stage_completed` after each stage.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub webhook_events: Vec<EventType>,
}

/// The texture's image format.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum TextureFormat {
    /// Lossless.
    #[default]
    Png,
    /// Smaller files, quality 90.
    Jpeg,
}

/// One real dimension of the object in metres; exactly one field is given.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct KnownSize {
    /// Height above the ground plane (the box's vertical side).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height_m: Option<f64>,
    /// The box's longest side.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub longest_side_m: Option<f64>,
}

/// The range a known size in metres may take (a grain of rice to a house).
pub const MIN_KNOWN_SIZE_M: f64 = 0.001;
pub const MAX_KNOWN_SIZE_M: f64 = 1000.0;

/// Which side of the object's box a [`KnownSize`] gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KnownSide {
    Height(f64),
    LongestSide(f64),
}

impl KnownSize {
    /// The side it gives, or what is wrong with it (the field named).
    pub fn side(&self) -> Result<KnownSide, String> {
        let check = |field: &str, v: f64| {
            if v.is_finite() && (MIN_KNOWN_SIZE_M..=MAX_KNOWN_SIZE_M).contains(&v) {
                Ok(v)
            } else {
                Err(format!(
                    "scale.{field} must be between {MIN_KNOWN_SIZE_M} and {MAX_KNOWN_SIZE_M} \
                     metres, got {v}"
                ))
            }
        };
        match (self.height_m, self.longest_side_m) {
            (Some(h), None) => check("height_m", h).map(KnownSide::Height),
            (None, Some(l)) => check("longest_side_m", l).map(KnownSide::LongestSide),
            _ => Err("scale must give exactly one of height_m and longest_side_m".into()),
        }
    }
}

impl JobOptions {
    pub fn max_frames(&self) -> u32 {
        self.max_frames.unwrap_or(DEFAULT_MAX_FRAMES)
    }

    /// Checks the values serde cannot; the message is meant for the person who sent them.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(n) = self.max_frames
            && !(MIN_MAX_FRAMES..=MAX_MAX_FRAMES).contains(&n)
        {
            return Err(format!(
                "max_frames must be between {MIN_MAX_FRAMES} and {MAX_MAX_FRAMES}, got {n}"
            ));
        }
        if let Some(n) = self.iterations
            && !(1..=MAX_ITERATIONS).contains(&n)
        {
            return Err(format!(
                "iterations must be between 1 and {MAX_ITERATIONS}, got {n}"
            ));
        }
        if let Some(n) = self.target_faces
            && !(MIN_TARGET_FACES..=MAX_TARGET_FACES).contains(&n)
        {
            return Err(format!(
                "target_faces must be between {MIN_TARGET_FACES} and {MAX_TARGET_FACES}, got {n}"
            ));
        }
        if let Some(size) = &self.scale {
            size.side()?;
        }
        if !self.webhook_events.is_empty() && self.webhook_url.is_none() {
            return Err("webhook_events needs a webhook_url to send them to".into());
        }
        Ok(())
    }
}

/// Most training steps a job may ask for.
pub const MAX_ITERATIONS: u32 = 200_000;

/// The range of `target_faces`.
pub const MIN_TARGET_FACES: u32 = 1_000;
pub const MAX_TARGET_FACES: u32 = 2_000_000;

/// What kind of upload the job was created from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    Video,
    Images,
}

impl InputKind {
    pub fn as_str(self) -> &'static str {
        match self {
            InputKind::Video => "video",
            InputKind::Images => "images",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "video" => Some(InputKind::Video),
            "images" => Some(InputKind::Images),
            _ => None,
        }
    }
}

/// One downloadable result file of a job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Artifact {
    /// Name inside the job, may contain `/` (`masks/000.png`).
    pub name: String,
    pub size: u64,
    pub content_type: String,
    /// Path of the download route for this artifact.
    pub url: String,
}

/// A job as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Job {
    pub id: String,
    pub state: JobState,
    pub stage: Option<Stage>,
    /// Progress of the whole job in [0, 1].
    pub progress: f64,
    pub message: String,
    pub input: InputKind,
    pub options: JobOptions,
    /// RFC 3339 timestamps.
    pub created_at: String,
    pub updated_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub attempts: u32,
    pub error: Option<ErrorInfo>,
    pub artifacts: Vec<Artifact>,
}

/// One step of a job's history, as the events stream's `transition` events carry it: the job
/// claimed by a worker, a stage started or completed, the job finished.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobTransition {
    /// RFC 3339 time of the step.
    pub at: String,
    /// The job's state after it.
    pub state: JobState,
    pub stage: Option<Stage>,
    pub message: String,
}

/// A page of `GET /v1/jobs`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<Job>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// Where a webhook message stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DeliveryState {
    /// Waiting for its next attempt.
    Pending,
    /// A receiver answered 2xx.
    Delivered,
    /// The receiver answered 410 Gone: no further attempts.
    Gone,
    /// Every attempt of the schedule failed.
    Failed,
}

impl DeliveryState {
    pub const ALL: [DeliveryState; 4] = [
        DeliveryState::Pending,
        DeliveryState::Delivered,
        DeliveryState::Gone,
        DeliveryState::Failed,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            DeliveryState::Pending => "pending",
            DeliveryState::Delivered => "delivered",
            DeliveryState::Gone => "gone",
            DeliveryState::Failed => "failed",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|state| state.as_str() == s)
    }
}

/// One attempt at delivering a webhook message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DeliveryAttempt {
    /// 1 for the first attempt.
    pub attempt: u32,
    /// RFC 3339 time the attempt started.
    pub at: String,
    /// The receiver's HTTP status; absent when there was no answer.
    pub status_code: Option<u16>,
    pub duration_ms: u64,
    /// Why there was no answer, or what was wrong with it.
    pub error: Option<String>,
}

/// One webhook message of a job (its `webhook-id`) with every attempt at it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Delivery {
    pub id: String,
    #[serde(rename = "type")]
    pub event_type: String,
    pub url: String,
    pub state: DeliveryState,
    /// RFC 3339 time of the next attempt, while the message is pending.
    pub next_attempt_at: Option<String>,
    pub created_at: String,
    pub attempts: Vec<DeliveryAttempt>,
}

/// Body of `GET /v1/jobs/{id}/deliveries`, oldest message first.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct DeliveryList {
    pub deliveries: Vec<Delivery>,
}

/// Webhook event types.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub enum EventType {
    #[serde(rename = "job.succeeded")]
    JobSucceeded,
    #[serde(rename = "job.failed")]
    JobFailed,
    #[serde(rename = "job.canceled")]
    JobCanceled,
    /// A stage finished and published its artifacts (sent when `webhook_events` asks).
    #[serde(rename = "job.stage_completed")]
    JobStageCompleted,
}

impl EventType {
    pub fn as_str(self) -> &'static str {
        match self {
            EventType::JobSucceeded => "job.succeeded",
            EventType::JobFailed => "job.failed",
            EventType::JobCanceled => "job.canceled",
            EventType::JobStageCompleted => "job.stage_completed",
        }
    }

    pub fn for_state(state: JobState) -> Option<Self> {
        match state {
            JobState::Succeeded => Some(EventType::JobSucceeded),
            JobState::Failed => Some(EventType::JobFailed),
            JobState::Canceled => Some(EventType::JobCanceled),
            JobState::Queued | JobState::Running => None,
        }
    }
}

/// Body of a webhook delivery (Standard Webhooks payload shape).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct WebhookEvent {
    #[serde(rename = "type")]
    pub event_type: EventType,
    /// RFC 3339 time of the event.
    pub timestamp: String,
    /// The stage a `job.stage_completed` event announces.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<Stage>,
    pub data: Job,
}

/// `GET /readyz` and `GET /healthz` body.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    pub status: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_reject_unknown_fields_and_presets() {
        assert!(serde_json::from_str::<JobOptions>(r#"{"preset":"ultra"}"#).is_err());
        assert!(serde_json::from_str::<JobOptions>(r#"{"colour":"red"}"#).is_err());
        let opts: JobOptions =
            serde_json::from_str(r#"{"preset":"preview","max_frames":48}"#).unwrap();
        assert_eq!(opts.preset, Preset::Preview);
        assert_eq!(opts.max_frames(), 48);
        assert!(opts.validate().is_ok());
        let too_many = JobOptions {
            max_frames: Some(5000),
            ..Default::default()
        };
        assert!(too_many.validate().unwrap_err().contains("max_frames"));
    }

    #[test]
    fn a_known_size_is_one_positive_plausible_length() {
        let parse = |json: &str| serde_json::from_str::<JobOptions>(json).unwrap();
        let options = parse(r#"{"scale":{"height_m":0.31},"texture_format":"jpeg"}"#);
        assert!(options.validate().is_ok());
        assert_eq!(options.texture_format, TextureFormat::Jpeg);
        assert_eq!(options.scale.unwrap().side(), Ok(KnownSide::Height(0.31)));
        for (json, field) in [
            (r#"{"scale":{"height_m":0}}"#, "scale.height_m"),
            (r#"{"scale":{"height_m":-2}}"#, "scale.height_m"),
            (
                r#"{"scale":{"longest_side_m":5000}}"#,
                "scale.longest_side_m",
            ),
            (r#"{"scale":{}}"#, "exactly one"),
            (
                r#"{"scale":{"height_m":1,"longest_side_m":2}}"#,
                "exactly one",
            ),
        ] {
            let message = parse(json).validate().unwrap_err();
            assert!(message.contains(field), "{json}: {message}");
        }
        let nan = KnownSize {
            height_m: Some(f64::NAN),
            longest_side_m: None,
        };
        assert!(nan.side().unwrap_err().contains("scale.height_m"));
        assert!(serde_json::from_str::<JobOptions>(r#"{"scale":{"width_m":1}}"#).is_err());
        assert!(serde_json::from_str::<JobOptions>(r#"{"texture_format":"webp"}"#).is_err());
    }

    #[test]
    fn names_round_trip() {
        for state in JobState::ALL {
            assert_eq!(JobState::parse(state.as_str()), Some(state));
            let json = serde_json::to_string(&state).unwrap();
            assert_eq!(json, format!("\"{}\"", state.as_str()));
        }
        for stage in Stage::ALL {
            assert_eq!(Stage::parse(stage.as_str()), Some(stage));
        }
        let code = ErrorCode::TooFewFrames;
        assert_eq!(ErrorCode::parse(code.as_str()), Some(code));
        assert_eq!(
            serde_json::to_string(&EventType::JobCanceled).unwrap(),
            "\"job.canceled\""
        );
    }
}
