//! Settings from defaults, an optional TOML file, `AUTORECON_*` variables and flags, in
//! that order of precedence.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use figment::Figment;
use figment::providers::{Env, Format, Serialized, Toml};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Home of the embedded default: SQLite file, artifacts, spool and work folders.
    pub data_dir: PathBuf,
    pub bind: String,
    /// `sqlite://PATH` or `postgres://...`; default: SQLite in the data dir.
    pub database_url: Option<String>,
    /// `file:///DIR` or `s3://bucket/prefix`; default: the data dir's `artifacts/`.
    pub store_url: Option<String>,
    /// Comma-separated hosts or CIDRs a webhook may target besides public addresses.
    pub webhook_allow: String,
    /// Webhook retry delays, e.g. "5s,5m,30m,2h,5h,10h,10h".
    pub webhook_backoff: String,
    pub webhook_timeout_seconds: f64,
    pub auth: bool,
    pub max_upload_bytes: u64,
    pub max_attempts: u32,
    pub lease_seconds: f64,
    pub heartbeat_seconds: f64,
    pub poll_seconds: f64,
    /// A long stage (training) saves a checkpoint to the store this often, so that a job
    /// taken over after a crash loses at most this much work.
    pub checkpoint_seconds: f64,
    /// A stage that runs longer than this fails its job with `timed_out`.
    pub stage_timeout_seconds: f64,
    /// Finished jobs are removed after this many hours.
    pub retention_hours: f64,
    pub key_cache_seconds: f64,
    /// A connection that sends no whole request head in this long is closed.
    pub header_timeout_seconds: f64,
    /// A request body that sends nothing for this long is cut off.
    pub body_idle_seconds: f64,
    /// A request body slower than this over twice `body_idle_seconds` is cut off; 0: no
    /// minimum.
    pub min_body_bytes_per_second: u64,
    /// Connections served at once; past it a connection gets a 503. Held under the
    /// process's descriptor limit, with room left for files and the database.
    pub max_connections: usize,
    /// When set, `/metrics` answers only scrapes that bring it as a bearer token.
    pub metrics_token: Option<String>,
    /// Comma-separated origins whose web pages may call the API (`*`: any); empty: none.
    pub cors_origins: String,
    /// How long an artifact's signed link stays valid.
    pub link_seconds: f64,
    /// With an S3 store, artifact links are S3 presigned URLs (downloads bypass the server).
    pub presigned_links: bool,
    /// Local scratch space of workers; default: the data dir's `work/`.
    pub work_dir: Option<PathBuf>,
    /// Model weights (`dinov2_vits14.safetensors`, segmenter checkpoints); default: the data
    /// dir's `models/`.
    pub models_dir: Option<PathBuf>,
    /// Jobs run at once by the in-process worker pool of `serve`.
    pub workers: u32,
    /// What workers train on: `auto` (a hardware GPU if there is one, else the CPU), `cpu`
    /// or `gpu` (a software adapter such as lavapipe when there is no hardware one).
    #[cfg(feature = "worker")]
    pub device: autorecon_pipeline::DeviceChoice,
    pub log_format: LogFormat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

/// The longest time any `*_seconds` setting may give (about 31 years); more is a typo.
const MAX_SECONDS: f64 = 1e9;

/// The longest lifetime of a signed artifact link.
const MAX_LINK_SECONDS: f64 = 7.0 * 24.0 * 3600.0;

/// Settings of a build with workers, read from `AUTORECON_<NAME>` besides [`FIELDS`]; a
/// server-only build leaves them to the environment of the workers.
#[cfg(feature = "worker")]
const WORKER_FIELDS: &[&str] = &["device"];
#[cfg(not(feature = "worker"))]
const WORKER_FIELDS: &[&str] = &[];

/// Settings read from `AUTORECON_<NAME>`; other `AUTORECON_*` variables (`AUTORECON_LOG`,
/// `AUTORECON_CONFIG`, the tests' own) are not settings.
const FIELDS: &[&str] = &[
    "data_dir",
    "bind",
    "database_url",
    "store_url",
    "webhook_allow",
    "webhook_backoff",
    "webhook_timeout_seconds",
    "auth",
    "max_upload_bytes",
    "max_attempts",
    "lease_seconds",
    "heartbeat_seconds",
    "poll_seconds",
    "checkpoint_seconds",
    "stage_timeout_seconds",
    "retention_hours",
    "key_cache_seconds",
    "header_timeout_seconds",
    "body_idle_seconds",
    "min_body_bytes_per_second",
    "max_connections",
    "metrics_token",
    "cors_origins",
    "link_seconds",
    "presigned_links",
    "work_dir",
    "models_dir",
    "workers",
    "log_format",
];

impl Default for Config {
    fn default() -> Self {
        Self {
            data_dir: PathBuf::from("data"),
            bind: "127.0.0.1:8080".into(),
            database_url: None,
            store_url: None,
            webhook_allow: String::new(),
            webhook_backoff: "5s,5m,30m,2h,5h,10h,10h".into(),
            webhook_timeout_seconds: 15.0,
            auth: true,
            max_upload_bytes: 2 * 1024 * 1024 * 1024,
            max_attempts: 3,
            lease_seconds: 30.0,
            heartbeat_seconds: 2.0,
            poll_seconds: 1.0,
            checkpoint_seconds: 120.0,
            stage_timeout_seconds: 6.0 * 3600.0,
            retention_hours: 24.0 * 30.0,
            key_cache_seconds: 5.0,
            header_timeout_seconds: 30.0,
            body_idle_seconds: 30.0,
            min_body_bytes_per_second: 1024,
            max_connections: 512,
            metrics_token: None,
            cors_origins: String::new(),
            link_seconds: 3600.0,
            presigned_links: false,
            work_dir: None,
            models_dir: None,
            workers: 1,
            #[cfg(feature = "worker")]
            device: autorecon_pipeline::DeviceChoice::Auto,
            log_format: LogFormat::Text,
        }
    }
}

