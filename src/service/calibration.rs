//! The calibration use cases: store a recording (idempotent by request_id), read, list and delete
//! recordings, identify a joint axis from one (on a blocking worker), and apply an identification:
//! check it may be applied, build the base version with the joint's axis replaced and store it
//! through the model service (idempotent by request_id, also after the recording was deleted).

use nalgebra::Unit;

use super::error::{ServiceError, ServiceResult};
use super::models::{Change, ModelService, provenance, recorded_rules};
use crate::calibration::identify::{
    AxisEstimate, ConcernKind, IdentifyOptions, Quality, check_gyro_units, identify_axis, identify_axis_raw,
};
use crate::calibration::recording::RecordingSamples;
use crate::calibration::scaling::build_model_with_rules;
use crate::domain::{
    AxisOverride, CalibrationQuality, CalibrationRecord, Caller, ClinicId, ConcernKindRecord, ConcernRecord,
    GyroRecord, ModelVersionName, PatientId, RecordingName, RequestId,
};
use crate::kinematics::model::HandModel;
use crate::kinematics::rom::JointLimits;
use crate::kinematics::segment_frame::override_from_segment_axis;
use crate::kinematics::{JointId, Side};
use crate::store::{
    Created, ModelVersionRecord, NewModelVersion, NewRecording, RecordingCursor, RecordingRecord, RecordingRepository,
    StoreError,
};

/// The upload's fields that its checks name (as the api receives them: the samples of all
/// chunks, and each sensor's gyroscope readings of a raw recording).
pub const SAMPLES_FIELD: &str = "chunks";
const PROXIMAL_GYRO_FIELD: &str = "chunks[].raw[].proximal.gyro_rad_s";
const DISTAL_GYRO_FIELD: &str = "chunks[].raw[].distal.gyro_rad_s";

/// A recording to store, its samples assembled and each checked (finite, unit, time increasing).
#[derive(Debug, Clone, PartialEq)]
pub struct Upload {
    pub patient: PatientId,
    pub request_id: Option<RequestId>,
    pub joint: JointId,
    pub side: Side,
    pub samples: RecordingSamples,
}

/// What an ApplyCalibration asks for.
#[derive(Debug, Clone)]
pub struct Apply {
    pub recording: RecordingName,
    pub request_id: Option<RequestId>,
    pub changed_by: String,
    /// Set per joint by the service (`anatomical_limits_rad`) once the recording is loaded.
    pub options: IdentifyOptions,
    /// The version to calibrate; none: the patient's newest of the recording's side.
    pub base: Option<ModelVersionName>,
    /// Apply a POOR identification.
    pub accept_poor: bool,
    /// Apply an identification with an implausibility concern.
    pub accept_implausible: bool,
}

/// What ApplyCalibration's request overrode (in a version's provenance only).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Accepted {
    pub poor: bool,
    pub implausible: bool,
}

/// An identification of a stored recording.
#[derive(Debug, Clone)]
pub struct Identified {
    pub recording: RecordingRecord,
    pub estimate: AxisEstimate,
}

/// The answer of an ApplyCalibration.
#[derive(Debug, Clone)]
pub enum Applied {
    /// Identified by this call; the version it stored (or, for a retry whose recording is still
    /// there, the version the first call stored).
    Identified {
        version: ModelVersionRecord,
        joint: JointId,
        estimate: AxisEstimate,
        accepted: Accepted,
    },
    /// A retry whose recording was deleted after the first call made its version: that version
    /// and the identification it keeps (no trajectory: the samples may be gone).
    Replayed {
        version: ModelVersionRecord,
        kept: CalibrationRecord,
    },
}

impl Applied {
    /// The version the call made (or the first call made).
    pub fn version(&self) -> &ModelVersionRecord {
        match self {
            Applied::Identified { version, .. } | Applied::Replayed { version, .. } => version,
        }
    }
}

