//! The metrics of a closed session (DESIGN.md section 6), computed once at close and stored as
//! JSON with the session. Progress queries read only these.
//!
//! [`compute_metrics`] is pure: the session's samples (already joint angles) and the model in,
//! the stored record [`SessionMetrics`] ([`crate::progress::session_metrics`]) out, built on the
//! functions of [`crate::progress`] (`joint_range`, TAM and Strickland, `resample_uniform`,
//! `sparc`, `ldlj`). Per measured joint: range and peak speed and its limit flags; per finger
//! whose TAM joints are measured: TAM against 260 deg (thumb: 140 deg), ASSH grade, Strickland;
//! the movements of the speed of the modality's independent coordinates, found by the rule
//! [`segmentation_rule`] states (stored with the values), with SPARC and LDLJ each; the least
//! squares ratios of coupled joints against the model's K. One pass per joint group over the
//! rows and no allocation per sample.
//!
//! Angles are radians except the clinical scores (TAM, Strickland), which are degrees and
//! percent as clinics use them. What is stored at close is graded against the population
//! normal; [`graded_tam`] grades against the other hand when the metrics are read.

use crate::kinematics::{Finger, HandModel, JOINT_COUNT, JointId, Modality, ModalityModel};
use crate::progress::input::finite_or_zero;
use crate::progress::session_metrics::population_tam_normal;
use crate::progress::{
    CouplingFidelity, FingerMetrics, JointArc, JointMetrics, JointRange, LDLJ_RESAMPLE_HZ, MetricsError, Movement,
    SessionMetrics, Smoothness, SparcParams, TamGrade, graded_tam, joint_range, movement_ldlj, resample_uniform,
    rising_swings, sparc, strickland, tam_deg,
};

// ---------------------------------------------------------------------------------------------
// Computation
// ---------------------------------------------------------------------------------------------

/// Rate the speed profile is resampled to before segmentation, SPARC and LDLJ.
pub const SEGMENTATION_HZ: f64 = LDLJ_RESAMPLE_HZ;

/// The movement threshold as a fraction of the session's reference speed.
pub const MOVEMENT_THRESHOLD_FRACTION: f64 = 0.10;

/// The threshold never goes below this speed, rad/s, so that numerical or sensor noise of a
/// hand at rest is not counted as movements.
pub const MOVEMENT_MIN_THRESHOLD_RAD_S: f64 = 0.01;

/// A movement lasts at least this long above the threshold (also the window of the reference
/// speed), seconds.
pub const MOVEMENT_MIN_DURATION_S: f64 = 0.2;

/// Stretches above the threshold separated by less than this are one movement, seconds.
pub const MOVEMENT_MERGE_GAP_S: f64 = 0.1;

/// A movement longer than this (continuous motion without a pause) is split at its slowest
/// point, seconds. Repetitions of finger exercises last a few seconds; this also bounds the
/// cost of SPARC, whose FFT grows with the movement's length.
pub const MOVEMENT_MAX_DURATION_S: f64 = 10.0;

/// A repetition is a flexion swing of at least this fraction of the session's range of the
/// flexion signal (and at least [`REPETITION_MIN_SWING_RAD`]).
pub const REPETITION_HYSTERESIS_FRACTION: f64 = 0.25;

/// The smallest swing of the flexion signal that counts, radians: a hand at rest with sensor
/// noise counts no repetition.
pub const REPETITION_MIN_SWING_RAD: f64 = 0.05;

/// The samples of a session, already turned into joint angles.
#[derive(Debug, Clone, Copy)]
pub struct SessionSamples<'a> {
    /// Seconds, finite and strictly increasing.
    pub t: &'a [f64],
    /// [`JOINT_COUNT`] angles per sample, row after row, in [`JointId`] order, radians.
    pub joints: &'a [f64],
    /// Per sample: bit `JointId::index()` set when that joint is outside its anatomical limits.
    pub outside_anatomical: &'a [u32],
    /// The same for the patient's safe limits.
    pub outside_safe: &'a [u32],
    /// Fingertip sessions: the IK residual of each sample, metres.
    pub ik_residual: Option<&'a [f64]>,
}

/// What the metrics of a session are computed against.
#[derive(Debug, Clone, Copy)]
pub struct MetricsContext<'a> {
    /// The model version the session was recorded with.
    pub model: &'a HandModel,
    /// The session's modality: its independent coordinates give the speed profile, its
    /// couplings the ratios the fitted ones are compared with.
    pub modality: Modality,
    /// Joints measured (or derived from measured ones): bit `JointId::index()`. Others are left
    /// out of every metric.
    pub measured: u32,
}

/// The segmentation rule in words, with its numbers (stored with the values).
pub fn segmentation_rule(coordinates: &[JointId]) -> String {
    let names: Vec<&str> = coordinates.iter().map(|j| j.name()).collect();
    let speed_of = if names.is_empty() {
        "no measured independent coordinate: no movements".to_owned()
    } else {
        names.join(", ")
    };
    format!(
        "speed = norm of the velocity (central differences) of the modality's measured independent \
         coordinates ({speed_of}), linearly resampled to {hz} Hz; reference speed = the highest \
         speed sustained for {min_s} s (maximum over {min_s} s windows of the window's minimum); \
         threshold = max({pct} % of the reference, {floor} rad/s); a movement is a maximal stretch \
         above the threshold, stretches less than {gap} s apart merged, kept when it lasts at least \
         {min_s} s, then extended on each side to the nearest local minimum of the speed; a movement \
         longer than {max_s} s is split at the lowest speed of its middle half, repeatedly, until no \
         part exceeds {max_s} s; SPARC (fc {fc} Hz, threshold {amp}, pad level {pad}) and LDLJ on \
         each movement's {hz} Hz speed, LDLJ with T = end - start of the movement",
        hz = SEGMENTATION_HZ,
        min_s = MOVEMENT_MIN_DURATION_S,
        pct = MOVEMENT_THRESHOLD_FRACTION * 100.0,
        floor = MOVEMENT_MIN_THRESHOLD_RAD_S,
        gap = MOVEMENT_MERGE_GAP_S,
        max_s = MOVEMENT_MAX_DURATION_S,
        fc = SparcParams::default().fc,
        amp = SparcParams::default().amp_threshold,
        pad = SparcParams::default().pad_level,
    )
}

/// The repetition rule in words, with its numbers (stored with the value).
pub fn repetition_rule(flexion: &[JointId]) -> String {
    let names: Vec<&str> = flexion.iter().map(|j| j.name()).collect();
    let signal = if names.is_empty() {
        "no measured independent flexion coordinate: no repetitions".to_owned()
    } else {
        names.join(" + ")
    };
    format!(
        "repetitions = flexion-extension cycles of the flexion signal (sum of the measured independent \
         flexion coordinates, abduction left out: {signal}), one per rising swing between turning points \
         with a hysteresis of {pct} % of the signal's range over the session (at least {floor} rad): \
         a turn counts once the signal has moved that far back from its extreme; a closure the \
         session ends on counts, an opening alone does not",
        pct = REPETITION_HYSTERESIS_FRACTION * 100.0,
        floor = REPETITION_MIN_SWING_RAD,
    )
}

/// The independent coordinates of a session that flex (abduction, `*_AA`, left out).
fn flexion_coordinates(coordinates: &[JointId]) -> Vec<JointId> {
    coordinates
        .iter()
        .copied()
        .filter(|j| !j.name().ends_with("_AA"))
        .collect()
}

/// Flexion-extension cycles (see [`repetition_rule`]) of the row-major joint angles.
fn count_repetitions(joints: &[f64], flexion: &[JointId]) -> u32 {
    if flexion.is_empty() {
        return 0;
    }
    let idx: Vec<usize> = flexion.iter().map(|j| j.index()).collect();
    let signal = || {
        joints
            .chunks_exact(JOINT_COUNT)
            .map(|row| idx.iter().map(|&k| row[k]).sum::<f64>())
    };
    let (lo, hi) = signal().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    if !(hi - lo).is_finite() {
        return 0;
    }
    let hysteresis = (REPETITION_HYSTERESIS_FRACTION * (hi - lo)).max(REPETITION_MIN_SWING_RAD);
    rising_swings(signal(), hysteresis)
}

