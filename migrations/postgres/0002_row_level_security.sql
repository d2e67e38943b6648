-- Tenancy as defence in depth (docs/postgres.md): every table that holds a clinic's data is
-- visible and writable only for the clinic the transaction names with
-- `set_config('app.clinic_id', <clinic id>, true)`; with no setting nothing is visible.
-- FORCE applies the policies to the tables' owner too; only a role with BYPASSRLS (the owner
-- role of the admin path, never the service's) or a superuser sees past them.
--
-- clinics, api_keys and server_secrets are the tenancy and authentication tables themselves:
-- they have no policy, and the service role is granted nothing on them (the store reads them
-- through the owner role's connection).

ALTER TABLE patients ENABLE ROW LEVEL SECURITY;
ALTER TABLE patients FORCE ROW LEVEL SECURITY;
CREATE POLICY patients_of_the_clinic ON patients
    USING (clinic_id = current_setting('app.clinic_id', true))
    WITH CHECK (clinic_id = current_setting('app.clinic_id', true));

ALTER TABLE idempotency_keys ENABLE ROW LEVEL SECURITY;
ALTER TABLE idempotency_keys FORCE ROW LEVEL SECURITY;
CREATE POLICY idempotency_keys_of_the_clinic ON idempotency_keys
    USING (clinic_id = current_setting('app.clinic_id', true))
    WITH CHECK (clinic_id = current_setting('app.clinic_id', true));

ALTER TABLE audit_log ENABLE ROW LEVEL SECURITY;
ALTER TABLE audit_log FORCE ROW LEVEL SECURITY;
CREATE POLICY audit_log_of_the_clinic ON audit_log
    USING (clinic_id = current_setting('app.clinic_id', true))
    WITH CHECK (clinic_id = current_setting('app.clinic_id', true));

-- The tables below a patient: visible when their patient is (the subquery reads patients under
-- its own policy).
ALTER TABLE model_versions ENABLE ROW LEVEL SECURITY;
ALTER TABLE model_versions FORCE ROW LEVEL SECURITY;
CREATE POLICY model_versions_of_the_clinic ON model_versions
    USING (EXISTS (SELECT 1 FROM patients p WHERE p.id = model_versions.patient_id))
    WITH CHECK (EXISTS (SELECT 1 FROM patients p WHERE p.id = model_versions.patient_id));

ALTER TABLE recordings ENABLE ROW LEVEL SECURITY;
ALTER TABLE recordings FORCE ROW LEVEL SECURITY;
CREATE POLICY recordings_of_the_clinic ON recordings
    USING (EXISTS (SELECT 1 FROM patients p WHERE p.id = recordings.patient_id))
    WITH CHECK (EXISTS (SELECT 1 FROM patients p WHERE p.id = recordings.patient_id));

ALTER TABLE sessions ENABLE ROW LEVEL SECURITY;
ALTER TABLE sessions FORCE ROW LEVEL SECURITY;
CREATE POLICY sessions_of_the_clinic ON sessions
    USING (EXISTS (SELECT 1 FROM patients p WHERE p.id = sessions.patient_id))
    WITH CHECK (EXISTS (SELECT 1 FROM patients p WHERE p.id = sessions.patient_id));

ALTER TABLE session_chunks ENABLE ROW LEVEL SECURITY;
ALTER TABLE session_chunks FORCE ROW LEVEL SECURITY;
CREATE POLICY session_chunks_of_the_clinic ON session_chunks
    USING (EXISTS (SELECT 1 FROM sessions s WHERE s.id = session_chunks.session_id))
    WITH CHECK (EXISTS (SELECT 1 FROM sessions s WHERE s.id = session_chunks.session_id));
