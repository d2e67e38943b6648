//! What the charts show: progress series turned into chart panels in clinical units.
//!
//! * [`default_selectors`] / [`default_chart`]: the chart a request without metrics gets, the
//!   therapist's first questions in order: TAM % of normal per finger against the ASSH grade
//!   bands; active range per joint in degrees (one small multiple per finger, each session's
//!   min-max as a bar, the joint's reference band behind); SPARC, with what "better" means.
//! * [`series_chart`]: any list of series, at most [`MAX_SERIES_PER_PANEL`] per panel, one
//!   metric kind (so one unit) per panel, bands once per reference.
//!
//! Angles are shown in degrees and angular speeds in deg/s (the series are SI on the wire).
//! A joint's reference band is the unaffected hand's range (its latest session of the same
//! modality and exercise, when the patient has exactly one affected hand), else the AAOS normal
//! active arc clipped to the anatomical envelope ([`super::reference`]), else none.

use crate::kinematics::{Finger, JointId};

use super::chart::{Band, COLORS, Chart, Line, MAX_SERIES_PER_PANEL, Panel, PanelKind, RangeGroup, iso_date};
use super::reference::aaos_arc_deg;
use super::series::{MetricKind, MetricSelector, MetricSeries};

/// The joints of a finger's range panel, in chain order: the TAM joints, and the thumb's TMC
/// flexion (which has no AAOS row).
pub fn range_joints(f: Finger) -> &'static [JointId] {
    use JointId::*;
    match f {
        Finger::Index => &[IndexMCP_FE, IndexPIP, IndexDIP],
        Finger::Middle => &[MiddleMCP_FE, MiddlePIP, MiddleDIP],
        Finger::Ring => &[RingMCP_FE, RingPIP, RingDIP],
        Finger::Little => &[LittleMCP_FE, LittlePIP, LittleDIP],
        Finger::Thumb => &[ThumbTMC_FE, ThumbMCP, ThumbIP],
    }
}

/// Short name of a joint within its finger's panel.
fn short_name(j: JointId) -> &'static str {
    let name = j.name();
    let f = j.finger().to_string();
    let rest = name.strip_prefix(f.as_str()).unwrap_or(name);
    match rest {
        "MCP_FE" => "MCP",
        "TMC_FE" => "TMC",
        other => other,
    }
}

/// The series the default chart is built from: TAM % per finger, min and max of each range
/// joint, SPARC.
pub fn default_selectors() -> Vec<MetricSelector> {
    let mut out: Vec<MetricSelector> = Finger::ALL
        .iter()
        .map(|&f| MetricSelector::finger(MetricKind::TamPercent, f))
        .collect();
    for f in Finger::ALL {
        for &j in range_joints(f) {
            out.push(MetricSelector::joint(MetricKind::JointMin, j));
            out.push(MetricSelector::joint(MetricKind::JointMax, j));
        }
    }
    out.push(MetricSelector::session(MetricKind::Sparc));
    out
}

/// Which TAM normal the sessions of a chart were graded against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TamNormalInUse {
    /// 260 deg (thumb 140 deg).
    Population,
    /// The unaffected hand's TAM for every graded finger.
    OtherHand,
    /// Some fingers against each.
    Mixed,
}

/// What the default chart needs besides the series.
#[derive(Debug, Clone, Default)]
pub struct DefaultContext {
    /// Per joint (`JointId::index()`), the unaffected hand's (min, max), rad.
    pub other_hand: Option<[Option<(f64, f64)>; crate::kinematics::JOINT_COUNT]>,
    pub tam_normal: Option<TamNormalInUse>,
}

/// The title of a chart or report: clinic reference, hand, session date range.
pub fn title(clinic_reference: &str, side: &str, first_last: Option<(f64, f64)>) -> String {
    let range = match first_last {
        Some((a, b)) if iso_date(a) == iso_date(b) => iso_date(a),
        Some((a, b)) => format!("{} to {}", iso_date(a), iso_date(b)),
        None => "no sessions".to_owned(),
    };
    format!("Patient {clinic_reference} · {side} hand · {range}")
}

