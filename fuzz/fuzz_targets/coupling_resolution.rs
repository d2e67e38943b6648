//! Arbitrary coupling rows -> `CouplingSet::custom(..).resolve()` and, when that resolves, a
//! model with the set as its circular preset. Nothing may panic; a model that builds must map
//! its coordinate centre to finite joint angles and a finite pose.
#![no_main]

use arbitrary::Arbitrary;
use handmodel::kinematics::{Coupling, CouplingSet, Finger, HandModel, JOINT_COUNT, JointId, Modality};
use libfuzzer_sys::fuzz_target;

/// A number: raw bits (NaN, infinities, huge values) or a small value in the accepted range.
#[derive(Arbitrary, Debug, Clone, Copy)]
enum Num {
    Raw(f64),
    Small(i8),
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
struct Row {
    child: u8,
    parent: u8,
    k: Num,
    b: Num,
}

#[derive(Arbitrary, Debug)]
struct Input {
    rows: Vec<Row>,
    /// Coordinate-bound overrides: joint, and `None` to remove the bound.
    bounds: Vec<(u8, Option<(Num, Num)>)>,
}

fn joint(i: u8) -> JointId {
    JointId::ALL[usize::from(i) % JOINT_COUNT]
}

fuzz_target!(|input: Input| {
    let couplings = input
        .rows
        .iter()
        .map(|r| Coupling {
            child: joint(r.child),
            parent: joint(r.parent),
            // Small: |K| <= 8 in steps of 1/16, |B| <= 3.2 rad (just past pi) in steps of 1/40.
            k: r.k.value(1.0 / 16.0),
            b: r.b.value(1.0 / 40.0),
        })
        .collect();
    let mut set = CouplingSet::custom(couplings);
    for (j, b) in &input.bounds {
        let b = b.map(|(lo, hi)| (lo.value(1.0 / 40.0), hi.value(1.0 / 40.0)));
        set = set.with_coordinate_bounds(joint(*j), b);
    }
    let Ok(resolved) = set.resolve() else {
        return;
    };
    let n = resolved.coordinates().len();
    assert!(n <= JOINT_COUNT);
    for j in JointId::ALL {
        let m = resolved.map(j);
        assert!(m.a.is_finite() && m.b.is_finite(), "{j}: non-finite map {m:?}");
        if let Some(c) = m.coordinate {
            assert!(c < n);
        }
        let _ = resolved.dependency(j);
    }
    let _ = resolved.matrix();

    let Ok(model) = HandModel::builder().couplings(Modality::Circular, set).build() else {
        return;
    };
    let m = model.modality(Modality::Circular);
    let centre = m.centre();
    assert_eq!(centre.len(), n);
    let theta = m
        .joint_angles(&centre)
        .unwrap_or_else(|e| panic!("centre {centre:?} of a built model is refused: {e}"));
    assert!(theta.0.iter().all(|t| t.is_finite()), "non-finite theta {theta:?}");
    let pose = model.forward(&theta);
    for f in Finger::ALL {
        let t = pose.tip(f).translation.vector;
        assert!(t.iter().all(|v| v.is_finite()), "{f} tip {t:?}");
        let _ = m.coordinates_of_finger(f);
    }
    let mut clamped = centre.clone();
    m.clamp(&mut clamped);
    assert_eq!(clamped, centre);
});