/// Computes the metrics of a closed session.
///
/// Degenerate sessions are not errors: no samples gives empty metrics, one sample or no motion
/// gives zero ranges and speeds and no movements. Every value is finite. Errors only for
/// malformed input: slices of disagreeing lengths, times not strictly increasing, a non-finite
/// time, angle or residual.
pub fn compute_metrics(ctx: &MetricsContext, s: &SessionSamples) -> Result<SessionMetrics, MetricsError> {
    let n = s.t.len();
    validate(s)?;
    let measured: Vec<JointId> = JointId::ALL
        .into_iter()
        .filter(|j| is_measured(ctx.measured, *j))
        .collect();
    let modality = ctx.model.modality(ctx.modality);
    let speed_coordinates: Vec<JointId> = modality
        .coordinates()
        .iter()
        .copied()
        .filter(|j| is_measured(ctx.measured, *j))
        .collect();

    let (mut joint_safe, mut joint_anat) = ([0u64; JOINT_COUNT], [0u64; JOINT_COUNT]);
    let samples_outside_safe = count_flags(s.outside_safe, &mut joint_safe);
    let samples_outside_anatomical = count_flags(s.outside_anatomical, &mut joint_anat);

    let mut joints = Vec::with_capacity(measured.len());
    let mut ranges: [Option<JointRange>; JOINT_COUNT] = [None; JOINT_COUNT];
    if n > 0 {
        for (j, r) in joint_ranges(s.t, s.joints, &measured)? {
            ranges[j.index()] = Some(r);
            joints.push(JointMetrics {
                joint: j,
                min_rad: r.min,
                max_rad: r.max,
                range_rad: r.range,
                peak_speed_rad_s: finite_or_zero(r.peak_speed),
                outside_safe: joint_safe[j.index()],
                outside_anatomical: joint_anat[j.index()],
            });
        }
    }

    let fingers = Finger::ALL
        .into_iter()
        .filter_map(|f| finger_metrics(f, &ranges))
        .collect();

    let smoothness = smoothness(s.t, s.joints, &speed_coordinates)?;
    let coupling = if n > 0 {
        coupling_fidelity(ctx.measured, s.joints, modality)
    } else {
        Vec::new()
    };

    let (ik_residual_max_m, ik_residual_rms_m) = match s.ik_residual {
        Some(r) if !r.is_empty() => {
            let max = r.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
            let rms = (r.iter().map(|x| x * x).sum::<f64>() / r.len() as f64).sqrt();
            (finite_or_zero(max), finite_or_zero(rms))
        }
        _ => (0.0, 0.0),
    };

    Ok(SessionMetrics {
        sample_count: n as u64,
        duration_s: if n > 1 { s.t[n - 1] - s.t[0] } else { 0.0 },
        joints,
        fingers,
        smoothness,
        coupling,
        samples_outside_safe,
        samples_outside_anatomical,
        ik_residual_max_m,
        ik_residual_rms_m,
    })
}

/// [`joint_range`] of every measured joint. The row-major angles are copied into columns a few
/// joints at a time (one cache-friendly pass over the rows per group): a small reused buffer
/// rather than a transposed copy of the whole session.
fn joint_ranges(t: &[f64], joints: &[f64], measured: &[JointId]) -> Result<Vec<(JointId, JointRange)>, MetricsError> {
    const GROUP: usize = 4;
    const BLOCK: usize = 256;
    let n = t.len();
    let mut out = Vec::with_capacity(measured.len());
    if n == 0 {
        return Ok(out);
    }
    let mut buffer = vec![0.0; n * GROUP.min(measured.len())];
    for group in measured.chunks(GROUP) {
        let mut cols: Vec<&mut [f64]> = buffer.chunks_exact_mut(n).take(group.len()).collect();
        // Blocks of rows small enough to stay in cache while each column takes its values.
        for (b, rows) in joints.chunks(BLOCK * JOINT_COUNT).enumerate() {
            for (col, j) in cols.iter_mut().zip(group) {
                for (d, row) in col[b * BLOCK..].iter_mut().zip(rows.chunks_exact(JOINT_COUNT)) {
                    *d = row[j.index()];
                }
            }
        }
        for (col, &j) in cols.iter().zip(group) {
            out.push((j, joint_range(t, col)?));
        }
    }
    Ok(out)
}

fn is_measured(mask: u32, j: JointId) -> bool {
    mask & (1 << j.index()) != 0
}

fn validate(s: &SessionSamples) -> Result<(), MetricsError> {
    let n = s.t.len();
    if n.checked_mul(JOINT_COUNT) != Some(s.joints.len()) {
        return Err(MetricsError::InvalidParameter(
            "joint angles must hold 24 values per sample",
        ));
    }
    for len in [
        s.outside_anatomical.len(),
        s.outside_safe.len(),
        s.ik_residual.map_or(n, <[f64]>::len),
    ] {
        if len != n {
            return Err(MetricsError::LengthMismatch { times: n, values: len });
        }
    }
    if let Some(index) = s.t.iter().position(|x| !x.is_finite()) {
        return Err(MetricsError::NonFinite { index });
    }
    if let Some(index) = (1..n).find(|&i| s.t[i] <= s.t[i - 1]) {
        return Err(MetricsError::TimesNotIncreasing { index });
    }
    // Branch-free per block so that the common all-finite case is a vectorised pass.
    if !s
        .joints
        .chunks(4096)
        .all(|b| b.iter().fold(true, |ok, x| ok & x.is_finite()))
        && let Some(k) = s.joints.iter().position(|x| !x.is_finite())
    {
        return Err(MetricsError::NonFinite { index: k / JOINT_COUNT });
    }
    if let Some(index) = s.ik_residual.and_then(|r| r.iter().position(|x| !x.is_finite())) {
        return Err(MetricsError::NonFinite { index });
    }
    Ok(())
}

/// Counts samples with any of the 24 joint bits set, and per joint the samples with its bit set.
fn count_flags(masks: &[u32], per_joint: &mut [u64; JOINT_COUNT]) -> u64 {
    const JOINT_BITS: u32 = (1 << JOINT_COUNT) - 1;
    let mut any = 0;
    for &m in masks {
        let mut m = m & JOINT_BITS;
        if m != 0 {
            any += 1;
        }
        while m != 0 {
            per_joint[m.trailing_zeros() as usize] += 1;
            m &= m - 1;
        }
    }
    any
}

/// TAM joints of a finger: long fingers MCP_FE, PIP, DIP; the thumb MCP and IP.
fn tam_joints(f: Finger) -> &'static [JointId] {
    match f {
        Finger::Index => &[JointId::IndexMCP_FE, JointId::IndexPIP, JointId::IndexDIP],
        Finger::Middle => &[JointId::MiddleMCP_FE, JointId::MiddlePIP, JointId::MiddleDIP],
        Finger::Ring => &[JointId::RingMCP_FE, JointId::RingPIP, JointId::RingDIP],
        Finger::Little => &[JointId::LittleMCP_FE, JointId::LittlePIP, JointId::LittleDIP],
        Finger::Thumb => &[JointId::ThumbMCP, JointId::ThumbIP],
    }
}

/// Graded against the population normal, as stored at close.
fn finger_metrics(f: Finger, ranges: &[Option<JointRange>; JOINT_COUNT]) -> Option<FingerMetrics> {
    let mut arcs = [JointArc::from_range(0.0, 0.0); 3];
    for (arc, j) in arcs.iter_mut().zip(tam_joints(f)) {
        *arc = ranges[j.index()]?.arc();
    }
    // The thumb's third arc stays the null arc (flexion 0, no deficit).
    let [mcp, pip, dip] = arcs;
    let tam_deg = finite_or_zero(tam_deg(mcp, pip, dip));
    let (strickland_percent, strickland_grade) = if f == Finger::Thumb {
        (None, None)
    } else {
        let s = strickland(pip, dip);
        (Some(finite_or_zero(s.percent)), Some(s.grade))
    };
    let stored = FingerMetrics {
        finger: f,
        tam_deg,
        tam_normal_deg: population_tam_normal(f),
        normal_from_other_hand: false,
        tam_percent_of_normal: 0.0,
        tam_grade: TamGrade::Poor,
        strickland_percent,
        strickland_grade,
    };
    Some(graded_tam(&stored, None))
}