/// The first and last session time of any series.
pub fn time_span(series: &[MetricSeries]) -> Option<(f64, f64)> {
    let times = series.iter().flat_map(|s| s.points.iter().map(|p| p.start_time_s));
    let (lo, hi) = times.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| (lo.min(t), hi.max(t)));
    lo.is_finite().then_some((lo, hi))
}

/// The ASSH grade bands of TAM % (of the normal in use), each once.
pub fn grade_bands() -> Vec<Band> {
    let band = |lo: f64, hi: f64, label: &str, color: &'static str, opacity: f64| Band {
        lo,
        hi,
        label: label.to_owned(),
        color,
        opacity,
    };
    vec![
        band(100.0, f64::INFINITY, "excellent ≥ 100 %", "#59a14f", 0.22),
        band(75.0, 100.0, "good 75–100 %", "#8cd17d", 0.22),
        band(50.0, 75.0, "fair 50–75 %", "#f1ce63", 0.25),
        band(f64::NEG_INFINITY, 50.0, "poor < 50 %", "#e15759", 0.12),
    ]
}

/// A value in its display unit, and the unit's name on the axis.
fn display(unit: &str) -> (f64, &'static str) {
    match unit {
        "rad" => (180.0 / std::f64::consts::PI, "degrees"),
        "rad/s" => (180.0 / std::f64::consts::PI, "deg/s"),
        "deg" => (1.0, "degrees"),
        "%" => (1.0, "%"),
        "samples" => (1.0, "samples"),
        _ => (1.0, "dimensionless"),
    }
}

fn points_of(s: &MetricSeries, scale: f64) -> Vec<(f64, f64)> {
    s.points.iter().map(|p| (p.start_time_s, p.value * scale)).collect()
}

/// The default chart of the default series (see the module doc).
pub fn default_chart(title: String, series: &[MetricSeries], ctx: &DefaultContext) -> Chart {
    let find = |sel: MetricSelector| series.iter().find(|s| s.metric == sel);
    let mut panels = Vec::new();
    if time_span(series).is_none() {
        return Chart { title, panels };
    }

    let tam_lines: Vec<Line> = Finger::ALL
        .iter()
        .filter_map(|&f| find(MetricSelector::finger(MetricKind::TamPercent, f)).map(|s| (f, s)))
        .filter(|(_, s)| !s.points.is_empty())
        .map(|(f, s)| Line {
            label: f.to_string(),
            points: points_of(s, 1.0),
        })
        .collect();
    if !tam_lines.is_empty() {
        let normal = match ctx.tam_normal {
            Some(TamNormalInUse::OtherHand) => "normal: the unaffected hand's TAM",
            Some(TamNormalInUse::Mixed) => "normal: the unaffected hand's TAM where it has one, else 260° (thumb 140°)",
            _ => "normal: 260° (thumb 140°)",
        };
        panels.push(Panel {
            title: "TAM, % of normal, per finger (ASSH grades)".into(),
            note: Some(format!("Higher is better; {normal}")),
            y_unit: "% of normal".into(),
            kind: PanelKind::Lines(tam_lines),
            bands: grade_bands(),
            // Room above 100 % so the "excellent" band shows.
            y_include: vec![0.0, 110.0],
            full_width: true,
        });
    }

    for f in Finger::ALL {
        let mut bands: Vec<Band> = Vec::new();
        let mut groups = Vec::new();
        for &j in range_joints(f) {
            let (Some(lo), Some(hi)) = (
                find(MetricSelector::joint(MetricKind::JointMin, j)),
                find(MetricSelector::joint(MetricKind::JointMax, j)),
            ) else {
                continue;
            };
            let deg = 180.0 / std::f64::consts::PI;
            let bars: Vec<(f64, f64, f64)> = lo
                .points
                .iter()
                .filter_map(|a| {
                    hi.points
                        .iter()
                        .find(|b| b.session == a.session)
                        .map(|b| (a.start_time_s, a.value * deg, b.value * deg))
                })
                .collect();
            if bars.is_empty() {
                continue;
            }
            let reference = ctx
                .other_hand
                .and_then(|o| o[j.index()])
                .map(|(a, b)| (a * deg, b * deg, "unaffected hand", "#b07aa1"))
                .or_else(|| aaos_arc_deg(j).map(|(a, b)| (a, b, "AAOS normal active range", COLORS[0])));
            let band = reference.map(|(a, b, label, color)| {
                let band = Band {
                    lo: a,
                    hi: b,
                    label: label.to_owned(),
                    color,
                    opacity: 0.14,
                };
                // One legend entry per reference: same label and colour share it.
                match bands.iter().position(|x| x.label == band.label) {
                    Some(k) if bands[k] == band => k,
                    _ => {
                        bands.push(band);
                        bands.len() - 1
                    }
                }
            });
            groups.push(RangeGroup {
                label: short_name(j).to_owned(),
                bars,
                band,
            });
        }
        if groups.is_empty() {
            continue;
        }
        // Bands of one reference with different numbers: one legend entry (the first), each
        // drawn behind its own joint.
        dedupe_band_labels(&mut bands);
        panels.push(Panel {
            title: format!("{f}: active range per joint"),
            note: None,
            y_unit: "degrees (flexion +)".into(),
            kind: PanelKind::Ranges(groups),
            bands,
            y_include: vec![0.0],
            full_width: false,
        });
    }

    if let Some(s) = find(MetricSelector::session(MetricKind::Sparc)).filter(|s| !s.points.is_empty()) {
        panels.push(Panel {
            title: "Smoothness (SPARC, median over the session's movements)".into(),
            note: Some("Closer to 0 is smoother (better); dimensionless, always ≤ 0".into()),
            y_unit: "SPARC".into(),
            kind: PanelKind::Lines(vec![Line {
                label: "SPARC".into(),
                points: points_of(s, 1.0),
            }]),
            bands: Vec::new(),
            y_include: Vec::new(),
            full_width: true,
        });
    }
    Chart { title, panels }
}

