//! What the service tests share: a fresh SQLite store in a temp dir, a caller of a clinic, a
//! patient, a model spec.

use std::sync::Arc;

use crate::domain::{AffectedHands, ApiKeyId, Caller, ClinicId, HandLength, ModelSpec, PatientId, Role};
use crate::kinematics::Side;
use crate::store::sqlite::SqliteStore;
use crate::store::{NewPatient, PatientRepository, TenancyRepository};

/// A fresh store; the directory lives as long as the returned guard.
pub(crate) async fn fresh_store() -> (tempfile::TempDir, Arc<SqliteStore>) {
    let dir = tempfile::tempdir().expect("temp dir");
    let store = SqliteStore::open(&dir.path().join("service.db")).await.expect("opens");
    (dir, Arc::new(store))
}

/// A read-write caller of `clinic`.
pub(crate) fn caller_of(clinic: ClinicId) -> Caller {
    Caller {
        clinic,
        key: ApiKeyId::from_uuid(uuid::Uuid::from_u128(7)),
        role: Role::ReadWrite,
        method: "Test",
    }
}

/// A new clinic and a read-write caller of it.
pub(crate) async fn new_clinic(store: &SqliteStore, name: &str) -> Caller {
    caller_of(store.create_clinic(name).await.expect("clinic").id)
}

/// Patient "P-1" of the caller's clinic.
pub(crate) async fn new_patient(
    store: &SqliteStore,
    caller: &Caller,
    dominant_side: Option<Side>,
    affected_hands: Option<AffectedHands>,
) -> PatientId {
    let new = NewPatient {
        clinic_reference: "P-1".to_owned(),
        dominant_side,
        affected_hands,
    };
    store
        .create_patient(caller, new, None)
        .await
        .expect("patient")
        .record
        .id
}

/// The uniformly scaled model of a 185 mm hand.
pub(crate) fn spec_185(side: Side) -> ModelSpec {
    ModelSpec::from_hand_length(
        side,
        HandLength::parse("hand_length_m", 0.185).expect("a valid hand length"),
    )
}
