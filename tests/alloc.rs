//! The hot paths allocate nothing per call (DESIGN.md section 8): FK, Jacobians, coupling
//! resolution and a single-fingertip IK solve, each called 1,000 times under a counting global
//! allocator. All inputs are built before counting starts.
//!
//! The counter is thread-local (declared `const`, so it needs no lazy initialisation and never
//! allocates itself): the test harness runs tests on parallel threads, and only the allocations
//! of the thread that runs the measured calls are counted.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::hint::black_box;

use handmodel::kinematics::model::default_local_axis;
use handmodel::kinematics::{
    Finger, HandModel, HandPose, IkOptions, IkStatus, IkTarget, JointAngles, JointId, Modality, Side,
};
use nalgebra::Vector3;

mod common;
use common::SplitMix64;

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn record_allocation() {
    // `try_with`: never panic inside the allocator, even while a thread is being torn down.
    let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged; counting only
// touches a thread-local `Cell`.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        record_allocation();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc`.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        record_allocation();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc_zeroed`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        record_allocation();
        // SAFETY: forwarded contract of `GlobalAlloc::realloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded contract of `GlobalAlloc::dealloc`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

/// Heap allocations (alloc, alloc_zeroed, realloc) made by this thread while `f` runs.
fn count_allocations<R>(f: impl FnOnce() -> R) -> (u64, R) {
    let before = allocations();
    let r = f();
    let after = allocations();
    (after - before, r)
}

const CALLS: usize = 1000;

/// The models measured: the default right hand and a left hand with identified axes.
fn models() -> [HandModel; 2] {
    let tilt = |d: Vector3<f64>| {
        let v = (d + d.cross(&Vector3::new(0.3, 0.5, 0.8)).normalize() * 0.05).normalize();
        [v.x, v.y, v.z]
    };
    let left = HandModel::builder()
        .side(Side::Left)
        .axis_override(JointId::IndexPIP, tilt(Vector3::z()))
        .axis_override(JointId::ThumbMCP, tilt(default_local_axis(JointId::ThumbMCP)))
        .build()
        .unwrap();
    [HandModel::default_median_male(), left]
}

/// `CALLS` coordinate vectors per modality, uniform inside the effective bounds, and their joint
/// angles.
struct Inputs {
    q: Vec<(Modality, Vec<f64>)>,
    theta: Vec<JointAngles>,
}

fn inputs(model: &HandModel, seed: u64) -> Inputs {
    let mut rng = SplitMix64(seed);
    let q: Vec<(Modality, Vec<f64>)> = (0..CALLS)
        .map(|i| {
            let m = Modality::ALL[i % Modality::ALL.len()];
            let q = model
                .modality(m)
                .bounds()
                .iter()
                .map(|b| b.lower.value + (b.upper.value - b.lower.value) * rng.unit())
                .collect();
            (m, q)
        })
        .collect();
    let theta = q
        .iter()
        .map(|(m, q)| model.modality(*m).joint_angles(q).expect("inside the bounds"))
        .collect();
    Inputs { q, theta }
}

fn finger(i: usize) -> Finger {
    Finger::ALL[i % Finger::ALL.len()]
}

#[test]
fn the_counter_sees_allocations() {
    let (n, v) = count_allocations(|| {
        let mut v = Vec::with_capacity(3);
        v.push(1u8);
        v.extend_from_slice(&[2, 3, 4, 5]);
        v
    });
    assert!(n >= 2, "allocation and growth are counted (got {n})");
    assert_eq!(v.len(), 5);
    let (n, _) = count_allocations(|| black_box(1 + 1));
    assert_eq!(n, 0);
}

#[test]
fn tip_position_does_not_allocate() {
    for (k, model) in models().iter().enumerate() {
        let inp = inputs(model, 10 + k as u64);
        let (n, sum) = count_allocations(|| {
            let mut sum = 0.0;
            for (i, theta) in inp.theta.iter().enumerate() {
                sum += black_box(model.tip_position(finger(i), black_box(theta))).x;
            }
            sum
        });
        assert!(sum.is_finite());
        assert_eq!(n, 0, "model {k}: {n} allocations in {CALLS} tip_position calls");
    }
}

#[test]
fn forward_into_does_not_allocate() {
    for (k, model) in models().iter().enumerate() {
        let inp = inputs(model, 20 + k as u64);
        let mut pose = HandPose::default();
        let (n, sum) = count_allocations(|| {
            let mut sum = 0.0;
            for (i, theta) in inp.theta.iter().enumerate() {
                model.forward_into(black_box(theta), &mut pose);
                sum += black_box(&pose).tip(finger(i)).translation.vector.y;
            }
            sum
        });
        assert!(sum.is_finite());
        assert_eq!(n, 0, "model {k}: {n} allocations in {CALLS} forward_into calls");
        // The last pose is the FK of the last input.
        let last = inp.theta.last().unwrap();
        assert_eq!(pose, model.forward(last));
    }
}

#[test]
fn forward_does_not_allocate() {
    for (k, model) in models().iter().enumerate() {
        let inp = inputs(model, 30 + k as u64);
        let (n, sum) = count_allocations(|| {
            let mut sum = 0.0;
            for (i, theta) in inp.theta.iter().enumerate() {
                let pose = black_box(model.forward(black_box(theta)));
                sum += pose.joint(JointId::ALL[i % 24]).translation.vector.z + pose.tip(finger(i)).translation.vector.x;
            }
            sum
        });
        assert!(sum.is_finite());
        assert_eq!(n, 0, "model {k}: {n} allocations in {CALLS} forward calls");
    }
}

#[test]
fn tip_jacobian_does_not_allocate() {
    for (k, model) in models().iter().enumerate() {
        let inp = inputs(model, 40 + k as u64);
        let (n, sum) = count_allocations(|| {
            let mut sum = 0.0;
            for (i, theta) in inp.theta.iter().enumerate() {
                let tj = black_box(model.tip_jacobian(finger(i), black_box(theta)));
                sum += tj.linear[0].x + tj.angular[1].y + tj.tip.translation.vector.z;
            }
            sum
        });
        assert!(sum.is_finite());
        assert_eq!(n, 0, "model {k}: {n} allocations in {CALLS} tip_jacobian calls");
    }
}

#[test]
fn tip_jacobian_q_does_not_allocate() {
    for (k, model) in models().iter().enumerate() {
        let inp = inputs(model, 50 + k as u64);
        let (n, sum) = count_allocations(|| {
            let mut sum = 0.0;
            for (i, (m, q)) in inp.q.iter().enumerate() {
                let (tip, j) = black_box(model.tip_jacobian_q(*m, finger(i / 5), black_box(q)));
                sum += j.sum() + tip.translation.vector.x;
            }
            sum
        });
        assert!(sum.is_finite());
        assert_eq!(n, 0, "model {k}: {n} allocations in {CALLS} tip_jacobian_q calls");
    }
}

#[test]
fn joint_angles_do_not_allocate() {
    for (k, model) in models().iter().enumerate() {
        let inp = inputs(model, 60 + k as u64);
        let (n, sum) = count_allocations(|| {
            let mut sum = 0.0;
            for (i, (m, q)) in inp.q.iter().enumerate() {
                let resolved = model.modality(*m).resolved();
                sum += black_box(resolved.joint_angles(black_box(q))).0[i % 24];
            }
            sum
        });
        assert!(sum.is_finite());
        assert_eq!(
            n, 0,
            "model {k}: {n} allocations in {CALLS} ResolvedCoupling::joint_angles calls"
        );

        // The checked form (ModalityModel::joint_angles) on valid input, too.
        let (n, ok) = count_allocations(|| {
            let mut ok = 0;
            for (m, q) in &inp.q {
                ok += usize::from(black_box(model.modality(*m).joint_angles(black_box(q))).is_ok());
            }
            ok
        });
        assert_eq!(ok, CALLS);
        assert_eq!(
            n, 0,
            "model {k}: {n} allocations in {CALLS} ModalityModel::joint_angles calls"
        );
    }
}

#[test]
fn single_fingertip_inverse_does_not_allocate() {
    let options = IkOptions::default();
    for (k, model) in models().iter().enumerate() {
        let circular = model.modality(Modality::Circular);
        let mut rng = SplitMix64(70 + k as u64);
        // Targets made by FK from varied in-range q (every finger in turn).
        let targets: Vec<IkTarget> = (0..CALLS)
            .map(|i| {
                let q: Vec<f64> = circular
                    .bounds()
                    .iter()
                    .map(|b| b.lower.value + (b.upper.value - b.lower.value) * rng.unit())
                    .collect();
                let f = if i % 2 == 0 { Finger::Index } else { finger(i / 2) };
                let theta = circular.joint_angles(&q).unwrap();
                IkTarget::position(f, model.tip_position(f, &theta))
            })
            .collect();
        let mut solutions = Vec::with_capacity(CALLS);
        let (n, ()) = count_allocations(|| {
            for t in &targets {
                let sol = model.inverse(Modality::Circular, std::slice::from_ref(t), None, &options);
                solutions.push(black_box(sol));
            }
        });
        assert_eq!(
            n, 0,
            "model {k}: {n} allocations in {CALLS} single-fingertip inverse calls"
        );

        // The answers are real: inside the range of motion, and their residual is the distance
        // of their FK tip to the target.
        let mut converged = 0;
        for (t, sol) in targets.iter().zip(&solutions) {
            let sol = sol.as_ref().expect("valid request");
            assert!(circular.check(sol.q()).is_ok(), "IK answer outside the ROM");
            let tip = model.tip_position(t.finger, &sol.theta);
            assert!(((tip - t.position).norm() - sol.position_residual).abs() < 1e-12);
            if sol.status == IkStatus::Converged {
                assert!(sol.position_residual < options.position_tolerance);
                converged += 1;
            }
        }
        println!("model {k}: {converged} of {CALLS} single-fingertip solves converged");
        assert!(converged > 0);
    }
}

#[test]
fn landmark_fit_does_not_allocate() {
    use handmodel::kinematics::landmarks::{LandmarkFitter, LandmarkLayout};
    for (k, model) in models().iter().enumerate() {
        for layout in LandmarkLayout::ALL {
            let circular = model.modality(Modality::Circular);
            let mut rng = SplitMix64(80 + k as u64);
            // Landmarks made by FK from varied in-range q, placed in a tracker frame.
            let frames: Vec<Vec<Vector3<f64>>> = (0..CALLS / 10)
                .map(|_| {
                    let q: Vec<f64> = circular
                        .bounds()
                        .iter()
                        .map(|b| b.lower.value + (b.upper.value - b.lower.value) * rng.unit())
                        .collect();
                    let pose = model.forward(&circular.joint_angles(&q).unwrap());
                    let offset = Vector3::new(rng.unit(), rng.unit(), rng.unit());
                    layout.points(&pose)[..layout.count()]
                        .iter()
                        .map(|p| Vector3::new(-p.y, p.x, p.z) * 1.1 + offset)
                        .collect()
                })
                .collect();
            let mut bad = frames[0].clone();
            bad[3].x = f64::NAN;
            let mut fitter = LandmarkFitter::new(model, Modality::Circular, layout).unwrap();
            let mut fits = Vec::with_capacity(2 * frames.len());
            let (n, errors) = count_allocations(|| {
                let mut prev = None;
                for y in &frames {
                    let cold = fitter.fit(black_box(y), None);
                    let warm = fitter.fit(black_box(y), prev.as_ref());
                    prev = warm.as_ref().ok().map(|f| f.start());
                    fits.push(cold);
                    fits.push(warm);
                }
                usize::from(black_box(fitter.fit(&bad, None)).is_err())
            });
            assert_eq!(
                n,
                0,
                "model {k} {layout}: {n} allocations in {} landmark fits",
                fits.len() + 1
            );
            assert_eq!(errors, 1);
            let exact = fits
                .iter()
                .filter(|f| f.as_ref().is_ok_and(|f| f.rms_residual < 1e-9))
                .count();
            assert_eq!(exact, fits.len(), "model {k} {layout}: every fit is exact");
        }
    }
}
