-- Issue 20: a reaching run's phase and an identification's protocol are closed
-- vocabularies (`store::states::{ReachPhase, JobProtocol, VersionProtocol}`), checked by
-- the schema as the statuses are (the column replacement of 0002).

ALTER TABLE reaching_runs ADD COLUMN phase_v2 TEXT NOT NULL DEFAULT 'queued'
    CHECK (phase_v2 IN ('queued', 'feasibility_map', 'reaching'));
UPDATE reaching_runs SET phase_v2 = CASE
    WHEN phase = 'feasibility map' AND progress_total > 0 AND progress_done >= progress_total
        THEN 'reaching'
    WHEN phase = 'feasibility map' THEN 'feasibility_map'
    ELSE 'queued' END;
ALTER TABLE reaching_runs DROP COLUMN phase;
ALTER TABLE reaching_runs RENAME COLUMN phase_v2 TO phase;

ALTER TABLE ident_jobs ADD COLUMN protocol_v2 TEXT NOT NULL DEFAULT 'full'
    CHECK (protocol_v2 IN ('full', 'reident', 'reduced'));
UPDATE ident_jobs SET protocol_v2 = protocol;
ALTER TABLE ident_jobs DROP COLUMN protocol;
ALTER TABLE ident_jobs RENAME COLUMN protocol_v2 TO protocol;

-- Model versions are immutable (no UPDATE, so no column replacement): new rows are
-- checked by a trigger instead of a CHECK list.
CREATE TRIGGER model_versions_protocol BEFORE INSERT ON model_versions
WHEN NEW.protocol NOT IN ('full', 'reduced')
BEGIN SELECT RAISE(ABORT, 'model_versions.protocol must be full or reduced'); END;
