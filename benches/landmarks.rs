//! Landmark fitting benchmarks: MediaPipe Hands' 21 points (and OpenXR's 26) fitted to the default
//! model, per frame on a smooth 90 Hz trajectory (warm-started from the previous frame, exact and
//! with 2 mm of noise per landmark) and on random poses (cold start). `cargo bench --bench
//! landmarks`; the report after the criterion runs prints median and p99 per frame, frames/s on
//! one core and how many frames were recovered. HANDMODEL_BENCH_REPORTS=0 skips the report.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "bench code: a panic is the failed run with its message"
)]

use std::f64::consts::TAU;
use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, criterion_group};
use handmodel::kinematics::landmarks::{FitStart, LandmarkFit, LandmarkFitter, LandmarkLayout};
use handmodel::kinematics::{HandModel, Modality};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};

#[path = "../tests/common/mod.rs"]
mod common;
use common::SplitMix64;

/// 10 s at 90 Hz; every frequency is a multiple of 0.1 Hz, so the trajectory is periodic and the
/// last frame leads smoothly into the first.
const FRAMES: usize = 900;
const RATE_HZ: f64 = 90.0;

/// One frame of ground truth and its landmarks.
struct Frame {
    q: Vec<f64>,
    landmarks: Vec<Vector3<f64>>,
}

fn landmarks_of(
    model: &HandModel,
    modality: Modality,
    layout: LandmarkLayout,
    q: &[f64],
    rotation: &Rotation3<f64>,
    translation: &Vector3<f64>,
    scale: f64,
) -> Vec<Vector3<f64>> {
    let theta = model.modality(modality).joint_angles(q).expect("inside the bounds");
    let pose = model.forward(&theta);
    layout.points(&pose)[..layout.count()]
        .iter()
        .map(|p| rotation * (p * scale) + translation)
        .collect()
}

fn normal(rng: &mut SplitMix64) -> f64 {
    let u = rng.unit().max(1e-300);
    (-2.0 * u.ln()).sqrt() * (TAU * rng.unit()).cos()
}

/// Every coordinate sweeps 80 % of its range at 0.2-0.9 Hz; the wrist turns (up to about
/// 1 rad/s) and moves 10 cm; the scale is 1. `noise` is the RMS length of a Gaussian error added
/// to each landmark (m).
fn smooth_trajectory(model: &HandModel, modality: Modality, layout: LandmarkLayout, noise: f64) -> Vec<Frame> {
    let bounds = model.modality(modality).bounds();
    let mut rng = SplitMix64(11);
    let phases: Vec<f64> = bounds.iter().map(|_| rng.uniform(0.0, TAU)).collect();
    (0..FRAMES)
        .map(|k| {
            let t = k as f64 / RATE_HZ;
            let q: Vec<f64> = bounds
                .iter()
                .enumerate()
                .map(|(i, b)| {
                    let f = 0.1 * (2 + (i * 3) % 8) as f64;
                    b.centre() + 0.4 * (b.upper.value - b.lower.value) * (TAU * f * t + phases[i]).sin()
                })
                .collect();
            let r = Vector3::new(
                0.3 + 0.5 * (TAU * 0.3 * t).sin(),
                -0.2 + 0.5 * (TAU * 0.2 * t + 1.0).sin(),
                1.0 + 0.8 * (TAU * 0.1 * t + 2.0).sin(),
            );
            let translation = Vector3::new(
                0.05 * (TAU * 0.5 * t).sin(),
                0.3 + 0.05 * (TAU * 0.3 * t).cos(),
                -0.4 + 0.03 * (TAU * 0.2 * t).sin(),
            );
            let mut landmarks = landmarks_of(model, modality, layout, &q, &Rotation3::new(r), &translation, 1.0);
            let sigma = noise / 3f64.sqrt();
            for y in &mut landmarks {
                *y += Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng)) * sigma;
            }
            Frame { q, landmarks }
        })
        .collect()
}

/// Coordinates uniform within the bounds, any wrist orientation, 0.5 m of translation, scale
/// 0.8-1.25.
fn random_poses(model: &HandModel, modality: Modality, layout: LandmarkLayout, count: usize) -> Vec<Frame> {
    let bounds = model.modality(modality).bounds();
    let mut rng = SplitMix64(12);
    (0..count)
        .map(|_| {
            let q: Vec<f64> = bounds
                .iter()
                .map(|b| rng.uniform(b.lower.value, b.upper.value))
                .collect();
            let quat =
                nalgebra::Quaternion::new(normal(&mut rng), normal(&mut rng), normal(&mut rng), normal(&mut rng));
            let rotation = UnitQuaternion::from_quaternion(quat).to_rotation_matrix();
            let translation = Vector3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5));
            let scale = rng.uniform(0.8, 1.25);
            let landmarks = landmarks_of(model, modality, layout, &q, &rotation, &translation, scale);
            Frame { q, landmarks }
        })
        .collect()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn q_error(fit: &LandmarkFit, q: &[f64]) -> f64 {
    fit.q().iter().zip(q).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max)
}

fn fitter(model: &HandModel, modality: Modality, layout: LandmarkLayout) -> LandmarkFitter {
    LandmarkFitter::new(model, modality, layout).expect("a valid model and modality")
}

