//! The full accuracy campaigns of the axis identification (`handmodel::calibration::accuracy`):
//! 50 seeded trials per orientation case, 200 per raw noise level. Prints the README's
//! calibration accuracy rows and exits non-zero when a target is missed.
//! `cargo bench --bench calibration_accuracy` (about a minute in the bench profile).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "bench code: a panic is the failed run with its message"
)]

use handmodel::calibration::accuracy::{
    GOOD_MEMS, TYPICAL_MEMS, Trial, coverage, drifting, fixed_axis, fraction, magnetometer, migrating_spread, quantile,
    raw_options, raw_trials,
};
use handmodel::calibration::identify::Quality;

const DEG: f64 = std::f64::consts::PI / 180.0;

struct Report {
    rows: Vec<String>,
    failures: Vec<String>,
}

impl Report {
    fn row(&mut self, case: &str, figure: String, target: &str, ok: bool) {
        self.rows.push(format!(
            "| {case} | {figure} | {target} | {} |",
            if ok { "met" } else { "MISSED" }
        ));
        if !ok {
            self.failures.push(format!("{case}: {figure} (target {target})"));
        }
    }
}

fn deg(x: f64) -> f64 {
    x / DEG
}

fn main() {
    // `cargo bench` passes --bench; nothing to configure.
    let started = std::time::Instant::now();
    let mut r = Report {
        rows: Vec::new(),
        failures: Vec::new(),
    };
    let orientation_trials = 0..50u64;

    // Spread of a migrating axis against the noise-free computation.
    let (migrating, differences) = migrating_spread(orientation_trials.clone());
    let within = fraction(&differences, |d| *d <= 1.0 * DEG);
    r.row(
        "spread, axis migrating +-3.5 deg, sigma 0.5 deg",
        format!(
            "within 1 deg of the noise-free spread in {:.0} % (median |diff| {:.2} deg, max {:.2} deg; spread median {:.2} deg)",
            100.0 * within,
            deg(quantile(&differences, 0.5)),
            deg(quantile(&differences, 1.0)),
            deg(quantile(&migrating.iter().map(|t| t.spread_max_rad).collect::<Vec<_>>(), 0.5)),
        ),
        ">= 95 %",
        within >= 0.95,
    );
    // Fixed axis.
    let fixed_1 = fixed_axis(1000..1050, 1.0 * DEG);
    let median = quantile(&fixed_1.iter().map(|t| t.spread_max_rad).collect::<Vec<_>>(), 0.5);
    r.row(
        "spread, fixed axis, sigma 1 deg",
        format!("median {:.2} deg", deg(median)),
        "median <= 1 deg",
        median <= 1.0 * DEG,
    );
    let fixed_3 = fixed_axis(2000..2050, 3.0 * DEG);
    let own = fraction(&fixed_3, |t| t.spread_max_rad <= t.spread_noise_95_rad);
    r.row(
        "spread, fixed axis, sigma 3 deg",
        format!(
            "within its noise bound in {:.0} % (spread median {:.2} deg, bound median {:.2} deg)",
            100.0 * own,
            deg(quantile(
                &fixed_3.iter().map(|t| t.spread_max_rad).collect::<Vec<_>>(),
                0.5
            )),
            deg(quantile(
                &fixed_3.iter().map(|t| t.spread_noise_95_rad).collect::<Vec<_>>(),
                0.5
            )),
        ),
        ">= 95 %",
        own >= 0.95,
    );

    // Robust range at sigma 1 and 3 deg (true range 0..60 deg).
    for (trials, sigma, limit) in [(&fixed_1, 1.0, 1.0), (&fixed_3, 3.0, 2.0)] {
        let lo = quantile(&trials.iter().map(|t| t.angle_min_rad.abs()).collect::<Vec<_>>(), 0.5);
        let hi = quantile(
            &trials
                .iter()
                .map(|t| (t.angle_max_rad - 60.0 * DEG).abs())
                .collect::<Vec<_>>(),
            0.5,
        );
        r.row(
            &format!("range ends, sigma {sigma} deg (true 0 and 60 deg)"),
            format!("median |min| {:.2} deg, median |max - 60| {:.2} deg", deg(lo), deg(hi)),
            &format!("both <= {limit} deg"),
            lo <= limit * DEG && hi <= limit * DEG,
        );
    }

    // Heading drift of 3 deg over the recording.
    let drift = drifting(3000..3050, 1.0 * DEG, 3.0 * DEG);
    let m = quantile(&drift.iter().map(|t| t.error_rad).collect::<Vec<_>>(), 0.5);
    r.row(
        "heading drift 3 deg, sigma 1 deg",
        format!(
            "axis error median {:.2} deg, p95 {:.2} deg",
            deg(m),
            deg(quantile(&drift.iter().map(|t| t.error_rad).collect::<Vec<_>>(), 0.95))
        ),
        "median <= 1 deg",
        m <= 1.0 * DEG,
    );

    // Raw campaigns.
    let mut raw_all: Vec<Trial> = Vec::new();
    for (level, seed0) in [(GOOD_MEMS, 10_000u64), (TYPICAL_MEMS, 20_000u64)] {
        let trials = raw_trials(seed0..seed0 + 200, &raw_options(&level));
        let gyro: Vec<f64> = trials.iter().filter_map(|t| t.gyro_error_rad).collect();
        let within3 = fraction(&gyro, |e| *e <= 3.0 * DEG) * gyro.len() as f64 / trials.len() as f64;
        r.row(
            &format!("gyro-only (Seel), {}", level.name),
            format!(
                "within 3 deg in {:.1} % (median {:.2} deg, p99 {:.2} deg, max {:.2} deg; {} restarted)",
                100.0 * within3,
                deg(quantile(&gyro, 0.5)),
                deg(quantile(&gyro, 0.99)),
                deg(quantile(&gyro, 1.0)),
                trials.iter().filter(|t| t.gyro_restarted).count()
            ),
            ">= 99 %",
            within3 >= 0.99,
        );
        let good_bad = trials
            .iter()
            .filter(|t| t.quality == Quality::Good && t.error_rad > 3.0 * DEG)
            .count();
        let good = trials.iter().filter(|t| t.quality == Quality::Good).count();
        r.row(
            &format!("GOOD with error > 3 deg, {}", level.name),
            format!("{good_bad} of {good} GOOD"),
            "none",
            good_bad == 0,
        );
        let fine: Vec<&Trial> = trials.iter().filter(|t| t.error_rad <= 1.5 * DEG).collect();
        let poor = fraction(&fine, |t| t.quality == Quality::Poor);
        r.row(
            &format!("POOR among axes within 1.5 deg, {}", level.name),
            format!(
                "{:.1} % of {} ({} disagreement concerns in all {})",
                100.0 * poor,
                fine.len(),
                trials.iter().filter(|t| t.disagree).count(),
                trials.len()
            ),
            "<= 5 %",
            poor <= 0.05,
        );
        let (cov, median_bound, p95) = coverage(&trials);
        r.rows.push(format!(
            "| uncertainty coverage, raw {} | error below the bound in {:.1} %, median bound {:.2} deg, p95 error {:.2} deg | (pooled below) | |",
            level.name,
            100.0 * cov,
            deg(median_bound),
            deg(p95)
        ));
        raw_all.extend(trials);
    }

    // Magnetometers (typical noise): the same seeds with and without.
    let seeds = 30_000u64..30_050;
    let without = raw_trials(seeds.clone(), &raw_options(&TYPICAL_MEMS));
    let with = raw_trials(seeds, &magnetometer(&TYPICAL_MEMS));
    let e = |v: &[Trial]| v.iter().map(|t| t.error_rad).collect::<Vec<_>>();
    let (m0, p0) = (quantile(&e(&without), 0.5), quantile(&e(&without), 0.95));
    let (m1, p1) = (quantile(&e(&with), 0.5), quantile(&e(&with), 0.95));
    r.row(
        "magnetometers (60 deg dip, 0.01 noise, 0.1 hard iron), typical noise",
        format!(
            "median {:.3} vs {:.3} deg without, p95 {:.3} vs {:.3} deg",
            deg(m1),
            deg(m0),
            deg(p1),
            deg(p0)
        ),
        "<= 1.05x without",
        m1 <= 1.05 * m0 && p1 <= 1.05 * p0,
    );

    // Uncertainty coverage over the spread (orientation) and raw campaigns.
    let mut orientation: Vec<Trial> = migrating.clone();
    orientation.extend(fixed_1.iter().copied());
    orientation.extend(fixed_3.iter().copied());
    for (name, trials) in [("orientation (spread trials)", &orientation), ("raw", &raw_all)] {
        let (cov, median_bound, p95) = coverage(trials);
        r.rows.push(format!(
            "| uncertainty coverage, {name} | error below the bound in {:.1} %, median bound {:.2} deg, p95 error {:.2} deg | | |",
            100.0 * cov,
            deg(median_bound),
            deg(p95)
        ));
    }
    let mut pooled = orientation;
    pooled.extend(raw_all);
    let (cov, median_bound, p95) = coverage(&pooled);
    r.row(
        &format!("uncertainty coverage, all {} trials", pooled.len()),
        format!(
            "error below the bound in {:.1} %, median bound {:.2} deg = {:.2} x p95 error ({:.2} deg)",
            100.0 * cov,
            deg(median_bound),
            median_bound / p95,
            deg(p95)
        ),
        "90-99 %, median bound <= 2 x p95 error",
        (0.90..=0.99).contains(&cov) && median_bound <= 2.0 * p95,
    );

    println!("| case | figure | target | |");
    println!("|---|---|---|---|");
    for row in &r.rows {
        println!("{row}");
    }
    println!("\n{:.0} s", started.elapsed().as_secs_f64());
    if !r.failures.is_empty() {
        eprintln!("targets missed:");
        for f in &r.failures {
            eprintln!("  {f}");
        }
        std::process::exit(1);
    }
}
