//! The job store: API keys, jobs and their state history, stage runs, artifact records,
//! idempotency keys and the webhook outbox, on SQLite (embedded default) or PostgreSQL.
//!
//! One implementation serves both databases through sqlx's `Any` driver; the few places
//! where the dialects differ (row locking on claim) are chosen by [`Backend`]. Every
//! timestamp is stored as milliseconds since the Unix epoch.
//!
//! Transactions always start with a write statement, so that on SQLite they take the write
//! lock up front (and wait for it) instead of failing when a read snapshot cannot be
//! upgraded.

mod deliveries;
mod keys;
pub mod layout;
mod queue;
mod records;
#[cfg(feature = "testing")]
pub mod testing;
mod workers;

use std::str::FromStr;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{AnyPool, Connection, Executor, SqlSafeStr};

pub use deliveries::{Delivery, DeliveryAttempt, DeliveryResult, DeliveryState};
pub use keys::{ApiKey, CreatedKey, KeyLimits, SECRET_OVERLAP, hash_secret};
pub use queue::{CancelOutcome, ClaimedJob, Finish, HeartbeatOutcome, NewArtifact, StageDuration};
pub use records::{
    ArtifactRecord, Created, IdempotencyRecord, JobEvent, JobRecord, NewJob, format_time,
};
pub use workers::{WORKER_SEEN_INTERVAL, WorkerDevice};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("unsupported database url {0:?}: use sqlite://PATH or postgres://...")]
    UnsupportedUrl(String),
    #[error("{0} not found")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("the lease on job {0} is no longer held by this worker")]
    LeaseLost(String),
    #[error("corrupt row: {0}")]
    Corrupt(String),
    /// The database cannot be trusted with writes: its file vanished, was replaced or does
    /// not read as a database.
    #[error("{0}")]
    Unhealthy(String),
}

impl StoreError {
    /// The database's disk (or its quota) is full: SQLite's `SQLITE_FULL`, PostgreSQL's
    /// `disk_full`, or an I/O error saying so.
    pub fn is_storage_full(&self) -> bool {
        let StoreError::Database(err) = self else {
            return false;
        };
        match err {
            sqlx::Error::Database(db) => {
                matches!(db.code().as_deref(), Some("13" | "53100"))
                    || db.message().contains("database or disk is full")
            }
            sqlx::Error::Io(io) => is_storage_full_io(io),
            _ => false,
        }
    }
}

/// `ENOSPC` or `EDQUOT`.
pub fn is_storage_full_io(err: &std::io::Error) -> bool {
    err.kind() == std::io::ErrorKind::StorageFull
        || err.kind() == std::io::ErrorKind::QuotaExceeded
        || matches!(err.raw_os_error(), Some(28 | 122))
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// Handle on the database; cheap to clone.
#[derive(Debug, Clone)]
pub struct JobStore {
    pool: AnyPool,
    backend: Backend,
    /// The SQLite file as it was opened, to notice it being removed or replaced.
    sqlite_file: Option<Arc<FileIdentity>>,
}

/// A file by path and inode.
#[derive(Debug)]
struct FileIdentity {
    path: std::path::PathBuf,
    device: u64,
    inode: u64,
}

impl FileIdentity {
    fn of(path: &std::path::Path) -> std::io::Result<Self> {
        use std::os::unix::fs::MetadataExt;
        let meta = std::fs::metadata(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            device: meta.dev(),
            inode: meta.ino(),
        })
    }

    /// Whether the path still names the file that was opened.
    fn check(&self) -> Result<()> {
        let shown = self.path.display();
        match Self::of(&self.path) {
            Ok(now) if now.device == self.device && now.inode == self.inode => Ok(()),
            Ok(_) => Err(StoreError::Unhealthy(format!(
                "the database file {shown} was replaced while the server was running: restart so that it is opened again"
            ))),
            Err(err) => Err(StoreError::Unhealthy(format!(
                "the database file {shown} is gone ({err}): writes would be lost; restore it from a backup and restart"
            ))),
        }
    }
}

/// An error opening a SQLite database, said so that a person knows what to do.
fn not_a_database(url: &str, err: sqlx::Error) -> StoreError {
    let path = sqlite_path(url)
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    StoreError::Unhealthy(format!(
        "cannot open the database {path}: {err}: if the file is corrupt or not a SQLite database, restore it from a backup or move it away"
    ))
}

/// The file of a `sqlite://PATH[?...]` URL (none for an in-memory database or another backend).
pub fn sqlite_path(url: &str) -> Option<std::path::PathBuf> {
    let rest = url
        .strip_prefix("sqlite://")
        .or_else(|| url.strip_prefix("sqlite:"))?;
    let path = rest.split('?').next().unwrap_or_default();
    (!path.is_empty() && path != ":memory:").then(|| std::path::PathBuf::from(path))
}

