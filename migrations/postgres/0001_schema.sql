-- The handmodel schema on PostgreSQL: the tables of the SQLite migrations (migrations/sqlite/)
-- as they stand after their last one, with PostgreSQL's types: microseconds and counters are
-- BIGINT, blobs BYTEA, seconds DOUBLE PRECISION. Ids stay lowercase hyphenated UUID text (the
-- store's one form for both backends) under the "C" collation, so that text order is byte order
-- as in SQLite and keyset pagination agrees across the two.
--
-- Migrations here are additive (new tables, new nullable columns, new indexes), so that a
-- replica one release behind keeps serving against the newer schema.

CREATE TABLE clinics (
    id         TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    name       TEXT   NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE api_keys (
    id         TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    clinic_id  TEXT COLLATE "C" NOT NULL REFERENCES clinics (id),
    digest     BYTEA  NOT NULL,
    role       TEXT   NOT NULL CHECK (role IN ('read_write', 'read_only')),
    label      TEXT   NOT NULL,
    created_at BIGINT NOT NULL,
    revoked_at BIGINT NULL
);

CREATE INDEX api_keys_clinic ON api_keys (clinic_id, created_at);

CREATE TABLE patients (
    id               TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    clinic_id        TEXT COLLATE "C" NOT NULL REFERENCES clinics (id),
    clinic_reference TEXT   NOT NULL,
    dominant_side    TEXT   NULL CHECK (dominant_side IN ('right', 'left')),
    affected_hands   TEXT   NULL CHECK (affected_hands IN ('right', 'left', 'both')),
    created_at       BIGINT NOT NULL,
    updated_at       BIGINT NOT NULL,
    revision         BIGINT NOT NULL CHECK (revision >= 0)
);

CREATE INDEX patients_created_at_id ON patients (created_at, id);
CREATE INDEX patients_clinic_created_at_id ON patients (clinic_id, created_at, id);

CREATE TABLE model_versions (
    patient_id      TEXT COLLATE "C" NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    version         BIGINT NOT NULL CHECK (version >= 1),
    side            TEXT   NOT NULL CHECK (side IN ('right', 'left')),
    spec_json       TEXT   NOT NULL,
    provenance_json TEXT   NOT NULL,
    created_at      BIGINT NOT NULL,
    PRIMARY KEY (patient_id, version)
);

CREATE INDEX model_versions_patient_side_version ON model_versions (patient_id, side, version);

CREATE TABLE recordings (
    id           TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    patient_id   TEXT COLLATE "C" NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    joint        TEXT   NOT NULL,
    side         TEXT   NOT NULL CHECK (side IN ('right', 'left')),
    kind         TEXT   NOT NULL CHECK (kind IN ('orientation', 'raw')),
    sample_count BIGINT NOT NULL CHECK (sample_count >= 0),
    duration_s   DOUBLE PRECISION NOT NULL,
    header_json  TEXT   NOT NULL,
    samples      BYTEA  NOT NULL,
    created_at   BIGINT NOT NULL
);

CREATE INDEX recordings_patient_created ON recordings (patient_id, created_at, id);

CREATE TABLE sessions (
    id            TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    patient_id    TEXT COLLATE "C" NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    model_version BIGINT NOT NULL,
    side          TEXT   NOT NULL CHECK (side IN ('right', 'left')),
    modality      TEXT   NOT NULL,
    exercise      TEXT   NOT NULL,
    layout_json   TEXT   NOT NULL,
    sample_width  BIGINT NOT NULL CHECK (sample_width > 0),
    start_time    BIGINT NOT NULL,
    state         TEXT   NOT NULL CHECK (state IN ('open', 'closed')),
    next_seq      BIGINT NOT NULL CHECK (next_seq >= 0),
    sample_count  BIGINT NOT NULL CHECK (sample_count >= 0),
    last_t_s      DOUBLE PRECISION NULL,
    created_at    BIGINT NOT NULL,
    closed_at     BIGINT NULL,
    metrics_json  TEXT   NULL,
    CHECK ((state = 'open' AND closed_at IS NULL AND metrics_json IS NULL)
        OR (state = 'closed' AND closed_at IS NOT NULL AND metrics_json IS NOT NULL)),
    FOREIGN KEY (patient_id, model_version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

CREATE INDEX sessions_patient_start ON sessions (patient_id, start_time, id);

CREATE TABLE session_chunks (
    session_id   TEXT COLLATE "C" NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    seq          BIGINT NOT NULL CHECK (seq >= 0),
    sample_count BIGINT NOT NULL CHECK (sample_count > 0),
    data         BYTEA  NOT NULL,
    PRIMARY KEY (session_id, seq)
);

CREATE TABLE idempotency_keys (
    clinic_id    TEXT COLLATE "C" NOT NULL REFERENCES clinics (id),
    request_id   TEXT COLLATE "C" NOT NULL,
    kind         TEXT   NOT NULL CHECK (kind IN ('create_patient', 'create_model_version', 'create_recording',
                                                 'start_session')),
    patient_id   TEXT COLLATE "C" NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    version      BIGINT NULL,
    recording_id TEXT COLLATE "C" NULL REFERENCES recordings (id) ON DELETE CASCADE,
    session_id   TEXT COLLATE "C" NULL REFERENCES sessions (id) ON DELETE CASCADE,
    created_at   BIGINT NOT NULL,
    PRIMARY KEY (clinic_id, request_id),
    CHECK ((kind = 'create_patient' AND version IS NULL AND recording_id IS NULL AND session_id IS NULL)
        OR (kind = 'create_model_version' AND version IS NOT NULL AND recording_id IS NULL AND session_id IS NULL)
        OR (kind = 'create_recording' AND version IS NULL AND recording_id IS NOT NULL AND session_id IS NULL)
        OR (kind = 'start_session' AND version IS NULL AND recording_id IS NULL AND session_id IS NOT NULL)),
    FOREIGN KEY (patient_id, version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

CREATE INDEX idempotency_keys_patient ON idempotency_keys (patient_id, version);
CREATE INDEX idempotency_keys_recording ON idempotency_keys (recording_id);
CREATE INDEX idempotency_keys_session ON idempotency_keys (session_id);

-- BY DEFAULT (not ALWAYS) so that `admin migrate-store` can copy the trail with its sequence
-- numbers; the service never writes seq itself.
CREATE TABLE audit_log (
    seq        BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY,
    at         BIGINT NOT NULL,
    clinic_id  TEXT COLLATE "C" NOT NULL REFERENCES clinics (id),
    key_id     TEXT COLLATE "C" NOT NULL,
    method     TEXT   NOT NULL,
    resource   TEXT   NOT NULL,
    request_id TEXT COLLATE "C" NULL
);

CREATE INDEX audit_log_clinic_seq ON audit_log (clinic_id, seq);

CREATE TABLE server_secrets (
    name  TEXT  NOT NULL PRIMARY KEY,
    value BYTEA NOT NULL
);
