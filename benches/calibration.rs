//! Calibration benchmarks: axis identification from 10,000 quaternion pairs, and the raw path
//! (two Madgwick filters, relative heading, identification and the gyroscope fit) from 10,000
//! raw samples, with the parts timed separately. `cargo bench --bench calibration`.
//! Targets: identification <= 2 ms, the Madgwick path <= 5 ms (medians).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "bench code: a panic is the failed run with its message"
)]

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use handmodel::calibration::gyro_hinge::fit_hinge_gyro;
use handmodel::calibration::identify::{
    IdentifyOptions, identify_axis, identify_axis_raw, madgwick_orientations, relative_heading,
};
use handmodel::calibration::synth::{RawOptions, SynthOptions, orientation_recording, raw_recording};
use nalgebra::{Unit, UnitQuaternion, Vector3};

const SAMPLES: usize = 10_000;

fn synth() -> SynthOptions {
    let mut o = SynthOptions::new(42, Unit::new_normalize(Vector3::new(0.998, 0.024, 0.061)));
    o.samples = SAMPLES;
    o.cycles = 30.0;
    o
}

fn identification(c: &mut Criterion) {
    let options = IdentifyOptions::default();
    let rec = orientation_recording(&synth());
    let mut g = c.benchmark_group("calibration");
    g.bench_function("identify_axis_10000_quaternion_pairs", |b| {
        b.iter(|| identify_axis(black_box(&rec), &options).expect("identifies"))
    });

    let raw = raw_recording(&synth(), &RawOptions::default());
    g.bench_function("identify_axis_raw_10000_samples", |b| {
        b.iter(|| identify_axis_raw(black_box(&raw), &options).expect("identifies"))
    });
    g.bench_function("madgwick_two_sensors_10000_samples", |b| {
        b.iter(|| {
            let p = madgwick_orientations(black_box(&raw.proximal), raw.sample_rate_hz, raw.madgwick_gain).unwrap();
            let d = madgwick_orientations(black_box(&raw.distal), raw.sample_rate_hz, raw.madgwick_gain).unwrap();
            (p, d)
        })
    });
    // The heading search alone, on filters without gyro bias (identify_axis_raw removes it first).
    let unbiased = raw_recording(
        &synth(),
        &RawOptions {
            gyro_bias_rad_s: 0.0,
            ..RawOptions::default()
        },
    );
    let p = madgwick_orientations(&unbiased.proximal, raw.sample_rate_hz, raw.madgwick_gain).unwrap();
    let d = madgwick_orientations(&unbiased.distal, raw.sample_rate_hz, raw.madgwick_gain).unwrap();
    let id = UnitQuaternion::identity();
    g.bench_function("relative_heading_10000_samples", |b| {
        b.iter(|| relative_heading(&unbiased.timestamps_s, black_box(&p), &d, &id, &id, 101).expect("observable"))
    });
    g.bench_function("gyro_hinge_fit_10000_samples", |b| {
        b.iter(|| {
            fit_hinge_gyro(
                black_box(&raw.proximal.gyro_rad_s[101..]),
                &raw.distal.gyro_rad_s[101..],
            )
        })
    });
    g.finish();
}

criterion_group!(benches, identification);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
