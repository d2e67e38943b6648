-- Initial schema of the handmodel store.
--
-- Portable on purpose (a PostgreSQL implementation of the same repository traits can follow):
-- only TEXT / INTEGER / BLOB columns, PRIMARY KEY, FOREIGN KEY ... ON DELETE CASCADE, CHECK and
-- plain indexes. For PostgreSQL, INTEGER columns holding microseconds become BIGINT and BLOB
-- becomes BYTEA; nothing else changes.
--
-- Conventions:
--   * ids are UUIDs in lowercase hyphenated text form (so text order = byte order);
--   * timestamps are microseconds since the Unix epoch (UTC);
--   * sides are 'right' / 'left'.

CREATE TABLE patients (
    id               TEXT    NOT NULL PRIMARY KEY,
    clinic_reference TEXT    NOT NULL,
    dominant_side    TEXT    NULL CHECK (dominant_side IN ('right', 'left')),
    created_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL,
    -- Incremented on every update; the API's etag.
    revision         INTEGER NOT NULL CHECK (revision >= 0)
);

-- Keyset pagination of ListPatients: (created_at, id) > cursor ORDER BY created_at, id.
CREATE INDEX patients_created_at_id ON patients (created_at, id);

CREATE TABLE model_versions (
    patient_id      TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    -- 1, 2, 3, ... per patient, across both sides.
    version         INTEGER NOT NULL CHECK (version >= 1),
    side            TEXT    NOT NULL CHECK (side IN ('right', 'left')),
    spec_json       TEXT    NOT NULL,
    provenance_json TEXT    NOT NULL,
    created_at      INTEGER NOT NULL,
    -- Also serves MAX(version) per patient and the newest-first list of all sides.
    PRIMARY KEY (patient_id, version)
);

-- Latest version of one side, and the newest-first list filtered by side.
CREATE INDEX model_versions_patient_side_version ON model_versions (patient_id, side, version);

-- Client request ids of creates, for idempotent retry. The record the first request produced is
-- found through (patient_id, version): the patient for 'create_patient' (version NULL), the model
-- version for 'create_model_version'.
CREATE TABLE idempotency_keys (
    request_id TEXT    NOT NULL PRIMARY KEY,
    kind       TEXT    NOT NULL CHECK (kind IN ('create_patient', 'create_model_version')),
    patient_id TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    version    INTEGER NULL,
    created_at INTEGER NOT NULL,
    CHECK ((kind = 'create_patient' AND version IS NULL)
        OR (kind = 'create_model_version' AND version IS NOT NULL)),
    -- Not enforced while version is NULL (MATCH SIMPLE, the default in SQL and SQLite).
    FOREIGN KEY (patient_id, version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

-- Deleting a patient deletes their keys (cascade and the explicit delete both look them up).
CREATE INDEX idempotency_keys_patient ON idempotency_keys (patient_id, version);

-- Server-wide secrets (e.g. the page-token signing key), 32 random bytes each.
CREATE TABLE server_secrets (
    name  TEXT NOT NULL PRIMARY KEY,
    value BLOB NOT NULL
);
