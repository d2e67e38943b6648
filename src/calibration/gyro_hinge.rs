//! Hinge axis from the two sensors' raw angular rates alone (Seel, Schauer & Raisch 2012, "Joint
//! axis and position estimation from inertial measurement data by exploiting kinematic
//! constraints"). Pure: no I/O.
//!
//! For a hinge with axis `j1` in the proximal sensor's frame and `j2` in the distal one's, the
//! angular rates `w1`, `w2` (each in its own sensor frame) differ only by a rotation about the
//! axis, so their components perpendicular to it have equal length at every instant:
//! `e_t = |w1_t x j1| - |w2_t x j2| = 0`. No orientation enters, so neither heading nor the
//! filters' noise does.
//!
//! - Initialisation (closed form, no random restarts): `|w x j|^2 = w^T (I - j j^T) w` is linear in
//!   `K = I - j j^T`, so `w1^T K1 w1 - w2^T K2 w2 = 0` is a homogeneous linear system in the 12
//!   entries of the symmetric `K1`, `K2`. Its least-squares solution (smallest eigenvector of the
//!   12x12 normal matrix) is `(K1, K2)` up to scale; each axis is the eigenvector of its `K` with
//!   the smallest eigenvalue.
//! - Or a given start (the orientation path's axis), with further starts only when the solution
//!   from it lands farther than a stated angle from it; the lowest cost wins
//!   ([`fit_hinge_gyro_from`]).
//! - Refinement: Gauss-Newton with Levenberg damping on `sum e_t^2`, the axes updated on the
//!   sphere (two tangent parameters each, no pole singularity of spherical coordinates).
//!   Iterated on up to 1,000 evenly spaced samples, then finished on all of them.
//! - Standard errors from `sigma^2 (J^T J)^-1`, `sigma^2 = sum e^2 / (n - 4)`.
//!
//! The axes' signs are arbitrary (the constraint has `+-j1`, `+-j2`). When the proximal sensor
//! hardly turns, `j1` is not determined (its standard error says so).

use nalgebra::{Matrix3, Matrix4, SMatrix, SymmetricEigen, Unit, Vector3, Vector4};

/// The fitted hinge.
#[derive(Debug, Clone, PartialEq)]
pub struct HingeGyroFit {
    /// Axis in the proximal sensor's frame (sign arbitrary).
    pub j1: Unit<Vector3<f64>>,
    /// Axis in the distal sensor's frame (sign arbitrary).
    pub j2: Unit<Vector3<f64>>,
    /// RMS of `e_t` at the solution, rad/s.
    pub residual_rms_rad_s: f64,
    /// Standard errors of the axes' directions (rms over both tangent directions), rad.
    pub j1_std_rad: f64,
    pub j2_std_rad: f64,
    pub iterations: usize,
    /// Starting points tried (see [`fit_hinge_gyro_from`]).
    pub starts: usize,
}

/// Fewest samples the fit accepts.
pub const MIN_GYRO_SAMPLES: usize = 10;

/// Fits the hinge constraint to paired angular rates (bias already removed), from the
/// closed-form start. `None` when there are too few samples or no rotation at all.
pub fn fit_hinge_gyro(w1: &[Vector3<f64>], w2: &[Vector3<f64>]) -> Option<HingeGyroFit> {
    fit_hinge_gyro_from(w1, w2, None, 0.0)
}

/// Fits the hinge constraint from `start` (`(j1, j2)`, e.g. another estimator's axis), or from
/// the closed-form start when `None`. When the solution from `start` lies farther than
/// `restart_rad` from `start`'s `j1` (the cost led elsewhere: a wrong basin, or a right one the
/// start missed), the fit runs again from the closed-form start and from the two mixes of both
/// starts' axes, and keeps the lowest cost.
pub fn fit_hinge_gyro_from(
    w1: &[Vector3<f64>],
    w2: &[Vector3<f64>],
    start: Option<(Vector3<f64>, Vector3<f64>)>,
    restart_rad: f64,
) -> Option<HingeGyroFit> {
    let zero = Vector3::zeros();
    fit_hinge_gyro_debiased(w1, &zero, w2, &zero, start, restart_rad)
}

