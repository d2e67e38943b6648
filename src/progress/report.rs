//! The progress report: one self-contained HTML page (inline SVG chart, no script, no external
//! asset) that prints on A4.
//!
//! Page 1: the title (clinic reference, hand, date range) and the chart. Page 2: the trend per
//! week of each metric with its standard error, and the table of sessions (date, exercise,
//! duration, TAM and ASSH grade per finger with the change since the first and since the
//! previous session). Up to [`FULL_TABLE_SESSIONS`] sessions the table lists each; beyond, the
//! first, one row per calendar week (Monday to Sunday, UTC) for the sessions in between, and the
//! last [`LAST_SESSIONS`]. Pure: the caller loads the sessions and renders the chart.

use std::fmt::Write;

use crate::kinematics::Finger;

use super::chart::iso_date;
use super::clinical::{TamGrade, tam_grade};
use super::svg::{FONT_FAMILY, escape};

/// Sessions the table lists one by one; more are summarised by week.
pub const FULL_TABLE_SESSIONS: usize = 26;
/// Sessions listed one by one at the end of a summarised table.
pub const LAST_SESSIONS: usize = 10;

/// The width the report's chart is drawn at, px: A4 (210 mm) less 12 mm margins at 96 px/in.
pub const REPORT_CHART_WIDTH: u32 = 700;

/// One finger of one session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerTam {
    pub finger: Finger,
    pub tam_deg: f64,
    pub percent_of_normal: f64,
    pub grade: TamGrade,
}

/// One closed session as the table shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportSession {
    pub start_time_s: f64,
    pub exercise: String,
    pub duration_s: f64,
    pub fingers: Vec<FingerTam>,
}

/// The weekly trend of one metric.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportTrend {
    pub label: String,
    /// Display unit, e.g. "%", "degrees", "" (dimensionless).
    pub unit: String,
    pub points: u32,
    pub change_from_baseline: f64,
    pub slope_per_week: f64,
    /// 0 when fewer than 3 points (undefined).
    pub slope_stderr: f64,
    /// What "better" means for the metric.
    pub better: &'static str,
}

/// Everything on the page.
#[derive(Debug, Clone)]
pub struct ReportInput {
    pub title: String,
    /// The chart, an `<svg>` document (inlined as is).
    pub chart_svg: String,
    pub normal_note: String,
    pub sessions: Vec<ReportSession>,
    pub trends: Vec<ReportTrend>,
}

/// A row of the session table: one session, or a week of them.
#[derive(Debug, Clone, PartialEq)]
struct Row {
    date: String,
    exercise: String,
    duration_s: f64,
    /// Per finger (`Finger::index()`): mean TAM, mean % of normal, grade of the mean %.
    fingers: [Option<(f64, f64, TamGrade)>; 5],
}

fn row_of(s: &ReportSession) -> Row {
    let mut fingers = [None; 5];
    for f in &s.fingers {
        fingers[f.finger.index()] = Some((f.tam_deg, f.percent_of_normal, f.grade));
    }
    Row {
        date: iso_date(s.start_time_s),
        exercise: s.exercise.clone(),
        duration_s: s.duration_s,
        fingers,
    }
}

/// Monday 00:00 UTC of the week of `t`.
fn week_start(t: f64) -> f64 {
    let day = (t / 86_400.0).floor();
    // 1970-01-01 was a Thursday: (day + 3) mod 7 is days since Monday.
    (day - (day + 3.0).rem_euclid(7.0)) * 86_400.0
}

fn week_row(sessions: &[&ReportSession]) -> Row {
    let mut fingers = [None; 5];
    for f in Finger::ALL {
        let values: Vec<&FingerTam> = sessions
            .iter()
            .flat_map(|s| s.fingers.iter().filter(move |x| x.finger == f))
            .collect();
        if values.is_empty() {
            continue;
        }
        let n = values.len() as f64;
        let tam = values.iter().map(|v| v.tam_deg).sum::<f64>() / n;
        let pct = values.iter().map(|v| v.percent_of_normal).sum::<f64>() / n;
        fingers[f.index()] = Some((tam, pct, tam_grade(pct)));
    }
    let mut exercises: Vec<&str> = sessions.iter().map(|s| s.exercise.as_str()).collect();
    exercises.sort_unstable();
    exercises.dedup();
    Row {
        date: format!(
            "week of {} ({} sessions, mean)",
            iso_date(week_start(sessions[0].start_time_s)),
            sessions.len()
        ),
        exercise: exercises.join(", "),
        duration_s: sessions.iter().map(|s| s.duration_s).sum(),
        fingers,
    }
}

/// The rows of the session table (see the module doc); sessions in start order.
fn table_rows(sessions: &[ReportSession]) -> Vec<Row> {
    if sessions.len() <= FULL_TABLE_SESSIONS {
        return sessions.iter().map(row_of).collect();
    }
    let middle = &sessions[1..sessions.len() - LAST_SESSIONS];
    let mut rows = vec![row_of(&sessions[0])];
    let mut week: Vec<&ReportSession> = Vec::new();
    for s in middle {
        if week
            .first()
            .is_some_and(|w| week_start(w.start_time_s) != week_start(s.start_time_s))
        {
            rows.push(week_row(&week));
            week.clear();
        }
        week.push(s);
    }
    if !week.is_empty() {
        rows.push(week_row(&week));
    }
    rows.extend(sessions[sessions.len() - LAST_SESSIONS..].iter().map(row_of));
    rows
}

