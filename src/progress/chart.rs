//! Progress chart: an SVG of metric series over sessions (DESIGN.md section 6), drawn with
//! `plotters` into a `String`.
//!
//! Pure: no file, no font file, no system library. `plotters` is built with only its SVG backend
//! and the line and point series; without its `ttf` / `ab_glyph` features text is written as SVG
//! `<text>` elements (the viewer picks the font) and laid out with a width estimate.
//!
//! Layout:
//! * x: days since the first session of any series (the date of day 0, UTC, is in the axis
//!   title); every panel shares the same x range so the sessions line up.
//! * Series with different units are not normalised (a therapist reads degrees and percent, not
//!   z-scores): one panel per unit, stacked vertically in the order the units first appear. The
//!   dimensionless metrics (SPARC, LDLJ, repetitions, coupling ratio, all unit "1") are not on
//!   one scale either, so each of those kinds gets its own panel.
//! * Each series: a line through its points with a marker per session; its normal band, when it
//!   has one, as a rectangle across the panel shaded in the series' colour; a legend entry with
//!   the metric, its unit and its band.
//! * No point in any series: a valid SVG with the title and "no sessions".

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::series::{MetricKind, MetricSeries};

/// Smallest accepted width or height, pixels.
pub const MIN_SIZE: u32 = 200;
/// Largest accepted width or height, pixels.
pub const MAX_SIZE: u32 = 4000;
/// Size the API uses when a request leaves width / height 0.
pub const DEFAULT_WIDTH: u32 = 800;
pub const DEFAULT_HEIGHT: u32 = 480;

/// Series colours (Tableau 10, yellow last for contrast on white), cycled within a panel.
const COLORS: [RGBColor; 10] = [
    RGBColor(0x4e, 0x79, 0xa7),
    RGBColor(0xf2, 0x8e, 0x2b),
    RGBColor(0xe1, 0x57, 0x59),
    RGBColor(0x59, 0xa1, 0x4f),
    RGBColor(0xb0, 0x7a, 0xa1),
    RGBColor(0x76, 0xb7, 0xb2),
    RGBColor(0x9c, 0x75, 0x5f),
    RGBColor(0xff, 0x9d, 0xa7),
    RGBColor(0xba, 0xb0, 0xac),
    RGBColor(0xed, 0xc9, 0x48),
];

/// Opacity of the normal band rectangles.
const BAND_OPACITY: f64 = 0.15;
const SECONDS_PER_DAY: f64 = 86_400.0;

/// Why a chart could not be drawn.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ChartError {
    /// Width or height outside `MIN_SIZE..=MAX_SIZE`.
    #[error("{dimension} {value} px is outside {MIN_SIZE}..={MAX_SIZE}")]
    BadSize { dimension: &'static str, value: u32 },
    /// The drawing backend failed (not expected with the in-memory SVG backend).
    #[error("chart rendering failed: {0}")]
    Render(String),
}

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for ChartError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        ChartError::Render(e.to_string())
    }
}

/// Which panel a series is drawn in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PanelKey {
    Unit(&'static str),
    Dimensionless(MetricKind),
}

impl PanelKey {
    fn of(series: &MetricSeries) -> Self {
        if series.unit == "1" {
            PanelKey::Dimensionless(series.metric.kind)
        } else {
            PanelKey::Unit(series.unit)
        }
    }

    fn axis_title(self) -> String {
        match self {
            PanelKey::Unit(unit) => unit.to_owned(),
            PanelKey::Dimensionless(kind) => kind.name().to_owned(),
        }
    }
}

/// Renders `series` as an SVG document of `width` x `height` pixels (each in
/// `MIN_SIZE..=MAX_SIZE`) with `title` on top. See the module doc for the layout.
pub fn render_svg(series: &[MetricSeries], width: u32, height: u32, title: &str) -> Result<String, ChartError> {
    for (dimension, value) in [("width", width), ("height", height)] {
        if !(MIN_SIZE..=MAX_SIZE).contains(&value) {
            return Err(ChartError::BadSize { dimension, value });
        }
    }
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let body = if title.is_empty() {
            root.clone()
        } else {
            root.titled(title, ("sans-serif", title_size(height)))?
        };
        let first_start = series
            .iter()
            .flat_map(|s| finite_points(s).map(|(t, _)| t))
            .min_by(f64::total_cmp);
        match first_start {
            None => draw_no_sessions(&body)?,
            Some(t0) => draw_panels(&body, series, t0)?,
        }
        root.present()?;
    }
    Ok(svg)
}