/// The calibration use cases over the recording repository and the model service.
#[derive(Clone, Copy)]
pub struct Calibrations<'a> {
    recordings: &'a dyn RecordingRepository,
    models: &'a ModelService,
}

impl<'a> Calibrations<'a> {
    pub fn new(recordings: &'a dyn RecordingRepository, models: &'a ModelService) -> Calibrations<'a> {
        Calibrations { recordings, models }
    }

    /// Stores a recording that can be identified at all: at least two samples, and gyroscope
    /// readings in rad/s. A retry with the same `request_id` answers the first call's recording.
    pub async fn upload(&self, caller: &Caller, upload: Upload) -> ServiceResult<Created<RecordingRecord>> {
        let Upload {
            patient,
            request_id,
            joint,
            side,
            samples,
        } = upload;
        if let RecordingSamples::Raw(r) = &samples {
            for (field, sensor) in [(PROXIMAL_GYRO_FIELD, &r.proximal), (DISTAL_GYRO_FIELD, &r.distal)] {
                check_gyro_units(field, &r.timestamps_s, &sensor.gyro_rad_s).map_err(ServiceError::RecordingUnfit)?;
            }
        }
        if samples.len() < 2 {
            return Err(ServiceError::field(
                SAMPLES_FIELD,
                "TOO_FEW_SAMPLES",
                format!("{} samples; at least 2", samples.len()),
            ));
        }
        let new = NewRecording { joint, side, samples };
        Ok(self
            .recordings
            .create_recording(caller, patient, new, request_id)
            .await?)
    }

    /// A recording's metadata (its samples are not read).
    pub async fn get(&self, clinic: ClinicId, name: RecordingName) -> ServiceResult<RecordingRecord> {
        Ok(self
            .recordings
            .get_recording(clinic, name.patient, name.recording)
            .await?)
    }

    /// The patient's recordings before `before`, newest first, at most `limit`.
    pub async fn list(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        before: Option<RecordingCursor>,
        limit: u32,
    ) -> ServiceResult<Vec<RecordingRecord>> {
        Ok(self.recordings.list_recordings(clinic, patient, before, limit).await?)
    }

    pub async fn delete(&self, caller: &Caller, name: RecordingName) -> ServiceResult<()> {
        Ok(self
            .recordings
            .delete_recording(caller, name.patient, name.recording)
            .await?)
    }

    /// The joint axis of a stored recording, judged against the joint's anatomical limits.
    pub async fn identify(
        &self,
        clinic: ClinicId,
        name: RecordingName,
        options: IdentifyOptions,
    ) -> ServiceResult<Identified> {
        let (recording, samples) = self
            .recordings
            .get_recording_samples(clinic, name.patient, name.recording)
            .await?;
        let estimate = identify(recording.joint, samples, options).await?;
        Ok(Identified { recording, estimate })
    }

    /// Identifies the recording's axis and stores the base version with that joint's axis
    /// replaced. A POOR identification needs `accept_poor`, an implausible one
    /// `accept_implausible`. A retry with the same `request_id` answers the first call's version,
    /// also when the recording was deleted since; a request_id that made something else is
    /// REQUEST_ID_REUSED.
    pub async fn apply(&self, caller: &Caller, apply: Apply) -> ServiceResult<Applied> {
        let clinic = caller.clinic;
        let Apply {
            recording: name,
            request_id,
            changed_by,
            options,
            base,
            accept_poor,
            accept_implausible,
        } = apply;
        if let Some(base) = base
            && base.patient != name.patient
        {
            return Err(ServiceError::field(
                "base_version",
                "PATIENT_MISMATCH",
                "names a version of another patient than the recording's",
            ));
        }
        let found = self
            .recordings
            .get_recording_samples(clinic, name.patient, name.recording)
            .await;
        let (record, samples) = match (found, request_id) {
            (Ok(found), _) => found,
            // A retry whose recording was deleted after the first call made its version: answer
            // what that call made (from the version's provenance).
            (Err(missing @ StoreError::RecordingNotFound { .. }), Some(id)) => {
                return self
                    .replayed_calibration(clinic, &name, id)
                    .await?
                    .ok_or(ServiceError::Store(missing));
            }
            (Err(e), _) => return Err(e.into()),
        };
        let base = match base {
            Some(b) => self.models.get(clinic, b).await?,
            None => self.models.latest(clinic, name.patient, record.side).await?,
        };
        if base.side != record.side {
            return Err(ServiceError::Precondition {
                field: "base_version".to_owned(),
                code: "SIDE_MISMATCH",
                reason: format!(
                    "the recording is of the {} hand, the version of the {}",
                    record.side.as_str(),
                    base.side.as_str()
                ),
            });
        }
        let joint = record.joint;
        let estimate = identify(joint, samples, options).await?;
        let accepted = check_applicable(&estimate, accept_poor, accept_implausible)?;
        let new = calibrated_version(base, &name, record.side, joint, &estimate, accepted, changed_by)?;
        let created = self
            .models
            .create_version(caller, name.patient, new, request_id)
            .await?;
        if let Some(id) = request_id {
            check_replay_is_of(&name, id, &created)?;
        }
        Ok(Applied::Identified {
            version: created.record,
            joint,
            estimate,
            accepted,
        })
    }

    /// The version the ApplyCalibration that `request_id` made from `recording` stored, if it
    /// made one, with the identification it keeps. A request_id that made something else is
    /// REQUEST_ID_REUSED.
    async fn replayed_calibration(
        &self,
        clinic: ClinicId,
        recording: &RecordingName,
        request_id: RequestId,
    ) -> ServiceResult<Option<Applied>> {
        let Some(first) = self
            .models
            .version_of_request(clinic, recording.patient, request_id)
            .await?
        else {
            return Ok(None);
        };
        match &first.provenance.calibration {
            Some(c) if c.recording == recording.name() => Ok(Some(Applied::Replayed {
                kept: c.clone(),
                version: first,
            })),
            Some(_) => Err(StoreError::RequestIdReused(request_id.as_uuid()).into()),
            // A CreateModelVersion's version, or a calibration stored before versions kept their
            // identification: nothing to answer from.
            None => Ok(None),
        }
    }
}

