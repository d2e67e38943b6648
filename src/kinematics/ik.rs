//! Inverse kinematics: bounded Levenberg-Marquardt over the independent coordinates `q` of a
//! modality (chain rule `J_q = J_theta A`), for one fingertip or several at once, position only or
//! full pose. Deterministic seeding: the request's seed, the centre of the range of motion, then
//! a fixed low-discrepancy set. Answers never leave the effective bounds and are never NaN.
//! Fixed-size buffers only: a solve does not allocate.

// Dense linear algebra over several parallel fixed-size arrays reads best with index loops.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::chain::MAX_CHAIN;
use super::coupling::Modality;
use super::fk::MAX_COORDINATES;
use super::joint::{Finger, JointAngles};
use super::model::{CoordinateError, HandModel, ModalityModel};
use super::rom::RomViolation;
use super::so3::log_rotation;

const N: usize = MAX_COORDINATES;

/// Largest orientation weight accepted (m per rad): beyond it the cost can overflow and the
/// position no longer counts at all.
pub const MAX_ORIENTATION_WEIGHT: f64 = 1e3;

/// Largest target coordinate accepted (m): far enough for any best-effort answer, near enough
/// that squared distances cannot overflow.
pub const MAX_TARGET_COORDINATE: f64 = 1e3;

/// Where one fingertip should be: a position (m, hand frame) and optionally an orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkTarget {
    pub finger: Finger,
    pub position: Vector3<f64>,
    pub orientation: Option<Rotation3<f64>>,
}

impl IkTarget {
    pub fn position(finger: Finger, position: Vector3<f64>) -> IkTarget {
        IkTarget {
            finger,
            position,
            orientation: None,
        }
    }

