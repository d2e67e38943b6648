//! Sine and cosine together for the FK hot path.
//!
//! Every joint costs one sine and one cosine of the same angle. libm computes them behind a
//! call with its own range reduction for arbitrary arguments; joint angles are small, so a
//! short Cody-Waite reduction by pi/2 and the fdlibm minimax kernels (the coefficients of
//! `__kernel_sin` / `__kernel_cos`, accurate to < 1 ulp on [-pi/4, pi/4]) inline into the chain
//! loop. Arguments beyond 1e5 rad or non-finite ones go to the standard library.

// The fdlibm constants keep their published digits.
#![allow(clippy::excessive_precision)]

const PIO2_HI: f64 = 1.570_796_326_734_125_614_17; // first 33 bits of pi/2
const PIO2_LO: f64 = 6.077_100_506_506_192_249_32e-11; // pi/2 - PIO2_HI
const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;

const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;

const C1: f64 = 4.166_666_666_666_660_190_37e-02;
const C2: f64 = -1.388_888_888_887_410_957_49e-03;
const C3: f64 = 2.480_158_728_947_672_941_78e-05;
const C4: f64 = -2.755_731_435_139_066_330_35e-07;
const C5: f64 = 2.087_572_321_298_174_827_90e-09;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

#[inline(always)]
fn kernel(r: f64) -> (f64, f64) {
    let z = r * r;
    let sp = S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)));
    let s = r + z * r * (S1 + z * sp);
    let cp = z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6)))));
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    let c = w + (((1.0 - w) - hz) + z * cp);
    (s, c)
}

/// `(sin x, cos x)`.
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    if x.is_nan() || x.abs() >= 1e5 {
        return x.sin_cos();
    }
    let n = (x * TWO_OVER_PI).round();
    let r = (x - n * PIO2_HI) - n * PIO2_LO;
    let (s, c) = kernel(r);
    match (n as i64) & 3 {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_standard_library_to_a_few_ulp() {
        let mut worst: f64 = 0.0;
        let n = 2_000_000;
        for i in 0..=n {
            let x = -8.0 + 16.0 * i as f64 / n as f64;
            let (s, c) = sin_cos(x);
            let (es, ec) = x.sin_cos();
            worst = worst.max((s - es).abs()).max((c - ec).abs());
        }
        assert!(worst < 4e-16, "worst absolute error {worst}");
        for x in [0.0, -0.0, 1e-300, 1e5 + 0.5, 1e9, f64::NAN, f64::INFINITY] {
            let (s, c) = sin_cos(x);
            let (es, ec) = x.sin_cos();
            assert!((s == es || (s.is_nan() && es.is_nan())) || (s - es).abs() < 1e-15);
            assert!((c == ec || (c.is_nan() && ec.is_nan())) || (c - ec).abs() < 1e-15);
        }
    }
}
