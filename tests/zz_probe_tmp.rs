use handmodel::calibration::identify::*;
use handmodel::calibration::synth::*;
use nalgebra::*;
#[test]
fn probe() {
    let axis = Unit::new_normalize(Vector3::new(0.998, 0.024, 0.061));
    for seed in 0..6u64 {
        for wander in [0.0, 2.0f64] {
            let mut o = SynthOptions::new(seed, axis);
            o.wander_rad = wander.to_radians();
            let r = raw_recording(&o, &RawOptions::default());
            let e = identify_axis_raw(&r, &IdentifyOptions::default());
            println!("seed {seed} wander {wander}: {:?}", e.map(|e| (e.axis, e.gyro.map(|g| g.agreement_rad))).map_err(|e| e.to_string()));
        }
    }
}
