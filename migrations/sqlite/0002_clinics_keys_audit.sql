-- Clinics own patients; API keys belong to a clinic; every write leaves an audit row.
--
-- Portable like 0001 (see there). `audit_log.seq` is an INTEGER PRIMARY KEY, SQLite's rowid
-- alias that numbers rows in insertion order; on PostgreSQL it becomes
-- `BIGINT GENERATED ALWAYS AS IDENTITY`.

CREATE TABLE clinics (
    id         TEXT    NOT NULL PRIMARY KEY,
    -- A label for the operator (e.g. "Clinic North"); never shown to other clinics.
    name       TEXT    NOT NULL,
    created_at INTEGER NOT NULL
);

CREATE TABLE api_keys (
    -- Public part of the token (`hm1.<id>.<secret>`); shown by `admin list-keys`.
    id         TEXT    NOT NULL PRIMARY KEY,
    clinic_id  TEXT    NOT NULL REFERENCES clinics (id),
    -- SHA-256 of the 32-byte secret; the secret itself is never stored.
    digest     BLOB    NOT NULL,
    role       TEXT    NOT NULL CHECK (role IN ('read_write', 'read_only')),
    label      TEXT    NOT NULL,
    created_at INTEGER NOT NULL,
    revoked_at INTEGER NULL
);

CREATE INDEX api_keys_clinic ON api_keys (clinic_id, created_at);

-- Patients stored before clinics existed belong to one 'legacy' clinic (created only when there
-- are such patients; an operator gives it a key with `admin create-key`).
INSERT INTO clinics (id, name, created_at)
SELECT '00000000-0000-0000-0000-000000000000', 'legacy', 0
WHERE EXISTS (SELECT 1 FROM patients);

-- A column added with REFERENCES must default to NULL (SQLite); the service always writes it and
-- every query filters on it, so a NULL row would be visible to no clinic.
ALTER TABLE patients ADD COLUMN clinic_id TEXT NULL REFERENCES clinics (id);
UPDATE patients SET clinic_id = '00000000-0000-0000-0000-000000000000';

-- ListPatients of one clinic: keyset pagination in (created_at, id) order.
CREATE INDEX patients_clinic_created_at_id ON patients (clinic_id, created_at, id);

-- Request ids are per clinic: the same UUID from two clinics is two different requests. The
-- table is rebuilt because its primary key changes (nothing references it).
CREATE TABLE idempotency_keys_v2 (
    clinic_id  TEXT    NOT NULL REFERENCES clinics (id),
    request_id TEXT    NOT NULL,
    kind       TEXT    NOT NULL CHECK (kind IN ('create_patient', 'create_model_version')),
    patient_id TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    version    INTEGER NULL,
    created_at INTEGER NOT NULL,
    PRIMARY KEY (clinic_id, request_id),
    CHECK ((kind = 'create_patient' AND version IS NULL)
        OR (kind = 'create_model_version' AND version IS NOT NULL)),
    FOREIGN KEY (patient_id, version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

INSERT INTO idempotency_keys_v2 (clinic_id, request_id, kind, patient_id, version, created_at)
SELECT p.clinic_id, k.request_id, k.kind, k.patient_id, k.version, k.created_at
FROM idempotency_keys k JOIN patients p ON p.id = k.patient_id;

DROP TABLE idempotency_keys;
ALTER TABLE idempotency_keys_v2 RENAME TO idempotency_keys;

CREATE INDEX idempotency_keys_patient ON idempotency_keys (patient_id, version);

-- Every write the service performed: who (clinic, key), what (method, resource name), when, and
-- the client's request_id. Resource names hold opaque ids only (no clinic references or
-- measurements), so the trail may outlive the patient it mentions.
CREATE TABLE audit_log (
    seq        INTEGER NOT NULL PRIMARY KEY,
    at         INTEGER NOT NULL,
    clinic_id  TEXT    NOT NULL REFERENCES clinics (id),
    key_id     TEXT    NOT NULL,
    method     TEXT    NOT NULL,
    resource   TEXT    NOT NULL,
    request_id TEXT    NULL
);

CREATE INDEX audit_log_clinic_seq ON audit_log (clinic_id, seq);