/// The joint's anatomical limits the range check uses: the default model's (rad).
fn anatomical_limits(joint: JointId) -> (f64, f64) {
    static LIMITS: std::sync::OnceLock<JointLimits> = std::sync::OnceLock::new();
    LIMITS
        .get_or_init(|| HandModel::default_median_male().limits().clone())
        .anatomical[joint.index()]
}

/// Identification of the joint's recording off the async workers (10,000 samples take
/// milliseconds), against the joint's anatomical limits.
async fn identify(joint: JointId, samples: RecordingSamples, options: IdentifyOptions) -> ServiceResult<AxisEstimate> {
    let options = IdentifyOptions {
        anatomical_limits_rad: Some(anatomical_limits(joint)),
        ..options
    };
    on_worker("identification task", move || match &samples {
        RecordingSamples::Orientation(r) => identify_axis(r, &options),
        RecordingSamples::Raw(r) => identify_axis_raw(r, &options),
    })
    .await?
    .map_err(ServiceError::RecordingUnfit)
}

/// Runs `f` on a blocking worker; a worker that panicked is an internal error named `what`.
async fn on_worker<T: Send + 'static>(what: &'static str, f: impl FnOnce() -> T + Send + 'static) -> ServiceResult<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ServiceError::internal(what, e))
}