fn fit_benches(c: &mut Criterion) {
    let model = HandModel::default_median_male();
    let mut g = c.benchmark_group("landmarks");
    for (modality, layout) in [
        (Modality::Circular, LandmarkLayout::MediaPipeHands),
        (Modality::Circular, LandmarkLayout::OpenXr),
    ] {
        let trajectory = smooth_trajectory(&model, modality, layout, 0.0);
        let mut f = fitter(&model, modality, layout);
        let mut prev: Option<FitStart> = f.fit(&trajectory[0].landmarks, None).ok().map(|fit| fit.start());
        let mut i = 0;
        g.bench_function(format!("{layout}_{modality}_smooth_90hz_warm"), |b| {
            b.iter(|| {
                i = (i + 1) % FRAMES;
                let fit = f.fit(black_box(&trajectory[i].landmarks), prev.as_ref());
                prev = fit.as_ref().ok().map(LandmarkFit::start);
                fit
            })
        });
        let poses = random_poses(&model, modality, layout, 1024);
        let mut f = fitter(&model, modality, layout);
        let mut i = 0;
        g.bench_function(format!("{layout}_{modality}_random_cold"), |b| {
            b.iter(|| {
                i = (i + 1) & 1023;
                f.fit(black_box(&poses[i].landmarks), None)
            })
        });
    }
    g.finish();
}

/// Per-frame latency percentiles and recovery counts of each case.
fn report() {
    let model = HandModel::default_median_male();
    for (modality, layout) in [
        (Modality::Circular, LandmarkLayout::MediaPipeHands),
        (Modality::Prismatic, LandmarkLayout::MediaPipeHands),
        (Modality::Circular, LandmarkLayout::OpenXr),
    ] {
        for noise in [0.0, 0.002] {
            let trajectory = smooth_trajectory(&model, modality, layout, noise);
            let mut f = fitter(&model, modality, layout);
            let mut prev = f.fit(&trajectory[0].landmarks, None).ok().map(|fit| fit.start());
            let mut times = Vec::with_capacity(FRAMES * 5);
            let (mut recovered, mut iterations, mut rms_sum, mut cold) = (0usize, 0u64, 0.0, 0usize);
            // Five laps of the periodic trajectory: the first frame follows the last.
            for lap in 0..5 {
                for frame in &trajectory {
                    let t0 = Instant::now();
                    let fit = f.fit(black_box(&frame.landmarks), prev.as_ref());
                    times.push(t0.elapsed().as_nanos() as f64 * 1e-3);
                    let fit = fit.expect("valid landmarks");
                    prev = Some(fit.start());
                    if lap == 0 {
                        iterations += u64::from(fit.iterations);
                        rms_sum += fit.rms_residual;
                        cold += usize::from(fit.cold_start);
                        if fit.rms_residual < 1e-9 && q_error(&fit, &frame.q) < 1e-6 {
                            recovered += 1;
                        }
                    }
                }
            }
            times.sort_by(f64::total_cmp);
            let median = percentile(&times, 0.5);
            let what = if noise == 0.0 {
                format!("recovered (RMS < 1e-9 m, q within 1e-6 rad) {recovered}/{FRAMES}")
            } else {
                format!("mean RMS residual {:.3} mm", 1e3 * rms_sum / FRAMES as f64)
            };
            println!(
                "landmarks/{layout}_{modality}_smooth_90hz_warm (noise {:.0} mm): median {median:.2} us, p99 {:.2} us per frame, {:.0} frames/s (target 20,000); mean {:.2} iterations, {cold} cold retries; {what}",
                noise * 1e3,
                percentile(&times, 0.99),
                1e6 / median,
                iterations as f64 / FRAMES as f64,
            );
        }
        let cases = 4096;
        let poses = random_poses(&model, modality, layout, cases);
        let mut f = fitter(&model, modality, layout);
        let mut times = Vec::with_capacity(cases);
        let (mut recovered, mut reached, mut iterations) = (0usize, 0usize, 0u64);
        for frame in &poses {
            let t0 = Instant::now();
            let fit = f.fit(black_box(&frame.landmarks), None);
            times.push(t0.elapsed().as_nanos() as f64 * 1e-3);
            let fit = fit.expect("valid landmarks");
            iterations += u64::from(fit.iterations);
            if fit.rms_residual < 1e-9 {
                reached += 1;
                if q_error(&fit, &frame.q) < 1e-6 {
                    recovered += 1;
                }
            }
        }
        times.sort_by(f64::total_cmp);
        let median = percentile(&times, 0.5);
        println!(
            "landmarks/{layout}_{modality}_random_cold: median {median:.2} us, p99 {:.2} us per frame, {:.0} frames/s; mean {:.2} iterations; RMS < 1e-9 m {reached}/{cases}, q also within 1e-6 rad {recovered}/{cases}",
            percentile(&times, 0.99),
            1e6 / median,
            iterations as f64 / cases as f64,
        );
    }
}

criterion_group!(benches, fit_benches);

fn main() {
    benches();
    if std::env::var("HANDMODEL_BENCH_REPORTS").as_deref() != Ok("0") {
        report();
    }
    Criterion::default().configure_from_args().final_summary();
}
