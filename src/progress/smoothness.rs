//! Movement smoothness of a speed profile: SPARC and LDLJ.
//!
//! Both follow the reference Python implementation of Balasubramanian, Melendez-Calderon,
//! Roby-Brami and Burdet (2015), "On the analysis of movement smoothness", J NeuroEng Rehabil
//! 12:112, and reproduce the test vectors of `shared/reference/README.md` to 1e-4:
//! for `v = exp(-5 t^2)`, `t = -1, -0.99, ..., 0.99` (fs = 100 Hz): SPARC -1.41403,
//! dimensionless jerk -335.74684, LDLJ -5.81636.
//!
//! Both metrics assume uniform sampling; use [`resample_uniform`] (at [`LDLJ_RESAMPLE_HZ`]) first
//! for irregular timestamps, or [`movement_smoothness`] which does both.

use std::cell::RefCell;

use rustfft::FftPlanner;
use rustfft::num_complex::Complex;

use super::input::{MetricsError, check_series};

/// The uniform rate speed profiles are resampled to before SPARC and LDLJ (DESIGN.md section 6).
pub const LDLJ_RESAMPLE_HZ: f64 = 100.0;

/// Parameters of [`sparc`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SparcParams {
    /// Upper cut-off frequency of the spectrum considered, Hz.
    pub fc: f64,
    /// Normalised magnitude threshold defining the adaptive cut-off.
    pub amp_threshold: f64,
    /// Zero padding: `nfft = 2^(ceil(log2(n)) + pad_level)`.
    pub pad_level: u32,
}

impl Default for SparcParams {
    /// The clinic's settings: 10 Hz, 0.05, pad level 4.
    fn default() -> Self {
        Self {
            fc: 10.0,
            amp_threshold: 0.05,
            pad_level: 4,
        }
    }
}

/// Spectral arc length (SPARC) of a uniformly sampled speed profile; always `<= 0`, closer to 0
/// is smoother, and invariant to scaling the amplitude.
///
/// Reference algorithm: `nfft = 2^(ceil(log2(n)) + pad_level)`; magnitude spectrum of the zero
/// padded signal normalised by its maximum; frequencies `f_k = k * fs / nfft <= fc`; then, as the
/// reference code does, keep the indices from the first to the last one whose magnitude is
/// `>= amp_threshold` (for a non-negative speed the first is DC); arc length
/// `-sum sqrt((df / (f_last - f_first))^2 + dM^2)`.
///
/// Returns NaN for degenerate input: fewer than 2 samples, a non-finite sample, an all-zero
/// signal, or non-positive `fs`/`fc`.
pub fn sparc(speed: &[f64], fs: f64, params: SparcParams) -> f64 {
    let n = speed.len();
    if n < 2
        || !fs.is_finite()
        || fs <= 0.0
        || params.fc.is_nan()
        || params.fc <= 0.0
        || speed.iter().any(|x| !x.is_finite())
    {
        return f64::NAN;
    }
    let exponent = n.next_power_of_two().trailing_zeros() + params.pad_level;
    let Some(nfft) = 1usize.checked_shl(exponent) else {
        return f64::NAN;
    };
    SPARC_SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => scratch.sparc(speed, nfft, fs, params),
        // Not reentrant in practice; a fresh scratch keeps it correct if it ever were.
        Err(_) => SparcScratch::default().sparc(speed, nfft, fs, params),
    })
}

thread_local! {
    /// Per thread: planning an FFT (twiddles) costs more than running it, and a session has
    /// hundreds of movements of a few lengths; the planner caches one plan per length.
    static SPARC_SCRATCH: RefCell<SparcScratch> = RefCell::new(SparcScratch::default());
}

/// The planner and the buffers [`sparc`] reuses between calls on one thread.
struct SparcScratch {
    planner: FftPlanner<f64>,
    buf: Vec<Complex<f64>>,
    fft_scratch: Vec<Complex<f64>>,
    sel: Vec<(f64, f64)>,
}

impl Default for SparcScratch {
    fn default() -> Self {
        SparcScratch {
            planner: FftPlanner::new(),
            buf: Vec::new(),
            fft_scratch: Vec::new(),
            sel: Vec::new(),
        }
    }
}

