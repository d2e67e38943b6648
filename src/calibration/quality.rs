//! What the samples of an identified hinge say about its accuracy: the axis' migration over
//! windows of joint angle (noise-corrected spread), a 95 % bound on the mean axis' error, and the
//! verdict derived from that bound. Pure: no I/O.
//!
//! Windows are aligned at multiples of 10 deg from the reference pose (the joint angle's zero).
//!
//! Noise model. A sample's rotation vector is `r_i = phi_i a(phi_i) + n_i` (joint angle `phi_i`,
//! instantaneous axis `a`, noise `n_i`). Its components perpendicular to the mean axis are fitted
//! by `phi p(phi)`, `p` a cubic in `phi` (the axis' smooth migration over the range); the residuals
//! `z_i` are the noise. The mean axis' error is `sum phi_i z_i / sum phi_i^2` per perpendicular
//! component, plus the reference pose's error `e0` (common to all samples) times
//! `sum |phi| / sum phi^2`. The variance of the first term is taken from [`BATCHES`] contiguous
//! batches of the recording (the variance of their sums), so noise that is correlated in time
//! (orientation filters) counts as it should; never less than the white-noise value
//! `sum phi^2 |z|^2`.

use nalgebra::Vector3;

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Width of the windows of joint angle over which the axis' migration is measured.
pub const SPREAD_WINDOW_RAD: f64 = 10.0 * DEG;
/// Fewest samples of a window that counts for the spread.
pub const SPREAD_MIN_WINDOW_SAMPLES: usize = 10;
/// `|e| <= K95 sigma` holds with 95 % probability for a 2-D normal error with `sigma` per
/// component (`sqrt(-2 ln 0.05)`).
pub const K95: f64 = 2.447_746_830_680_816;
/// Contiguous batches whose sums give the variance of correlated noise.
pub const BATCHES: usize = 25;
/// Verdict thresholds on the 95 % axis uncertainty: GOOD at most this...
pub const GOOD_MAX_UNCERTAINTY_RAD: f64 = 2.0 * DEG;
/// ...ACCEPTABLE at most this, POOR above.
pub const ACCEPTABLE_MAX_UNCERTAINTY_RAD: f64 = 5.0 * DEG;

/// How good a recording was for identifying a hinge axis, from the 95 % bound `u` on the mean
/// axis' error: `Good` for `u <= 2 deg`, `Acceptable` for `u <= 5 deg`, `Poor` above.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quality {
    Good,
    Acceptable,
    Poor,
}

/// The verdict for a 95 % axis uncertainty.
pub fn verdict(uncertainty_95_rad: f64) -> Quality {
    if uncertainty_95_rad <= GOOD_MAX_UNCERTAINTY_RAD {
        Quality::Good
    } else if uncertainty_95_rad <= ACCEPTABLE_MAX_UNCERTAINTY_RAD {
        Quality::Acceptable
    } else {
        Quality::Poor
    }
}

/// The samples that define the axis, in time order.
pub struct Samples<'a> {
    /// Rotation vectors since the reference pose (proximal segment frame).
    pub rotvecs: &'a [Vector3<f64>],
    /// Joint angle (twist about the mean axis) of each, rad.
    pub angles: &'a [f64],
    /// Which of them define the axis (rotation at least the minimum angle).
    pub used: &'a [bool],
    /// The mean axis (unit).
    pub axis: Vector3<f64>,
    /// Per-component error of the reference pose, rad.
    pub reference_noise: f64,
}

/// The accuracy figures of one identification.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accuracy {
    /// Largest noise-corrected angle between a window's axis and the mean axis, rad.
    pub spread_max_rad: f64,
    /// RMS of the noise-corrected window angles, weighted by each window's `sum phi^2`, rad.
    pub spread_rms_rad: f64,
    /// The largest of the windows' 95 % noise bounds, rad (what the spread cannot resolve).
    pub spread_noise_95_rad: f64,
    /// Per-component standard error of the mean axis from the samples' noise and the reference
    /// pose, rad (95 % bound: `K95` times it).
    pub axis_sigma_rad: f64,
}

