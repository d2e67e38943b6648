//! Arbitrary bytes -> prost `handmodel.v1.ModelSpec` -> `api::convert::model_spec` (the
//! service's field validation) -> `calibration::scaling::build_model`. Nothing may panic.
#![no_main]

use handmodel::kinematics::{Finger, Modality};
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    let Ok(msg) = handmodel::proto::ModelSpec::decode(data) else {
        return;
    };
    let Ok(spec) = handmodel::api::convert::model_spec("spec", Some(&msg)) else {
        return;
    };
    // The domain spec converts back to proto without panicking.
    let _ = handmodel::api::convert::model_spec_to_proto(&spec);
    let Ok((model, segments)) = handmodel::calibration::scaling::build_model(&spec) else {
        return;
    };
    assert!(
        segments.iter().all(|s| s.length_m.is_finite() && s.length_m > 0.0),
        "{segments:?}"
    );
    for modality in Modality::ALL {
        let m = model.modality(modality);
        let centre = m.centre();
        let theta = m
            .joint_angles(&centre)
            .unwrap_or_else(|e| panic!("{modality}: centre {centre:?} of a built model is refused: {e}"));
        let pose = model.forward(&theta);
        for f in Finger::ALL {
            let t = pose.tip(f).translation.vector;
            assert!(t.iter().all(|v| v.is_finite()), "{modality} {f} tip {t:?}");
        }
    }
});
