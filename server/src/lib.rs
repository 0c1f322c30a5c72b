//! The AutoRecon HTTP API v1 on axum: uploads, job status, listing, cancel, delete,
//! artifact downloads, OpenAPI, health and metrics, plus the server's background duties
//! (webhook delivery, settling abandoned jobs, retention).
//!
//! The server talks to workers only through the job store and the artifact store; it never
//! runs pipeline code.

mod auth;
mod background;
mod body_rate;
mod cors;
mod deliveries;
mod error;
mod events;
mod extract;
mod links;
mod listen;
mod metrics;
mod openapi;
mod request;
mod routes;
mod upload;
mod viewer;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use tokio_util::sync::CancellationToken;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::timeout::RequestBodyTimeoutLayer;

use autorecon_artifacts::ArtifactStore;
use autorecon_jobs::{ApiKey, JobStore};
use autorecon_webhooks::{Backoff, UrlPolicy};

pub use auth::{KeyCache, RateLimiter};
pub use body_rate::MinimumRate;
pub use cors::{CorsOrigins, InvalidOrigin};
pub use error::ApiError;
pub use listen::ConnectionLimits;
pub use openapi::openapi_json;

/// Settings of the API server.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Where uploads are spooled while they are checked.
    pub spool_dir: PathBuf,
    /// Spool files untouched for this long are removed as stale (at start-up and by the
    /// maintenance pass).
    pub stale_spool_age: Duration,
    pub connections: ConnectionLimits,
    /// A request body that sends nothing for this long is cut off.
    pub body_idle_timeout: Duration,
    /// A request body slower than this over a window is cut off with `408`.
    pub min_body_rate: MinimumRate,
    /// When set, `/metrics` answers only requests bearing it.
    pub metrics_token: Option<String>,
    /// Web pages on these origins may call the API.
    pub cors_origins: CorsOrigins,
    /// How long an artifact's signed link stays valid.
    pub link_lifetime: Duration,
    /// With an S3 store: artifact links are S3 presigned URLs, so that downloads go to the
    /// store and not through the server.
    pub presigned_links: bool,
    /// Largest accepted upload body, in bytes.
    pub max_upload_bytes: u64,
    /// When false every request acts as the built-in `anonymous` key.
    pub auth: bool,
    /// Hosts or CIDRs a webhook may target besides public addresses.
    pub webhook_allow: Vec<String>,
    pub webhook_backoff: Backoff,
    pub webhook_timeout: Duration,
    /// How often the background tasks look for work.
    pub poll_interval: Duration,
    /// Runs of a job before it fails for good.
    pub max_attempts: u32,
    /// Finished jobs and their artifacts are removed after this long.
    pub retention: Duration,
    /// How long a looked-up API key is trusted without asking the database again.
    pub key_cache_ttl: Duration,
    /// Time limit of the upload check (ffprobe).
    pub probe_timeout: Duration,
    pub max_video_seconds: f64,
    pub max_video_side: u32,
}

impl ServerConfig {
    pub fn new(spool_dir: PathBuf) -> Self {
        Self {
            spool_dir,
            stale_spool_age: upload::STALE_SPOOL_AGE,
            connections: ConnectionLimits::default(),
            body_idle_timeout: Duration::from_secs(30),
            min_body_rate: MinimumRate {
                bytes_per_second: 1024,
                window: Duration::from_secs(60),
            },
            metrics_token: None,
            cors_origins: CorsOrigins::Off,
            link_lifetime: Duration::from_secs(3600),
            presigned_links: false,
            max_upload_bytes: 2 * 1024 * 1024 * 1024,
            auth: true,
            webhook_allow: Vec::new(),
            webhook_backoff: Backoff::default(),
            webhook_timeout: Duration::from_secs(15),
            poll_interval: Duration::from_millis(500),
            max_attempts: 3,
            retention: Duration::from_secs(30 * 24 * 3600),
            key_cache_ttl: Duration::from_secs(5),
            probe_timeout: Duration::from_secs(30),
            max_video_seconds: 900.0,
            max_video_side: 7680,
        }
    }
}

/// Shared state of the handlers.
#[derive(Clone)]
pub struct AppState {
    pub(crate) store: JobStore,
    pub(crate) artifacts: ArtifactStore,
    pub(crate) config: Arc<ServerConfig>,
    pub(crate) policy: Arc<UrlPolicy>,
    pub(crate) anonymous: Option<Arc<ApiKey>>,
    pub(crate) key_cache: Arc<KeyCache>,
    pub(crate) rate_limiter: Arc<RateLimiter>,
    pub(crate) metrics: Arc<metrics::Counters>,
    pub(crate) links: Arc<links::LinkSigner>,
    pub(crate) watchers: Arc<events::JobWatchers>,
    /// Why the database cannot be trusted with writes now (none: it can).
    database_fault: Arc<std::sync::RwLock<Option<String>>>,
}