/// A series' points with finite time and value, as (unix seconds, value).
fn finite_points(s: &MetricSeries) -> impl Iterator<Item = (f64, f64)> + '_ {
    s.points
        .iter()
        .map(|p| (p.start_time_s, p.value))
        .filter(|(t, v)| t.is_finite() && v.is_finite())
}

fn finite_band(s: &MetricSeries) -> Option<(f64, f64)> {
    s.normal_band
        .filter(|(lo, hi)| lo.is_finite() && hi.is_finite() && lo <= hi)
}

fn title_size(height: u32) -> u32 {
    (height / 24).clamp(12, 28)
}

fn draw_no_sessions<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (w, h) = area.dim_in_pixel();
    let grey = BLACK.mix(0.6);
    let style = TextStyle::from(("sans-serif", (h / 10).clamp(14, 40)).into_font())
        .color(&grey)
        .pos(Pos::new(HPos::Center, VPos::Center));
    area.draw_text("no sessions", &style, ((w / 2) as i32, (h / 2) as i32))
}

fn draw_panels<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    series: &[MetricSeries],
    t0: f64,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mut panels: Vec<(PanelKey, Vec<usize>)> = Vec::new();
    for (i, s) in series.iter().enumerate() {
        let key = PanelKey::of(s);
        match panels.iter_mut().find(|(k, _)| *k == key) {
            Some((_, members)) => members.push(i),
            None => panels.push((key, vec![i])),
        }
    }
    let days = |t: f64| (t - t0) / SECONDS_PER_DAY;
    let last_day = series
        .iter()
        .flat_map(|s| finite_points(s).map(|(t, _)| days(t)))
        .fold(0.0, f64::max);
    let x_range = padded(0.0, last_day, 1.0);
    let x_title = format!("days since {} (UTC)", utc_date(t0));

    let areas = area.split_evenly((panels.len(), 1));
    let panel_h = areas.first().map_or(0, |a| a.dim_in_pixel().1);
    let total_w = area.dim_in_pixel().0;
    let font = (panel_h / 16).clamp(9, 14);
    let last = panels.len() - 1;
    for (p, ((key, members), panel)) in panels.iter().zip(&areas).enumerate() {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for &i in members {
            for (_, v) in finite_points(&series[i]) {
                lo = lo.min(v);
                hi = hi.max(v);
            }
            if let Some((b_lo, b_hi)) = finite_band(&series[i]) {
                lo = lo.min(b_lo);
                hi = hi.max(b_hi);
            }
        }
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        let y_range = padded(lo, hi, (hi.abs().max(lo.abs()) * 0.1).max(1e-3));

        let bottom = p == last;
        let x_label_area = if bottom {
            (font * 3).min(panel_h / 3)
        } else {
            (font * 2).min(panel_h / 4)
        };
        let mut chart = ChartBuilder::on(panel)
            .margin(4)
            .margin_right(12)
            .x_label_area_size(x_label_area)
            .y_label_area_size((font * 5).min(total_w / 5))
            .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)?;
        let mut mesh = chart.configure_mesh();
        mesh.x_labels(8)
            .y_labels(((panel_h / 40) as usize).clamp(2, 8))
            .x_label_formatter(&|x| fmt_num(*x))
            .y_label_formatter(&|y| fmt_num(*y))
            .bold_line_style(BLACK.mix(0.12))
            .light_line_style(TRANSPARENT)
            .y_desc(key.axis_title())
            .label_style(("sans-serif", font))
            .axis_desc_style(("sans-serif", font));
        if bottom {
            mesh.x_desc(x_title.as_str());
        }
        mesh.draw()?;

        let color_of = |k: usize| COLORS[k % COLORS.len()].to_rgba();
        for (k, &i) in members.iter().enumerate() {
            let s = &series[i];
            let color = color_of(k);
            if let Some((b_lo, b_hi)) = finite_band(s) {
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x_range.0, b_lo), (x_range.1, b_hi)],
                    color.mix(BAND_OPACITY).filled(),
                )))?;
            }
        }
        for (k, &i) in members.iter().enumerate() {
            let s = &series[i];
            let color = color_of(k);
            let pts: Vec<(f64, f64)> = finite_points(s).map(|(t, v)| (days(t), v)).collect();
            let mut label = s.label_with_unit();
            if let Some((b_lo, b_hi)) = finite_band(s) {
                label.push_str(&format!(", normal {} to {}", fmt_num(b_lo), fmt_num(b_hi)));
            }
            if pts.is_empty() {
                label.push_str(" (no data)");
            }
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2)));
            chart.draw_series(PointSeries::of_element(pts, 3, color.filled(), &|c, size, style| {
                EmptyElement::at(c) + Circle::new((0, 0), size, style)
            }))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", font))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.4))
            .draw()?;
    }
    Ok(())
}