    pub fn pose(finger: Finger, position: Vector3<f64>, orientation: Rotation3<f64>) -> IkTarget {
        IkTarget {
            finger,
            position,
            orientation: Some(orientation),
        }
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Converged when every tip is closer than this to its target (m).
    pub position_tolerance: f64,
    /// ... and every oriented tip within this angle of its target orientation (rad).
    pub orientation_tolerance: f64,
    /// Metres of position error that weigh as much as one radian of orientation error.
    pub orientation_weight: f64,
    /// Total LM iterations over all starts.
    pub max_iterations: u32,
    /// Starts after the first (centre or request seed) from the fixed seed set.
    pub max_restarts: u32,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            position_tolerance: 1e-9,
            orientation_tolerance: 1e-9,
            orientation_weight: 0.05,
            max_iterations: 400,
            max_restarts: 8,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IkStatus {
    /// Every target reached within tolerance.
    Converged,
    /// A target could not be reached: the closest pose found within the range of motion.
    BestEffort,
}

/// The answer of a solve. `q` has one value per coordinate of the modality (first `len` slots).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    pub status: IkStatus,
    pub q: [f64; N],
    pub len: usize,
    pub theta: JointAngles,
    /// Largest tip position error over the targets (m).
    pub position_residual: f64,
    /// Largest tip orientation error over the oriented targets (rad; 0 when none).
    pub orientation_residual: f64,
    pub iterations: u32,
    /// Starts used (1 = converged from the first seed).
    pub starts: u32,
    /// Bit `k` set when coordinate `k` ends on its lower bound.
    pub at_lower: u32,
    /// Bit `k` set when coordinate `k` ends on its upper bound.
    pub at_upper: u32,
}

impl IkSolution {
    pub fn q(&self) -> &[f64] {
        &self.q[..self.len]
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("targets: at least one fingertip target is required")]
    NoTargets,
    #[error("targets: {0} is targeted twice")]
    DuplicateFinger(Finger),
    #[error("targets: the {0} target is not finite")]
    NonFiniteTarget(Finger),
    #[error("targets: the {0} target is more than 1000 m from the hand origin")]
    TargetTooFar(Finger),
    #[error("targets: the {0} orientation is not a rotation matrix")]
    BadOrientation(Finger),
    #[error("seed: {0}")]
    BadSeed(#[from] CoordinateError),
    #[error("options: {field} = {value} must be finite, positive (and an orientation weight at most 1000 m/rad)")]
    BadOption { field: &'static str, value: f64 },
    /// The modality holds a joint frozen outside the patient's safe limits: every answer would.
    #[error("modality: no pose is inside the safe range: {0}")]
    FrozenOutsideSafe(RomViolation),
}

/// One target prepared for the solver: which free variables move its chain, and how.
#[derive(Clone, Copy)]
struct Prepared {
    finger: Finger,
    position: Vector3<f64>,
    orientation: Option<Matrix3<f64>>,
    /// For each chain joint: slot in `cols` and the coupling slope (slot `u8::MAX` = fixed).
    joint_slot: [(u8, f64); MAX_CHAIN],
    /// For each chain joint: `theta = a * q[coordinate] + b` (coordinate `usize::MAX` = frozen).
    joint_map: [(usize, f64, f64); MAX_CHAIN],
    cols: [u8; MAX_CHAIN],
    ncols: usize,
}

/// Per-iteration state at one point: cost, residual maxima, gradient and Gauss-Newton matrix
/// over the free variables.
struct Eval<const M: usize> {
    cost: f64,
    max_position: f64,
    max_orientation: f64,
    g: [f64; M],
    h: [[f64; M]; M],
}

impl<const M: usize> Eval<M> {
    fn new() -> Self {
        Eval {
            cost: f64::INFINITY,
            max_position: f64::INFINITY,
            max_orientation: f64::INFINITY,
            g: [0.0; M],
            h: [[0.0; M]; M],
        }
    }
}

struct Problem<'a> {
    model: &'a HandModel,
    modality: &'a ModalityModel,
    targets: [Prepared; 5],
    ntargets: usize,
    /// Free variable -> coordinate index.
    free: [usize; N],
    nfree: usize,
    lower: [f64; N],
    upper: [f64; N],
    weight: f64,
}

impl HandModel {
    /// Solves for the coordinates of `modality` that put the targeted tips on their targets.
    /// Coordinates that move none of the targeted fingers keep the seed's values (or the centre).
    pub fn inverse(
        &self,
        modality: Modality,
        targets: &[IkTarget],
        seed: Option<&[f64]>,
        options: &IkOptions,
    ) -> Result<IkSolution, IkError> {
        let m = self.modality(modality);
        validate(m, targets, seed, options)?;
        let problem = Problem::new(self, m, targets, options);
        let n = m.bounds().len();
        let mut base = [0.0; N];
        for (slot, b) in base.iter_mut().zip(m.bounds()) {
            *slot = b.centre();
        }
        if let Some(s) = seed {
            base[..n].copy_from_slice(s);
            m.clamp(&mut base[..n]);
        }
        Ok(problem.solve(&base, options))
    }
}

fn validate(m: &ModalityModel, targets: &[IkTarget], seed: Option<&[f64]>, o: &IkOptions) -> Result<(), IkError> {
    if let Some(v) = m.frozen_outside_safe() {
        return Err(IkError::FrozenOutsideSafe(*v));
    }
    if targets.is_empty() {
        return Err(IkError::NoTargets);
    }
    let mut seen = 0u8;
    for t in targets {
        let bit = 1 << t.finger.index();
        if seen & bit != 0 {
            return Err(IkError::DuplicateFinger(t.finger));
        }
        seen |= bit;
        if !t.position.iter().all(|v| v.is_finite()) {
            return Err(IkError::NonFiniteTarget(t.finger));
        }
        if t.position.amax() > MAX_TARGET_COORDINATE {
            return Err(IkError::TargetTooFar(t.finger));
        }
        if let Some(r) = &t.orientation {
            let r = r.matrix();
            let orthonormal = (r.transpose() * r - Matrix3::identity()).amax() < 1e-6 && r.determinant() > 0.0;
            if !r.iter().all(|v| v.is_finite()) || !orthonormal {
                return Err(IkError::BadOrientation(t.finger));
            }
        }
    }
    if let Some(s) = seed {
        if s.len() != m.bounds().len() {
            return Err(IkError::BadSeed(CoordinateError::WrongLength {
                modality: m.modality(),
                expected: m.bounds().len(),
                got: s.len(),
            }));
        }
        if let Some((i, v)) = s.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(IkError::BadSeed(CoordinateError::OutOfRange(
                super::rom::RomViolation {
                    joint: m.coordinates()[i],
                    value: *v,
                    limit: m.bounds()[i].lower,
                    side: super::rom::BoundSide::NotFinite,
                },
            )));
        }
    }
    for (field, value) in [
        ("position_tolerance", o.position_tolerance),
        ("orientation_tolerance", o.orientation_tolerance),
        ("orientation_weight", o.orientation_weight),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(IkError::BadOption { field, value });
        }
    }
    if o.orientation_weight > MAX_ORIENTATION_WEIGHT {
        return Err(IkError::BadOption {
            field: "orientation_weight",
            value: o.orientation_weight,
        });
    }
    if o.max_iterations == 0 {
        return Err(IkError::BadOption {
            field: "max_iterations",
            value: 0.0,
        });
    }
    Ok(())
}