/// The speed profile, its segmentation and the smoothness of each movement.
fn smoothness(t: &[f64], joints: &[f64], coordinates: &[JointId]) -> Result<Smoothness, MetricsError> {
    let segmentation_rule = segmentation_rule(coordinates);
    let flexion = flexion_coordinates(coordinates);
    let repetition_rule = repetition_rule(&flexion);
    let repetitions = count_repetitions(joints, &flexion);
    if t.len() < 2 || coordinates.is_empty() {
        return Ok(Smoothness {
            segmentation_rule,
            movements: Vec::new(),
            repetitions,
            repetition_rule,
            sparc_median: 0.0,
            ldlj_median: 0.0,
        });
    }
    let speed = coordinate_speed(t, joints, coordinates);
    let uniform = resample_uniform(t, &speed, SEGMENTATION_HZ)?;
    let segments = segment_movements(&uniform.v, SEGMENTATION_HZ);
    let movements: Vec<Movement> = segments
        .iter()
        .map(|&(a, b)| {
            let v = &uniform.v[a..=b];
            Movement {
                start_s: uniform.t[a],
                end_s: uniform.t[b],
                sparc: finite_or_zero(sparc(v, SEGMENTATION_HZ, SparcParams::default())),
                ldlj: finite_or_zero(movement_ldlj(v, SEGMENTATION_HZ)),
                peak_speed_rad_s: v.iter().copied().fold(0.0, f64::max),
            }
        })
        .collect();
    let sparc_median = median(movements.iter().map(|m| m.sparc));
    let ldlj_median = median(movements.iter().map(|m| m.ldlj));
    Ok(Smoothness {
        segmentation_rule,
        repetitions,
        repetition_rule,
        movements,
        sparc_median,
        ldlj_median,
    })
}

/// `|d q / dt|` at every sample over the given joints: central differences inside, one-sided
/// at the ends (as [`joint_range`] does), in one pass over the rows. Needs at least 2 samples.
fn coordinate_speed(t: &[f64], joints: &[f64], coordinates: &[JointId]) -> Vec<f64> {
    let n = t.len();
    let idx: Vec<usize> = coordinates.iter().map(|j| j.index()).collect();
    let row = |i: usize| &joints[i * JOINT_COUNT..(i + 1) * JOINT_COUNT];
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            let (ra, rb) = (row(a), row(b));
            let inv_dt = 1.0 / (t[b] - t[a]);
            idx.iter()
                .map(|&k| {
                    let w = (rb[k] - ra[k]) * inv_dt;
                    w * w
                })
                .sum::<f64>()
                .sqrt()
        })
        .collect()
}

/// Movements of a uniformly sampled speed profile as inclusive index ranges (see
/// [`segmentation_rule`]).
fn segment_movements(speed: &[f64], hz: f64) -> Vec<(usize, usize)> {
    let n = speed.len();
    // Durations in samples of the uniform grid.
    let min_len = (MOVEMENT_MIN_DURATION_S * hz).round() as usize;
    let merge_gap = (MOVEMENT_MERGE_GAP_S * hz).round() as usize;
    if n <= min_len {
        return Vec::new();
    }
    // The highest speed held over a whole window spanning the minimum duration: a spike
    // shorter than a movement does not raise the threshold.
    let reference = speed
        .windows(min_len + 1)
        .map(|w| w.iter().copied().fold(f64::INFINITY, f64::min))
        .fold(0.0, f64::max);
    let threshold = (MOVEMENT_THRESHOLD_FRACTION * reference).max(MOVEMENT_MIN_THRESHOLD_RAD_S);

    // Maximal stretches above the threshold, merged when closer than the gap.
    let mut stretches: Vec<(usize, usize)> = Vec::new();
    let mut i = 0;
    while i < n {
        if speed[i] > threshold {
            let start = i;
            while i + 1 < n && speed[i + 1] > threshold {
                i += 1;
            }
            match stretches.last_mut() {
                Some(last) if start - last.1 < merge_gap => last.1 = i,
                _ => stretches.push((start, i)),
            }
        }
        i += 1;
    }
    stretches.retain(|&(a, b)| b - a >= min_len);

    // Extend each to the nearest local minimum on both sides, never into the previous one.
    let mut previous_end = 0;
    for (a, b) in stretches.iter_mut() {
        while *a > previous_end && speed[*a - 1] < speed[*a] {
            *a -= 1;
        }
        while *b + 1 < n && speed[*b + 1] < speed[*b] {
            *b += 1;
        }
        previous_end = *b;
    }

    // Split the long ones at the lowest speed of their middle half until no part is too long.
    let max_len = (MOVEMENT_MAX_DURATION_S * hz).round() as usize;
    let mut movements = Vec::with_capacity(stretches.len());
    let mut pending = Vec::new();
    for stretch in stretches {
        pending.push(stretch);
        while let Some((a, b)) = pending.pop() {
            if b - a <= max_len {
                movements.push((a, b));
                continue;
            }
            let quarter = (b - a) / 4;
            let (lo, hi) = (a + quarter, b - quarter);
            let split = (lo..=hi).fold(lo, |m, i| if speed[i] < speed[m] { i } else { m });
            // The right part waits under the left one: movements come out in time order.
            pending.push((split, b));
            pending.push((a, split));
        }
    }
    movements
}

