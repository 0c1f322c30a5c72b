-- The workers that have run here, with the device each trains on, for /metrics.
CREATE TABLE workers (
    id TEXT PRIMARY KEY,
    device TEXT NOT NULL,
    adapter TEXT,
    backend TEXT,
    device_type TEXT,
    started_at BIGINT NOT NULL,
    seen_at BIGINT NOT NULL
);