impl SparcScratch {
    fn sparc(&mut self, speed: &[f64], nfft: usize, fs: f64, params: SparcParams) -> f64 {
        let fft = self.planner.plan_fft_forward(nfft);
        self.buf.clear();
        self.buf.extend(speed.iter().map(|&x| Complex::new(x, 0.0)));
        self.buf.resize(nfft, Complex::new(0.0, 0.0));
        self.fft_scratch
            .resize(fft.get_inplace_scratch_len(), Complex::new(0.0, 0.0));
        fft.process_with_scratch(&mut self.buf, &mut self.fft_scratch);
        let peak = peak_magnitude(&self.buf);
        if !peak.is_finite() || peak <= 0.0 {
            return f64::NAN;
        }
        // numpy's arange(0, fs, fs / nfft): f_k = k * step, k < nfft.
        let step = fs / nfft as f64;
        self.sel.clear();
        self.sel.extend(
            self.buf
                .iter()
                .enumerate()
                .map(|(k, c)| (k as f64 * step, c))
                .take_while(|&(f, _)| f <= params.fc)
                .map(|(f, c)| (f, c.norm() / peak)),
        );
        let sel = &self.sel;
        let above = |&(_, m): &(f64, f64)| m >= params.amp_threshold;
        let (Some(first), Some(last)) = (sel.iter().position(above), sel.iter().rposition(above)) else {
            return 0.0;
        };
        let sel = &sel[first..=last];
        let span = sel[sel.len() - 1].0 - sel[0].0;
        -sel.windows(2)
            .map(|w| {
                let df = (w[1].0 - w[0].0) / span;
                let dm = w[1].1 - w[0].1;
                (df * df + dm * dm).sqrt()
            })
            .sum::<f64>()
    }
}

/// `max |X_k|` exactly as the maximum of every bin's `norm()` (hypot), without a hypot per bin:
/// the squared magnitudes find the bins within rounding of the largest, and only those are
/// measured with `norm()`. Falls back to every bin when a square is not finite (overflow, NaN).
fn peak_magnitude(spectrum: &[Complex<f64>]) -> f64 {
    let full = || spectrum.iter().map(|c| c.norm()).fold(0.0, f64::max);
    let mut top = 0.0_f64;
    for c in spectrum {
        let sq = c.norm_sqr();
        if !sq.is_finite() {
            return full();
        }
        top = top.max(sq);
    }
    // Squares near the subnormal range lose their relative precision.
    if top < 1e-280 {
        return full();
    }
    // The squares are within a few ulps of the exact |X_k|^2, hypot within one ulp of |X_k|:
    // a bin below this bound cannot have the largest norm().
    let bound = top * (1.0 - 1e-12);
    spectrum
        .iter()
        .filter(|c| c.norm_sqr() >= bound)
        .map(|c| c.norm())
        .fold(0.0, f64::max)
}

/// Dimensionless jerk of a uniformly sampled speed profile (`<= 0`):
/// `-(T^3 / v_peak^2) * integral (d2v/dt2)^2 dt`.
///
/// Discretisation (the reference code's, which reproduces -335.74684 for the test vector; the
/// alternatives with `np.gradient` twice, trapezoid sums or `T = (n - 1) / fs` are off by up to
/// 1.5 %): `T = n / fs`; jerk by the second forward difference
/// `(v[i+2] - 2 v[i+1] + v[i]) * fs^2` over the `n - 2` interior points; integral by the
/// rectangle sum `sum(jerk^2) / fs`; `v_peak = max |v|`.
///
/// Returns NaN for fewer than 3 samples, a non-finite sample, an all-zero profile or bad `fs`.
pub fn dimensionless_jerk(speed: &[f64], fs: f64) -> f64 {
    dimensionless_jerk_over(speed, fs, speed.len() as f64 / fs)
}

