-- Secrets the server processes share, such as the key that signs artifact links.
CREATE TABLE server_secrets (
    name TEXT PRIMARY KEY,
    secret TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

-- What the request that used an idempotency key looked like, so that the same key with a
-- different request is refused.
ALTER TABLE idempotency ADD COLUMN fingerprint TEXT;

-- After a rotation the old webhook secret signs beside the new one until this time, so that
-- receivers can switch over without dropping a message.
ALTER TABLE api_keys ADD COLUMN previous_webhook_secret TEXT;
ALTER TABLE api_keys ADD COLUMN previous_secret_until BIGINT;