/// [`fit_hinge_gyro_from`] on the rates `w1 - bias1`, `w2 - bias2`, without collecting them
/// first.
pub fn fit_hinge_gyro_debiased(
    w1: &[Vector3<f64>],
    bias1: &Vector3<f64>,
    w2: &[Vector3<f64>],
    bias2: &Vector3<f64>,
    start: Option<(Vector3<f64>, Vector3<f64>)>,
    restart_rad: f64,
) -> Option<HingeGyroFit> {
    let n = w1.len().min(w2.len());
    if n < MIN_GYRO_SAMPLES {
        return None;
    }
    let all: Vec<Pair> = w1[..n]
        .iter()
        .zip(&w2[..n])
        .map(|(a, b)| Pair::new(&(a - bias1), &(b - bias2)))
        .collect();
    let step = n.div_ceil(SUBSAMPLE).max(1);
    let sub: Vec<Pair> = all.iter().step_by(step).copied().collect();
    let arr = |v: Vector3<f64>| -> Option<V3> {
        let n = v.norm();
        (n.is_finite() && n > 0.0).then(|| [v.x / n, v.y / n, v.z / n])
    };
    let mut starts = 0usize;
    let mut iterations = 0usize;
    let mut best: Option<Refined> = None;
    let mut run = |j1: V3, j2: V3, best: &mut Option<Refined>| {
        starts += 1;
        let r = refine(&sub, &all, j1, j2);
        iterations += r.iterations;
        let (a, b) = (r.j1, r.j2);
        if best.as_ref().is_none_or(|c| r.cost < c.cost) {
            *best = Some(r);
        }
        (a, b)
    };
    let given = start.and_then(|(a, b)| Some((arr(a)?, arr(b)?)));
    match given {
        Some((s1, s2)) => {
            let (a, _) = run(s1, s2, &mut best);
            let off = cross3(&a, &s1);
            let angle = dot3(&off, &off).sqrt().atan2(dot3(&a, &s1).abs());
            if angle > restart_rad
                && let Some((l1, l2)) = lifted_initial(&sub)
            {
                run(l1, l2, &mut best);
                run(s1, l2, &mut best);
                run(l1, s2, &mut best);
            }
        }
        None => {
            let (l1, l2) = lifted_initial(&sub)?;
            run(l1, l2, &mut best);
        }
    }
    let Refined { j1, j2, cost, h, .. } = best?;
    let sigma2 = cost / (n as f64 - 4.0).max(1.0);
    let (s1, s2) = match h.try_inverse() {
        Some(inv) => (
            (sigma2 * (inv[(0, 0)] + inv[(1, 1)])).max(0.0).sqrt(),
            (sigma2 * (inv[(2, 2)] + inv[(3, 3)])).max(0.0).sqrt(),
        ),
        None => (f64::INFINITY, f64::INFINITY),
    };
    let unit = |v: V3| Unit::new_normalize(Vector3::new(v[0], v[1], v[2]));
    Some(HingeGyroFit {
        j1: unit(j1),
        j2: unit(j2),
        residual_rms_rad_s: (cost / n as f64).sqrt(),
        j1_std_rad: s1,
        j2_std_rad: s2,
        iterations,
        starts,
    })
}

/// The result of [`refine`]: the axes, the cost on all samples, `J^T J` there (for the standard
/// errors) and the iterations.
struct Refined {
    j1: V3,
    j2: V3,
    cost: f64,
    h: Matrix4<f64>,
    iterations: usize,
}

/// The cost and, in the tangent parameters at `(j1, j2)`, `J^T J` and `J^T e`.
fn linearise(data: &[Pair], j1: &V3, j2: &V3) -> (f64, Matrix4<f64>, Vector4<f64>) {
    let mut h = Matrix4::zeros();
    let mut g = Vector4::zeros();
    let (b1, b2) = (tangent(j1), tangent(j2));
    let cost = eval(data, j1, j2, Some((&b1, &b2, &mut h, &mut g)));
    (cost, h, g)
}

/// Gauss-Newton with Levenberg damping from `(j1, j2)`: converged on the subsample, then
/// polished on all samples. Each trial point is linearised in the same pass that costs it, so an
/// accepted step needs no second pass.
fn refine(sub: &[Pair], all: &[Pair], j1: V3, j2: V3) -> Refined {
    let mut lambda = 1e-4;
    let first = converge(sub, j1, j2, 40, &mut lambda);
    let mut last = converge(all, first.j1, first.j2, 3, &mut lambda);
    last.iterations += first.iterations;
    last
}

