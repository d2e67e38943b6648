//! Repetitions of a flexion-extension exercise: the closures a therapist counts.
//!
//! Counted from one flexion signal (the caller chooses it; the session metrics use the sum of
//! the measured independent flexion coordinates) by its turning points with hysteresis: a
//! swing counts only once the signal has moved at least `hysteresis` away from the last
//! turning point, so noise smaller than that neither starts nor ends a swing. A repetition is
//! one rising (flexing) swing; a closure the session ends on counts too, an opening does not.
//! Unlike the movement segmentation of the speed (SPARC, LDLJ), this does not need the hand to
//! pause between closures: continuous open-close motion counts one per cycle.

/// Direction of the swing in progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Swing {
    /// No swing of `hysteresis` yet since the start.
    Undecided,
    Rising,
    Falling,
}

/// The number of rising swings of at least `hysteresis` between turning points of `signal`.
///
/// A swing starts when the signal has moved `hysteresis` or more from the last turning point
/// (the lowest or highest value since the previous turn, or since the start); non-finite
/// values are skipped. A non-positive or non-finite `hysteresis` counts nothing.
pub fn rising_swings(signal: impl IntoIterator<Item = f64>, hysteresis: f64) -> u32 {
    if !(hysteresis.is_finite() && hysteresis > 0.0) {
        return 0;
    }
    let mut values = signal.into_iter().filter(|x| x.is_finite());
    let Some(first) = values.next() else {
        return 0;
    };
    let (mut swing, mut lo, mut hi) = (Swing::Undecided, first, first);
    let mut count = 0u32;
    for x in values {
        match swing {
            Swing::Undecided | Swing::Falling if x - lo >= hysteresis => {
                swing = Swing::Rising;
                count = count.saturating_add(1);
                hi = x;
            }
            Swing::Undecided | Swing::Rising if hi - x >= hysteresis => {
                swing = Swing::Falling;
                lo = x;
            }
            Swing::Undecided | Swing::Rising | Swing::Falling => {}
        }
        // The running extremes of the swing in progress (both while undecided).
        match swing {
            Swing::Undecided => {
                lo = lo.min(x);
                hi = hi.max(x);
            }
            Swing::Rising => hi = hi.max(x),
            Swing::Falling => lo = lo.min(x),
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn closures_from_rest_count_one_each_and_an_unfinished_one_counts() {
        // 1 - cos: starts open, three closures, ends open.
        let s = (0..600).map(|k| 1.0 - (PI * k as f64 / 100.0).cos());
        assert_eq!(rising_swings(s, 0.5), 3);
        // Ending closed (two and a half cycles): the last closure counts.
        let s = (0..500).map(|k| 1.0 - (PI * k as f64 / 100.0).cos());
        assert_eq!(rising_swings(s, 0.5), 3);
        // Starting closed and opening first (closed, open, closed, open, closed, open): only
        // the two closures count.
        let s = (0..500).map(|k| 1.0 + (PI * k as f64 / 100.0).cos());
        assert_eq!(rising_swings(s, 0.5), 2);
    }

    #[test]
    fn swings_smaller_than_the_hysteresis_and_bad_input_count_nothing() {
        let s: Vec<f64> = (0..600).map(|k| 0.1 * (PI * k as f64 / 10.0).sin()).collect();
        assert_eq!(rising_swings(s.iter().copied(), 0.25), 0);
        // 30 cycles starting at 0 rising: the first rise (0.1) is too small, the other 29 count.
        assert_eq!(rising_swings(s.iter().copied(), 0.15), 29);
        assert_eq!(rising_swings(s.iter().copied(), 0.0), 0);
        assert_eq!(rising_swings(s.iter().copied(), f64::NAN), 0);
        assert_eq!(rising_swings([], 1.0), 0);
        assert_eq!(rising_swings([f64::NAN, 0.0, 2.0, f64::INFINITY, 0.0, 2.0], 1.0), 2);
    }
}