/// Bands with the same label after the first are listed with an empty label (drawn, not
/// listed again).
fn dedupe_band_labels(bands: &mut [Band]) {
    for k in 1..bands.len() {
        if bands[..k]
            .iter()
            .any(|b| b.label == bands[k].label && !b.label.is_empty())
        {
            bands[k].label.clear();
        }
    }
}

/// Any series as panels (see the module doc): one metric kind (hence one unit) per panel, kinds
/// in first-appearance order, cut into panels of at most [`MAX_SERIES_PER_PANEL`] series.
pub fn series_chart(title: String, series: &[MetricSeries]) -> Chart {
    let mut groups: Vec<(MetricKind, Vec<&MetricSeries>)> = Vec::new();
    for s in series {
        let key = s.metric.kind;
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, members)) => members.push(s),
            None => groups.push((key, vec![s])),
        }
    }
    let mut panels = Vec::new();
    for (key, members) in groups {
        let (scale, unit) = display(members[0].unit);
        let chunks: Vec<&[&MetricSeries]> = members.chunks(MAX_SERIES_PER_PANEL).collect();
        let parts = chunks.len();
        for (k, chunk) in chunks.into_iter().enumerate() {
            let what = key.name();
            let part = if parts > 1 {
                format!(" ({} of {parts})", k + 1)
            } else {
                String::new()
            };
            let mut bands: Vec<Band> = if key == MetricKind::TamPercent {
                grade_bands()
            } else {
                Vec::new()
            };
            if bands.is_empty() {
                for s in chunk.iter() {
                    let Some((lo, hi)) = s.normal_band else { continue };
                    let (lo, hi) = (lo * scale, hi * scale);
                    if bands
                        .iter()
                        .any(|b| (b.lo - lo).abs() < 1e-9 && (b.hi - hi).abs() < 1e-9)
                    {
                        continue;
                    }
                    let f = |v: f64| format!("{}", (v * 10.0).round() / 10.0);
                    bands.push(Band {
                        lo,
                        hi,
                        label: format!("normal {} to {} {unit}", f(lo), f(hi)),
                        color: "#4e79a7",
                        opacity: 0.1,
                    });
                }
            }
            let lines = chunk
                .iter()
                .map(|s| Line {
                    label: s.metric.label(),
                    points: points_of(s, scale),
                })
                .collect();
            panels.push(Panel {
                title: format!("{what}, {unit}{part}"),
                note: None,
                y_unit: unit.to_owned(),
                kind: PanelKind::Lines(lines),
                bands,
                y_include: match key {
                    // Room above 100 % so the "excellent" band shows.
                    MetricKind::TamPercent => vec![0.0, 110.0],
                    MetricKind::JointRange
                    | MetricKind::JointMin
                    | MetricKind::JointMax
                    | MetricKind::JointPeakSpeed
                    | MetricKind::Tam
                    | MetricKind::StricklandPercent
                    | MetricKind::Sparc
                    | MetricKind::Ldlj
                    | MetricKind::Repetitions
                    | MetricKind::SamplesOutsideSafe
                    | MetricKind::CouplingRatio => {
                        if unit == "%" {
                            vec![0.0, 100.0]
                        } else {
                            Vec::new()
                        }
                    }
                },
                full_width: true,
            });
        }
    }
    Chart { title, panels }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::progress::chart::render;
    use crate::progress::chart::tests::{assert_layout_clean, assert_well_formed};
    use crate::progress::series::tests::{hundred_sessions, session_metrics};
    use crate::progress::series::{SessionPoint, build_series};

    fn sessions(
        n: usize,
    ) -> (
        Vec<String>,
        Vec<f64>,
        Vec<crate::progress::session_metrics::SessionMetrics>,
    ) {
        let names = (0..n).map(|k| format!("patients/p/sessions/s{k}")).collect();
        let times = (0..n).map(|k| 1_735_689_600.0 + k as f64 * 7.0 * 86_400.0).collect();
        let metrics = (0..n)
            .map(|k| session_metrics(&Finger::ALL, 120.0 + 5.0 * k as f64, 3))
            .collect();
        (names, times, metrics)
    }

    fn points<'a>(
        names: &'a [String],
        times: &[f64],
        metrics: &'a [crate::progress::session_metrics::SessionMetrics],
    ) -> Vec<SessionPoint<'a>> {
        (0..names.len())
            .map(|k| SessionPoint {
                session: &names[k],
                start_time_s: times[k],
                metrics: &metrics[k],
            })
            .collect()
    }

    #[test]
    fn the_default_chart_answers_tam_grades_joint_ranges_and_smoothness() {
        let (names, times, metrics) = sessions(12);
        let series = build_series(&points(&names, &times, &metrics), &default_selectors(), None, None);
        let title = title("A-0001", "right", time_span(&series));
        assert_eq!(title, "Patient A-0001 · right hand · 2025-01-01 to 2025-03-19");
        let chart = default_chart(title, &series, &DefaultContext::default());
        // TAM %, five fingers, SPARC.
        assert_eq!(chart.panels.len(), 7);
        assert_eq!(chart.panels[0].bands, grade_bands());
        match &chart.panels[1].kind {
            PanelKind::Ranges(groups) => {
                let labels: Vec<&str> = groups.iter().map(|g| g.label.as_str()).collect();
                assert_eq!(labels, ["MCP", "PIP", "DIP"]);
                assert_eq!(groups[0].bars.len(), 12);
                // Degrees: the test sessions put 85/260 of the TAM on the MCP.
                let (_, lo, hi) = groups[0].bars[0];
                assert!((lo - 0.0).abs() < 1e-9 && (hi - 120.0 * 85.0 / 260.0).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        // AAOS bands: one legend entry, MCP -30..90, PIP 0..92.5, DIP 0..80.
        let bands = &chart.panels[1].bands;
        assert_eq!(bands.len(), 3);
        assert_eq!(bands[0].label, "AAOS normal active range");
        assert!(bands[1].label.is_empty() && bands[2].label.is_empty());
        assert!((bands[0].lo + 30.0).abs() < 1e-9 && (bands[0].hi - 90.0).abs() < 1e-9);
        // The thumb's TMC has no AAOS row and no unaffected hand here: no band.
        match &chart.panels[5].kind {
            PanelKind::Ranges(groups) => {
                assert_eq!(groups[0].label, "TMC");
                assert_eq!(groups[0].band, None);
            }
            other => panic!("{other:?}"),
        }
        assert!(
            chart.panels[6]
                .note
                .as_deref()
                .unwrap()
                .contains("Closer to 0 is smoother")
        );
        for width in [480, 700, 800, 1200] {
            let r = render(&chart, width, 0).unwrap();
            assert_well_formed(&r.svg);
            assert_layout_clean(&r);
            // The grade bands are drawn once each (plus their legend swatches).
            assert_eq!(r.svg.matches(r#"class="band""#).count(), 4 + 4 * 3 + 2);
            assert!(r.svg.contains("excellent ≥ 100 %") && r.svg.contains("poor &lt; 50 %"));
        }

        // The unaffected hand's range replaces AAOS, and gives the TMC a band.
        let mut other = [None; crate::kinematics::JOINT_COUNT];
        other[JointId::ThumbTMC_FE.index()] = Some((0.0, 0.5));
        other[JointId::IndexPIP.index()] = Some((0.0, 1.5));
        let ctx = DefaultContext {
            other_hand: Some(other),
            tam_normal: Some(TamNormalInUse::OtherHand),
        };
        let chart = default_chart("t".into(), &series, &ctx);
        let index = &chart.panels[1];
        let labels: Vec<&str> = index.bands.iter().map(|b| b.label.as_str()).collect();
        assert_eq!(labels, ["AAOS normal active range", "unaffected hand", ""]);
        match &chart.panels[5].kind {
            PanelKind::Ranges(groups) => {
                let b = &chart.panels[5].bands[groups[0].band.unwrap()];
                assert_eq!(b.label, "unaffected hand");
                assert!((b.hi - 0.5_f64.to_degrees()).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        assert!(chart.panels[0].note.as_deref().unwrap().contains("unaffected hand"));
    }

    #[test]
    fn no_sessions_give_a_chart_that_says_so() {
        let series = build_series(&[], &default_selectors(), None, None);
        let chart = default_chart(
            title("A", "left", time_span(&series)),
            &series,
            &DefaultContext::default(),
        );
        assert!(chart.panels.is_empty());
        let r = render(&chart, 800, 0).unwrap();
        assert!(r.svg.contains("no sessions") && r.svg.contains("left hand"));
    }

    #[test]
    fn many_series_become_panels_of_at_most_six_in_clinical_units() {
        let (names, times, metrics) = hundred_sessions();
        let pts = points(&names, &times, &metrics);
        let all = build_series(&pts, &[], None, None);
        assert_eq!(all.len(), 123);
        let chart = series_chart("everything".into(), &all);
        for p in &chart.panels {
            match &p.kind {
                PanelKind::Lines(lines) => assert!(lines.len() <= MAX_SERIES_PER_PANEL && !lines.is_empty()),
                other => panic!("{other:?}"),
            }
            assert!(!p.y_unit.contains("rad"), "{}", p.y_unit);
        }
        let drawn: usize = chart
            .panels
            .iter()
            .map(|p| match &p.kind {
                PanelKind::Lines(l) => l.len(),
                PanelKind::Ranges(_) => 0,
            })
            .sum();
        assert_eq!(drawn, all.len());
        // TAM % panels carry the four grade bands once each, not one band per finger.
        let tam = chart
            .panels
            .iter()
            .find(|p| p.title.starts_with("TAM % of normal"))
            .unwrap();
        assert_eq!(tam.bands.len(), 4);
        let range = chart
            .panels
            .iter()
            .find(|p| p.title.starts_with("range, degrees"))
            .unwrap();
        assert!(range.title.contains(" of "), "{}", range.title);
        for width in [480, 800] {
            let r = render(&chart, width, 0).unwrap();
            assert_well_formed(&r.svg);
            assert_layout_clean(&r);
        }
    }
}
