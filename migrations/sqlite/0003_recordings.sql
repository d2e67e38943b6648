-- Calibration recordings (IMU orientation or raw inertial samples of the two segments around one
-- joint). The samples are one compact blob per recording (little-endian f64 values, layout in
-- src/domain/recording.rs), not a row per sample.

CREATE TABLE recordings (
    id           TEXT    NOT NULL PRIMARY KEY,
    patient_id   TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    joint        TEXT    NOT NULL,
    side         TEXT    NOT NULL CHECK (side IN ('right', 'left')),
    kind         TEXT    NOT NULL CHECK (kind IN ('orientation', 'raw')),
    sample_count INTEGER NOT NULL CHECK (sample_count >= 0),
    duration_s   REAL    NOT NULL,
    -- Mountings and Madgwick settings (JSON).
    header_json  TEXT    NOT NULL,
    samples      BLOB    NOT NULL,
    created_at   INTEGER NOT NULL
);

-- ListRecordings of a patient, newest first.
CREATE INDEX recordings_patient_created ON recordings (patient_id, created_at, id);

-- Request ids may now name a recording too: the table is rebuilt for its CHECK and the new column.
CREATE TABLE idempotency_keys_v3 (
    clinic_id    TEXT    NOT NULL REFERENCES clinics (id),
    request_id   TEXT    NOT NULL,
    kind         TEXT    NOT NULL CHECK (kind IN ('create_patient', 'create_model_version', 'create_recording')),
    patient_id   TEXT    NOT NULL REFERENCES patients (id) ON DELETE CASCADE,
    version      INTEGER NULL,
    recording_id TEXT    NULL REFERENCES recordings (id) ON DELETE CASCADE,
    created_at   INTEGER NOT NULL,
    PRIMARY KEY (clinic_id, request_id),
    CHECK ((kind = 'create_patient' AND version IS NULL AND recording_id IS NULL)
        OR (kind = 'create_model_version' AND version IS NOT NULL AND recording_id IS NULL)
        OR (kind = 'create_recording' AND version IS NULL AND recording_id IS NOT NULL)),
    FOREIGN KEY (patient_id, version) REFERENCES model_versions (patient_id, version) ON DELETE CASCADE
);

INSERT INTO idempotency_keys_v3 (clinic_id, request_id, kind, patient_id, version, recording_id, created_at)
SELECT clinic_id, request_id, kind, patient_id, version, NULL, created_at FROM idempotency_keys;

DROP TABLE idempotency_keys;
ALTER TABLE idempotency_keys_v3 RENAME TO idempotency_keys;

CREATE INDEX idempotency_keys_patient ON idempotency_keys (patient_id, version);
CREATE INDEX idempotency_keys_recording ON idempotency_keys (recording_id);