impl<'a> Problem<'a> {
    fn new(model: &'a HandModel, modality: &'a ModalityModel, targets: &[IkTarget], o: &IkOptions) -> Problem<'a> {
        let resolved = modality.resolved();
        let mut free_of = [u8::MAX; N];
        let mut free = [0usize; N];
        let mut nfree = 0;
        let mut prepared = [Prepared {
            finger: Finger::Index,
            position: Vector3::zeros(),
            orientation: None,
            joint_slot: [(u8::MAX, 0.0); MAX_CHAIN],
            joint_map: [(usize::MAX, 0.0, 0.0); MAX_CHAIN],
            cols: [0; MAX_CHAIN],
            ncols: 0,
        }; 5];
        for (p, t) in prepared.iter_mut().zip(targets) {
            p.finger = t.finger;
            p.position = t.position;
            p.orientation = t.orientation.map(|r| *r.matrix());
            for (i, j) in t.finger.joints().iter().enumerate() {
                let map = resolved.map(*j);
                p.joint_map[i] = (map.coordinate.unwrap_or(usize::MAX), map.a, map.b);
                let Some(c) = map.coordinate else { continue };
                if free_of[c] == u8::MAX {
                    free_of[c] = nfree as u8;
                    free[nfree] = c;
                    nfree += 1;
                }
                let var = free_of[c];
                let slot = match p.cols[..p.ncols].iter().position(|&v| v == var) {
                    Some(s) => s,
                    None => {
                        p.cols[p.ncols] = var;
                        p.ncols += 1;
                        p.ncols - 1
                    }
                };
                p.joint_slot[i] = (slot as u8, map.a);
            }
        }
        let mut lower = [0.0; N];
        let mut upper = [0.0; N];
        for v in 0..nfree {
            let b = &modality.bounds()[free[v]];
            lower[v] = b.lower.value;
            upper[v] = b.upper.value;
        }
        Problem {
            model,
            modality,
            targets: prepared,
            ntargets: targets.len(),
            free,
            nfree,
            lower,
            upper,
            weight: o.orientation_weight,
        }
    }

    fn theta(&self, q: &[f64; N]) -> JointAngles {
        self.modality
            .resolved()
            .joint_angles(&q[..self.modality.bounds().len()])
    }

    /// Cost, residual maxima and (when asked) gradient and Gauss-Newton matrix at `q`.
    fn evaluate<const M: usize>(&self, q: &[f64; N], with_derivatives: bool, e: &mut Eval<M>) {
        e.cost = 0.0;
        e.max_position = 0.0;
        e.max_orientation = 0.0;
        if with_derivatives {
            for v in 0..self.nfree {
                e.g[v] = 0.0;
                e.h[v][..self.nfree].fill(0.0);
            }
        }
        for t in &self.targets[..self.ntargets] {
            // Only this chain's angles: theta = a q + b joint by joint.
            let mut chain_theta = [0.0; MAX_CHAIN];
            for (th, &(c, a, b)) in chain_theta.iter_mut().zip(&t.joint_map) {
                *th = if c == usize::MAX { b } else { a * q[c] + b };
            }
            let tj = self.model.chain(t.finger).tip_jacobian(&chain_theta);
            let rp = tj.tip.translation.vector - t.position;
            e.max_position = e.max_position.max(rp.norm());
            let mut r = [0.0; 6];
            r[..3].copy_from_slice(rp.as_slice());
            let rows = match &t.orientation {
                Some(target) => {
                    let err = log_rotation(&(tj.tip.rotation.matrix() * target.transpose()));
                    e.max_orientation = e.max_orientation.max(err.norm());
                    for k in 0..3 {
                        r[3 + k] = self.weight * err[k];
                    }
                    6
                }
                None => 3,
            };
            e.cost += r[..rows].iter().map(|v| v * v).sum::<f64>();
            if !with_derivatives {
                continue;
            }
            // Jacobian block of this tip over its own free variables (chain rule through A).
            let mut jb = [[0.0; MAX_CHAIN]; 6];
            for (i, &(slot, a)) in t.joint_slot.iter().enumerate().take(t.finger.joint_count()) {
                if slot == u8::MAX {
                    continue;
                }
                let s = slot as usize;
                for k in 0..3 {
                    jb[k][s] += a * tj.linear[i][k];
                }
                if rows == 6 {
                    for k in 0..3 {
                        jb[3 + k][s] += a * self.weight * tj.angular[i][k];
                    }
                }
            }
            for u in 0..t.ncols {
                let cu = t.cols[u] as usize;
                e.g[cu] += (0..rows).map(|k| jb[k][u] * r[k]).sum::<f64>();
                for v in 0..t.ncols {
                    let cv = t.cols[v] as usize;
                    e.h[cu][cv] += jb.iter().take(rows).map(|row| row[u] * row[v]).sum::<f64>();
                }
            }
        }
        e.cost *= 0.5;
    }

    fn converged<const M: usize>(&self, e: &Eval<M>, o: &IkOptions) -> bool {
        e.max_position < o.position_tolerance && e.max_orientation < o.orientation_tolerance
    }

    /// Writes free variable values into a full coordinate vector.
    fn scatter<const M: usize>(&self, x: &[f64; M], q: &mut [f64; N]) {
        for v in 0..self.nfree {
            q[self.free[v]] = x[v];
        }
    }

    fn solve(&self, base: &[f64; N], o: &IkOptions) -> IkSolution {
        // Size the dense buffers to the problem: a single finger has at most 5 free variables.
        if self.nfree <= 6 {
            self.solve_sized::<6>(base, o)
        } else if self.nfree <= 12 {
            self.solve_sized::<12>(base, o)
        } else {
            self.solve_sized::<N>(base, o)
        }
    }

    fn solve_sized<const M: usize>(&self, base: &[f64; N], o: &IkOptions) -> IkSolution {
        let mut best_q = *base;
        let mut best = Eval::<M>::new();
        if self.nfree == 0 {
            // Nothing can move: report how far the fixed pose is from the targets.
            self.evaluate(base, false, &mut best);
        }
        let mut iterations = 0u32;
        let mut starts = 0u32;
        let mut x = [0.0; M];
        for v in 0..self.nfree {
            x[v] = base[self.free[v]];
        }
        let mut cur = Eval::<M>::new();
        let mut trial = Eval::<M>::new();
        let mut restart = 0;
        while self.nfree > 0 && !self.converged(&best, o) && iterations < o.max_iterations && starts <= o.max_restarts {
            starts += 1;
            let mut q = *base;
            let used = self.descend(&mut x, &mut q, o, o.max_iterations - iterations, &mut cur, &mut trial);
            iterations += used;
            // The first run always counts: if its cost overflowed to infinity, `<` alone would
            // keep the placeholder and answer infinite residuals.
            if starts == 1 || cur.cost < best.cost {
                std::mem::swap(&mut best, &mut cur);
                best_q = q;
            }
            if self.converged(&best, o) {
                break;
            }
            // Next start: a run that stalled on a bound is usually held by a second, out-of-range
            // solution; restart it from the far side of that bound, keeping the other variables.
            // Otherwise take the next point of the fixed low-discrepancy set.
            let mut flipped = false;
            for v in 0..self.nfree {
                let range = self.upper[v] - self.lower[v];
                let xv = best_q[self.free[v]];
                x[v] = xv;
                if starts == 1 && xv <= self.lower[v] {
                    x[v] = self.lower[v] + 0.8 * range;
                    flipped = true;
                } else if starts == 1 && xv >= self.upper[v] {
                    x[v] = self.upper[v] - 0.8 * range;
                    flipped = true;
                }
            }
            if !flipped {
                restart += 1;
                for v in 0..self.nfree {
                    let t = seed_fraction(restart, v);
                    x[v] = self.lower[v] + t * (self.upper[v] - self.lower[v]);
                }
            }
        }
        self.answer(best_q, &best, o, iterations, starts)
    }

    /// Bounded LM from `x` until converged, stalled or out of budget; leaves the final point in
    /// `x`/`q` and its evaluation in `cur`. Returns the iterations used.
    fn descend<const M: usize>(
        &self,
        x: &mut [f64; M],
        q: &mut [f64; N],
        o: &IkOptions,
        budget: u32,
        cur: &mut Eval<M>,
        trial: &mut Eval<M>,
    ) -> u32 {
        let n = self.nfree;
        self.scatter(x, q);
        self.evaluate(q, true, cur);
        let mut mu = 1e-3;
        let mut nu = 2.0;
        let mut used = 0;
        let mut stalls = 0;
        let mut a = [[0.0; M]; M];
        let mut b = [0.0; M];
        while used < budget && !self.converged(cur, o) {
            used += 1;
            // Variables on a bound whose gradient pushes outwards stay fixed this step.
            let mut active = [0usize; M];
            let mut na = 0;
            for v in 0..n {
                let at_lo = x[v] <= self.lower[v] && cur.g[v] > 0.0;
                let at_hi = x[v] >= self.upper[v] && cur.g[v] < 0.0;
                if !(at_lo || at_hi) {
                    active[na] = v;
                    na += 1;
                }
            }
            if na == 0 {
                break;
            }
            let scale = (0..na).map(|i| cur.h[active[i]][active[i]]).fold(0.0f64, f64::max);
            let floor = 1e-12 * scale.max(1e-30);
            for i in 0..na {
                for k in 0..na {
                    a[i][k] = cur.h[active[i]][active[k]];
                }
                a[i][i] += mu * scale + floor;
                b[i] = -cur.g[active[i]];
            }
            if !cholesky_solve(&mut a, &mut b, na) {
                mu *= 10.0;
                continue;
            }
            let mut xn = *x;
            let mut step = 0.0f64;
            for i in 0..na {
                let v = active[i];
                xn[v] = (x[v] + b[i]).clamp(self.lower[v], self.upper[v]);
                step = step.max((xn[v] - x[v]).abs());
            }
            // Gain ratio of the step actually taken (after capping and clamping) against the
            // Gauss-Newton model; Nielsen's damping update keeps steps where the model holds.
            let mut predicted = 0.0;
            for i in 0..n {
                let si = xn[i] - x[i];
                let hs: f64 = (0..n).map(|k| cur.h[i][k] * (xn[k] - x[k])).sum();
                predicted -= cur.g[i] * si + 0.5 * si * hs;
            }
            let mut qn = *q;
            self.scatter(&xn, &mut qn);
            self.evaluate(&qn, true, trial);
            let actual = cur.cost - trial.cost;
            if actual > 0.0 {
                let rho = if predicted > 0.0 { actual / predicted } else { 0.0 };
                *x = xn;
                *q = qn;
                std::mem::swap(cur, trial);
                mu *= if rho > 0.75 {
                    0.1
                } else {
                    (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0)
                };
                mu = mu.max(1e-12);
                nu = 2.0;
                stalls = if actual < 1e-10 * cur.cost.max(1e-300) {
                    stalls + 1
                } else {
                    0
                };
            } else {
                mu *= nu;
                nu *= 2.0;
                stalls += 1;
            }
            if step < 1e-15 || mu > 1e12 || stalls > 6 {
                break;
            }
        }
        used
    }

    fn answer<const M: usize>(
        &self,
        q: [f64; N],
        e: &Eval<M>,
        o: &IkOptions,
        iterations: u32,
        starts: u32,
    ) -> IkSolution {
        let len = self.modality.bounds().len();
        let (mut at_lower, mut at_upper) = (0u32, 0u32);
        for (k, b) in self.modality.bounds().iter().enumerate() {
            if q[k] <= b.lower.value {
                at_lower |= 1 << k;
            }
            if q[k] >= b.upper.value {
                at_upper |= 1 << k;
            }
        }
        IkSolution {
            status: if self.converged(e, o) {
                IkStatus::Converged
            } else {
                IkStatus::BestEffort
            },
            q,
            len,
            theta: self.theta(&q),
            position_residual: e.max_position,
            orientation_residual: e.max_orientation,
            iterations,
            starts,
            at_lower,
            at_upper,
        }
    }
}