/// The number of rows the session table has for `n` sessions at `times` (start order).
pub fn table_row_count(sessions: &[ReportSession]) -> usize {
    table_rows(sessions).len()
}

fn grade_name(g: TamGrade) -> &'static str {
    match g {
        TamGrade::Excellent => "excellent",
        TamGrade::Good => "good",
        TamGrade::Fair => "fair",
        TamGrade::Poor => "poor",
    }
}

fn signed(v: f64, decimals: usize) -> String {
    let s = format!("{:+.decimals$}", v);
    let zero = format!("{:+.decimals$}", 0.0);
    if s == zero || s == format!("-{}", &zero[1..]) {
        format!("±{}", &zero[1..])
    } else {
        s.replace('-', "−")
    }
}

fn duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 60 {
        format!("{} min {:02} s", s / 60, s % 60)
    } else {
        format!("{s} s")
    }
}

const STYLE: &str = "@page { size: A4; margin: 12mm; }
html { font-family: 'DejaVu Sans'; font-size: 8pt; color: #222; }
body { margin: 0; }
h1 { font-size: 13pt; margin: 0 0 1mm; }
h2 { font-size: 10pt; margin: 0 0 1.5mm; }
p { margin: 0 0 2mm; }
.meta { color: #555; }
svg { display: block; width: 100%; height: auto; }
table { border-collapse: collapse; width: 100%; margin-bottom: 4mm; }
th, td { border-bottom: 0.5pt solid #ccc; padding: 0.6pt 2.5pt; text-align: left; vertical-align: top; }
th { font-weight: bold; background: #f2f2f2; }
td.n, th.n { text-align: right; white-space: nowrap; }
.d { color: #555; font-size: 7pt; }
.page2 { break-before: page; }
tr { break-inside: avoid; }";

/// The report page (see the module doc).
pub fn report_html(input: &ReportInput) -> String {
    let mut h = String::with_capacity(input.chart_svg.len() + 32 * 1024);
    let title = escape(&input.title);
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>Progress report · {title}</title><style>{STYLE}</style></head><body>"
    );
    debug_assert!(STYLE.contains(FONT_FAMILY));
    let _ = write!(
        h,
        "<h1>Progress report</h1><p class=\"meta\">{title} · {} closed sessions · {}</p>",
        input.sessions.len(),
        escape(&input.normal_note)
    );
    h.push_str("<section class=\"chart\">");
    h.push_str(&input.chart_svg);
    h.push_str("</section>");

    h.push_str("<section class=\"page2\"><h2>Trend per week</h2>");
    h.push_str(
        "<p class=\"meta\">Least squares slope over the sessions' dates, with its standard error (a slope within \
         about two standard errors of 0 is no clear change); change = last session minus first.</p>",
    );
    h.push_str("<table><thead><tr><th>Metric</th><th class=\"n\">Sessions</th><th class=\"n\">Change since first</th><th class=\"n\">Per week ± SE</th><th>Better</th></tr></thead><tbody>");
    for t in &input.trends {
        let unit = if t.unit.is_empty() {
            String::new()
        } else {
            format!(" {}", escape(&t.unit))
        };
        let per_week = if t.points < 2 {
            "—".to_owned()
        } else if t.points < 3 {
            format!("{}{unit} (no SE with 2 sessions)", signed(t.slope_per_week, 2))
        } else {
            format!("{} ± {:.2}{unit}", signed(t.slope_per_week, 2), t.slope_stderr)
        };
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}{unit}</td><td class=\"n\">{per_week}</td><td>{}</td></tr>",
            escape(&t.label),
            t.points,
            signed(t.change_from_baseline, 2),
            escape(t.better)
        );
    }
    h.push_str("</tbody></table>");

    let rows = table_rows(&input.sessions);
    let fingers: Vec<Finger> = Finger::ALL
        .into_iter()
        .filter(|f| rows.iter().any(|r| r.fingers[f.index()].is_some()))
        .collect();
    h.push_str("<h2>Sessions</h2>");
    let summary = if input.sessions.len() > FULL_TABLE_SESSIONS {
        format!(
            " {} sessions: the first, one row per week in between (means), and the last {LAST_SESSIONS}.",
            input.sessions.len()
        )
    } else {
        String::new()
    };
    let _ = write!(
        h,
        "<p class=\"meta\">Per finger: TAM in degrees and its ASSH grade; below, the change in degrees since the first \
         row · since the previous row.{summary}</p>"
    );
    h.push_str("<table><thead><tr><th>Date</th><th>Exercise</th><th class=\"n\">Duration</th>");
    for f in &fingers {
        let _ = write!(h, "<th class=\"n\">{f}</th>");
    }
    h.push_str("</tr></thead><tbody>");
    let mut first: [Option<f64>; 5] = [None; 5];
    let mut previous: [Option<f64>; 5] = [None; 5];
    for r in &rows {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td class=\"n\">{}</td>",
            escape(&r.date),
            escape(&r.exercise),
            duration(r.duration_s)
        );
        for f in &fingers {
            let k = f.index();
            match r.fingers[k] {
                Some((tam, _, grade)) => {
                    let since = |base: Option<f64>| base.map_or("—".to_owned(), |b| signed(tam - b, 0));
                    let _ = write!(
                        h,
                        "<td class=\"n\">{tam:.0}° {}<br><span class=\"d\">{} · {}</span></td>",
                        grade_name(grade),
                        since(first[k]),
                        since(previous[k])
                    );
                    first[k].get_or_insert(tam);
                    previous[k] = Some(tam);
                }
                None => h.push_str("<td class=\"n\">—</td>"),
            }
        }
        h.push_str("</tr>");
    }
    h.push_str("</tbody></table></section></body></html>\n");
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    const T0: f64 = 1_735_689_600.0; // 2025-01-01, a Wednesday

    fn session(k: usize, days: f64) -> ReportSession {
        ReportSession {
            start_time_s: T0 + days * 86_400.0,
            exercise: "fist".into(),
            duration_s: 95.0,
            fingers: vec![
                FingerTam {
                    finger: Finger::Index,
                    tam_deg: 150.0 + k as f64,
                    percent_of_normal: (150.0 + k as f64) / 2.6,
                    grade: super::super::tam_grade((150.0 + k as f64) / 2.6),
                },
                FingerTam {
                    finger: Finger::Thumb,
                    tam_deg: 100.0,
                    percent_of_normal: 100.0 / 1.4,
                    grade: TamGrade::Fair,
                },
            ],
        }
    }

    fn input(sessions: Vec<ReportSession>) -> ReportInput {
        ReportInput {
            title: "Patient <A&1> · right hand".into(),
            chart_svg: "<svg xmlns=\"http://www.w3.org/2000/svg\"></svg>".into(),
            normal_note: "normal 260°".into(),
            sessions,
            trends: vec![ReportTrend {
                label: "Index TAM % of normal".into(),
                unit: "%".into(),
                points: 12,
                change_from_baseline: 4.2,
                slope_per_week: 0.5,
                slope_stderr: 0.04,
                better: "higher",
            }],
        }
    }

    #[test]
    fn the_page_is_self_contained_a4_with_table_and_trend() {
        let sessions: Vec<ReportSession> = (0..12).map(|k| session(k, 7.0 * k as f64)).collect();
        let html = report_html(&input(sessions));
        assert!(html.starts_with("<!DOCTYPE html>"));
        assert!(html.contains("@page { size: A4;"));
        assert!(html.contains("font-family: 'DejaVu Sans'"));
        for forbidden in ["<script", "src=", "href=", "url(", "@import"] {
            assert!(!html.contains(forbidden), "{forbidden}");
        }
        assert!(html.contains("Patient &lt;A&amp;1&gt;"));
        assert!(html.contains("+0.50 ± 0.04 %"));
        // 12 rows, index and thumb columns only; the first row has nothing to compare with, the
        // next +1 / +1.
        assert_eq!(html.matches("<tr><td>2025-").count(), 12);
        assert!(html.contains("<th class=\"n\">Index</th><th class=\"n\">Thumb</th></tr>"));
        assert!(html.contains("150° fair<br><span class=\"d\">— · —</span>"));
        assert!(html.contains("151° fair<br><span class=\"d\">+1 · +1</span>"));
        assert!(html.contains("1 min 35 s"));
    }

    #[test]
    fn beyond_26_sessions_the_table_keeps_the_first_weeks_and_the_last_ten() {
        let all: Vec<ReportSession> = (0..26).map(|k| session(k, 2.0 * k as f64)).collect();
        assert_eq!(table_row_count(&all), 26);
        // 40 sessions, every other day from Wednesday 2025-01-01: the first, weeks of the middle
        // 29, the last 10.
        let all: Vec<ReportSession> = (0..40).map(|k| session(k, 2.0 * k as f64)).collect();
        let rows = table_rows(&all);
        let weeks = rows.iter().filter(|r| r.date.starts_with("week of")).count();
        assert_eq!(rows.len(), 1 + weeks + 10);
        assert_eq!(rows[1].date, "week of 2024-12-30 (2 sessions, mean)");
        let in_weeks: usize = rows
            .iter()
            .filter_map(|r| r.date.strip_prefix("week of "))
            .map(|d| d[12..].split(' ').next().unwrap().parse::<usize>().unwrap())
            .sum();
        assert_eq!(in_weeks, 29);
        // The second and third sessions (k = 1 and 2: days 2 and 4): mean TAM 151.5 deg.
        let (tam, _, _) = rows[1].fingers[Finger::Index.index()].unwrap();
        assert!((tam - 151.5).abs() < 1e-9);
        assert_eq!(rows.last().unwrap().date, iso_date(all[39].start_time_s));
        assert_eq!(week_start(T0), T0 - 2.0 * 86_400.0);
    }
}