/// Up to `max_iter` damped Gauss-Newton steps on `data`.
fn converge(data: &[Pair], mut j1: V3, mut j2: V3, max_iter: usize, lambda: &mut f64) -> Refined {
    let (mut cost, mut h, mut g) = linearise(data, &j1, &j2);
    let mut iterations = 0;
    for _ in 0..max_iter {
        iterations += 1;
        let (b1, b2) = (tangent(&j1), tangent(&j2));
        let mut improved = false;
        let mut small = false;
        for _ in 0..10 {
            let mut a = h;
            for k in 0..4 {
                a[(k, k)] += *lambda * h[(k, k)].max(1e-12);
            }
            let Some(delta) = a.cholesky().map(|c| c.solve(&(-g))) else {
                *lambda *= 10.0;
                continue;
            };
            let c1 = normalize3(add3(j1, b1.0, b1.1, delta[0], delta[1]));
            let c2 = normalize3(add3(j2, b2.0, b2.1, delta[2], delta[3]));
            let (new_cost, new_h, new_g) = linearise(data, &c1, &c2);
            small = delta.norm() < 1e-10;
            if new_cost <= cost {
                j1 = c1;
                j2 = c2;
                (cost, h, g) = (new_cost, new_h, new_g);
                *lambda = (*lambda * 0.3).max(1e-12);
                improved = true;
                break;
            }
            *lambda *= 10.0;
        }
        if !improved || small {
            break;
        }
    }
    Refined {
        j1,
        j2,
        cost,
        h,
        iterations,
    }
}

/// Samples the iterations run on (evenly spaced); the last iterations use all.
const SUBSAMPLE: usize = 1000;

/// Plain arrays: the inner loops stay cheap in debug builds too.
type V3 = [f64; 3];

#[derive(Debug, Clone, Copy)]
struct Pair {
    w1: V3,
    w2: V3,
    n1: f64,
    n2: f64,
}

impl Pair {
    fn new(a: &Vector3<f64>, b: &Vector3<f64>) -> Pair {
        Pair {
            w1: [a.x, a.y, a.z],
            w2: [b.x, b.y, b.z],
            n1: a.norm_squared(),
            n2: b.norm_squared(),
        }
    }
}