/// Whether ApplyCalibration may apply `e`: a POOR verdict needs `accept_poor`, an implausibility
/// concern `accept_implausible`. Returns which of them the application needed.
fn check_applicable(e: &AxisEstimate, accept_poor: bool, accept_implausible: bool) -> ServiceResult<Accepted> {
    let poor = e.quality == Quality::Poor;
    if poor && !accept_poor {
        return Err(ServiceError::Precondition {
            field: "accept_poor".to_owned(),
            code: "CALIBRATION_POOR",
            reason: format!(
                "the identification is POOR (95 % axis uncertainty {:.1} deg, more than {:.0} deg); record again, or set accept_poor to apply it anyway",
                e.axis_uncertainty_95_rad.to_degrees(),
                crate::calibration::quality::ACCEPTABLE_MAX_UNCERTAINTY_RAD.to_degrees()
            ),
        });
    }
    let implausible = e.concerns.iter().find(|c| c.kind.is_implausibility());
    if let Some(c) = implausible
        && !accept_implausible
    {
        return Err(ServiceError::Precondition {
            field: "accept_implausible".to_owned(),
            code: match c.kind {
                ConcernKind::AxisFarFromDefault => "AXIS_FAR_FROM_DEFAULT",
                // Only implausibilities get here; the estimators' disagreement is not one.
                ConcernKind::RangeBeyondLimits | ConcernKind::EstimatorsDisagree => "RANGE_BEYOND_LIMITS",
            },
            reason: format!("{}; set accept_implausible to apply it anyway", c.message),
        });
    }
    Ok(Accepted {
        poor,
        implausible: implausible.is_some(),
    })
}

/// A replayed create must be this call's: a version that keeps a calibration of another
/// recording was made by another call with the same request_id.
fn check_replay_is_of(
    recording: &RecordingName,
    request_id: RequestId,
    created: &Created<ModelVersionRecord>,
) -> ServiceResult<()> {
    if !created.replayed {
        return Ok(());
    }
    match &created.record.provenance.calibration {
        Some(c) if c.recording != recording.name() => Err(StoreError::RequestIdReused(request_id.as_uuid()).into()),
        _ => Ok(()),
    }
}

/// The base version with `joint`'s axis replaced by the identified one (given in the proximal
/// segment frame of a `side` hand), built by the base's geometry rules, with its provenance.
fn calibrated_version(
    base: ModelVersionRecord,
    recording: &RecordingName,
    side: Side,
    joint: JointId,
    estimate: &AxisEstimate,
    accepted: Accepted,
    changed_by: String,
) -> ServiceResult<NewModelVersion> {
    // The new version keeps the base's geometry rules: only this joint's axis changes.
    let rules = recorded_rules(&base.provenance)?;
    let mut spec = base.spec;
    spec.axis_overrides.retain(|o| o.joint != joint);
    let mut right = spec.clone();
    right.side = Side::Right;
    let (right_model, _) =
        build_model_with_rules(&right, rules).map_err(|e| ServiceError::CorruptModel(e.to_string()))?;
    let local = override_from_segment_axis(&right_model, joint, side, &estimate.axis)
        .map_err(|e| ServiceError::CorruptModel(e.to_string()))?;
    spec.axis_overrides.push(AxisOverride {
        joint,
        axis: local.into(),
    });
    let (_, segments) = build_model_with_rules(&spec, rules).map_err(|e| ServiceError::Precondition {
        field: "recording".to_owned(),
        code: "AXIS_NOT_APPLICABLE",
        reason: format!("the identified axis does not fit the model: {}", e.field),
    })?;
    let change = Change {
        changed_by,
        reason: format!(
            "calibration of {} from {} on version {} (axis {:.4}, {:.4}, {:.4} in the segment frame)",
            joint.name(),
            recording.name(),
            base.version,
            estimate.axis.x,
            estimate.axis.y,
            estimate.axis.z
        ),
    };
    let calibration = calibration_record(recording, joint, estimate, accepted);
    let provenance = provenance(&spec, segments, rules, change, Some(calibration));
    Ok(NewModelVersion { spec, provenance })
}