/// [`dimensionless_jerk`] with the movement's duration `duration_s` as `T` instead of `n / fs`.
///
/// NaN also for a non-positive or non-finite duration.
pub fn dimensionless_jerk_over(speed: &[f64], fs: f64, duration_s: f64) -> f64 {
    let n = speed.len();
    if n < 3
        || !(fs > 0.0 && fs.is_finite())
        || !(duration_s > 0.0 && duration_s.is_finite())
        || speed.iter().any(|x| !x.is_finite())
    {
        return f64::NAN;
    }
    let v_peak = speed.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
    if v_peak <= 0.0 {
        return f64::NAN;
    }
    let dt = 1.0 / fs;
    let duration = duration_s;
    let sum_sq: f64 = speed
        .windows(3)
        .map(|w| {
            let j = (w[2] - 2.0 * w[1] + w[0]) / (dt * dt);
            j * j
        })
        .sum();
    -(duration.powi(3) / (v_peak * v_peak)) * sum_sq * dt
}

/// Log dimensionless jerk of a speed profile: `-ln(-dimensionless_jerk)`; closer to 0 is
/// smoother. A profile with zero jerk gives `+inf`; degenerate input gives NaN (see
/// [`dimensionless_jerk`]).
pub fn ldlj(speed: &[f64], fs: f64) -> f64 {
    -(-dimensionless_jerk(speed, fs)).ln()
}

/// LDLJ of one movement whose speed is sampled from its first to its last sample at `fs`:
/// `-ln(T^3 / v_peak^2 * sum(jerk^2) / fs)` as [`ldlj`], but with `T = (n - 1) / fs`, the time
/// from the first to the last sample (the movement's `end_s - start_s`). The reference code's
/// `T = n / fs` counts one sample interval more than the movement lasts: for a 1 s movement at
/// 100 Hz that lowers LDLJ by `3 ln(1.01) = 0.03`.
pub fn movement_ldlj(speed: &[f64], fs: f64) -> f64 {
    let duration = speed.len().saturating_sub(1) as f64 / fs;
    -(-dimensionless_jerk_over(speed, fs, duration)).ln()
}

/// A signal on a uniform time grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Resampled {
    /// `t[0] + k / hz`, up to the last original time.
    pub t: Vec<f64>,
    /// Linearly interpolated values.
    pub v: Vec<f64>,
}

/// Linear interpolation of `(t, v)` onto the grid `t[0] + k / hz`, `k = 0, 1, ...` while the
/// grid time does not exceed `t[n-1]` (with a 1e-9 sample tolerance).
///
/// `t` must be finite and strictly increasing, with at least one sample; `hz > 0`.
pub fn resample_uniform(t: &[f64], v: &[f64], hz: f64) -> Result<Resampled, MetricsError> {
    check_series(t, v, 1)?;
    if !(hz > 0.0 && hz.is_finite()) {
        return Err(MetricsError::InvalidParameter("resampling rate must be positive"));
    }
    let t0 = t[0];
    let count = ((t[t.len() - 1] - t0) * hz + 1e-9).floor() as usize + 1;
    let mut out_t = Vec::with_capacity(count);
    let mut out_v = Vec::with_capacity(count);
    let mut j = 0;
    for k in 0..count {
        let tk = t0 + k as f64 / hz;
        while j + 2 < t.len() && t[j + 1] <= tk {
            j += 1;
        }
        let value = if t.len() == 1 {
            v[0]
        } else {
            let (ta, tb) = (t[j], t[j + 1]);
            let s = ((tk - ta) / (tb - ta)).clamp(0.0, 1.0);
            v[j] + s * (v[j + 1] - v[j])
        };
        out_t.push(tk);
        out_v.push(value);
    }
    Ok(Resampled { t: out_t, v: out_v })
}

/// Smoothness of one movement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovementSmoothness {
    /// SPARC with the default [`SparcParams`].
    pub sparc: f64,
    /// Log dimensionless jerk.
    pub ldlj: f64,
}

/// Resamples one movement's speed profile to [`LDLJ_RESAMPLE_HZ`] and computes SPARC (default
/// parameters) and LDLJ on it.
pub fn movement_smoothness(t: &[f64], speed: &[f64]) -> Result<MovementSmoothness, MetricsError> {
    let r = resample_uniform(t, speed, LDLJ_RESAMPLE_HZ)?;
    if r.v.len() < 3 {
        return Err(MetricsError::TooShort {
            needed: 3,
            got: r.v.len(),
        });
    }
    Ok(MovementSmoothness {
        sparc: sparc(&r.v, LDLJ_RESAMPLE_HZ, SparcParams::default()),
        ldlj: ldlj(&r.v, LDLJ_RESAMPLE_HZ),
    })
}
