//! One serial chain evaluated as a product of exponentials (POE) in the hand frame.
//!
//! Joint `i` is a unit axis `omega_i` through a point `q_i` (the joint centre), both at the
//! neutral pose; `M_i` is the joint's frame at neutral. Then
//! `hand_T_joint_i(theta) = exp([S_1] theta_1) ... exp([S_i] theta_i) M_i`.
//! The default axes come from the modified-DH parameters (see `dh`), an identified axis replaces
//! `omega_i` and keeps `q_i`. Everything here is fixed-size and allocation-free.

use nalgebra::{Matrix3, Rotation3, Translation3, Vector3};

/// A rigid transform with a rotation matrix, e.g. `hand_T_tip`.
pub type Frame = nalgebra::IsometryMatrix3<f64>;

/// Longest chain in the hand (the long fingers: CMC, MCP_FE, MCP_AA, PIP, DIP).
pub const MAX_CHAIN: usize = 5;

/// A revolute screw with the constants its exponential needs.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Screw {
    omega: Vector3<f64>,
    point: Vector3<f64>,
    /// omega x point and omega (omega . point) - point: exp's translation is -s u - (1-c) w.
    u: Vector3<f64>,
    w: Vector3<f64>,
}

impl Screw {
    fn new(omega: Vector3<f64>, point: Vector3<f64>) -> Screw {
        Screw {
            omega,
            point,
            u: omega.cross(&point),
            w: omega * omega.dot(&point) - point,
        }
    }

    /// Rodrigues' formula for the rotation and `(I - R) q` for the translation.
    #[inline(always)]
    fn exp(&self, theta: f64) -> (Matrix3<f64>, Vector3<f64>) {
        let (s, c) = theta.sin_cos();
        let v = 1.0 - c;
        let [x, y, z] = [self.omega.x, self.omega.y, self.omega.z];
        let (xs, ys, zs) = (x * s, y * s, z * s);
        let (xv, yv, zv) = (x * v, y * v, z * v);
        let (xyv, xzv, yzv) = (x * yv, x * zv, y * zv);
        let r = Matrix3::new(
            c + x * xv,
            xyv - zs,
            xzv + ys,
            xyv + zs,
            c + y * yv,
            yzv - xs,
            xzv - ys,
            yzv + xs,
            c + z * zv,
        );
        (r, -self.u * s - self.w * v)
    }

    /// Rotates a point about this screw's axis line.
    #[inline(always)]
    fn apply(&self, theta: f64, p: Vector3<f64>) -> Vector3<f64> {
        let (s, c) = theta.sin_cos();
        let d = p - self.point;
        let o = self.omega;
        self.point + d * c + o.cross(&d) * s + o * (o.dot(&d) * (1.0 - c))
    }
}

/// The geometry of one finger chain in the hand frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    len: usize,
    screws: [Screw; MAX_CHAIN],
    neutral: [Frame; MAX_CHAIN],
    neutral_tip: Frame,
}

/// Tip pose and the geometric Jacobian of one chain: column `i` is d(tip)/d(theta_i), in the hand
/// frame, linear part about the tip point.
#[derive(Debug, Clone, Copy)]
pub struct TipJacobian {
    pub tip: Frame,
    pub linear: [Vector3<f64>; MAX_CHAIN],
    pub angular: [Vector3<f64>; MAX_CHAIN],
}