fn axis_array(v: &Unit<nalgebra::Vector3<f64>>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// What a calibration version keeps of its identification (all but the trajectory).
fn calibration_record(name: &RecordingName, joint: JointId, e: &AxisEstimate, accepted: Accepted) -> CalibrationRecord {
    CalibrationRecord {
        recording: name.name(),
        joint,
        axis: axis_array(&e.axis),
        spread_max_rad: e.spread_max_rad,
        spread_rms_rad: e.spread_rms_rad,
        angle_min_rad: e.angle_min_rad,
        angle_max_rad: e.angle_max_rad,
        samples_used: e.samples_used as u64,
        samples_dropped: e.samples_dropped as u64,
        quality: match e.quality {
            Quality::Good => CalibrationQuality::Good,
            Quality::Acceptable => CalibrationQuality::Acceptable,
            Quality::Poor => CalibrationQuality::Poor,
        },
        gyro: e.gyro.as_ref().map(|g| GyroRecord {
            axis: axis_array(&g.axis),
            residual_rms_rad_s: g.residual_rms_rad_s,
            agreement_rad: g.agreement_rad,
            proximal_via_orientation: g.proximal_via_orientation,
            sigma_rad: g.sigma_rad,
            starts: g.starts as u32,
        }),
        axis_uncertainty_95_rad: e.axis_uncertainty_95_rad,
        spread_noise_95_rad: e.spread_noise_95_rad,
        concerns: e
            .concerns
            .iter()
            .map(|c| ConcernRecord {
                kind: match c.kind {
                    ConcernKind::EstimatorsDisagree => ConcernKindRecord::EstimatorsDisagree,
                    ConcernKind::AxisFarFromDefault => ConcernKindRecord::AxisFarFromDefault,
                    ConcernKind::RangeBeyondLimits => ConcernKindRecord::RangeBeyondLimits,
                },
                message: c.message.clone(),
            })
            .collect(),
        accepted_poor: accepted.poor,
        accepted_implausible: accepted.implausible,
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use nalgebra::Vector3;

    use super::*;
    use crate::calibration::synth::{SynthOptions, orientation_recording};
    use crate::domain::{AffectedHands, HandLength, ModelSpec};
    use crate::kinematics::segment_frame::segment_frame;
    use crate::service::test_support::{fresh_store, new_clinic, new_patient, spec_185};
    use crate::store::sqlite::SqliteStore;

    const JOINT: JointId = JointId::IndexPIP;

    struct Fixture {
        _dir: tempfile::TempDir,
        store: Arc<SqliteStore>,
        models: ModelService,
        caller: Caller,
        patient: PatientId,
    }

    impl Fixture {
        fn service(&self) -> Calibrations<'_> {
            Calibrations::new(self.store.as_ref(), &self.models)
        }
    }

    /// The use cases over a fresh SQLite store in a temp dir, with one clinic and one patient
    /// who has a right-hand model (version 1).
    async fn fixture() -> Fixture {
        let (dir, store) = fresh_store().await;
        let caller = new_clinic(&store, "North").await;
        let patient = new_patient(&store, &caller, Some(Side::Right), Some(AffectedHands::Right)).await;
        let models = ModelService::new(store.clone(), 16);
        models
            .create(&caller, patient, spec_185(Side::Right), Change::default(), None)
            .await
            .expect("base version");
        Fixture {
            _dir: dir,
            store,
            models,
            caller,
            patient,
        }
    }

    /// The PIP axis Zhu et al. identified, in the proximal segment frame.
    fn pip_axis() -> Unit<Vector3<f64>> {
        Unit::new_normalize(Vector3::new(0.998, 0.024, 0.061))
    }

    fn upload_of(f: &Fixture, options: &SynthOptions, request_id: Option<u128>) -> Upload {
        Upload {
            patient: f.patient,
            request_id: request_id.map(|r| RequestId::from_uuid(uuid::Uuid::from_u128(r))),
            joint: JOINT,
            side: Side::Right,
            samples: RecordingSamples::Orientation(orientation_recording(options)),
        }
    }

    async fn stored(f: &Fixture, options: &SynthOptions) -> RecordingName {
        let created = f
            .service()
            .upload(&f.caller, upload_of(f, options, None))
            .await
            .expect("stored");
        RecordingName {
            patient: f.patient,
            recording: created.record.id,
        }
    }

    /// The api's defaults.
    fn options() -> IdentifyOptions {
        IdentifyOptions {
            static_s: 1.0,
            min_angle_rad: 5f64.to_radians(),
            default_axis: Unit::new_unchecked(Vector3::x()),
            reference_angle_rad: None,
            anatomical_limits_rad: None,
        }
    }

    fn apply_of(recording: RecordingName, request_id: Option<u128>) -> Apply {
        Apply {
            recording,
            request_id: request_id.map(|r| RequestId::from_uuid(uuid::Uuid::from_u128(r))),
            changed_by: "therapist".to_owned(),
            options: options(),
            base: None,
            accept_poor: false,
            accept_implausible: false,
        }
    }

    fn assert_precondition(e: &ServiceError, want_field: &str, want_code: &str) {
        assert!(
            matches!(e, ServiceError::Precondition { field, code, .. } if field == want_field && *code == want_code),
            "{e:?}"
        );
    }

    #[tokio::test]
    async fn an_upload_is_stored_once_per_request_id() {
        let f = fixture().await;
        let synth = SynthOptions::new(1, pip_axis());
        let first = f
            .service()
            .upload(&f.caller, upload_of(&f, &synth, Some(5)))
            .await
            .expect("stored");
        assert!(!first.replayed);
        assert_eq!((first.record.joint, first.record.side), (JOINT, Side::Right));
        assert_eq!(first.record.sample_count, 1000);
        let again = f
            .service()
            .upload(&f.caller, upload_of(&f, &synth, Some(5)))
            .await
            .expect("replayed");
        assert!(again.replayed);
        assert_eq!(again.record, first.record);
        let listed = f
            .service()
            .list(f.caller.clinic, f.patient, None, 10)
            .await
            .expect("listed");
        assert_eq!(listed, vec![first.record.clone()]);
        let name = RecordingName {
            patient: f.patient,
            recording: first.record.id,
        };
        assert_eq!(
            f.service().get(f.caller.clinic, name).await.expect("read"),
            first.record
        );
        // One sample cannot be identified.
        let mut one = upload_of(&f, &synth, None);
        if let RecordingSamples::Orientation(r) = &mut one.samples {
            r.timestamps_s.truncate(1);
            r.proximal.truncate(1);
            r.distal.truncate(1);
        }
        let e = f.service().upload(&f.caller, one).await.expect_err("too few");
        assert!(
            matches!(&e, ServiceError::Field(fe) if fe.field == SAMPLES_FIELD && fe.code == "TOO_FEW_SAMPLES"),
            "{e:?}"
        );
        f.service().delete(&f.caller, name).await.expect("deleted");
        let e = f.service().get(f.caller.clinic, name).await.expect_err("gone");
        assert!(
            matches!(e, ServiceError::Store(StoreError::RecordingNotFound { .. })),
            "{e:?}"
        );
    }

    #[tokio::test]
    async fn identify_finds_the_axis_of_a_synthetic_recording() {
        let f = fixture().await;
        let name = stored(&f, &SynthOptions::new(2, pip_axis())).await;
        let Identified { recording, estimate } = f
            .service()
            .identify(f.caller.clinic, name, options())
            .await
            .expect("identified");
        assert_eq!(recording.joint, JOINT);
        let error = estimate.axis.dot(&pip_axis()).clamp(-1.0, 1.0).acos();
        assert!(error < 2f64.to_radians(), "{} deg off", error.to_degrees());
        assert_eq!(estimate.quality, Quality::Good);
        assert!(estimate.concerns.is_empty(), "{:?}", estimate.concerns);
    }

    #[tokio::test]
    async fn apply_stores_a_version_turning_about_the_identified_axis_and_a_replay_answers_it() {
        let f = fixture().await;
        let clinic = f.caller.clinic;
        let name = stored(&f, &SynthOptions::new(3, pip_axis())).await;
        let applied = f
            .service()
            .apply(&f.caller, apply_of(name, Some(9)))
            .await
            .expect("applied");
        let Applied::Identified {
            version,
            joint,
            estimate,
            accepted,
        } = &applied
        else {
            panic!("identified by this call: {applied:?}");
        };
        assert_eq!((version.version, *joint, *accepted), (2, JOINT, Accepted::default()));
        let kept = version.provenance.calibration.as_ref().expect("identification kept");
        assert_eq!(kept.recording, name.name());
        assert_eq!(kept.axis, [estimate.axis.x, estimate.axis.y, estimate.axis.z]);
        assert!(
            version.provenance.reason.contains("on version 1"),
            "{}",
            version.provenance.reason
        );
        // The new version's joint turns about the identified axis in the base's segment frame.
        let at = |v| ModelVersionName {
            patient: f.patient,
            version: v,
        };
        let base = f.models.load(clinic, at(1)).await.expect("base");
        let calibrated = f.models.load(clinic, at(2)).await.expect("calibrated");
        let i = JOINT.position_in_chain();
        let in_hand = calibrated.model.chain(JOINT.finger()).neutral_axis(i).0;
        let in_segment = segment_frame(&base.model, JOINT).expect("frame").transpose() * in_hand;
        assert!(
            (in_segment - estimate.axis.into_inner()).norm() < 1e-9,
            "{in_segment:?} against {:?}",
            estimate.axis
        );
        // A retry answers the same version and stores nothing.
        let again = f
            .service()
            .apply(&f.caller, apply_of(name, Some(9)))
            .await
            .expect("replayed");
        assert_eq!(again.version(), version);
        // Also once the recording is gone: from what the version keeps.
        f.service().delete(&f.caller, name).await.expect("deleted");
        let replayed = f
            .service()
            .apply(&f.caller, apply_of(name, Some(9)))
            .await
            .expect("replayed");
        let Applied::Replayed {
            version: first,
            kept: from,
        } = &replayed
        else {
            panic!("replayed from the version: {replayed:?}");
        };
        assert_eq!((first, from), (version, kept));
        let all = f.models.list(clinic, f.patient, None, None, 10).await.expect("listed");
        assert_eq!(all.len(), 2);
        // Without a request_id the deleted recording is not found.
        let e = f
            .service()
            .apply(&f.caller, apply_of(name, None))
            .await
            .expect_err("gone");
        assert!(
            matches!(e, ServiceError::Store(StoreError::RecordingNotFound { .. })),
            "{e:?}"
        );
    }

    #[tokio::test]
    async fn a_request_id_of_another_calibration_is_reused() {
        let f = fixture().await;
        let first = stored(&f, &SynthOptions::new(4, pip_axis())).await;
        let second = stored(&f, &SynthOptions::new(5, pip_axis())).await;
        f.service()
            .apply(&f.caller, apply_of(first, Some(11)))
            .await
            .expect("applied");
        let e = f
            .service()
            .apply(&f.caller, apply_of(second, Some(11)))
            .await
            .expect_err("another recording");
        assert!(
            matches!(e, ServiceError::Store(StoreError::RequestIdReused(_))),
            "{e:?}"
        );
    }

    #[tokio::test]
    async fn poor_and_implausible_estimates_are_applied_only_when_accepted() {
        let f = fixture().await;
        let clinic = f.caller.clinic;
        let mut poor = SynthOptions::new(81, pip_axis());
        poor.samples = 400;
        poor.range_rad = 20f64.to_radians();
        poor.orientation_noise_rad = 4f64.to_radians();
        let poor = stored(&f, &poor).await;
        let e = f
            .service()
            .apply(&f.caller, apply_of(poor, None))
            .await
            .expect_err("poor");
        assert_precondition(&e, "accept_poor", "CALIBRATION_POOR");
        let mut accepting = apply_of(poor, None);
        accepting.accept_poor = true;
        let applied = f.service().apply(&f.caller, accepting).await.expect("accepted");
        let kept = applied.version().provenance.calibration.as_ref().expect("kept");
        assert!(kept.accepted_poor && !kept.accepted_implausible, "{kept:?}");

        let tilted = Unit::new_normalize(Vector3::new(60f64.to_radians().cos(), 60f64.to_radians().sin(), 0.0));
        let far = stored(&f, &SynthOptions::new(83, tilted)).await;
        let e = f
            .service()
            .apply(&f.caller, apply_of(far, None))
            .await
            .expect_err("far");
        assert_precondition(&e, "accept_implausible", "AXIS_FAR_FROM_DEFAULT");
        let mut accepting = apply_of(far, None);
        accepting.accept_implausible = true;
        let applied = f.service().apply(&f.caller, accepting).await.expect("accepted");
        let kept = applied.version().provenance.calibration.as_ref().expect("kept");
        assert!(kept.accepted_implausible, "{kept:?}");
        // Only the two accepted calls stored a version.
        let all = f.models.list(clinic, f.patient, None, None, 10).await.expect("listed");
        assert_eq!(all.iter().map(|v| v.version).collect::<Vec<_>>(), vec![3, 2, 1]);
    }

    #[tokio::test]
    async fn a_base_of_another_patient_or_side_is_refused() {
        let f = fixture().await;
        let name = stored(&f, &SynthOptions::new(6, pip_axis())).await;
        let mut other = apply_of(name, None);
        other.base = Some(ModelVersionName {
            patient: PatientId::from_uuid(uuid::Uuid::from_u128(3)),
            version: 1,
        });
        let e = f.service().apply(&f.caller, other).await.expect_err("another patient");
        assert!(
            matches!(&e, ServiceError::Field(fe) if fe.field == "base_version" && fe.code == "PATIENT_MISMATCH"),
            "{e:?}"
        );
        let spec = ModelSpec::from_hand_length(
            Side::Left,
            HandLength::parse("hand_length_m", 0.18).expect("a valid hand length"),
        );
        let left = f
            .models
            .create(&f.caller, f.patient, spec, Change::default(), None)
            .await
            .expect("left");
        let mut on_left = apply_of(name, None);
        on_left.base = Some(ModelVersionName {
            patient: f.patient,
            version: left.version,
        });
        let e = f.service().apply(&f.caller, on_left).await.expect_err("other side");
        assert_precondition(&e, "base_version", "SIDE_MISMATCH");
    }

    #[tokio::test]
    async fn another_clinic_never_sees_the_recording() {
        let f = fixture().await;
        let name = stored(&f, &SynthOptions::new(7, pip_axis())).await;
        let stranger = new_clinic(&f.store, "South").await;
        let not_found = |e: ServiceError| {
            assert!(
                matches!(
                    e,
                    ServiceError::Store(StoreError::PatientNotFound(_) | StoreError::RecordingNotFound { .. })
                ),
                "{e:?}"
            );
        };
        let s = f.service();
        not_found(s.get(stranger.clinic, name).await.expect_err("get"));
        not_found(
            s.identify(stranger.clinic, name, options())
                .await
                .expect_err("identify"),
        );
        not_found(s.apply(&stranger, apply_of(name, None)).await.expect_err("apply"));
        not_found(
            s.apply(&stranger, apply_of(name, Some(13)))
                .await
                .expect_err("apply replay"),
        );
        not_found(s.delete(&stranger, name).await.expect_err("delete"));
        let listed = s.list(stranger.clinic, f.patient, None, 10).await;
        match listed {
            Ok(rows) => assert!(rows.is_empty(), "{rows:?}"),
            Err(e) => not_found(e),
        }
        // Still there for its own clinic.
        s.get(f.caller.clinic, name).await.expect("own clinic");
    }

    #[tokio::test]
    async fn a_panicking_worker_is_an_internal_error() {
        let e = on_worker("test task", || -> u32 { panic!("on purpose") })
            .await
            .expect_err("panicked");
        assert!(matches!(&e, ServiceError::Internal { what: "test task", .. }), "{e:?}");
    }
}