#[inline(always)]
fn dot3(a: &V3, b: &V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn add3(j: V3, u: V3, v: V3, du: f64, dv: f64) -> V3 {
    [
        j[0] + u[0] * du + v[0] * dv,
        j[1] + u[1] * du + v[1] * dv,
        j[2] + u[2] * du + v[2] * dv,
    ]
}

fn normalize3(v: V3) -> V3 {
    let n = dot3(&v, &v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

fn cross3(a: &V3, b: &V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// An orthonormal basis of the plane perpendicular to the unit vector `j`.
fn tangent(j: &V3) -> (V3, V3) {
    let e = if j[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let u = normalize3(cross3(j, &e));
    let v = cross3(j, &u);
    (u, v)
}

type Accum<'a> = (&'a (V3, V3), &'a (V3, V3), &'a mut Matrix4<f64>, &'a mut Vector4<f64>);

/// `sum e_t^2`; with `acc`, also `J^T J` and `J^T e` in the tangent parameters.
/// `|w x j| = sqrt(|w|^2 - (w . j)^2)` for a unit `j`; on the sphere its derivative along a
/// tangent `t` is `-(w . j)(w . t) / |w x j|`.
fn eval(data: &[Pair], j1: &V3, j2: &V3, acc: Option<Accum>) -> f64 {
    let mut cost = 0.0;
    match acc {
        None => {
            for p in data {
                let (d1, d2) = (dot3(&p.w1, j1), dot3(&p.w2, j2));
                let e = (p.n1 - d1 * d1).max(0.0).sqrt() - (p.n2 - d2 * d2).max(0.0).sqrt();
                cost += e * e;
            }
        }
        Some((b1, b2, h, g)) => {
            let mut hh = [0.0f64; 10];
            let mut gg = [0.0f64; 4];
            for p in data {
                let (d1, d2) = (dot3(&p.w1, j1), dot3(&p.w2, j2));
                let (f1, f2) = ((p.n1 - d1 * d1).max(0.0).sqrt(), (p.n2 - d2 * d2).max(0.0).sqrt());
                let e = f1 - f2;
                cost += e * e;
                let mut row = [0.0f64; 4];
                if f1 > 1e-9 {
                    let k = -d1 / f1;
                    row[0] = k * dot3(&p.w1, &b1.0);
                    row[1] = k * dot3(&p.w1, &b1.1);
                }
                if f2 > 1e-9 {
                    let k = d2 / f2;
                    row[2] = k * dot3(&p.w2, &b2.0);
                    row[3] = k * dot3(&p.w2, &b2.1);
                }
                let mut idx = 0;
                for r in 0..4 {
                    gg[r] += row[r] * e;
                    for c in r..4 {
                        hh[idx] += row[r] * row[c];
                        idx += 1;
                    }
                }
            }
            let mut idx = 0;
            for r in 0..4 {
                g[r] += gg[r];
                for c in r..4 {
                    h[(r, c)] += hh[idx];
                    h[(c, r)] = h[(r, c)];
                    idx += 1;
                }
            }
        }
    }
    cost
}

/// Closed-form start (module docs).
fn lifted_initial(data: &[Pair]) -> Option<(V3, V3)> {
    let quad = |w: &V3| {
        [
            w[0] * w[0],
            w[1] * w[1],
            w[2] * w[2],
            2.0 * w[0] * w[1],
            2.0 * w[0] * w[2],
            2.0 * w[1] * w[2],
        ]
    };
    let mut upper = [0.0f64; 78];
    for p in data {
        let (qa, qb) = (quad(&p.w1), quad(&p.w2));
        let mut phi = [0.0f64; 12];
        phi[..6].copy_from_slice(&qa);
        for k in 0..6 {
            phi[6 + k] = -qb[k];
        }
        let mut idx = 0;
        for r in 0..12 {
            for c in r..12 {
                upper[idx] += phi[r] * phi[c];
                idx += 1;
            }
        }
    }
    let mut m = SMatrix::<f64, 12, 12>::zeros();
    let mut idx = 0;
    for r in 0..12 {
        for c in r..12 {
            m[(r, c)] = upper[idx];
            m[(c, r)] = upper[idx];
            idx += 1;
        }
    }
    if m.trace() == 0.0 {
        return None;
    }
    let eig = SymmetricEigen::new(m);
    let x = eig.eigenvectors.column(eig.eigenvalues.imin()).into_owned();
    let sym = |o: usize| {
        Matrix3::new(
            x[o],
            x[o + 3],
            x[o + 4],
            x[o + 3],
            x[o + 1],
            x[o + 5],
            x[o + 4],
            x[o + 5],
            x[o + 2],
        )
    };
    let (mut k1, mut k2) = (sym(0), sym(6));
    if k1.trace() + k2.trace() < 0.0 {
        k1 = -k1;
        k2 = -k2;
    }
    let axis = |k: Matrix3<f64>| {
        let e = SymmetricEigen::new(k);
        let v = e.eigenvectors.column(e.eigenvalues.imin()).into_owned().normalize();
        [v.x, v.y, v.z]
    };
    Some((axis(k1), axis(k2)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// Rates of an exact hinge with a tumbling proximal sensor: the fit recovers both axes.
    #[test]
    fn recovers_the_axes_of_an_exact_hinge() {
        let j1 = Unit::new_normalize(Vector3::new(0.3, -0.2, 0.93));
        let j2 = Unit::new_normalize(Vector3::new(-0.5, 0.8, 0.1));
        // Distal sensor -> proximal sensor at zero joint angle: maps j2 onto j1.
        let r0 = UnitQuaternion::rotation_between(&j2, &j1).unwrap();
        let (mut w1, mut w2) = (Vec::new(), Vec::new());
        for i in 0..2000 {
            let t = i as f64 * 0.01;
            let wp = Vector3::new((0.7 * t).sin(), 0.8 * (1.3 * t).cos(), 0.5 * (0.4 * t + 1.0).sin());
            let rate = 1.5 * (0.9 * t).cos();
            let angle = 1.5 / 0.9 * (0.9 * t).sin();
            // Distal sensor -> proximal sensor: rotation about j1 by the joint angle, then r0.
            let rel = UnitQuaternion::from_axis_angle(&j1, angle) * r0;
            w1.push(wp);
            w2.push(rel.inverse() * wp + j2.into_inner() * rate);
        }
        let fit = fit_hinge_gyro(&w1, &w2).unwrap();
        assert!(fit.j1.dot(&j1).abs() > 1.0 - 1e-12, "{:?}", fit.j1);
        assert!(fit.j2.dot(&j2).abs() > 1.0 - 1e-12, "{:?}", fit.j2);
        assert!(fit.residual_rms_rad_s < 1e-9);
    }
}
