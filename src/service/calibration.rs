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
            .create_recording(caller, patient, new, request_id.map(|r| r.0))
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
            Some(_) => Err(StoreError::RequestIdReused(request_id.0).into()),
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
        Some(c) if c.recording != recording.name() => Err(StoreError::RequestIdReused(request_id.0).into()),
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