/// The schema's migrations, `migrations/{sqlite,postgres}/NNNN_NAME.sql`: (version, name,
/// SQLite text, PostgreSQL text). Version and checksum are what sqlx records in
/// `_sqlx_migrations`, so a database migrated by any earlier build stays valid.
const MIGRATIONS: &[(i64, &str, &str, &str)] = &[
    (
        1,
        "init",
        include_str!("../../../migrations/sqlite/0001_init.sql"),
        include_str!("../../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        "links_and_fingerprints",
        include_str!("../../../migrations/sqlite/0002_links_and_fingerprints.sql"),
        include_str!("../../../migrations/postgres/0002_links_and_fingerprints.sql"),
    ),
    (
        3,
        "workers",
        include_str!("../../../migrations/sqlite/0003_workers.sql"),
        include_str!("../../../migrations/postgres/0003_workers.sql"),
    ),
];

fn migrator(backend: Backend) -> Migrator {
    Migrator::with_migrations(
        MIGRATIONS
            .iter()
            .map(|&(version, name, sqlite, postgres)| {
                let sql = match backend {
                    Backend::Sqlite => sqlite,
                    Backend::Postgres => postgres,
                };
                Migration::new(
                    version,
                    name.into(),
                    MigrationType::Simple,
                    sql.into_sql_str(),
                    false,
                )
            })
            .collect(),
    )
}

impl JobStore {
    /// Connects and applies pending migrations. `sqlite://PATH` creates the file when
    /// missing; `postgres://...` needs an existing database.
    pub async fn connect(url: &str) -> Result<Self> {
        sqlx::any::install_default_drivers();
        let backend = if url.starts_with("sqlite:") {
            Backend::Sqlite
        } else if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            Backend::Postgres
        } else {
            return Err(StoreError::UnsupportedUrl(url.to_string()));
        };
        let url = match backend {
            Backend::Sqlite if !url.contains("mode=") => {
                let sep = if url.contains('?') { '&' } else { '?' };
                format!("{url}{sep}mode=rwc")
            }
            _ => url.to_string(),
        };
        let options = AnyConnectOptions::from_str(&url)?;
        if backend == Backend::Sqlite {
            // One connection first, so that a file that is not a database fails at once with
            // its reason rather than after the pool's acquire timeout.
            let mut conn = sqlx::AnyConnection::connect_with(&options)
                .await
                .map_err(|err| not_a_database(&url, err))?;
            sqlx::query("SELECT count(*) FROM sqlite_master")
                .execute(&mut conn)
                .await
                .map_err(|err| not_a_database(&url, err))?;
            conn.close().await?;
        }
        let pool = match backend {
            Backend::Sqlite => {
                AnyPoolOptions::new()
                    .max_connections(8)
                    .min_connections(1)
                    .acquire_timeout(Duration::from_secs(30))
                    .after_connect(|conn, _meta| {
                        Box::pin(async move {
                            conn.execute(
                                "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; \
                                 PRAGMA busy_timeout = 15000; PRAGMA foreign_keys = ON;",
                            )
                            .await?;
                            Ok(())
                        })
                    })
                    .connect_with(options)
                    .await?
            }
            Backend::Postgres => {
                AnyPoolOptions::new()
                    .max_connections(16)
                    .acquire_timeout(Duration::from_secs(30))
                    .connect_with(options)
                    .await?
            }
        };
        migrator(backend).run(&pool).await?;
        let sqlite_file = match sqlite_path(&url) {
            Some(path) => Some(Arc::new(FileIdentity::of(&path).map_err(|err| {
                StoreError::Unhealthy(format!(
                    "cannot inspect the database file {}: {err}",
                    path.display()
                ))
            })?)),
            None => None,
        };
        Ok(Self {
            pool,
            backend,
            sqlite_file,
        })
    }

    /// Whether the SQLite file is still the one opened (a `stat`, cheap enough for every
    /// write; always true for PostgreSQL).
    pub fn check_file(&self) -> Result<()> {
        match &self.sqlite_file {
            Some(file) => file.check(),
            None => Ok(()),
        }
    }

    /// Whether writes can be trusted to the database: its file (SQLite) is the one opened,
    /// and a real table reads.
    pub async fn check_health(&self) -> Result<()> {
        self.check_file()?;
        sqlx::query("SELECT 1 FROM jobs LIMIT 1")
            .execute(&self.pool)
            .await
            .map_err(|err| StoreError::Unhealthy(format!("the database does not read: {err}")))?;
        Ok(())
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Checks that the database answers.
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// `FOR UPDATE SKIP LOCKED` where the database has row locks; SQLite serialises writers.
    fn skip_locked(&self) -> &'static str {
        match self.backend {
            Backend::Postgres => "FOR UPDATE SKIP LOCKED",
            Backend::Sqlite => "",
        }
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

pub(crate) fn duration_ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX)
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_migration_file_is_listed_once_in_order() {
        let listed: Vec<String> = super::MIGRATIONS
            .iter()
            .map(|(version, name, ..)| format!("{version:04}_{name}.sql"))
            .collect();
        for backend in ["sqlite", "postgres"] {
            let dir = format!("{}/../../migrations/{backend}", env!("CARGO_MANIFEST_DIR"));
            let mut files: Vec<String> = std::fs::read_dir(&dir)
                .unwrap()
                .map(|entry| entry.unwrap().file_name().into_string().unwrap())
                .collect();
            files.sort();
            assert_eq!(files, listed, "{dir}");
        }
    }
}
