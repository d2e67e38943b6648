//! FK/IK of the default model with arbitrary inputs. The service's request validation
//! (`api::kinematics::fk_input`) is private, so this drives the public library calls the service
//! makes: `ModalityModel::check` / `joint_angles` / `clamp`, `HandModel::forward` and
//! `HandModel::inverse` with arbitrary targets, seeds and options. Nothing may panic; an Ok
//! answer is finite and within the modality's bounds.
#![no_main]

use std::sync::OnceLock;

use arbitrary::Arbitrary;
use handmodel::kinematics::{Finger, HandModel, IkOptions, IkTarget, Modality};
use libfuzzer_sys::fuzz_target;
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// A number: raw bits, or a value of `Small * scale` near the interesting range.
#[derive(Arbitrary, Debug, Clone, Copy)]
enum Num {
    Raw(f64),
    Small(i16),
}

impl Num {
    fn value(self, scale: f64) -> f64 {
        match self {
            Num::Raw(v) => v,
            Num::Small(v) => f64::from(v) * scale,
        }
    }
}

#[derive(Arbitrary, Debug)]
enum Orientation {
    None,
    /// Normalised (a zero quaternion gives NaN, which must be refused).
    Quaternion([Num; 4]),
    /// Any matrix, orthonormal or not.
    Matrix([Num; 9]),
}

#[derive(Arbitrary, Debug)]
struct Target {
    finger: u8,
    position: [Num; 3],
    orientation: Orientation,
}

#[derive(Arbitrary, Debug)]
struct Input {
    modality: u8,
    q: Vec<Num>,
    /// Make `q` the modality's length (padding with the centre) so the range checks are reached.
    fit_length: bool,
    targets: Vec<Target>,
    seed: Option<Vec<Num>>,
    tolerances: [Num; 3],
    max_iterations: u16,
    max_restarts: u8,
}

const ANGLE: f64 = 1.0 / 8000.0; // Small: +/- 4.1 rad
const METRE: f64 = 1.0 / 100_000.0; // Small: +/- 0.33 m

fn model() -> &'static HandModel {
    static MODEL: OnceLock<HandModel> = OnceLock::new();
    MODEL.get_or_init(HandModel::default_median_male)
}

fn finite_pose(model: &HandModel, theta: &handmodel::kinematics::JointAngles) {
    let pose = model.forward(theta);
    for f in Finger::ALL {
        let t = pose.tip(f).translation.vector;
        assert!(t.iter().all(|v| v.is_finite()), "{f} tip {t:?} for {theta:?}");
    }
}

fuzz_target!(|input: Input| {
    let model = model();
    let modality = Modality::ALL[usize::from(input.modality) % Modality::ALL.len()];
    let m = model.modality(modality);
    let n = m.bounds().len();

    // Forward kinematics.
    let mut q: Vec<f64> = input.q.iter().map(|v| v.value(ANGLE)).collect();
    if input.fit_length {
        let centre = m.centre();
        q.resize(n, 0.0);
        for (v, c) in q.iter_mut().zip(centre).skip(input.q.len()) {
            *v = c;
        }
    }
    let checked = m.check(&q);
    match m.joint_angles(&q) {
        Ok(theta) => {
            assert!(checked.is_ok());
            assert_eq!(q.len(), n);
            assert!(q.iter().zip(m.bounds()).all(|(v, b)| b.contains(*v)), "{q:?}");
            assert!(theta.0.iter().all(|t| t.is_finite()), "{theta:?}");
            finite_pose(model, &theta);
        }
        Err(_) => assert!(checked.is_err()),
    }
    if q.len() == n {
        let mut clamped = q.clone();
        m.clamp(&mut clamped);
        // NaN goes to the lower bound, everything else into the bounds.
        m.joint_angles(&clamped)
            .unwrap_or_else(|e| panic!("clamped {clamped:?} (from {q:?}) refused: {e}"));
    }

    // Inverse kinematics.
    let targets: Vec<IkTarget> = input
        .targets
        .iter()
        .take(6)
        .map(|t| {
            let finger = Finger::ALL[usize::from(t.finger) % Finger::ALL.len()];
            let p = t.position.map(|v| v.value(METRE));
            let orientation = match &t.orientation {
                Orientation::None => None,
                Orientation::Quaternion(w) => {
                    let [w, i, j, k] = w.map(|v| v.value(1.0 / 1000.0));
                    Some(UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k)).to_rotation_matrix())
                }
                Orientation::Matrix(e) => Some(Rotation3::from_matrix_unchecked(Matrix3::from_iterator(
                    e.iter().map(|v| v.value(1.0 / 1000.0)),
                ))),
            };
            IkTarget {
                finger,
                position: Vector3::new(p[0], p[1], p[2]),
                orientation,
            }
        })
        .collect();
    let seed: Option<Vec<f64>> = input.seed.as_ref().map(|s| s.iter().map(|v| v.value(ANGLE)).collect());
    let [pt, ot, ow] = input.tolerances.map(|v| v.value(1e-6));
    let options = IkOptions {
        position_tolerance: pt,
        orientation_tolerance: ot,
        orientation_weight: ow,
        // Bounded so that a run measures correctness, not patience.
        max_iterations: u32::from(input.max_iterations % 300),
        max_restarts: u32::from(input.max_restarts % 10),
    };
    if let Ok(sol) = model.inverse(modality, &targets, seed.as_deref(), &options) {
        assert_eq!(sol.len, n);
        let q = sol.q();
        assert!(
            q.iter().zip(m.bounds()).all(|(v, b)| b.contains(*v)),
            "IK q out of bounds: {q:?}"
        );
        assert!(sol.theta.0.iter().all(|t| t.is_finite()), "{sol:?}");
        // Known finding (README, Fuzzing): when the cost overflows at every start (a finite but
        // absurd target, |p| >~ 1e154 m; or a huge orientation weight with an oriented target),
        // the solver answers Ok(BestEffort) with the centre and infinite placeholder residuals.
        // The residual check stays for everything short of those overflows.
        let oriented = targets.iter().any(|t| t.orientation.is_some());
        let absurd = targets.iter().any(|t| t.position.norm() > 1e100) || (oriented && ow > 1e100);
        assert!(
            absurd
                || sol.position_residual.is_finite()
                    && sol.position_residual >= 0.0
                    && sol.orientation_residual.is_finite()
                    && sol.orientation_residual >= 0.0,
            "{sol:?}"
        );
        let theta = m.joint_angles(q).unwrap_or_else(|e| panic!("IK q {q:?} refused: {e}"));
        assert_eq!(theta, sol.theta);
        finite_pose(model, &theta);
    }
});