impl AppState {
    pub async fn new(
        store: JobStore,
        artifacts: ArtifactStore,
        config: ServerConfig,
    ) -> anyhow::Result<Self> {
        use anyhow::Context;
        let policy = UrlPolicy::new(&config.webhook_allow)
            .context("invalid AUTORECON_WEBHOOK_ALLOW entry")?;
        let anonymous = if config.auth {
            None
        } else {
            Some(Arc::new(store.anonymous_key().await?))
        };
        tokio::fs::create_dir_all(&config.spool_dir)
            .await
            .with_context(|| format!("cannot create {}", config.spool_dir.display()))?;
        upload::remove_stale_spool_files(&config.spool_dir, config.stale_spool_age).await;
        if config.link_lifetime > links::MAX_LINK_LIFETIME || config.link_lifetime.is_zero() {
            anyhow::bail!(
                "the artifact links' lifetime must be between 1 second and {} days",
                links::MAX_LINK_LIFETIME.as_secs() / 86400
            );
        }
        if config.presigned_links && !artifacts.can_presign() {
            anyhow::bail!(
                "presigned links need an S3 artifact store (store_url s3://...), not {}",
                artifacts.describe()
            );
        }
        let link_key = store
            .server_secret(links::LINK_SECRET_NAME)
            .await
            .context("cannot read the artifact links' key")?;
        Ok(Self {
            links: Arc::new(links::LinkSigner::new(link_key, config.link_lifetime)),
            watchers: Arc::default(),
            store,
            artifacts,
            key_cache: Arc::new(KeyCache::new(config.key_cache_ttl)),
            config: Arc::new(config),
            policy: Arc::new(policy),
            anonymous,
            rate_limiter: Arc::new(RateLimiter::default()),
            metrics: Arc::new(metrics::Counters::default()),
            database_fault: Arc::default(),
        })
    }

    /// Records the database's fault (none: healthy) and returns the one before.
    pub(crate) fn set_database_fault(&self, fault: Option<String>) -> Option<String> {
        let mut slot = self
            .database_fault
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        std::mem::replace(&mut *slot, fault)
    }

    /// A job as the API shows it, its artifacts with signed links (S3 presigned URLs when the
    /// server is set to hand those out).
    pub(crate) async fn api_job(
        &self,
        job: &autorecon_jobs::JobRecord,
        artifacts: &[autorecon_jobs::ArtifactRecord],
    ) -> autorecon_api::Job {
        let mut out = job.to_api(artifacts);
        self.links.sign_job(&mut out);
        if self.config.presigned_links {
            for (shown, record) in out.artifacts.iter_mut().zip(artifacts) {
                let disposition = routes::content_disposition(&record.name, &record.content_type);
                match self
                    .artifacts
                    .presigned_get(
                        &record.object_key,
                        self.config.link_lifetime,
                        &record.content_type,
                        &disposition,
                    )
                    .await
                {
                    Ok(Some(url)) => shown.url = url.into(),
                    Ok(None) => {}
                    Err(err) => {
                        tracing::warn!(job_id = %job.id, artifact = %record.name, error = %err, "cannot presign an artifact's link; the server's own link stands");
                    }
                }
            }
        }
        out
    }

    pub(crate) fn database_fault(&self) -> Option<String> {
        self.database_fault
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }
}

/// The API's routes.
pub fn router(state: AppState) -> Router {
    let body_idle = state.config.body_idle_timeout;
    let upload_limit = usize::try_from(state.config.max_upload_bytes)
        .unwrap_or(usize::MAX)
        .saturating_add(1024 * 1024);
    let cors = state.config.cors_origins.layer();
    Router::new()
        .route(
            "/v1/jobs",
            post(upload::create_job)
                .layer(DefaultBodyLimit::max(upload_limit))
                .get(routes::list_jobs),
        )
        .route(
            "/v1/jobs/{id}",
            get(routes::get_job).delete(routes::delete_job),
        )
        .route("/v1/jobs/{id}/cancel", post(routes::cancel_job))
        .route("/v1/jobs/{id}/events", get(events::job_events))
        .route("/v1/jobs/{id}/deliveries", get(deliveries::list_deliveries))
        .route(
            "/v1/jobs/{id}/deliveries/{delivery_id}/redeliver",
            post(deliveries::redeliver),
        )
        .route(
            "/v1/jobs/{id}/artifacts/{*name}",
            get(routes::download_artifact),
        )
        .route("/", get(viewer::index))
        .route("/viewer/{*path}", get(viewer::file))
        .route("/v1/openapi.json", get(openapi::serve))
        .route("/healthz", get(routes::healthz))
        .route("/readyz", get(routes::readyz))
        .route("/metrics", get(metrics::serve))
        .fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            routes::refuse_writes_when_unhealthy,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            body_rate::enforce_minimum_rate,
        ))
        .layer(RequestBodyTimeoutLayer::new(body_idle))
        .layer(CatchPanicLayer::custom(routes::panic_response))
        .layer(tower::util::option_layer(cors))
        .layer(axum::middleware::from_fn(request::trace_request))
        .with_state(state)
}

/// Serves the API on `listener` until `shutdown` fires, then stops accepting and finishes
/// the requests in flight. Background tasks run alongside and stop with it.
pub async fn serve(
    state: AppState,
    listener: tokio::net::TcpListener,
    shutdown: CancellationToken,
) -> anyhow::Result<()> {
    let background = background::spawn(state.clone(), shutdown.clone());
    let limits = state.config.connections;
    let app = router(state);
    listen::serve_connections(listener, app, limits, shutdown.clone()).await;
    shutdown.cancel();
    for task in background {
        let _ = task.await;
    }
    Ok(())
}