/// `[lo, hi]` widened by 5 % of its span on both sides, or by `min_pad` when it is narrower.
fn padded(lo: f64, hi: f64, min_pad: f64) -> (f64, f64) {
    let pad = ((hi - lo) * 0.05).max(if hi > lo { 0.0 } else { min_pad });
    (lo - pad, hi + pad)
}

/// A number with at most 3 decimals and no trailing zeros.
fn fmt_num(x: f64) -> String {
    let s = format!("{x:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".to_owned() } else { s.to_owned() }
}

/// The UTC calendar date of a unix time, "YYYY-MM-DD" (proleptic Gregorian, Hinnant's algorithm).
fn utc_date(unix_s: f64) -> String {
    let days = (unix_s / SECONDS_PER_DAY).floor() as i64 + 719_468;
    let era = days.div_euclid(146_097);
    let doe = days.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::{Finger, JointId};
    use crate::progress::series::tests::{hundred_sessions, session_metrics};
    use crate::progress::series::{MetricSelector, SessionPoint, build_series};

    /// Start and end tags balance (a minimal well-formedness check without an XML crate).
    fn assert_well_formed(svg: &str) {
        assert!(svg.starts_with("<svg"), "{}", &svg[..svg.len().min(80)]);
        let mut stack: Vec<&str> = Vec::new();
        let mut rest = svg;
        while let Some(open) = rest.find('<') {
            let close = rest[open..].find('>').expect("unclosed tag") + open;
            let tag = &rest[open + 1..close];
            assert!(!tag.contains('<'), "'<' inside a tag: {tag}");
            if let Some(name) = tag.strip_prefix('/') {
                assert_eq!(stack.pop(), Some(name.trim()), "mismatched </{name}>");
            } else if !tag.ends_with('/') && !tag.starts_with('?') && !tag.starts_with('!') {
                stack.push(tag.split_whitespace().next().unwrap_or(""));
            }
            rest = &rest[close + 1..];
        }
        assert!(stack.is_empty(), "unclosed: {stack:?}");
        assert!(svg.trim_end().ends_with("</svg>"));
    }

    fn sample_series() -> Vec<MetricSeries> {
        let names: Vec<String> = (0..6).map(|k| format!("patients/p/sessions/s{k}")).collect();
        let metrics: Vec<_> = (0..6)
            .map(|k| session_metrics(&[Finger::Index], 150.0 + 8.0 * k as f64, 3))
            .collect();
        let pts: Vec<SessionPoint> = (0..6)
            .map(|k| SessionPoint {
                session: &names[k],
                start_time_s: 1_735_689_600.0 + k as f64 * 7.0 * SECONDS_PER_DAY,
                metrics: &metrics[k],
            })
            .collect();
        build_series(
            &pts,
            &[
                MetricSelector::finger(MetricKind::Tam, Finger::Index),
                MetricSelector::finger(MetricKind::TamPercent, Finger::Index),
                MetricSelector::joint(MetricKind::JointPeakSpeed, JointId::IndexPIP),
                MetricSelector::session(MetricKind::Sparc),
                MetricSelector::session(MetricKind::Repetitions),
            ],
            None,
            None,
        )
    }

    #[test]
    fn chart_is_an_svg_with_series_bands_and_dates() {
        let series = sample_series();
        let svg = render_svg(&series, 900, 900, "Patient <p> & progress").unwrap();
        assert_well_formed(&svg);
        assert!(svg.contains(r#"width="900""#));
        for s in &series {
            assert!(
                svg.contains(&s.label_with_unit()),
                "legend misses {}",
                s.label_with_unit()
            );
        }
        assert!(svg.contains("Index TAM [deg], normal 195 to 260"));
        assert!(svg.contains("Index TAM % of normal [%], normal 75 to 100"));
        assert!(svg.contains("Patient &lt;p&gt; &amp; progress"));
        assert!(svg.contains("days since 2025-01-01 (UTC)"));
        // One band rectangle per series with a band (TAM, TAM %).
        let bands = svg
            .match_indices("<rect")
            .filter(|(i, _)| svg[*i..].split('>').next().unwrap().contains(r#"opacity="0.15""#))
            .count();
        assert_eq!(bands, 2);
        // Markers: 6 sessions x 5 series.
        assert_eq!(svg.matches("<circle").count(), 30);
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
    }

    #[test]
    fn empty_input_says_no_sessions() {
        for series in [
            Vec::new(),
            build_series(&[], &[MetricSelector::session(MetricKind::Ldlj)], None, None),
        ] {
            let svg = render_svg(&series, DEFAULT_WIDTH, DEFAULT_HEIGHT, "Progress").unwrap();
            assert_well_formed(&svg);
            assert!(svg.contains("no sessions"));
            assert!(svg.contains("Progress"));
        }
        let svg = render_svg(&[], MIN_SIZE, MIN_SIZE, "").unwrap();
        assert_well_formed(&svg);
        assert!(svg.contains("no sessions"));
    }

    #[test]
    fn sizes_outside_the_range_are_rejected() {
        let series = sample_series();
        for (w, h, dimension, value) in [
            (199, 480, "width", 199),
            (0, 480, "width", 0),
            (4001, 480, "width", 4001),
            (800, 199, "height", 199),
            (800, 5000, "height", 5000),
        ] {
            assert_eq!(
                render_svg(&series, w, h, "t"),
                Err(ChartError::BadSize { dimension, value })
            );
        }
        assert_eq!(
            ChartError::BadSize {
                dimension: "width",
                value: 10
            }
            .to_string(),
            "width 10 px is outside 200..=4000"
        );
        assert!(render_svg(&series, MIN_SIZE, MIN_SIZE, "t").is_ok());
        assert!(render_svg(&series, MAX_SIZE, MAX_SIZE, "t").is_ok());
    }

    #[test]
    fn single_session_and_many_panels_render() {
        let mut series = sample_series();
        for s in &mut series {
            s.points.truncate(1);
        }
        let svg = render_svg(&series, 200, 200, "one").unwrap();
        assert_well_formed(&svg);

        let (names, times, metrics) = hundred_sessions();
        let pts: Vec<SessionPoint> = (0..names.len())
            .map(|k| SessionPoint {
                session: &names[k],
                start_time_s: times[k],
                metrics: &metrics[k],
            })
            .collect();
        let all = build_series(&pts, &[], None, None);
        let svg = render_svg(&all, 1200, 2000, "everything").unwrap();
        assert_well_formed(&svg);
        assert!(svg.contains("IndexPIP range [rad]"));
        let svg = render_svg(&all, 200, 200, "everything, small").unwrap();
        assert_well_formed(&svg);
    }

    #[test]
    fn helpers() {
        assert_eq!(utc_date(0.0), "1970-01-01");
        assert_eq!(utc_date(1_735_689_600.0), "2025-01-01");
        assert_eq!(utc_date(951_782_400.0), "2000-02-29");
        assert_eq!(utc_date(-86_400.0), "1969-12-31");
        assert_eq!(fmt_num(1.5), "1.5");
        assert_eq!(fmt_num(260.0), "260");
        assert_eq!(fmt_num(-0.0001), "0");
        assert_eq!(fmt_num(0.12345), "0.123");
        assert_eq!(padded(1.0, 1.0, 0.5), (0.5, 1.5));
        assert_eq!(padded(0.0, 10.0, 1.0), (-0.5, 10.5));
    }
}