/// A deterministic low-discrepancy point in (0, 1) for restart `start` and variable `v`
/// (additive recurrence with the generalised golden ratio, offset away from the centre).
fn seed_fraction(start: u32, v: usize) -> f64 {
    const ALPHA: [f64; 4] = [
        0.754_877_666_246_692_7,
        0.569_840_290_998_053_3,
        0.430_159_709_001_946_7,
        0.245_122_333_753_307_3,
    ];
    let a = ALPHA[v % 4] + 0.1 * (v / 4) as f64;
    let t = (0.5 + a * start as f64).fract();
    0.05 + 0.9 * t
}

/// Solves `a x = b` in place for the leading `n x n` block (symmetric positive definite);
/// false when the factorisation breaks down. Up to 3 x 3 (a single finger's usual problem) by
/// cofactors, which needs one division instead of Cholesky's chain of square roots.
pub(super) fn cholesky_solve<const M: usize>(a: &mut [[f64; M]; M], b: &mut [f64; M], n: usize) -> bool {
    if n <= 3 {
        return small_solve(a, b, n);
    }
    for j in 0..n {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        if d.is_nan() || d <= 0.0 || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[j][j] = d;
        let inv = 1.0 / d;
        for i in j + 1..n {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s * inv;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
    true
}

/// Symmetric positive definite solve of size 1 to 3 by the adjugate.
fn small_solve<const M: usize>(a: &[[f64; M]; M], b: &mut [f64; M], n: usize) -> bool {
    // Positive definite: every leading minor positive (Sylvester), checked relative to the scale.
    let ok = |minor: f64, scale: f64| minor.is_finite() && minor > 1e-300 * scale.max(1.0);
    match n {
        0 => true,
        1 => {
            if !ok(a[0][0], 1.0) {
                return false;
            }
            b[0] /= a[0][0];
            true
        }
        2 => {
            let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
            if !ok(a[0][0], 1.0) || !ok(det, a[0][0] * a[1][1]) {
                return false;
            }
            let inv = 1.0 / det;
            let (x, y) = (b[0], b[1]);
            b[0] = (a[1][1] * x - a[0][1] * y) * inv;
            b[1] = (a[0][0] * y - a[1][0] * x) * inv;
            true
        }
        _ => {
            let c00 = a[1][1] * a[2][2] - a[1][2] * a[2][1];
            let c01 = a[1][2] * a[2][0] - a[1][0] * a[2][2];
            let c02 = a[1][0] * a[2][1] - a[1][1] * a[2][0];
            let det = a[0][0] * c00 + a[0][1] * c01 + a[0][2] * c02;
            let m2 = a[0][0] * a[1][1] - a[0][1] * a[1][0];
            if !ok(a[0][0], 1.0) || !ok(m2, a[0][0] * a[1][1]) || !ok(det, a[0][0] * a[1][1] * a[2][2]) {
                return false;
            }
            let c11 = a[0][0] * a[2][2] - a[0][2] * a[2][0];
            let c12 = a[0][1] * a[2][0] - a[0][0] * a[2][1];
            let c22 = a[0][0] * a[1][1] - a[0][1] * a[1][0];
            let inv = 1.0 / det;
            let (x, y, z) = (b[0], b[1], b[2]);
            // The adjugate of a symmetric matrix is symmetric: (adj)_ij = C_ji.
            b[0] = (c00 * x + c01 * y + c02 * z) * inv;
            b[1] = (c01 * x + c11 * y + c12 * z) * inv;
            b[2] = (c02 * x + c12 * y + c22 * z) * inv;
            true
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_and_cholesky_solves_agree() {
        for n in 1..=6 {
            // A = L L^T + I with a fixed L: symmetric positive definite.
            let mut a = [[0.0; 6]; 6];
            for i in 0..n {
                for j in 0..n {
                    let l = |r: usize, c: usize| {
                        if c <= r {
                            1.0 + (r * 7 + c * 3) as f64 * 0.1
                        } else {
                            0.0
                        }
                    };
                    a[i][j] = (0..n).map(|k| l(i, k) * l(j, k)).sum::<f64>() + if i == j { 1.0 } else { 0.0 };
                }
            }
            let x: Vec<f64> = (0..n).map(|i| 0.5 - i as f64).collect();
            let mut b = [0.0; 6];
            for i in 0..n {
                b[i] = (0..n).map(|k| a[i][k] * x[k]).sum();
            }
            let mut work = a;
            assert!(cholesky_solve(&mut work, &mut b, n));
            for i in 0..n {
                assert!((b[i] - x[i]).abs() < 1e-10, "n {n}: {:?} vs {x:?}", &b[..n]);
            }
        }
        let mut singular = [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut b = [1.0; 3];
        assert!(!cholesky_solve(&mut singular, &mut b, 3));
    }
}
