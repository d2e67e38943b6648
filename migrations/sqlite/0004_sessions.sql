-- Therapy sessions (DESIGN.md section 6). A session's samples are stored as one compact blob per
-- acknowledged chunk (layout in src/sessions/chunk.rs), not a row per sample; its metrics are
-- computed once at close and stored with it (JSON of src/sessions/metrics.rs).

CREATE TABLE sessions (
    id             TEXT    NOT NULL PRIMARY KEY,
    patient_id     TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    model_version  INTEGER NOT NULL,
    side           TEXT    NOT NULL CHECK (side IN ('right', 'left')),
    modality       TEXT    NOT NULL,
    exercise       TEXT    NOT NULL,
    -- Sample kind, fingertips and IMU sensors (JSON of sessions::samples::SampleLayout).
    layout_json    TEXT    NOT NULL,
    sample_width   INTEGER NOT NULL CHECK (sample_width > 0),
    -- Microseconds since the Unix epoch; sample times are seconds after it.
    start_time     INTEGER NOT NULL,
    state          TEXT    NOT NULL CHECK (state IN ('open', 'closed')),
    next_seq       INTEGER NOT NULL CHECK (next_seq >= 0),
    sample_count   INTEGER NOT NULL CHECK (sample_count >= 0),
    last_t_s       REAL    NULL,
    created_at     INTEGER NOT NULL,
    closed_at      INTEGER NULL,
    metrics_json   TEXT    NULL,
    CHECK ((state = 'open' AND closed_at IS NULL AND metrics_json IS NULL)
        OR (state = 'closed' AND closed_at IS NOT NULL AND metrics_json IS NOT NULL)),
    FOREIGN KEY (patient_id, model_version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

-- ListSessions (newest start first) and progress queries (a time range of one patient).
CREATE INDEX sessions_patient_start ON sessions (patient_id, start_time, id);

CREATE TABLE session_chunks (
    session_id   TEXT    NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    seq          INTEGER NOT NULL CHECK (seq >= 0),
    sample_count INTEGER NOT NULL CHECK (sample_count > 0),
    data         BLOB    NOT NULL,
    PRIMARY KEY (session_id, seq)
);

-- Request ids may now name a session too: the table is rebuilt for its CHECK and the new column.
CREATE TABLE idempotency_keys_v4 (
    clinic_id    TEXT    NOT NULL REFERENCES clinics (id),
    request_id   TEXT    NOT NULL,
    kind         TEXT    NOT NULL CHECK (kind IN ('create_patient', 'create_model_version', 'create_recording',
                                                  'start_session')),
    patient_id   TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    version      INTEGER NULL,
    recording_id TEXT    NULL REFERENCES recordings (id) ON DELETE CASCADE,
    session_id   TEXT    NULL REFERENCES sessions (id) ON DELETE CASCADE,
    created_at   INTEGER NOT NULL,
    PRIMARY KEY (clinic_id, request_id),
    CHECK ((kind = 'create_patient' AND version IS NULL AND recording_id IS NULL AND session_id IS NULL)
        OR (kind = 'create_model_version' AND version IS NOT NULL AND recording_id IS NULL AND session_id IS NULL)
        OR (kind = 'create_recording' AND version IS NULL AND recording_id IS NOT NULL AND session_id IS NULL)
        OR (kind = 'start_session' AND version IS NULL AND recording_id IS NULL AND session_id IS NOT NULL)),
    FOREIGN KEY (patient_id, version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

INSERT INTO idempotency_keys_v4 (clinic_id, request_id, kind, patient_id, version, recording_id, session_id,
                                 created_at)
SELECT clinic_id, request_id, kind, patient_id, version, recording_id, NULL, created_at FROM idempotency_keys;

DROP TABLE idempotency_keys;
ALTER TABLE idempotency_keys_v4 RENAME TO idempotency_keys;

CREATE INDEX idempotency_keys_patient ON idempotency_keys (patient_id, version);
CREATE INDEX idempotency_keys_recording ON idempotency_keys (recording_id);
CREATE INDEX idempotency_keys_session ON idempotency_keys (session_id);
