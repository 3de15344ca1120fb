-- The work queue: what a worker needs to run a queued episode, who runs it, and its heartbeat.
ALTER TABLE episodes ADD COLUMN planner TEXT;              -- the hl planner's spec
ALTER TABLE episodes ADD COLUMN progress TEXT;             -- the progress judge's spec
-- Only this worker may take it (an episode a person drives through one server's queue).
ALTER TABLE episodes ADD COLUMN pinned_to TEXT;
ALTER TABLE episodes ADD COLUMN worker TEXT;               -- who runs or ran it
ALTER TABLE episodes ADD COLUMN heartbeat_at TEXT;
ALTER TABLE episodes ADD COLUMN attempts BIGINT NOT NULL DEFAULT 0;
ALTER TABLE episodes ADD COLUMN stop_requested BIGINT NOT NULL DEFAULT 0;
CREATE INDEX episodes_queue ON episodes (status, created_at);

-- Processes attached to the queue, each with its heartbeat.
CREATE TABLE workers (
    id            TEXT PRIMARY KEY,
    host          TEXT NOT NULL,
    slots         BIGINT NOT NULL,
    started_at    TEXT NOT NULL,
    heartbeat_at  TEXT NOT NULL
);