/// Median of finite values; 0 when there are none.
fn median(values: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// The pairs fitted: every coupling of the modality between measured joints, and the PIP and
/// DIP of each long finger on its MCP_FE when the three are measured; in (child, parent) order.
fn coupling_fidelity(measured: u32, joints: &[f64], modality: &ModalityModel) -> Vec<CouplingFidelity> {
    let couplings = modality.couplings().couplings();
    let mut pairs: Vec<(JointId, JointId)> = couplings
        .iter()
        .filter(|c| is_measured(measured, c.child) && is_measured(measured, c.parent))
        .map(|c| (c.child, c.parent))
        .collect();
    for f in Finger::LONG {
        let [mcp, pip, dip] = [tam_joints(f)[0], tam_joints(f)[1], tam_joints(f)[2]];
        if [mcp, pip, dip].iter().all(|j| is_measured(measured, *j)) {
            pairs.push((pip, mcp));
            pairs.push((dip, mcp));
        }
    }
    pairs.sort();
    pairs.dedup();
    let fits = fit_lines(joints, &pairs);
    pairs
        .into_iter()
        .zip(fits)
        .map(|((child, parent), (fitted_ratio, r_squared))| {
            let model_ratio = couplings
                .iter()
                .find(|c| c.child == child && c.parent == parent)
                .map_or(0.0, |c| c.k);
            CouplingFidelity {
                child,
                parent,
                fitted_ratio,
                model_ratio,
                r_squared,
            }
        })
        .collect()
}

/// Least squares `child = slope parent + c` of each `(child, parent)` pair over the row-major
/// angles, in two passes over the rows (means, then centred sums): the slope and r² of each.
fn fit_lines(joints: &[f64], pairs: &[(JointId, JointId)]) -> Vec<(f64, f64)> {
    let rows = joints.chunks_exact(JOINT_COUNT);
    let n = rows.len();
    if n == 0 {
        return vec![(0.0, 0.0); pairs.len()];
    }
    let mut mean = [0.0; JOINT_COUNT];
    for row in rows.clone() {
        for (m, x) in mean.iter_mut().zip(row) {
            *m += x;
        }
    }
    for m in &mut mean {
        *m /= n as f64;
    }
    let idx: Vec<(usize, usize)> = pairs.iter().map(|(c, p)| (p.index(), c.index())).collect();
    // (sxx, syy, sxy) of each pair.
    let mut sums = vec![[0.0; 3]; pairs.len()];
    for row in rows {
        for (acc, &(x, y)) in sums.iter_mut().zip(&idx) {
            let (dx, dy) = (row[x] - mean[x], row[y] - mean[y]);
            acc[0] += dx * dx;
            acc[1] += dy * dy;
            acc[2] += dx * dy;
        }
    }
    sums.iter().map(|&[sxx, syy, sxy]| line_fit(n, sxx, syy, sxy)).collect()
}

/// Slope and r² from the centred sums of `n` points. A constant `x` (spread below 1e-12 rad)
/// gives (0, 0); a constant `y` with a moving `x` is fitted exactly: (slope, 1).
fn line_fit(n: usize, sxx: f64, syy: f64, sxy: f64) -> (f64, f64) {
    const SPREAD: f64 = 1e-12;
    let floor = n as f64 * SPREAD * SPREAD;
    // NaN sums count as no spread.
    if sxx.is_nan() || sxx <= floor {
        return (0.0, 0.0);
    }
    let slope = sxy / sxx;
    let r2 = if syy > floor {
        (sxy * sxy / (sxx * syy)).clamp(0.0, 1.0)
    } else {
        1.0
    };
    (finite_or_zero(slope), finite_or_zero(r2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::CouplingSet;
    use crate::progress::{self, StricklandGrade, TAM_NORMAL_DEG, THUMB_TAM_NORMAL_DEG};
    use std::f64::consts::PI;

    const HZ: f64 = 100.0;

    /// A session built sample by sample.
    struct Session {
        t: Vec<f64>,
        joints: Vec<f64>,
        anatomical: Vec<u32>,
        safe: Vec<u32>,
        ik: Option<Vec<f64>>,
    }

    impl Session {
        /// `n` samples at 100 Hz, angles from `f(t, &mut angles)`.
        fn from_fn(n: usize, mut f: impl FnMut(f64, &mut [f64; JOINT_COUNT])) -> Session {
            let mut s = Session {
                t: Vec::with_capacity(n),
                joints: Vec::with_capacity(n * JOINT_COUNT),
                anatomical: vec![0; n],
                safe: vec![0; n],
                ik: None,
            };
            for i in 0..n {
                let t = i as f64 / HZ;
                let mut q = [0.0; JOINT_COUNT];
                f(t, &mut q);
                s.t.push(t);
                s.joints.extend_from_slice(&q);
            }
            s
        }

        fn samples(&self) -> SessionSamples<'_> {
            SessionSamples {
                t: &self.t,
                joints: &self.joints,
                outside_anatomical: &self.anatomical,
                outside_safe: &self.safe,
                ik_residual: self.ik.as_deref(),
            }
        }
    }

    fn mask(joints: &[JointId]) -> u32 {
        joints.iter().fold(0, |m, j| m | (1 << j.index()))
    }

    fn ctx(model: &HandModel, modality: Modality, measured: &[JointId]) -> MetricsContext<'static> {
        // Tests leak one model per context so the context can be returned by value.
        let model: &'static HandModel = Box::leak(Box::new(model.clone()));
        MetricsContext {
            model,
            modality,
            measured: mask(measured),
        }
    }

    fn compute(ctx: &MetricsContext, s: &Session) -> SessionMetrics {
        let m = compute_metrics(ctx, &s.samples()).expect("well formed session");
        assert_all_finite(&m);
        m
    }

    /// Every number of the metrics is finite, and the JSON round trip is exact.
    fn assert_all_finite(m: &SessionMetrics) {
        let mut values = vec![m.duration_s, m.ik_residual_max_m, m.ik_residual_rms_m];
        for j in &m.joints {
            values.extend([j.min_rad, j.max_rad, j.range_rad, j.peak_speed_rad_s]);
        }
        for f in &m.fingers {
            values.extend([f.tam_deg, f.tam_normal_deg, f.tam_percent_of_normal]);
            values.extend(f.strickland_percent);
        }
        values.extend([m.smoothness.sparc_median, m.smoothness.ldlj_median]);
        for mv in &m.smoothness.movements {
            values.extend([mv.start_s, mv.end_s, mv.sparc, mv.ldlj, mv.peak_speed_rad_s]);
        }
        for c in &m.coupling {
            values.extend([c.fitted_ratio, c.model_ratio, c.r_squared]);
        }
        assert!(values.iter().all(|v| v.is_finite()), "non-finite value in {m:?}");
        let json = serde_json::to_string(m).expect("serialises");
        let back: SessionMetrics = serde_json::from_str(&json).expect("deserialises");
        assert_eq!(&back, m);
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// Linear ramp from `a` to `b` degrees over `[0, 1]` s.
    fn ramp_deg(t: f64, a: f64, b: f64) -> f64 {
        (a + (b - a) * t.min(1.0)).to_radians()
    }

    const INDEX_TAM: [JointId; 3] = [JointId::IndexMCP_FE, JointId::IndexPIP, JointId::IndexDIP];

    fn index_ramp_session() -> Session {
        // MCP 0 -> 80, PIP 0 -> 100, DIP 10 -> 60 degrees over one second.
        Session::from_fn(101, |t, q| {
            q[JointId::IndexMCP_FE.index()] = ramp_deg(t, 0.0, 80.0);
            q[JointId::IndexPIP.index()] = ramp_deg(t, 0.0, 100.0);
            q[JointId::IndexDIP.index()] = ramp_deg(t, 10.0, 60.0);
        })
    }

    #[test]
    fn tam_of_a_hand_made_index_session() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        let m = compute(&c, &index_ramp_session());
        assert_eq!(m.sample_count, 101);
        assert!(close(m.duration_s, 1.0, 1e-12));
        let joints: Vec<JointId> = m.joints.iter().map(|j| j.joint).collect();
        assert_eq!(joints, INDEX_TAM);
        let mcp = &m.joints[0];
        assert!(close(mcp.min_rad, 0.0, 1e-12) && close(mcp.max_rad, 80f64.to_radians(), 1e-12));
        assert!(close(mcp.range_rad, 80f64.to_radians(), 1e-12));
        assert!(close(mcp.peak_speed_rad_s, 80f64.to_radians(), 1e-9));
        let dip = &m.joints[2];
        assert!(close(dip.min_rad, 10f64.to_radians(), 1e-12) && close(dip.range_rad, 50f64.to_radians(), 1e-12));

        assert_eq!(m.fingers.len(), 1);
        let f = &m.fingers[0];
        assert_eq!(f.finger, Finger::Index);
        assert!(close(f.tam_deg, 230.0, 1e-9), "{}", f.tam_deg);
        assert_eq!(f.tam_normal_deg, 260.0);
        assert!(!f.normal_from_other_hand);
        assert!(close(f.tam_percent_of_normal, 100.0 * 230.0 / 260.0, 1e-9));
        assert!(close(f.tam_percent_of_normal, 88.4615, 1e-4));
        assert_eq!(f.tam_grade, TamGrade::Good);
        // Strickland: (100 + 50) / 175 = 85.71 % -> excellent.
        assert!(close(f.strickland_percent.unwrap(), 100.0 * 150.0 / 175.0, 1e-9));
        assert_eq!(f.strickland_grade, Some(StricklandGrade::Excellent));
    }

    #[test]
    fn tam_percent_is_graded_against_the_other_hand_when_given_one() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        let stored = compute(&c, &index_ramp_session()).fingers[0].clone();
        let f = graded_tam(&stored, Some(250.0));
        assert!(f.normal_from_other_hand);
        assert_eq!(f.tam_normal_deg, 250.0);
        assert!(close(f.tam_percent_of_normal, 92.0, 1e-9));
        assert_eq!(f.tam_grade, TamGrade::Good);
        // Only the normal and what follows from it change.
        assert_eq!(
            (f.tam_deg, f.strickland_percent),
            (stored.tam_deg, stored.strickland_percent)
        );

        let f = graded_tam(&stored, Some(200.0));
        assert!(close(f.tam_percent_of_normal, 115.0, 1e-9));
        assert_eq!(f.tam_grade, TamGrade::Excellent);
        // Graded again without the other hand: the stored grading exactly.
        assert_eq!(graded_tam(&f, None), stored);

        // An unusable other-hand value falls back to the standard normal.
        for bad in [None, Some(0.0), Some(-10.0), Some(f64::NAN), Some(f64::INFINITY)] {
            let f = graded_tam(&stored, bad);
            assert!(!f.normal_from_other_hand);
            assert_eq!(f.tam_normal_deg, TAM_NORMAL_DEG);
            assert_eq!(f, stored);
        }
    }

    #[test]
    fn tam_subtracts_extension_deficits_and_does_not_credit_hyperextension() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        // MCP -20 -> 80 (hyperextension not credited: 80), PIP 15 -> 100 (deficit 15: 85),
        // DIP 10 -> 60 (50): TAM 215 deg = 82.7 %, good; Strickland 135 / 175 = 77.1 %, good.
        let s = Session::from_fn(101, |t, q| {
            q[JointId::IndexMCP_FE.index()] = ramp_deg(t, -20.0, 80.0);
            q[JointId::IndexPIP.index()] = ramp_deg(t, 15.0, 100.0);
            q[JointId::IndexDIP.index()] = ramp_deg(t, 10.0, 60.0);
        });
        let m = compute(&c, &s);
        let f = &m.fingers[0];
        assert!(close(f.tam_deg, 215.0, 1e-9), "{}", f.tam_deg);
        assert_eq!(f.tam_grade, TamGrade::Good);
        assert!(close(f.strickland_percent.unwrap(), 100.0 * 135.0 / 175.0, 1e-9));
        assert_eq!(f.strickland_grade, Some(StricklandGrade::Good));
        // The joint range itself keeps the hyperextension.
        assert!(close(m.joints[0].range_rad, 100f64.to_radians(), 1e-12));
    }

    #[test]
    fn thumb_tam_is_mcp_plus_ip_against_140_degrees() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &[JointId::ThumbMCP, JointId::ThumbIP]);
        let s = Session::from_fn(101, |t, q| {
            q[JointId::ThumbMCP.index()] = ramp_deg(t, 0.0, 50.0);
            q[JointId::ThumbIP.index()] = ramp_deg(t, 5.0, 70.0);
        });
        let m = compute(&c, &s);
        assert_eq!(m.fingers.len(), 1);
        let f = &m.fingers[0];
        assert_eq!(f.finger, Finger::Thumb);
        assert!(close(f.tam_deg, 115.0, 1e-9));
        assert_eq!(f.tam_normal_deg, THUMB_TAM_NORMAL_DEG);
        assert!(close(f.tam_percent_of_normal, 100.0 * 115.0 / 140.0, 1e-9));
        assert_eq!(f.tam_grade, TamGrade::Good);
        assert_eq!(f.strickland_percent, None);
        assert_eq!(f.strickland_grade, None);
    }

    #[test]
    fn only_measured_joints_and_fully_measured_fingers_are_reported() {
        let model = HandModel::default_median_male();
        // Index MCP and PIP only (no DIP): joints reported, no TAM, no coupling of the index
        // DIP; PIP/MCP is a coupling of the modality between measured joints.
        let c = ctx(&model, Modality::Circular, &[JointId::IndexMCP_FE, JointId::IndexPIP]);
        let m = compute(&c, &index_ramp_session());
        let joints: Vec<JointId> = m.joints.iter().map(|j| j.joint).collect();
        assert_eq!(joints, [JointId::IndexMCP_FE, JointId::IndexPIP]);
        assert!(m.fingers.is_empty());
        let pairs: Vec<(JointId, JointId)> = m.coupling.iter().map(|c| (c.child, c.parent)).collect();
        assert_eq!(pairs, [(JointId::IndexPIP, JointId::IndexMCP_FE)]);
        // Nothing measured: nothing per joint, finger or coupling, and no movements.
        let c = ctx(&model, Modality::Circular, &[]);
        let m = compute(&c, &index_ramp_session());
        assert!(m.joints.is_empty() && m.fingers.is_empty() && m.coupling.is_empty());
        assert_eq!(m.smoothness.repetitions, 0);
        assert!(
            m.smoothness
                .segmentation_rule
                .contains("no measured independent coordinate")
        );
    }

    /// Raised-cosine speed bump of duration `d` and area 1 rad: the angle moved `u` s after its
    /// start.
    fn bump_angle(u: f64, d: f64) -> f64 {
        let u = u.clamp(0.0, d);
        u / d - (2.0 * PI * u / d).sin() / (2.0 * PI)
    }

    /// `reps` flex/extend movements of the index MCP, each a raised-cosine speed bump of 1 s
    /// followed by a 1 s rest, after a 1 s rest.
    fn repetitions_session(reps: usize) -> Session {
        let n = (1 + 2 * reps) * 100 + 1;
        Session::from_fn(n, |t, q| {
            let k = ((t - 1.0) / 2.0).floor().clamp(0.0, reps as f64 - 1.0);
            let start = 1.0 + 2.0 * k;
            let within = bump_angle(t - start, 1.0);
            // Even movements flex 0 -> 1 rad, odd ones extend back.
            let angle = if (k as usize).is_multiple_of(2) {
                within
            } else {
                1.0 - within
            };
            q[JointId::IndexMCP_FE.index()] = if t < 1.0 { 0.0 } else { angle };
        })
    }

    #[test]
    fn clean_repetitions_give_one_movement_each_with_the_sparc_of_one_bump() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &[JointId::IndexMCP_FE]);
        let single = compute(&c, &repetitions_session(1));
        assert_eq!(single.smoothness.repetitions, 1);
        let one = &single.smoothness.movements[0];

        // The analytic bump sampled at 100 Hz from rest to rest.
        let bump: Vec<f64> = (0..=100).map(|i| 1.0 - (2.0 * PI * i as f64 / 100.0).cos()).collect();
        let analytic_sparc = sparc(&bump, HZ, SparcParams::default());
        // The speed is the central difference of the angles: 8.8e-5 away from the analytic
        // bump (one more sample of near-zero speed at each end, O(h^2) shape error).
        assert!(
            close(one.sparc, analytic_sparc, 2e-4),
            "{} vs {analytic_sparc}",
            one.sparc
        );
        // The movement spans the bump, extended to the rest on both sides: the central
        // difference sees the motion one sample before it starts and after it ends.
        assert!(
            close(one.start_s, 0.99, 1e-9) && close(one.end_s, 2.01, 1e-9),
            "{one:?}"
        );
        // Peak speed of a unit-area 1 s raised cosine is 2 rad/s; by central differences over
        // h = 0.01 s it is 1 + sin(2 pi h) / (2 pi h).
        let h = 2.0 * PI / HZ;
        assert!(
            close(one.peak_speed_rad_s, 1.0 + h.sin() / h, 1e-9),
            "{}",
            one.peak_speed_rad_s
        );

        for reps in [2, 5, 8] {
            let m = compute(&c, &repetitions_session(reps));
            let sm = &m.smoothness;
            // Each movement is half a cycle (flex, then extend): the closures are the flexions.
            assert_eq!(sm.repetitions as usize, reps.div_ceil(2));
            assert_eq!(sm.movements.len(), reps);
            for (k, mv) in sm.movements.iter().enumerate() {
                let start = 1.0 + 2.0 * k as f64;
                assert!(
                    close(mv.start_s, start - 0.01, 1e-9) && close(mv.end_s, start + 1.01, 1e-9),
                    "{mv:?}"
                );
                assert!(close(mv.sparc, one.sparc, 1e-9), "{} vs {}", mv.sparc, one.sparc);
                assert!(close(mv.ldlj, one.ldlj, 1e-9), "{} vs {}", mv.ldlj, one.ldlj);
            }
            assert!(close(sm.sparc_median, one.sparc, 1e-9));
            assert!(close(sm.ldlj_median, one.ldlj, 1e-9));
        }
    }

    #[test]
    fn a_short_glitch_neither_counts_as_a_movement_nor_hides_the_real_ones() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &[JointId::IndexMCP_FE]);
        let mut s = repetitions_session(3);
        // One sample of the rest between movements 1 and 2 jumps by 0.5 rad: a 25 rad/s spike,
        // 12 times the movements' peak speed.
        let glitch = 250 * JOINT_COUNT + JointId::IndexMCP_FE.index();
        s.joints[glitch] += 0.5;
        let m = compute(&c, &s);
        assert_eq!(m.smoothness.movements.len(), 3);
        // Flex, extend, flex: two closures; the spike at the top only turns the signal earlier.
        assert_eq!(m.smoothness.repetitions, 2);
        assert!(m.joints[0].peak_speed_rad_s > 20.0);
    }

    /// Minimum-jerk position from 0 to 1 over `[0, 1]` (0 before, 1 after).
    fn min_jerk(u: f64) -> f64 {
        let u = u.clamp(0.0, 1.0);
        u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    }

    #[test]
    fn the_readme_tours_three_fist_closures_in_6_s_count_3() {
        // The tour's samples: the nine circular coordinates in the model's order, values
        // f, 0, f, f, 0.13, f, 0, 0, 0.5 f with f = 0.35 (1 - cos(2 pi t / 2)), t = k / 100.
        let model = HandModel::default_median_male();
        let coords = model.modality(Modality::Circular).coordinates().to_vec();
        assert_eq!(coords.len(), 9);
        let s = Session::from_fn(600, |t, q| {
            let f = 0.35 * (1.0 - (2.0 * PI * t / 2.0).cos());
            for (j, v) in coords.iter().zip([f, 0.0, f, f, 0.13, f, 0.0, 0.0, 0.5 * f]) {
                q[j.index()] = v;
            }
        });
        let m = compute(&ctx(&model, Modality::Circular, &coords), &s);
        assert_eq!(m.smoothness.repetitions, 3, "{:?}", m.smoothness.repetition_rule);
        assert!(m.smoothness.repetition_rule.contains("25 % of the signal's range"));
        assert!(!m.smoothness.repetition_rule.contains("_AA"));
    }

    #[test]
    fn two_hundred_and_fifty_noisy_cycles_count_250() {
        // 250 closures over 500 s (2 s each, no pause), 0 to 1.2 rad, with uniform noise of
        // +-0.03 rad on every sample: the movement segmentation sees one continuous motion.
        let model = HandModel::default_median_male();
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut noise = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            0.06 * ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5)
        };
        let s = Session::from_fn(50_000, |t, q| {
            q[JointId::IndexMCP_FE.index()] = 0.6 * (1.0 - (PI * t).cos()) + noise();
        });
        let m = compute(&ctx(&model, Modality::Circular, &[JointId::IndexMCP_FE]), &s);
        assert_eq!(m.smoothness.repetitions, 250);
        assert!(m.smoothness.movements.len() < 250, "{}", m.smoothness.movements.len());
    }

    #[test]
    fn separated_minimum_jerk_closures_keep_their_movements_and_count_one_each() {
        // Five closures: 1 s minimum-jerk flexion to 1 rad, 0.5 s hold, 1 s extension, 1 s rest.
        let model = HandModel::default_median_male();
        let s = Session::from_fn(1 + 100 + 5 * 350, |t, q| {
            let u = t - 1.0;
            let k = (u / 3.5).floor().clamp(0.0, 4.0);
            let w = u - 3.5 * k;
            q[JointId::IndexMCP_FE.index()] = if u < 0.0 { 0.0 } else { min_jerk(w) - min_jerk(w - 1.5) };
        });
        let m = compute(&ctx(&model, Modality::Circular, &[JointId::IndexMCP_FE]), &s);
        assert_eq!(m.smoothness.repetitions, 5);
        // Every flexion and every extension is its own movement, as before.
        assert_eq!(m.smoothness.movements.len(), 10);
        for (k, mv) in m.smoothness.movements.iter().enumerate() {
            let start = 1.0 + 3.5 * (k / 2) as f64 + 1.5 * (k % 2) as f64;
            assert!(
                close(mv.start_s, start - 0.01, 1e-9) && close(mv.end_s, start + 1.01, 1e-9),
                "{k}: {mv:?}"
            );
        }
    }

    #[test]
    fn a_one_second_minimum_jerk_stroke_has_the_closed_form_ldlj() {
        // Closed form: v = 30 u^2 (1 - u)^2 over T = 1 s, v_peak = 1.875, integral of
        // (d2v/dt2)^2 = 720, so the dimensionless jerk is 720 / 1.875^2 = 204.8.
        let model = HandModel::default_median_male();
        let s = Session::from_fn(301, |t, q| q[JointId::IndexMCP_FE.index()] = min_jerk(t - 1.0));
        let m = compute(&ctx(&model, Modality::Circular, &[JointId::IndexMCP_FE]), &s);
        assert_eq!(m.smoothness.movements.len(), 1);
        let mv = &m.smoothness.movements[0];
        let closed_form = -(204.8_f64.ln());
        assert!(close(closed_form, -5.322, 5e-4));
        assert!(close(mv.ldlj, closed_form, 0.02), "{} vs {closed_form}", mv.ldlj);
        // The reference code's duration n / fs (one interval more) is 0.03 lower.
        let speed: Vec<f64> = {
            let coords = [JointId::IndexMCP_FE];
            let v = coordinate_speed(&s.t, &s.joints, &coords);
            v[99..=201].to_vec()
        };
        assert!(close(movement_ldlj(&speed, HZ), mv.ldlj, 1e-12));
        assert!(close(
            progress::ldlj(&speed, HZ) - mv.ldlj,
            -3.0 * (103.0_f64 / 102.0).ln(),
            1e-9
        ));
        assert_eq!(m.smoothness.repetitions, 1);
    }

    #[test]
    fn segmentation_merges_close_stretches_and_drops_short_ones() {
        let profile = |parts: &[(usize, f64)]| -> Vec<f64> {
            parts.iter().flat_map(|&(len, v)| std::iter::repeat_n(v, len)).collect()
        };
        // Two 0.5 s stretches 0.05 s apart: one movement; 0.1 s apart or more: two.
        let close_pair = profile(&[(30, 0.0), (50, 1.0), (6, 0.0), (50, 1.0), (30, 0.0)]);
        assert_eq!(segment_movements(&close_pair, HZ), [(29, 136)]);
        // 9 samples below the threshold: the next stretch starts 0.1 s after the last sample
        // of the first one, not closer: two movements.
        let apart = profile(&[(30, 0.0), (50, 1.0), (9, 0.0), (50, 1.0), (30, 0.0)]);
        assert_eq!(segment_movements(&apart, HZ), [(29, 80), (88, 139)]);
        // 8 below: 0.09 s apart, merged.
        let merged = profile(&[(30, 0.0), (50, 1.0), (8, 0.0), (50, 1.0), (30, 0.0)]);
        assert_eq!(segment_movements(&merged, HZ).len(), 1);
        // A stretch shorter than 0.2 s next to a long one is dropped; exactly 0.2 s is kept.
        let short = profile(&[
            (30, 0.0),
            (50, 1.0),
            (30, 0.0),
            (20, 1.0),
            (30, 0.0),
            (21, 1.0),
            (30, 0.0),
        ]);
        assert_eq!(segment_movements(&short, HZ), [(29, 80), (159, 181)]);
        // Below the absolute floor nothing moves, whatever the relative threshold.
        let still = profile(&[(30, 0.0), (50, 0.009), (30, 0.0)]);
        assert!(segment_movements(&still, HZ).is_empty());
        assert!(segment_movements(&[], HZ).is_empty());
        assert!(segment_movements(&[1.0; 20], HZ).is_empty());
    }

    #[test]
    fn long_movements_are_split_at_their_slowest_point() {
        // Three 4 s repetitions whose speed dips to 0.3 between them, above the threshold:
        // one 12 s stretch, split at the first dip of its middle half (4 s); the 8 s rest stays.
        let mut speed = vec![0.0; 100];
        for i in 0..1200 {
            let u = (i % 400) as f64 / 400.0;
            speed.push(0.3 + 0.7 * (PI * u).sin());
        }
        speed.extend([0.0; 100]);
        let got = segment_movements(&speed, HZ);
        assert_eq!(got, [(99, 500), (500, 1300)]);

        // Continuous motion for 60 s (constant speed with a slow ripple): parts of at most 10 s
        // covering the whole motion, in time order, each starting where the previous ended.
        let mut speed = vec![0.0; 50];
        speed.extend((0..6000).map(|i| 1.0 + 0.1 * (i as f64 * 0.0123).sin()));
        speed.extend([0.0; 50]);
        let parts = segment_movements(&speed, HZ);
        assert!(parts.len() >= 6, "{parts:?}");
        assert_eq!(parts[0].0, 49);
        assert_eq!(parts[parts.len() - 1].1, 6050);
        for w in parts.windows(2) {
            assert_eq!(w[0].1, w[1].0);
        }
        for &(a, b) in &parts {
            assert!(b - a <= 1000 && b - a >= 250, "{parts:?}");
        }
    }

    #[test]
    fn segmentation_rule_is_stored_in_words_with_its_numbers() {
        let rule = segmentation_rule(&[JointId::IndexMCP_FE, JointId::ThumbMCP]);
        for part in [
            "IndexMCP_FE, ThumbMCP",
            "100 Hz",
            "10 % of the reference",
            "0.01 rad/s",
            "0.2 s",
            "0.1 s apart merged",
            "longer than 10 s is split",
            "fc 10 Hz",
            "threshold 0.05",
            "pad level 4",
        ] {
            assert!(rule.contains(part), "{part:?} not in {rule:?}");
        }
        assert_eq!(
            SparcParams::default(),
            SparcParams {
                fc: 10.0,
                amp_threshold: 0.05,
                pad_level: 4
            }
        );
    }

    #[test]
    fn speed_is_the_norm_over_the_measured_coordinates() {
        let model = HandModel::default_median_male();
        let coords = model.modality(Modality::Circular).coordinates();
        assert!(coords.contains(&JointId::IndexMCP_FE) && coords.contains(&JointId::MiddleMCP_FE));
        assert!(!coords.contains(&JointId::IndexPIP));
        // Index and middle MCP move together, 3 and 4 rad per bump: speed 5 per unit bump.
        // The index PIP (a coupled joint, not a coordinate) moving fast is not part of it.
        let s = Session::from_fn(301, |t, q| {
            let b = bump_angle(t - 1.0, 1.0);
            q[JointId::IndexMCP_FE.index()] = 3.0 * b;
            q[JointId::MiddleMCP_FE.index()] = 4.0 * b;
            q[JointId::IndexPIP.index()] = 20.0 * b;
        });
        let joints = [JointId::IndexMCP_FE, JointId::MiddleMCP_FE, JointId::IndexPIP];
        let m = compute(&ctx(&model, Modality::Circular, &joints), &s);
        assert_eq!(m.smoothness.repetitions, 1);
        assert!(close(m.smoothness.movements[0].peak_speed_rad_s, 10.0, 5e-3));
        assert!(m.smoothness.segmentation_rule.contains("(IndexMCP_FE, MiddleMCP_FE)"));
        // Without the middle MCP measured only the index MCP counts.
        let joints = [JointId::IndexMCP_FE, JointId::IndexPIP];
        let m = compute(&ctx(&model, Modality::Circular, &joints), &s);
        assert!(close(m.smoothness.movements[0].peak_speed_rad_s, 6.0, 5e-3));
    }

    #[test]
    fn coupling_ratio_of_noise_free_joints_is_fitted_exactly() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        let s = Session::from_fn(500, |t, q| {
            let mcp = 0.6 + 0.5 * (2.0 * PI * 0.4 * t).sin();
            q[JointId::IndexMCP_FE.index()] = mcp;
            q[JointId::IndexPIP.index()] = 1.3 * mcp;
            q[JointId::IndexDIP.index()] = 0.4 * mcp + 0.1;
        });
        let m = compute(&c, &s);
        assert_eq!(m.coupling.len(), 2);
        let (pip, dip) = (&m.coupling[0], &m.coupling[1]);
        assert_eq!((pip.child, pip.parent), (JointId::IndexPIP, JointId::IndexMCP_FE));
        assert!(close(pip.fitted_ratio, 1.3, 1e-12) && close(pip.r_squared, 1.0, 1e-12));
        assert_eq!(pip.model_ratio, 0.75);
        assert_eq!((dip.child, dip.parent), (JointId::IndexDIP, JointId::IndexMCP_FE));
        assert!(close(dip.fitted_ratio, 0.4, 1e-12) && close(dip.r_squared, 1.0, 1e-12));
        assert_eq!(dip.model_ratio, 0.5);
        // The prismatic grasp's K for the same joints.
        let m = compute(&ctx(&model, Modality::Prismatic, &INDEX_TAM), &s);
        assert!(close(m.coupling[0].model_ratio, 2.0 / 3.0, 1e-15));
        assert!(close(m.coupling[1].model_ratio, 1.0 / 3.0, 1e-15));
    }

    #[test]
    fn coupling_fit_has_the_textbook_r_squared() {
        // x = 0, 1, 2, 3; y = 0, 1, 1, 2 (tenths of a radian): slope 3/5, r^2 = 9 / (5 * 2).
        let (x, y, z) = (JointId::ThumbMCP, JointId::ThumbIP, JointId::IndexCMC);
        let mut rows = Vec::new();
        for (a, b) in [(0.0, 0.0), (0.1, 0.1), (0.2, 0.1), (0.3, 0.2)] {
            let mut q = [0.0; JOINT_COUNT];
            q[x.index()] = a;
            q[y.index()] = b;
            q[z.index()] = 0.2;
            rows.extend_from_slice(&q);
        }
        let fits = fit_lines(&rows, &[(y, x), (y, z), (z, x)]);
        let (slope, r2) = fits[0];
        assert!(close(slope, 0.6, 1e-12) && close(r2, 0.9, 1e-12), "{slope} {r2}");
        // Constant parent: no information, (0, 0); constant child: exact, slope 0, r^2 1.
        assert_eq!(fits[1], (0.0, 0.0));
        assert_eq!(fits[2], (0.0, 1.0));
        assert_eq!(fit_lines(&[], &[(y, x)]), [(0.0, 0.0)]);
    }

    #[test]
    fn every_coupling_of_the_modality_between_measured_joints_is_fitted() {
        let model = HandModel::default_median_male();
        // Thumb IP <- MCP (K 5/4) and TMC_FE <- MCP (K 11/10, B -45 deg) in the circular grasp.
        let joints = [JointId::ThumbTMC_FE, JointId::ThumbMCP, JointId::ThumbIP];
        let s = Session::from_fn(200, |t, q| {
            let mcp = 0.3 + 0.2 * (2.0 * PI * t).sin();
            q[JointId::ThumbMCP.index()] = mcp;
            q[JointId::ThumbIP.index()] = 1.25 * mcp;
            q[JointId::ThumbTMC_FE.index()] = 1.1 * mcp - 45f64.to_radians();
        });
        let m = compute(&ctx(&model, Modality::Circular, &joints), &s);
        let got: Vec<(JointId, JointId, f64)> = m.coupling.iter().map(|c| (c.child, c.parent, c.model_ratio)).collect();
        assert_eq!(
            got,
            [
                (JointId::ThumbTMC_FE, JointId::ThumbMCP, 1.1),
                (JointId::ThumbIP, JointId::ThumbMCP, 1.25)
            ]
        );
        for c in &m.coupling {
            assert!(
                close(c.fitted_ratio, c.model_ratio, 1e-12) && close(c.r_squared, 1.0, 1e-12),
                "{c:?}"
            );
        }
    }

    #[test]
    fn long_finger_ratios_are_fitted_even_when_the_modality_does_not_couple_them() {
        // A model whose circular grasp couples nothing: model K is 0, the fit is still there.
        let model = HandModel::builder()
            .couplings(Modality::Circular, CouplingSet::custom(Vec::new()))
            .build()
            .expect("valid model");
        let s = Session::from_fn(200, |t, q| {
            let mcp = 0.5 + 0.4 * (2.0 * PI * t).sin();
            q[JointId::IndexMCP_FE.index()] = mcp;
            q[JointId::IndexPIP.index()] = 0.9 * mcp;
            q[JointId::IndexDIP.index()] = 0.6 * mcp;
        });
        let m = compute(&ctx(&model, Modality::Circular, &INDEX_TAM), &s);
        let got: Vec<(JointId, f64)> = m.coupling.iter().map(|c| (c.child, c.model_ratio)).collect();
        assert_eq!(got, [(JointId::IndexPIP, 0.0), (JointId::IndexDIP, 0.0)]);
        assert!(close(m.coupling[0].fitted_ratio, 0.9, 1e-12));
        assert!(close(m.coupling[1].fitted_ratio, 0.6, 1e-12));
    }

    #[test]
    fn limit_flags_are_counted_per_joint_and_per_sample() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        let mut s = index_ramp_session();
        let (pip, dip, thumb) = (
            1 << JointId::IndexPIP.index(),
            1 << JointId::IndexDIP.index(),
            1 << JointId::ThumbIP.index(),
        );
        for i in 0..101 {
            if i % 10 == 0 {
                s.safe[i] |= pip; // 11 samples
            }
            if i % 20 == 0 {
                s.safe[i] |= dip; // 6 samples, all among the PIP ones
            }
            if i % 25 == 1 {
                s.safe[i] |= thumb; // 4 samples (1, 26, 51, 76) of an unmeasured joint
            }
            if i >= 95 {
                s.anatomical[i] |= pip | dip; // 6 samples
            }
        }
        s.anatomical[3] = 1 << 30; // not a joint bit: ignored
        let m = compute(&c, &s);
        let by = |j: JointId| m.joints.iter().find(|x| x.joint == j).unwrap();
        assert_eq!(
            (
                by(JointId::IndexPIP).outside_safe,
                by(JointId::IndexPIP).outside_anatomical
            ),
            (11, 6)
        );
        assert_eq!(
            (
                by(JointId::IndexDIP).outside_safe,
                by(JointId::IndexDIP).outside_anatomical
            ),
            (6, 6)
        );
        assert_eq!(
            (
                by(JointId::IndexMCP_FE).outside_safe,
                by(JointId::IndexMCP_FE).outside_anatomical
            ),
            (0, 0)
        );
        assert_eq!(m.samples_outside_safe, 11 + 4);
        assert_eq!(m.samples_outside_anatomical, 6);
    }

    #[test]
    fn ik_residual_max_and_rms() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        let mut s = Session::from_fn(3, |_, _| {});
        s.ik = Some(vec![0.001, 0.002, 0.002]);
        let m = compute(&c, &s);
        assert!(close(m.ik_residual_max_m, 0.002, 1e-15));
        assert!(close(m.ik_residual_rms_m, 3f64.sqrt() * 1e-3, 1e-15));
        s.ik = None;
        let m = compute(&c, &s);
        assert_eq!((m.ik_residual_max_m, m.ik_residual_rms_m), (0.0, 0.0));
    }

    #[test]
    fn degenerate_sessions_give_finite_metrics() {
        let model = HandModel::default_median_male();
        let all: Vec<JointId> = JointId::ALL.to_vec();
        let c = ctx(&model, Modality::Circular, &all);

        // No motion at all.
        let still = Session::from_fn(1000, |_, q| q[JointId::IndexPIP.index()] = 0.3);
        let m = compute(&c, &still);
        assert_eq!(m.joints.len(), JOINT_COUNT);
        assert!(m.joints.iter().all(|j| j.range_rad == 0.0 && j.peak_speed_rad_s == 0.0));
        assert_eq!(m.smoothness.repetitions, 0);
        assert!(m.smoothness.movements.is_empty());
        assert_eq!((m.smoothness.sparc_median, m.smoothness.ldlj_median), (0.0, 0.0));
        assert_eq!(m.fingers.len(), 5);
        assert!(
            m.fingers
                .iter()
                .all(|f| f.tam_deg <= 0.0 && f.tam_grade == TamGrade::Poor)
        );
        // A constant parent gives no ratio rather than NaN.
        assert!(m.coupling.iter().all(|c| c.fitted_ratio == 0.0 && c.r_squared == 0.0));

        // One sample.
        let one = Session::from_fn(1, |_, q| q[JointId::IndexMCP_FE.index()] = 0.5);
        let m = compute(&c, &one);
        assert_eq!(m.sample_count, 1);
        assert_eq!(m.duration_s, 0.0);
        let mcp = m.joints.iter().find(|j| j.joint == JointId::IndexMCP_FE).unwrap();
        assert_eq!(
            (mcp.min_rad, mcp.max_rad, mcp.range_rad, mcp.peak_speed_rad_s),
            (0.5, 0.5, 0.0, 0.0)
        );
        assert_eq!(m.smoothness.repetitions, 0);

        // Two samples, and no samples at all.
        let two = Session::from_fn(2, |t, q| q[JointId::IndexMCP_FE.index()] = t);
        assert_eq!(compute(&c, &two).smoothness.repetitions, 0);
        let empty = Session::from_fn(0, |_, _| {});
        let m = compute(&c, &empty);
        assert_eq!(m.sample_count, 0);
        assert!(m.joints.is_empty() && m.fingers.is_empty() && m.coupling.is_empty());
    }

    #[test]
    fn irregular_noisy_sessions_of_all_joints_stay_finite() {
        let model = HandModel::default_median_male();
        let all: Vec<JointId> = JointId::ALL.to_vec();
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut rand = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for modality in Modality::ALL {
            let c = ctx(&model, modality, &all);
            let mut s = Session::from_fn(3000, |t, q| {
                for (k, v) in q.iter_mut().enumerate() {
                    *v = 0.8 * (t * (0.3 + 0.1 * k as f64)).sin() + 0.02 * (rand() - 0.5);
                }
            });
            // Irregular but increasing timestamps, some very close together.
            let mut t = 0.0;
            for x in s.t.iter_mut() {
                t += if rand() < 0.05 { 1e-6 } else { 0.002 + 0.02 * rand() };
                *x = t;
            }
            let m = compute(&c, &s);
            assert_eq!(m.joints.len(), JOINT_COUNT);
            assert!(m.smoothness.repetitions > 0);
            assert!(m.coupling.iter().all(|c| (0.0..=1.0).contains(&c.r_squared)));
        }
    }

    #[test]
    fn malformed_input_is_an_error() {
        let model = HandModel::default_median_male();
        let c = ctx(&model, Modality::Circular, &INDEX_TAM);
        let s = index_ramp_session();
        let ok = s.samples();

        let short_joints = SessionSamples {
            joints: &s.joints[..s.joints.len() - 1],
            ..ok
        };
        assert!(matches!(
            compute_metrics(&c, &short_joints),
            Err(MetricsError::InvalidParameter(_))
        ));
        let short_flags = SessionSamples {
            outside_safe: &s.safe[..100],
            ..ok
        };
        assert_eq!(
            compute_metrics(&c, &short_flags),
            Err(MetricsError::LengthMismatch {
                times: 101,
                values: 100
            })
        );
        let short_anatomical = SessionSamples {
            outside_anatomical: &s.anatomical[..1],
            ..ok
        };
        assert!(matches!(
            compute_metrics(&c, &short_anatomical),
            Err(MetricsError::LengthMismatch { .. })
        ));
        let residual = vec![0.0; 5];
        let short_residual = SessionSamples {
            ik_residual: Some(&residual),
            ..ok
        };
        assert!(matches!(
            compute_metrics(&c, &short_residual),
            Err(MetricsError::LengthMismatch { .. })
        ));

        let mut t = s.t.clone();
        t[40] = t[39];
        let repeated = SessionSamples { t: &t, ..ok };
        assert_eq!(
            compute_metrics(&c, &repeated),
            Err(MetricsError::TimesNotIncreasing { index: 40 })
        );
        t[40] = f64::NAN;
        let nan_time = SessionSamples { t: &t, ..ok };
        assert_eq!(
            compute_metrics(&c, &nan_time),
            Err(MetricsError::NonFinite { index: 40 })
        );

        let mut joints = s.joints.clone();
        joints[7 * JOINT_COUNT + 23] = f64::INFINITY;
        let bad_angle = SessionSamples { joints: &joints, ..ok };
        assert_eq!(
            compute_metrics(&c, &bad_angle),
            Err(MetricsError::NonFinite { index: 7 })
        );
        assert!(compute_metrics(&c, &ok).is_ok());
    }
}
