//! Session benchmarks of the pure parts: the metrics of a 30-minute 100 Hz session (180,000
//! samples x 24 joints), IMU orientations to joint angles for one sample, and progress series
//! over 100 sessions. `cargo bench --bench sessions`. The end-to-end figures over gRPC (ingest,
//! close, progress) come from `scripts/sessionload.sh`.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "bench code: a panic is the failed run with its message"
)]

use std::f64::consts::PI;
use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use handmodel::kinematics::{Finger, HandModel, JOINT_COUNT, JointId, Modality};
use handmodel::progress::{MetricSelector, SessionMetrics, SessionPoint, build_series};
use handmodel::sessions::imu::{ImuLayout, Segment};
use handmodel::sessions::metrics::{MetricsContext, SessionSamples, compute_metrics};
use nalgebra::UnitQuaternion;

/// Ten fist closures a minute for 30 minutes at 100 Hz, every joint moving within its limits.
fn thirty_minutes(model: &HandModel) -> (Vec<f64>, Vec<f64>) {
    let n = 180_000;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / 100.0).collect();
    let mut joints = Vec::with_capacity(n * JOINT_COUNT);
    for &ti in &t {
        let phase = 0.5 * (1.0 - (2.0 * PI * ti / 6.0).cos());
        for j in JointId::ALL {
            let (lo, hi) = model.limits().anatomical[j.index()];
            joints.push(lo + 0.1 * (hi - lo) + 0.8 * (hi - lo) * phase);
        }
    }
    (t, joints)
}

fn metrics(c: &mut Criterion) {
    let model = HandModel::default_median_male();
    let (t, joints) = thirty_minutes(&model);
    let flags = vec![0u32; t.len()];
    let ctx = MetricsContext {
        model: &model,
        modality: Modality::Circular,
        measured: (1u32 << JOINT_COUNT) - 1,
    };
    let samples = SessionSamples {
        t: &t,
        joints: &joints,
        outside_anatomical: &flags,
        outside_safe: &flags,
        ik_residual: None,
    };
    let mut g = c.benchmark_group("sessions");
    g.sample_size(20);
    g.bench_function("compute_metrics_180000_samples", |b| {
        b.iter(|| compute_metrics(&ctx, black_box(&samples)).expect("metrics"))
    });

    // IMU: hand and the four index segments, the sensors as FK puts them at some pose.
    let sensors: Vec<(Segment, UnitQuaternion<f64>)> = [
        Segment::Hand,
        Segment::IndexMetacarpal,
        Segment::IndexProximal,
        Segment::IndexMiddle,
        Segment::IndexDistal,
    ]
    .into_iter()
    .map(|s| (s, UnitQuaternion::identity()))
    .collect();
    let layout = ImuLayout::new(&model, &sensors).expect("layout");
    let orientations: Vec<UnitQuaternion<f64>> = (0..sensors.len())
        .map(|k| UnitQuaternion::from_euler_angles(0.1 * k as f64, 0.02, 0.01))
        .collect();
    g.bench_function("imu_joint_angles_5_sensors", |b| {
        b.iter(|| {
            let mut out = [0.0; JOINT_COUNT];
            layout.joint_angles(black_box(&orientations), &mut out).expect("angles");
            out
        })
    });

    // Progress: 100 daily sessions, every metric.
    let short_t: Vec<f64> = t[..2_000].to_vec();
    let short_j: Vec<f64> = joints[..2_000 * JOINT_COUNT].to_vec();
    let short_flags = vec![0u32; short_t.len()];
    let one = compute_metrics(
        &ctx,
        &SessionSamples {
            t: &short_t,
            joints: &short_j,
            outside_anatomical: &short_flags,
            outside_safe: &short_flags,
            ik_residual: None,
        },
    )
    .expect("metrics");
    let all: Vec<SessionMetrics> = (0..100).map(|_| one.clone()).collect();
    let names: Vec<String> = (0..100).map(|i| format!("patients/p/sessions/{i}")).collect();
    let points: Vec<SessionPoint> = (0..100)
        .map(|i| SessionPoint {
            session: &names[i],
            start_time_s: 1.8e9 + 86_400.0 * i as f64,
            metrics: &all[i],
        })
        .collect();
    let none: [MetricSelector; 0] = [];
    g.bench_function("build_series_100_sessions_every_metric", |b| {
        b.iter(|| build_series(black_box(&points), &none, None, None))
    });
    g.bench_function("build_series_100_sessions_index_tam", |b| {
        b.iter(|| build_series(black_box(&points), &none, Some(Finger::Index), None))
    });
    g.finish();
}

criterion_group!(benches, metrics);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
