//! Validated domain types: built only by parsing, so the layers below never see bad input.
//! Every error names the field and the reason.

pub mod error;
pub mod hand_length;
pub mod ids;
pub mod quaternion;
pub mod spec;
pub mod tenancy;

use uuid::Uuid;

use crate::kinematics::Side;

pub use error::FieldError;
pub use hand_length::{HAND_LENGTH_RANGE_M, HandLength};
pub use ids::{ApiKeyId, ClinicId, PatientId, RecordingId, SessionId};
pub use quaternion::{QuaternionError, UNIT_NORM_TOLERANCE, UnitQuat};
pub use spec::{
    AxisOverride, CalibrationQuality, CalibrationRecord, ConcernKindRecord, ConcernRecord, CouplingOverride,
    GyroRecord, HAND_LENGTH_DEFINITION, ModelSpec, Provenance, ScalingMethod, SegmentLength, SegmentOverride,
};
pub use tenancy::{ApiKeyToken, Caller, Role, SecretDigest};

/// `patients/{uuid}`.
impl PatientId {
    pub fn parse_name(field: &str, name: &str) -> Result<PatientId, FieldError> {
        let id = name.strip_prefix("patients/").ok_or_else(|| {
            FieldError::new(
                field,
                "INVALID_NAME",
                format!("{name:?} is not a patient name (patients/{{id}})"),
            )
        })?;
        parse_uuid(field, id).map(PatientId::from_uuid)
    }

    pub fn name(&self) -> String {
        format!("patients/{self}")
    }
}

/// `patients/{uuid}/models/{version}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ModelVersionName {
    pub patient: PatientId,
    pub version: u32,
}

impl ModelVersionName {
    pub fn parse(field: &str, name: &str) -> Result<ModelVersionName, FieldError> {
        let bad = || {
            FieldError::new(
                field,
                "INVALID_NAME",
                format!("{name:?} is not a model version name (patients/{{id}}/models/{{version}})"),
            )
        };
        let (patient, version) = name.rsplit_once("/models/").ok_or_else(bad)?;
        let patient = PatientId::parse_name(field, patient)?;
        let version: u32 = version.parse().map_err(|_| bad())?;
        if version == 0 {
            return Err(bad());
        }
        Ok(ModelVersionName { patient, version })
    }

    pub fn name(&self) -> String {
        format!("patients/{}/models/{}", self.patient, self.version)
    }
}

/// `patients/{uuid}/recordings/{uuid}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RecordingName {
    pub patient: PatientId,
    pub recording: RecordingId,
}

impl RecordingName {
    pub fn parse(field: &str, name: &str) -> Result<RecordingName, FieldError> {
        let (patient, recording) = name.rsplit_once("/recordings/").ok_or_else(|| {
            FieldError::new(
                field,
                "INVALID_NAME",
                format!("{name:?} is not a recording name (patients/{{id}}/recordings/{{id}})"),
            )
        })?;
        Ok(RecordingName {
            patient: PatientId::parse_name(field, patient)?,
            recording: RecordingId::from_uuid(parse_uuid(field, recording)?),
        })
    }

    pub fn name(&self) -> String {
        format!("patients/{}/recordings/{}", self.patient, self.recording)
    }
}

/// `patients/{uuid}/sessions/{uuid}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SessionName {
    pub patient: PatientId,
    pub session: SessionId,
}

impl SessionName {
    pub fn parse(field: &str, name: &str) -> Result<SessionName, FieldError> {
        let (patient, session) = name.rsplit_once("/sessions/").ok_or_else(|| {
            FieldError::new(
                field,
                "INVALID_NAME",
                format!("{name:?} is not a session name (patients/{{id}}/sessions/{{id}})"),
            )
        })?;
        Ok(SessionName {
            patient: PatientId::parse_name(field, patient)?,
            session: SessionId::from_uuid(parse_uuid(field, session)?),
        })
    }

    pub fn name(&self) -> String {
        format!("patients/{}/sessions/{}", self.patient, self.session)
    }
}

/// The id of a resource name, spelled as the service writes it (lowercase, hyphenated), so that a
/// resource has exactly one name: `Uuid::try_parse` alone also takes upper case, braces,
/// `urn:uuid:` and no hyphens.
fn parse_uuid(field: &str, s: &str) -> Result<Uuid, FieldError> {
    let id = Uuid::try_parse(s).map_err(|_| FieldError::new(field, "INVALID_ID", format!("{s:?} is not a UUID")))?;
    if id.hyphenated().encode_lower(&mut Uuid::encode_buffer()) != s {
        return Err(FieldError::new(
            field,
            "INVALID_ID",
            format!("{s:?} is not written as this service writes ids (lowercase, hyphenated: {id})"),
        ));
    }
    Ok(id)
}

/// A client's idempotency key: a UUID when given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RequestId(Uuid);

impl RequestId {
    pub fn from_uuid(id: Uuid) -> RequestId {
        RequestId(id)
    }

    pub fn as_uuid(self) -> Uuid {
        self.0
    }

    /// Empty means no key.
    pub fn parse_optional(field: &str, s: &str) -> Result<Option<RequestId>, FieldError> {
        if s.is_empty() {
            return Ok(None);
        }
        Uuid::try_parse(s)
            .map(|u| Some(RequestId(u)))
            .map_err(|_| FieldError::new(field, "INVALID_REQUEST_ID", format!("{s:?} is not a UUID")))
    }
}

