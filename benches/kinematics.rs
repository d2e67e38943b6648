//! Kinematics benchmarks: FK, Jacobian and IK of the default hand, with baselines measured in
//! the same run. `cargo bench --bench kinematics`; the IK grid and whole-hand sections print
//! their counts and latency percentiles.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "bench code: a panic is the failed run with its message"
)]

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, criterion_group};
use handmodel::kinematics::dh::{DhLink, table5_links};
use handmodel::kinematics::grid::{PAPER_GRID_LEN, paper_grid_q};
use handmodel::kinematics::{Finger, HandModel, HandPose, IkOptions, IkStatus, IkTarget, JointAngles, Modality};
use nalgebra::Matrix4;

#[path = "../tests/common/mod.rs"]
mod common;
use common::SplitMix64;

/// Baseline: the paper's modified-DH chain as six plain 4x4 products (what Eigen-style code does).
fn dh_4x4_tip(links: &[DhLink; 5], tip: &DhLink, theta: &[f64; 5]) -> Matrix4<f64> {
    let t = |l: &DhLink, q: f64| {
        let (st, ct) = (q + l.offset).sin_cos();
        let (sa, ca) = l.alpha.sin_cos();
        Matrix4::new(
            ct,
            -st,
            0.0,
            l.a,
            st * ca,
            ct * ca,
            -sa,
            -l.d * sa,
            st * sa,
            ct * sa,
            ca,
            l.d * ca,
            0.0,
            0.0,
            0.0,
            1.0,
        )
    };
    let mut m: Matrix4<f64> = Matrix4::identity();
    for (l, &q) in links.iter().zip(theta) {
        m *= t(l, q);
    }
    m * t(tip, 0.0)
}

fn sample_angles(model: &HandModel, n: usize) -> Vec<JointAngles> {
    let m = model.modality(Modality::Circular);
    (0..n)
        .map(|i| {
            m.joint_angles(&paper_grid_q(model, (i * 7919) % PAPER_GRID_LEN))
                .expect("grid is in ROM")
        })
        .collect()
}

fn fk(c: &mut Criterion) {
    let model = HandModel::default_median_male();
    let poses = sample_angles(&model, 1024);
    let (links, tip) = table5_links(
        [0.0634, 0.0426, 0.0251, 0.0180],
        [2f64, 0.0, 7.0, -3.0].map(f64::to_radians),
    );
    let mut g = c.benchmark_group("fk");
    let mut i = 0;
    g.bench_function("baseline_six_4x4_dh_products", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            dh_4x4_tip(&links, &tip, &poses[i].of_finger(Finger::Index))
        })
    });
    g.bench_function("index_tip_position", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            model.tip_position(Finger::Index, black_box(&poses[i]))
        })
    });
    let mut pose = HandPose::default();
    g.bench_function("all_24_frames_and_5_tips", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            model.forward_into(black_box(&poses[i]), &mut pose);
            pose.tips[0].translation.x
        })
    });
    g.bench_function("index_tip_jacobian", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            model.tip_jacobian(Finger::Index, black_box(&poses[i]))
        })
    });
    g.finish();
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// All 64,000 grid targets: a timed pass (one solve each, default options), then the accuracy
/// passes (tight tolerance, seeded, full pose): counts, median and p99.
fn ik_grid_report() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let default = IkOptions::default();
    let tight = IkOptions {
        position_tolerance: 1e-12,
        ..default
    };
    let truth: Vec<(Vec<f64>, JointAngles)> = (0..PAPER_GRID_LEN)
        .map(|i| {
            let q = paper_grid_q(&model, i);
            let theta = m.joint_angles(&q).expect("grid is in ROM");
            (q, theta)
        })
        .collect();
    let tips: Vec<_> = truth
        .iter()
        .map(|(_, theta)| model.forward(theta).tips[Finger::Index.index()])
        .collect();

    let mut times = Vec::with_capacity(PAPER_GRID_LEN);
    let mut reached = 0;
    for tip in &tips {
        let targets = [IkTarget::position(Finger::Index, tip.translation.vector)];
        let t0 = Instant::now();
        let s = model.inverse(Modality::Circular, black_box(&targets), None, &default);
        times.push(t0.elapsed().as_nanos() as f64);
        let s = s.expect("valid request");
        if s.status == IkStatus::Converged && s.position_residual < 1e-6 {
            reached += 1;
        }
    }

    let (mut recovered, mut second, mut tracked, mut pose_recovered) = (0, 0, 0, 0);
    let index_error = |a: &JointAngles, b: &JointAngles| {
        Finger::Index
            .joints()
            .iter()
            .map(|j| (a.get(*j) - b.get(*j)).abs())
            .fold(0.0, f64::max)
    };
    let one_hundredth = 0.01f64.to_radians();
    for (i, ((q, theta), tip)) in truth.iter().zip(&tips).enumerate() {
        let targets = [IkTarget::position(Finger::Index, tip.translation.vector)];
        let s = model
            .inverse(Modality::Circular, &targets, None, &tight)
            .expect("valid request");
        if index_error(&s.theta, theta) < one_hundredth {
            recovered += 1;
        } else if s.position_residual < 1e-10 {
            second += 1;
        }
        // A seed within 0.5 deg of the truth (tracking sample by sample).
        let mut seed = q.clone();
        for (k, v) in seed.iter_mut().enumerate() {
            *v += if (i + k) % 2 == 0 { 0.49 } else { -0.49 } * 1f64.to_radians();
        }
        m.clamp(&mut seed);
        let s = model
            .inverse(Modality::Circular, &targets, Some(&seed), &tight)
            .expect("valid request");
        if s.position_residual < 1e-10 && index_error(&s.theta, theta) < one_hundredth {
            tracked += 1;
        }
        let pose = [IkTarget::pose(Finger::Index, tip.translation.vector, tip.rotation)];
        let s = model
            .inverse(Modality::Circular, &pose, None, &tight)
            .expect("valid request");
        if index_error(&s.theta, theta) < one_hundredth {
            pose_recovered += 1;
        }
    }
    times.sort_by(f64::total_cmp);
    let n = PAPER_GRID_LEN as f64;
    println!(
        "ik/index_grid: {PAPER_GRID_LEN} targets (position only, default seeding, tolerance {} m)",
        default.position_tolerance
    );
    println!(
        "  tip residual < 1e-6 m: {reached} ({:.3} %)",
        100.0 * reached as f64 / n
    );
    println!(
        "  solve time: median {:.0} ns, p99 {:.0} ns, max {:.0} ns",
        percentile(&times, 0.5),
        percentile(&times, 0.99),
        times[times.len() - 1]
    );
    println!(
        "  joints recovered (0.01 deg, tolerance 1e-12 m): {recovered} ({:.3} %); second exact solutions (residual < 1e-10 m): {second}; other misses: {}",
        100.0 * recovered as f64 / n,
        PAPER_GRID_LEN - recovered - second
    );
    println!(
        "  seeded within 0.5 deg: recovered {tracked} ({:.3} %)",
        100.0 * tracked as f64 / n
    );
    println!(
        "  full pose: recovered {pose_recovered} ({:.3} %)",
        100.0 * pose_recovered as f64 / n
    );
}

