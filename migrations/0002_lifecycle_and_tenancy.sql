-- Issue 20: a platform `operator` role beside a clinic's `admin`; a session without a
-- usable model has its own status (`needs_model`); reaching runs can be `cancelled` (a
-- drain); a session's stream counters are saved with its state.
--
-- Each widened CHECK list is a new column that replaces the old one (ADD COLUMN, copy,
-- DROP COLUMN, RENAME COLUMN): `sessions` is referenced by six tables, which the
-- twelve-step table rebuild cannot drop inside the transaction that sqlx runs a SQLite
-- migration in (foreign keys cannot be switched off there). The CHECK lists are the
-- Rust enums of `store::states`, which `tests/it/store_states.rs` compares with them.

ALTER TABLE api_keys ADD COLUMN role_v2 TEXT NOT NULL DEFAULT 'clinician'
    CHECK (role_v2 IN ('operator', 'admin', 'clinician', 'device'));
UPDATE api_keys SET role_v2 = role;
ALTER TABLE api_keys DROP COLUMN role;
ALTER TABLE api_keys RENAME COLUMN role_v2 TO role;

ALTER TABLE sessions ADD COLUMN status_v2 TEXT NOT NULL DEFAULT 'identifying'
    CHECK (status_v2 IN ('identifying', 'needs_model', 'ready', 'faulted', 'closed'));
UPDATE sessions SET status_v2 = status;
ALTER TABLE sessions DROP COLUMN status;
ALTER TABLE sessions RENAME COLUMN status_v2 TO status;
-- `session::Counters` as JSON, written with `state_json`.
ALTER TABLE sessions ADD COLUMN counters_json TEXT;

ALTER TABLE reaching_runs ADD COLUMN status_v2 TEXT NOT NULL DEFAULT 'running'
    CHECK (status_v2 IN ('running', 'succeeded', 'failed', 'cancelled'));
UPDATE reaching_runs SET status_v2 = status;
ALTER TABLE reaching_runs DROP COLUMN status;
ALTER TABLE reaching_runs RENAME COLUMN status_v2 TO status;