/// Values given on the command line, which win over everything else.
#[derive(Debug, Default, Serialize)]
pub struct Overrides {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub data_dir: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bind: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub database_url: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub store_url: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub auth: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub work_dir: Option<PathBuf>,
}

impl Config {
    pub fn load(file: Option<&std::path::Path>, overrides: &Overrides) -> anyhow::Result<Self> {
        let mut figment = Figment::from(Serialized::defaults(Config::default()));
        if let Some(file) = file {
            if !file.exists() {
                bail!("config file {} does not exist", file.display());
            }
            figment = figment.merge(Toml::file(file));
        }
        let config: Config = figment
            .merge(Env::prefixed("AUTORECON_").only(&[FIELDS, WORKER_FIELDS].concat()))
            .merge(Serialized::defaults(overrides))
            .extract()
            .context("invalid configuration")?;
        config.check()?;
        Ok(config)
    }

    fn check(&self) -> anyhow::Result<()> {
        for (name, value) in [
            ("lease_seconds", self.lease_seconds),
            ("heartbeat_seconds", self.heartbeat_seconds),
            ("poll_seconds", self.poll_seconds),
            ("checkpoint_seconds", self.checkpoint_seconds),
            ("stage_timeout_seconds", self.stage_timeout_seconds),
            ("webhook_timeout_seconds", self.webhook_timeout_seconds),
            ("link_seconds", self.link_seconds),
        ] {
            if !(value.is_finite() && value > 0.0 && value <= MAX_SECONDS) {
                bail!(
                    "{name} must be a positive number of seconds up to {MAX_SECONDS}, got {value}"
                );
            }
        }
        if self.link_seconds > MAX_LINK_SECONDS {
            bail!(
                "link_seconds must be at most {MAX_LINK_SECONDS} (7 days), got {}",
                self.link_seconds
            );
        }
        if self.heartbeat_seconds >= self.lease_seconds {
            bail!(
                "heartbeat_seconds ({}) must be shorter than lease_seconds ({})",
                self.heartbeat_seconds,
                self.lease_seconds
            );
        }
        if self.max_attempts == 0 {
            bail!("max_attempts must be at least 1");
        }
        Ok(())
    }

    pub fn database_url(&self) -> anyhow::Result<String> {
        match &self.database_url {
            Some(url) => Ok(url.clone()),
            None => Ok(format!(
                "sqlite://{}",
                absolute(&self.data_dir)?.join("autorecon.db").display()
            )),
        }
    }

    pub fn store_url(&self) -> anyhow::Result<String> {
        match &self.store_url {
            Some(url) => Ok(url.clone()),
            None => Ok(format!(
                "file://{}",
                absolute(&self.data_dir)?.join("artifacts").display()
            )),
        }
    }

    #[cfg_attr(not(feature = "worker"), allow(dead_code))]
    pub fn work_dir(&self) -> PathBuf {
        self.work_dir
            .clone()
            .unwrap_or_else(|| self.data_dir.join("work"))
    }

    #[cfg_attr(not(feature = "worker"), allow(dead_code))]
    pub fn models_dir(&self) -> PathBuf {
        self.models_dir
            .clone()
            .unwrap_or_else(|| self.data_dir.join("models"))
    }

    pub fn webhook_allow(&self) -> Vec<String> {
        self.webhook_allow
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(str::to_string)
            .collect()
    }

    pub fn seconds(value: f64) -> Duration {
        Duration::from_secs_f64(value)
    }
}

fn absolute(path: &std::path::Path) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(path).with_context(|| format!("cannot create {}", path.display()))?;
    std::fs::canonicalize(path).with_context(|| format!("cannot resolve {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_field_can_come_from_the_environment() {
        let value = serde_json::to_value(Config::default()).unwrap();
        let mut names: Vec<_> = value.as_object().unwrap().keys().cloned().collect();
        names.sort();
        let mut listed: Vec<_> = [FIELDS, WORKER_FIELDS]
            .concat()
            .iter()
            .map(|s| s.to_string())
            .collect();
        listed.sort();
        assert_eq!(names, listed);
    }

    #[test]
    fn durations_out_of_range_are_refused_before_they_are_used() {
        for (config, field) in [
            (
                Config {
                    link_seconds: 1e30,
                    ..Config::default()
                },
                "link_seconds",
            ),
            (
                Config {
                    link_seconds: 8.0 * 24.0 * 3600.0,
                    ..Config::default()
                },
                "7 days",
            ),
            (
                Config {
                    lease_seconds: f64::INFINITY,
                    ..Config::default()
                },
                "lease_seconds",
            ),
            (
                Config {
                    checkpoint_seconds: 2e9,
                    ..Config::default()
                },
                "checkpoint_seconds",
            ),
        ] {
            let err = config.check().unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
        assert!(Config::default().check().is_ok());
    }

    #[test]
    fn rejects_a_heartbeat_longer_than_the_lease() {
        let config = Config {
            lease_seconds: 1.0,
            heartbeat_seconds: 2.0,
            ..Config::default()
        };
        assert!(
            config
                .check()
                .unwrap_err()
                .to_string()
                .contains("heartbeat")
        );
    }
}
