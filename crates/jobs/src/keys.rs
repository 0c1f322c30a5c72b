use base64::Engine;
use base64::engine::general_purpose::{STANDARD, URL_SAFE_NO_PAD};
use rand::RngCore;
use sha2::{Digest, Sha256};
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::{JobStore, Result, StoreError, now_ms};

/// Per-key limits enforced by the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyLimits {
    /// Sustained requests per second; 0 means unlimited.
    pub rate_per_second: u32,
    /// Jobs queued or running at once; 0 means unlimited.
    pub max_active_jobs: u32,
}

impl Default for KeyLimits {
    fn default() -> Self {
        Self {
            rate_per_second: 50,
            max_active_jobs: 8,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ApiKey {
    pub id: String,
    pub name: String,
    /// SHA-256 of the secret, lowercase hex.
    pub key_hash: String,
    /// First characters of the secret, to recognise a key in listings.
    pub key_prefix: String,
    pub webhook_secret: String,
    /// The secret before the last rotation and until when (ms) it still signs.
    pub previous_webhook_secret: Option<(String, i64)>,
    pub limits: KeyLimits,
    pub created_at: i64,
    pub revoked_at: Option<i64>,
}

impl ApiKey {
    /// The secrets a webhook is signed with at `now` (ms): the current one, and the one
    /// before a rotation while its overlap lasts.
    pub fn signing_secrets(&self, now: i64) -> Vec<&str> {
        let mut secrets = vec![self.webhook_secret.as_str()];
        if let Some((previous, until)) = &self.previous_webhook_secret
            && now < *until
        {
            secrets.push(previous);
        }
        secrets
    }
}

/// How long the secret before a rotation goes on signing beside the new one.
pub const SECRET_OVERLAP: std::time::Duration = std::time::Duration::from_secs(24 * 3600);

/// A key right after creation: the only moment its secret is known.
#[derive(Debug, Clone)]
pub struct CreatedKey {
    pub key: ApiKey,
    pub secret: String,
}

/// Lowercase hex SHA-256 of an API key secret, as stored.
pub fn hash_secret(secret: &str) -> String {
    hex::encode(Sha256::digest(secret.as_bytes()))
}

fn random_bytes<const N: usize>() -> [u8; N] {
    let mut bytes = [0u8; N];
    rand::rng().fill_bytes(&mut bytes);
    bytes
}

fn new_webhook_secret() -> String {
    format!("whsec_{}", STANDARD.encode(random_bytes::<32>()))
}

const KEY_COLUMNS: &str = "id, name, key_hash, key_prefix, webhook_secret, rate_per_second, \
                           max_active_jobs, created_at, revoked_at, previous_webhook_secret, \
                           previous_secret_until";

fn key_from_row(row: &AnyRow) -> Result<ApiKey> {
    Ok(ApiKey {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        key_hash: row.try_get("key_hash")?,
        key_prefix: row.try_get("key_prefix")?,
        webhook_secret: row.try_get("webhook_secret")?,
        previous_webhook_secret: match (
            row.try_get::<Option<String>, _>("previous_webhook_secret")?,
            row.try_get::<Option<i64>, _>("previous_secret_until")?,
        ) {
            (Some(secret), Some(until)) => Some((secret, until)),
            _ => None,
        },
        limits: KeyLimits {
            rate_per_second: row.try_get::<i64, _>("rate_per_second")?.max(0) as u32,
            max_active_jobs: row.try_get::<i64, _>("max_active_jobs")?.max(0) as u32,
        },
        created_at: row.try_get("created_at")?,
        revoked_at: row.try_get("revoked_at")?,
    })
}

impl JobStore {
    /// The 32-byte secret called `name` that every server process shares (the key of the
    /// artifact links, say), made by the first process that asks for it.
    pub async fn server_secret(&self, name: &str) -> Result<[u8; 32]> {
        sqlx::query(
            "INSERT INTO server_secrets (name, secret, created_at) VALUES ($1, $2, $3) \
             ON CONFLICT (name) DO NOTHING",
        )
        .bind(name)
        .bind(hex::encode(random_bytes::<32>()))
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        let row = sqlx::query("SELECT secret FROM server_secrets WHERE name = $1")
            .bind(name)
            .fetch_one(&self.pool)
            .await?;
        let secret: String = row.try_get("secret")?;
        hex::decode(&secret)
            .ok()
            .and_then(|bytes| <[u8; 32]>::try_from(bytes).ok())
            .ok_or_else(|| {
                StoreError::Corrupt(format!("server secret {name:?} is not 32 bytes of hex"))
            })
    }

    /// Creates a key with a fresh random 32-byte secret and its own webhook signing secret.
    pub async fn create_key(&self, name: &str, limits: KeyLimits) -> Result<CreatedKey> {
        let name = name.trim();
        if name.is_empty() || name.len() > 100 {
            return Err(StoreError::Conflict(
                "a key name must have 1 to 100 characters".into(),
            ));
        }
        let secret = format!("ark_{}", URL_SAFE_NO_PAD.encode(random_bytes::<32>()));
        let key = ApiKey {
            id: uuid::Uuid::now_v7().to_string(),
            name: name.to_string(),
            key_hash: hash_secret(&secret),
            key_prefix: secret[..10].to_string(),
            webhook_secret: new_webhook_secret(),
            previous_webhook_secret: None,
            limits,
            created_at: now_ms(),
            revoked_at: None,
        };
        let inserted = sqlx::query(
            "INSERT INTO api_keys (id, name, key_hash, key_prefix, webhook_secret, \
             rate_per_second, max_active_jobs, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) \
             ON CONFLICT (name) DO NOTHING",
        )
        .bind(&key.id)
        .bind(&key.name)
        .bind(&key.key_hash)
        .bind(&key.key_prefix)
        .bind(&key.webhook_secret)
        .bind(i64::from(limits.rate_per_second))
        .bind(i64::from(limits.max_active_jobs))
        .bind(key.created_at)
        .execute(&self.pool)
        .await?;
        if inserted.rows_affected() == 0 {
            return Err(StoreError::Conflict(format!(
                "a key named {name:?} already exists"
            )));
        }
        Ok(CreatedKey { key, secret })
    }

    /// Looks a key up by the hash of a presented secret; revoked keys are not returned.
    pub async fn find_key_by_hash(&self, key_hash: &str) -> Result<Option<ApiKey>> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {KEY_COLUMNS} FROM api_keys WHERE key_hash = $1 AND revoked_at IS NULL"
        )))
        .bind(key_hash)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(key_from_row).transpose()
    }

    pub async fn get_key(&self, id: &str) -> Result<Option<ApiKey>> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {KEY_COLUMNS} FROM api_keys WHERE id = $1"
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(key_from_row).transpose()
    }

    pub async fn list_keys(&self) -> Result<Vec<ApiKey>> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {KEY_COLUMNS} FROM api_keys ORDER BY created_at, id"
        )))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(key_from_row).collect()
    }

    /// Revokes the key with this id or name.
    pub async fn revoke_key(&self, id_or_name: &str) -> Result<ApiKey> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE api_keys SET revoked_at = $1 WHERE (id = $2 OR name = $2) \
             AND revoked_at IS NULL RETURNING {KEY_COLUMNS}"
        )))
        .bind(now_ms())
        .bind(id_or_name)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => key_from_row(&row),
            None => Err(StoreError::NotFound(format!("active key {id_or_name:?}"))),
        }
    }

    /// Replaces the key's webhook signing secret and returns the key with the new one; the
    /// old one goes on signing beside it for [`SECRET_OVERLAP`].
    pub async fn rotate_webhook_secret(&self, id_or_name: &str) -> Result<ApiKey> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE api_keys SET previous_webhook_secret = webhook_secret, \
             previous_secret_until = $3, webhook_secret = $1 WHERE (id = $2 OR name = $2) \
             AND revoked_at IS NULL RETURNING {KEY_COLUMNS}"
        )))
        .bind(new_webhook_secret())
        .bind(id_or_name)
        .bind(now_ms() + crate::duration_ms(SECRET_OVERLAP))
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => key_from_row(&row),
            None => Err(StoreError::NotFound(format!("active key {id_or_name:?}"))),
        }
    }

    /// The key that owns jobs submitted while authentication is off; created on first use.
    pub async fn anonymous_key(&self) -> Result<ApiKey> {
        const NAME: &str = "anonymous";
        let existing = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {KEY_COLUMNS} FROM api_keys WHERE name = $1"
        )))
        .bind(NAME)
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = existing {
            return key_from_row(&row);
        }
        match self
            .create_key(
                NAME,
                KeyLimits {
                    rate_per_second: 0,
                    max_active_jobs: 0,
                },
            )
            .await
        {
            Ok(created) => {
                // Nobody can present this key: its secret is discarded, it exists only
                // to own jobs and sign their webhooks.
                Ok(created.key)
            }
            Err(StoreError::Conflict(_)) => Box::pin(self.anonymous_key()).await,
            Err(err) => Err(err),
        }
    }
}