/// Which of a patient's hands the condition being treated affects (`None` where it is used:
/// not recorded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AffectedHands {
    Right,
    Left,
    Both,
}

impl AffectedHands {
    /// The hand whose TAM is the normal of a session of `graded`: the other hand, only when
    /// `graded` is the one affected hand. With both hands affected neither is a normal, and the
    /// unaffected hand is graded against the population normal (260 deg) like any healthy hand.
    pub fn tam_reference_for(affected: Option<AffectedHands>, graded: Side) -> Option<Side> {
        match (affected?, graded) {
            (AffectedHands::Right, Side::Right) => Some(Side::Left),
            (AffectedHands::Left, Side::Left) => Some(Side::Right),
            _ => None,
        }
    }
}

/// The clinic's pseudonymous reference: 1-64 characters of `[A-Za-z0-9._:-]`. The restricted
/// alphabet keeps names, dates of birth with slashes and free text out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClinicReference(String);

impl ClinicReference {
    pub const MAX_LEN: usize = 64;

    pub fn parse(field: &str, s: &str) -> Result<ClinicReference, FieldError> {
        if s.is_empty() || s.len() > Self::MAX_LEN {
            return Err(FieldError::new(
                field,
                "INVALID_CLINIC_REFERENCE",
                format!("must be 1-{} characters, got {}", Self::MAX_LEN, s.len()),
            ));
        }
        if let Some(c) = s
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-')))
        {
            return Err(FieldError::new(
                field,
                "INVALID_CLINIC_REFERENCE",
                format!("character {c:?} is not allowed (use letters, digits and . _ : -; no names)"),
            ));
        }
        Ok(ClinicReference(s.to_owned()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_print() {
        let id = Uuid::new_v4();
        let p = PatientId::parse_name("name", &format!("patients/{id}")).unwrap();
        assert_eq!(p.name(), format!("patients/{id}"));
        let v = ModelVersionName::parse("name", &format!("patients/{id}/models/3")).unwrap();
        assert_eq!((v.patient, v.version), (p, 3));
        assert_eq!(v.name(), format!("patients/{id}/models/3"));
        for bad in [
            "",
            "patients/",
            "patients/x",
            "people/1",
            &format!("patients/{id}/models/0"),
            &format!("patients/{id}/models/-1"),
        ] {
            assert!(ModelVersionName::parse("name", bad).is_err(), "{bad}");
        }
        assert!(PatientId::parse_name("name", "patients/not-a-uuid").is_err());
    }

    #[test]
    fn a_resource_has_one_name_other_spellings_of_its_id_are_refused() {
        let (id, session) = (Uuid::new_v4(), Uuid::new_v4());
        assert!(SessionName::parse("name", &format!("patients/{id}/sessions/{session}")).is_ok());
        let spellings = |u: Uuid| {
            [
                u.hyphenated().to_string().to_uppercase(),
                u.simple().to_string(),
                u.braced().to_string(),
                u.urn().to_string(),
            ]
        };
        for other in spellings(id) {
            let e = PatientId::parse_name("name", &format!("patients/{other}")).unwrap_err();
            assert_eq!((e.field.as_str(), e.code), ("name", "INVALID_ID"), "{other}");
        }
        for other in spellings(session) {
            let e = SessionName::parse("name", &format!("patients/{id}/sessions/{other}")).unwrap_err();
            assert_eq!((e.field.as_str(), e.code), ("name", "INVALID_ID"), "{other}");
        }
    }

    #[test]
    fn only_the_one_affected_hand_is_graded_against_the_other() {
        use AffectedHands::{Both, Left, Right};
        let reference = AffectedHands::tam_reference_for;
        assert_eq!(reference(Some(Right), Side::Right), Some(Side::Left));
        assert_eq!(reference(Some(Left), Side::Left), Some(Side::Right));
        // The unaffected hand, both hands affected, or not recorded: the population normal.
        for graded in [Side::Right, Side::Left] {
            assert_eq!(reference(Some(Both), graded), None);
            assert_eq!(reference(None, graded), None);
        }
        assert_eq!(reference(Some(Right), Side::Left), None);
        assert_eq!(reference(Some(Left), Side::Right), None);
    }

    #[test]
    fn clinic_references_are_pseudonymous_tokens() {
        assert!(ClinicReference::parse("f", "MRN-2024.0042").is_ok());
        for bad in ["", "John Smith", "a/b", &"x".repeat(65), "é"] {
            let e = ClinicReference::parse("patient.clinic_reference", bad).unwrap_err();
            assert_eq!(e.field, "patient.clinic_reference");
        }
    }

    #[test]
    fn request_ids_are_uuids_or_empty() {
        assert_eq!(RequestId::parse_optional("request_id", ""), Ok(None));
        assert!(
            RequestId::parse_optional("request_id", &Uuid::new_v4().to_string())
                .unwrap()
                .is_some()
        );
        let e = RequestId::parse_optional("request_id", "retry-1").unwrap_err();
        assert_eq!((e.field.as_str(), e.code), ("request_id", "INVALID_REQUEST_ID"));
    }
}