/// 10,000 whole-hand cases per grasp: success rate, median and p99.
fn whole_hand_report() {
    let model = HandModel::default_median_male();
    let mut rng = SplitMix64(7);
    for modality in [Modality::Circular, Modality::Prismatic] {
        let m = model.modality(modality);
        let cases = 10_000;
        let mut times = Vec::with_capacity(cases);
        let mut reached = 0;
        for _ in 0..cases {
            let q: Vec<f64> = m
                .bounds()
                .iter()
                .map(|b| b.lower.value + rng.unit() * (b.upper.value - b.lower.value))
                .collect();
            let theta = m.joint_angles(&q).expect("in ROM");
            let targets = Finger::ALL.map(|f| IkTarget::position(f, model.tip_position(f, &theta)));
            let t0 = Instant::now();
            let s = model
                .inverse(modality, black_box(&targets), None, &IkOptions::default())
                .expect("valid request");
            times.push(t0.elapsed().as_nanos() as f64);
            if s.position_residual < 1e-6 {
                reached += 1;
            }
        }
        times.sort_by(f64::total_cmp);
        println!(
            "ik/whole_hand_{modality}: {reached}/{cases} reached ({:.2} %); median {:.0} ns, p99 {:.0} ns",
            100.0 * reached as f64 / cases as f64,
            percentile(&times, 0.5),
            percentile(&times, 0.99)
        );
    }
}

fn ik(c: &mut Criterion) {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let targets: Vec<_> = (0..1024)
        .map(|i| {
            let theta = m
                .joint_angles(&paper_grid_q(&model, (i * 7919) % PAPER_GRID_LEN))
                .expect("in ROM");
            IkTarget::position(Finger::Index, model.tip_position(Finger::Index, &theta))
        })
        .collect();
    let mut i = 0;
    c.bench_function("ik/index_position_grid_sample", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            model.inverse(Modality::Circular, &targets[i..i + 1], None, &IkOptions::default())
        })
    });
}

criterion_group!(benches, fk, ik);

fn main() {
    benches();
    // The grid and whole-hand reports take about a minute; HANDMODEL_BENCH_REPORTS=0 skips them.
    if std::env::var("HANDMODEL_BENCH_REPORTS").as_deref() != Ok("0") {
        ik_grid_report();
        whole_hand_report();
    }
    Criterion::default().configure_from_args().final_summary();
}