impl Chain {
    /// A chain from each joint's neutral frame, its axis in that frame, and the tip's neutral
    /// frame. Axes must be unit vectors (the model builder checks).
    pub fn from_neutral(neutral: &[Frame], local_axes: &[Vector3<f64>], neutral_tip: Frame) -> Chain {
        assert!(neutral.len() == local_axes.len() && neutral.len() <= MAX_CHAIN);
        let mut screws = [Screw::new(Vector3::z(), Vector3::zeros()); MAX_CHAIN];
        let mut frames = [Frame::identity(); MAX_CHAIN];
        for (i, (m, axis)) in neutral.iter().zip(local_axes).enumerate() {
            screws[i] = Screw::new(m.rotation * axis, m.translation.vector);
            frames[i] = *m;
        }
        Chain {
            len: neutral.len(),
            screws,
            neutral: frames,
            neutral_tip,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Joint `i`'s axis and centre in the hand frame at the neutral pose.
    pub fn neutral_axis(&self, i: usize) -> (Vector3<f64>, Vector3<f64>) {
        (self.screws[i].omega, self.screws[i].point)
    }

    /// Joint `i`'s axis in its own neutral frame (what a URDF `<axis>` holds).
    pub fn local_axis(&self, i: usize) -> Vector3<f64> {
        self.neutral[i].rotation.inverse() * self.screws[i].omega
    }

    pub fn neutral_frame(&self, i: usize) -> Frame {
        self.neutral[i]
    }

    pub fn neutral_tip(&self) -> Frame {
        self.neutral_tip
    }

    /// The same chain with joint `i`'s axis replaced (given in the joint's neutral frame).
    pub fn with_local_axis(&self, i: usize, local_axis: Vector3<f64>) -> Chain {
        let mut out = self.clone();
        let m = self.neutral[i];
        out.screws[i] = Screw::new(m.rotation * local_axis, m.translation.vector);
        out
    }

    /// The mirror image through the plane with normal `n` (a unit vector) through the origin.
    /// Angles keep their sign: a reflection turns a rotation about `omega` into one about
    /// `-S omega`, so flexion stays flexion.
    pub fn mirrored(&self, n: &Vector3<f64>) -> Chain {
        let s = Matrix3::identity() - 2.0 * n * n.transpose();
        let reflect = |f: &Frame| {
            let r = Rotation3::from_matrix_unchecked(s * f.rotation.matrix() * s);
            Frame::from_parts(Translation3::from(s * f.translation.vector), r)
        };
        let mut out = self.clone();
        for i in 0..self.len {
            out.neutral[i] = reflect(&self.neutral[i]);
            out.screws[i] = Screw::new(-(s * self.screws[i].omega), s * self.screws[i].point);
        }
        out.neutral_tip = reflect(&self.neutral_tip);
        out
    }

    /// Tip position only: the cheapest evaluation (applies the screws to one point, distal first).
    #[inline]
    pub fn tip_position(&self, theta: &[f64; MAX_CHAIN]) -> Vector3<f64> {
        let mut p = self.neutral_tip.translation.vector;
        for i in (0..self.len).rev() {
            p = self.screws[i].apply(theta[i], p);
        }
        p
    }

    /// The tip frame alone (no joint frames stored).
    #[inline]
    pub fn tip_frame(&self, theta: &[f64; MAX_CHAIN]) -> Frame {
        let mut gr = Matrix3::identity();
        let mut gp = Vector3::zeros();
        for (screw, &angle) in self.screws[..self.len].iter().zip(theta) {
            let (r, p) = screw.exp(angle);
            gp += gr * p;
            gr *= r;
        }
        compose(&gr, &gp, &self.neutral_tip)
    }

    /// Every joint frame and the tip frame at `theta`.
    #[inline]
    pub fn frames(&self, theta: &[f64; MAX_CHAIN], joints: &mut [Frame]) -> Frame {
        let mut gr = Matrix3::identity();
        let mut gp = Vector3::zeros();
        for i in 0..self.len {
            let (r, p) = self.screws[i].exp(theta[i]);
            gp += gr * p;
            gr *= r;
            joints[i] = compose(&gr, &gp, &self.neutral[i]);
        }
        compose(&gr, &gp, &self.neutral_tip)
    }

    /// Tip frame and geometric Jacobian at `theta`.
    #[inline]
    pub fn tip_jacobian(&self, theta: &[f64; MAX_CHAIN]) -> TipJacobian {
        let mut gr = Matrix3::identity();
        let mut gp = Vector3::zeros();
        let mut axes = [Vector3::zeros(); MAX_CHAIN];
        let mut points = [Vector3::zeros(); MAX_CHAIN];
        for i in 0..self.len {
            let sc = &self.screws[i];
            axes[i] = gr * sc.omega;
            points[i] = gp + gr * sc.point;
            let (r, p) = sc.exp(theta[i]);
            gp += gr * p;
            gr *= r;
        }
        let tip = compose(&gr, &gp, &self.neutral_tip);
        let pt = tip.translation.vector;
        let mut linear = [Vector3::zeros(); MAX_CHAIN];
        for i in 0..self.len {
            linear[i] = axes[i].cross(&(pt - points[i]));
        }
        TipJacobian {
            tip,
            linear,
            angular: axes,
        }
    }
}

#[inline(always)]
fn compose(gr: &Matrix3<f64>, gp: &Vector3<f64>, m: &Frame) -> Frame {
    Frame::from_parts(
        Translation3::from(gp + gr * m.translation.vector),
        Rotation3::from_matrix_unchecked(gr * m.rotation.matrix()),
    )
}