/// Spread over windows of joint angle and the mean axis' standard error (module docs).
pub fn accuracy(s: &Samples) -> Accuracy {
    let a = s.axis;
    let e = if a.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let u = a.cross(&e).normalize();
    let v = a.cross(&u);
    let scale = s
        .angles
        .iter()
        .zip(s.used)
        .filter(|(_, u)| **u)
        .map(|(p, _)| p.abs())
        .fold(0.0f64, f64::max)
        .max(f64::MIN_POSITIVE);
    // Weighted cubic fit of the perpendicular components: r_perp = phi (c0 + c1 x + c2 x^2 + c3 x^3).
    let basis = |phi: f64| {
        let x = phi / scale;
        [phi, phi * x, phi * x * x, phi * x * x * x]
    };
    let mut m = nalgebra::Matrix4::<f64>::zeros();
    let mut bu = nalgebra::Vector4::<f64>::zeros();
    let mut bv = nalgebra::Vector4::<f64>::zeros();
    for ((r, &phi), _) in s.rotvecs.iter().zip(s.angles).zip(s.used).filter(|(_, u)| **u) {
        let g = nalgebra::Vector4::from(basis(phi));
        m += g * g.transpose();
        bu += g * r.dot(&u);
        bv += g * r.dot(&v);
    }
    let (cu, cv) = match m.cholesky() {
        Some(ch) => (ch.solve(&bu), ch.solve(&bv)),
        None => (nalgebra::Vector4::zeros(), nalgebra::Vector4::zeros()),
    };
    // One pass: residuals, the mean axis' white and batch sums, and the windows' sums.
    #[derive(Clone, Copy, Default)]
    struct Window {
        sum: Vector3<f64>,
        n: usize,
        sum_abs: f64,
        sum_phi2: f64,
        white: f64,
    }
    // Windows cover joint angles from -pi to pi.
    const WINDOWS: usize = 37;
    let mut windows = [Window::default(); WINDOWS];
    let n_used = s.used.iter().filter(|u| **u).count().max(1);
    let per_batch = n_used.div_ceil(BATCHES).max(1);
    let (mut sum_phi, mut sum_phi2, mut white) = (0.0, 0.0, 0.0);
    let mut batch = [(0.0f64, 0.0f64); BATCHES];
    let used = s.rotvecs.iter().zip(s.angles).zip(s.used).filter(|(_, u)| **u);
    for (k, ((r, &phi), _)) in used.enumerate() {
        let g = nalgebra::Vector4::from(basis(phi));
        let (zu, zv) = (r.dot(&u) - g.dot(&cu), r.dot(&v) - g.dot(&cv));
        sum_phi += phi.abs();
        sum_phi2 += phi * phi;
        white += phi * phi * (zu * zu + zv * zv);
        let b = (k / per_batch).min(BATCHES - 1);
        batch[b].0 += phi * zu;
        batch[b].1 += phi * zv;
        let index = ((phi + std::f64::consts::PI) / SPREAD_WINDOW_RAD)
            .floor()
            .clamp(0.0, (WINDOWS - 1) as f64) as usize;
        let w = &mut windows[index];
        w.sum += if r.dot(&a) < 0.0 { -r } else { *r };
        w.n += 1;
        w.sum_abs += phi.abs();
        w.sum_phi2 += phi * phi;
        w.white += zu * zu + zv * zv;
    }
    let filled = BATCHES.min(n_used.div_ceil(per_batch)).max(1);
    let (mu, mv) = batch[..filled]
        .iter()
        .fold((0.0, 0.0), |acc, b| (acc.0 + b.0, acc.1 + b.1));
    let (mu, mv) = (mu / filled as f64, mv / filled as f64);
    let batched = if filled > 1 {
        batch[..filled]
            .iter()
            .map(|b| (b.0 - mu).powi(2) + (b.1 - mv).powi(2))
            .sum::<f64>()
            * filled as f64
            / (filled - 1) as f64
    } else {
        white
    };
    // Both are sums over two components; per component: half.
    let noise_var = 0.5 * white.max(batched) / (sum_phi2 * sum_phi2).max(f64::MIN_POSITIVE);
    let inflation = if white > 0.0 { (batched / white).max(1.0) } else { 1.0 };
    let mean_ref = s.reference_noise * sum_phi / sum_phi2.max(f64::MIN_POSITIVE);
    let axis_sigma = (noise_var + mean_ref * mean_ref).sqrt();

    let (mut max, mut wsum, mut w2, mut noise_max) = (0.0f64, 0.0, 0.0, 0.0f64);
    for w in &windows {
        if w.n < SPREAD_MIN_WINDOW_SAMPLES || w.sum.norm_squared() == 0.0 || w.sum_abs <= 0.0 {
            continue;
        }
        let angle = w.sum.cross(&a).norm().atan2(w.sum.dot(&a));
        // The window axis' own noise (white, inflated for correlation), the reference pose's
        // part that does not cancel against the mean axis', and the mean axis' noise.
        let own = 0.5 * w.white * inflation / (w.sum_abs * w.sum_abs);
        let reference = s.reference_noise * (w.n as f64 / w.sum_abs - sum_phi / sum_phi2);
        let bound = K95 * (own + reference * reference + noise_var).sqrt();
        let corrected = (angle - bound).max(0.0);
        max = max.max(corrected);
        noise_max = noise_max.max(bound);
        wsum += w.sum_phi2;
        w2 += w.sum_phi2 * corrected * corrected;
    }
    Accuracy {
        spread_max_rad: max,
        spread_rms_rad: if wsum > 0.0 { (w2 / wsum).sqrt() } else { 0.0 },
        spread_noise_95_rad: noise_max,
        axis_sigma_rad: axis_sigma,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdict_thresholds() {
        assert_eq!(verdict(0.0), Quality::Good);
        assert_eq!(verdict(2.0 * DEG), Quality::Good);
        assert_eq!(verdict(2.01 * DEG), Quality::Acceptable);
        assert_eq!(verdict(5.0 * DEG), Quality::Acceptable);
        assert_eq!(verdict(5.01 * DEG), Quality::Poor);
        assert_eq!(verdict(f64::INFINITY), Quality::Poor);
    }

    /// An exact hinge: no spread, no uncertainty beyond rounding.
    #[test]
    fn an_exact_hinge_has_no_spread_and_no_uncertainty() {
        let axis = Vector3::new(0.6, 0.8, 0.0);
        let angles: Vec<f64> = (0..600).map(|i| (i % 60) as f64 * DEG + 0.1).collect();
        let rotvecs: Vec<Vector3<f64>> = angles.iter().map(|p| axis * *p).collect();
        let used = vec![true; angles.len()];
        let acc = accuracy(&Samples {
            rotvecs: &rotvecs,
            angles: &angles,
            used: &used,
            axis,
            reference_noise: 0.0,
        });
        assert!(acc.spread_max_rad < 1e-12 && acc.axis_sigma_rad < 1e-12, "{acc:?}");
    }
}
