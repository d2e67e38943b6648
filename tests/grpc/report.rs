//! RenderProgressChart's default chart and layout, and RenderProgressReport, through the server.

use handmodel::proto;

use super::helpers::*;
use super::tam_normal::{closed, patient};

const AFFECTED_RIGHT: i32 = proto::AffectedHands::Right as i32;

fn query(parent: &str) -> proto::GetProgressRequest {
    proto::GetProgressRequest {
        parent: parent.to_owned(),
        side: RIGHT,
        ..Default::default()
    }
}

async fn chart(app: &TestApp, query: proto::GetProgressRequest, width: u32) -> proto::ProgressChart {
    app.sessions()
        .render_progress_chart(proto::RenderProgressChartRequest {
            query: Some(query),
            width,
            height: 0,
        })
        .await
        .expect("chart")
        .into_inner()
}

/// The text of every `<text>` element.
fn texts(svg: &str) -> Vec<&str> {
    svg.split("<text ")
        .skip(1)
        .filter_map(|t| t.split_once('>').and_then(|(_, rest)| rest.split_once("</text>")))
        .map(|(text, _)| text)
        .collect()
}

#[tokio::test]
async fn the_default_chart_answers_grades_joint_ranges_against_references_and_smoothness() {
    let app = TestApp::spawn().await;
    let p = patient(&app, "R-0042", AFFECTED_RIGHT).await;
    // Four weekly right-hand sessions, index flexing further each week; one left-hand session
    // of the same exercise: the unaffected hand is the reference.
    for week in 0..4 {
        let d = 30.0 + 10.0 * week as f64;
        closed(&app, &p.name, RIGHT, "fist", week * 24 * 7, [d, d + 10.0, d - 10.0]).await;
    }
    closed(&app, &p.name, LEFT, "fist", 1, [80.0, 95.0, 70.0]).await;

    let c = chart(&app, query(&p.name), 0).await;
    let svg = &c.svg;
    assert!(svg.starts_with("<svg") && svg.ends_with("</svg>"));
    assert!(svg.contains(r#"width="800""#));
    assert_eq!(svg.matches(r#"<g class="panel""#).count() as u32, c.panel_count);
    assert_eq!(svg.matches(r#"class="panel-frame""#).count() as u32, c.panel_count);
    let t = texts(svg);
    assert!(
        t[0].starts_with("Patient R-0042 · right hand · 2026-03-02 to 2026-03-23"),
        "{t:?}"
    );
    // TAM %: the grade bands once each; ranges of the index (the only finger that moves has
    // TAM > 0, but every measured finger has its panel); SPARC with what better means.
    for label in ["excellent ≥ 100 %", "good 75–100 %", "fair 50–75 %", "poor &lt; 50 %"] {
        assert_eq!(t.iter().filter(|x| **x == label).count(), 1, "{label}: {t:?}");
    }
    assert!(t.contains(&"Index: active range per joint"), "{t:?}");
    assert!(t.contains(&"unaffected hand"), "{t:?}");
    // The unaffected hand's index PIP went from 0 to 95 degrees: that is its band.
    assert!(t.contains(&"0 to 95"), "{t:?}");
    assert!(t.iter().any(|x| x.starts_with("Closer to 0 is smoother")), "{t:?}");
    assert!(t.contains(&"degrees (flexion +)") && t.contains(&"% of normal"));
    assert!(
        !t.iter()
            .any(|x| x.contains("rad/s") || x.contains("[rad]") || x.ends_with(" rad")),
        "angles in degrees only: {t:?}"
    );
    assert!(svg.contains(r#"font-family="DejaVu Sans""#));
    assert_eq!(svg.matches("font-family=").count(), 1);

    // Every metric of the index: the layout rules cut it into panels of at most six series.
    let mut finger = query(&p.name);
    finger.finger = FINGER_INDEX;
    let c = chart(&app, finger, 480).await;
    assert!(c.series_count > 6);
    assert!(c.panel_count as usize >= c.series_count.div_ceil(6) as usize);
    assert!(c.svg.contains(r#"width="480""#));

    // The report: one HTML page, self-contained, with the four sessions.
    let r = app
        .sessions()
        .render_progress_report(proto::RenderProgressReportRequest {
            query: Some(query(&p.name)),
        })
        .await
        .expect("report")
        .into_inner();
    assert_eq!((r.session_count, r.table_rows), (4, 4));
    let html = &r.html;
    assert!(html.starts_with("<!DOCTYPE html>") && html.contains("@page { size: A4;"));
    for forbidden in ["<script", "src=", "href=", "url(", "@import"] {
        assert!(!html.contains(forbidden), "{forbidden}");
    }
    assert!(html.contains("Patient R-0042 · right hand"));
    assert_eq!(html.matches("<tr><td>2026-03-").count(), 4);
    assert!(html.contains("<svg") && html.contains("Trend per week"));
    assert!(html.contains("TAM normal: the unaffected hand"));

    // `handmodel report` and `handmodel chart` give the same pages, from the database file (as
    // its operator) and through the server.
    let dir = tempfile::tempdir().expect("temp dir");
    let key_file = dir.path().join("key");
    std::fs::write(&key_file, &app.key).expect("key file written");
    let db = app.db_path.to_string_lossy().into_owned();
    let addr = app.addr.to_string();
    let key = key_file.to_string_lossy().into_owned();
    for (command, source) in [
        ("report", ["--database", db.as_str(), "", ""]),
        ("report", ["--addr", addr.as_str(), "--key-file", key.as_str()]),
        ("chart", ["--database", db.as_str(), "", ""]),
    ] {
        let mut args = vec![command, "--patient", p.name.as_str()];
        args.extend(source.iter().filter(|a| !a.is_empty()));
        let args: Vec<String> = args.into_iter().map(str::to_owned).collect();
        let out = tokio::task::spawn_blocking(move || {
            std::process::Command::new(env!("CARGO_BIN_EXE_handmodel"))
                .args(&args)
                .env_remove("HANDMODEL_DATABASE")
                .output()
                .expect("the binary runs")
        })
        .await
        .expect("joins");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{command} {source:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        if command == "report" {
            assert_eq!(text.trim_end(), html.trim_end(), "{command} {source:?}");
        } else {
            let svg = c_default_svg(&app, &p.name).await;
            assert_eq!(text.trim_end(), svg.trim_end(), "{command} {source:?}");
        }
    }
}

async fn c_default_svg(app: &TestApp, parent: &str) -> String {
    chart(app, query(parent), 0).await.svg
}

#[tokio::test]
async fn a_patient_without_sessions_gets_a_chart_and_a_report_that_say_so() {
    let app = TestApp::spawn().await;
    let p = patient(&app, "R-0043", 0).await;
    let c = chart(&app, query(&p.name), 0).await;
    assert_eq!(c.panel_count, 0);
    assert!(c.svg.contains("no sessions") && c.svg.contains("Patient R-0043"));
    let r = app
        .sessions()
        .render_progress_report(proto::RenderProgressReportRequest {
            query: Some(query(&p.name)),
        })
        .await
        .expect("report")
        .into_inner();
    assert_eq!((r.session_count, r.table_rows), (0, 0));
    let e = app
        .sessions()
        .render_progress_report(proto::RenderProgressReportRequest { query: None })
        .await
        .unwrap_err();
    assert_reason(&e, tonic::Code::InvalidArgument, "FIELD_REQUIRED");
}
