//! The `handmodel` binary, run as a user would.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use std::process::{Command, Output};

use handmodel::kinematics::{Finger, HandModel, JointAngles, JointId, Modality};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_handmodel"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The three numbers after `key` in `text` (`key` ends just before a `[`).
fn numbers_after(text: &str, key: &str) -> [f64; 3] {
    let start = text.find(key).unwrap_or_else(|| panic!("{key:?} not in {text}")) + key.len();
    let rest = &text[start..];
    let open = rest.find('[').expect("a list follows");
    let close = rest.find(']').expect("the list closes");
    let values: Vec<f64> = rest[open + 1..close]
        .split(',')
        .map(|v| v.trim().parse().expect("a number"))
        .collect();
    values.try_into().expect("three numbers")
}

#[test]
fn fk_at_neutral_prints_the_index_tip() {
    let model = HandModel::default_median_male();
    let tip = model.tip_position(Finger::Index, &JointAngles::ZERO);

    let out = run(&["fk"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = stdout(&out);
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with("Index "))
        .expect("an index line");
    let mm = numbers_after(line, "Index");
    for k in 0..3 {
        assert!((mm[k] - tip[k] * 1e3).abs() < 6e-4, "{line} vs {tip:?} m");
    }
    assert!(line.contains(&format!("{:.6}", tip.x)), "metres too: {line}");

    // The JSON form carries full precision, in metres.
    let out = run(&["fk", "--json", "--frames"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let json = stdout(&out);
    assert!(json.trim_start().starts_with('{') && json.trim_end().ends_with('}'));
    let tips = &json[json.find("\"tips\"").expect("tips")..];
    let m = numbers_after(tips, "\"Index\":{\"position_m\":");
    for k in 0..3 {
        assert!((m[k] - tip[k]).abs() < 1e-15, "{m:?} vs {tip:?}");
    }
    assert!(json.contains("\"joints\":{\"IndexCMC\":"));
}

#[test]
fn fk_of_a_modality_uses_the_coordinates_and_the_centre() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let mut q = m.centre();
    q[m.resolved().coordinate_index(JointId::IndexMCP_FE).unwrap()] = 45f64.to_radians();
    let tip = model.tip_position(Finger::Index, &m.joint_angles(&q).unwrap());

    let out = run(&["fk", "--modality", "circular", "--q", "IndexMCP_FE=45", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let json = stdout(&out);
    let tips = &json[json.find("\"tips\"").expect("tips")..];
    let got = numbers_after(tips, "\"Index\":{\"position_m\":");
    for k in 0..3 {
        assert!((got[k] - tip[k]).abs() < 1e-12, "{got:?} vs {tip:?}");
    }
}

/// `fk --json` is one JSON object per line: the pose, how it was given, what `--clamp` moved.
#[test]
fn fk_json_names_the_modality_the_clamped_values_and_every_joint_once() {
    let out = run(&[
        "fk",
        "--modality",
        "circular",
        "--q",
        "IndexMCP_FE=100",
        "--clamp",
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = stdout(&out);
    assert_eq!(text.lines().count(), 1, "{text}");
    let json: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    assert_eq!(json["side"], "right");
    assert_eq!(json["modality"], "circular");
    assert_eq!(json["clamped"][0]["joint"], "IndexMCP_FE");
    assert_eq!(json["clamped"][0]["given_rad"].as_f64(), Some(100f64.to_radians()));
    assert_eq!(json["clamped"][0]["used_rad"].as_f64(), Some(90f64.to_radians()));
    assert_eq!(json["q_rad"]["IndexMCP_FE"].as_f64(), Some(90f64.to_radians()));
    assert_eq!(json["theta_rad"].as_object().map(|m| m.len()), Some(24));
    assert_eq!(json["tips"].as_object().map(|m| m.len()), Some(5));
    assert!(json.get("joints").is_none());

    let out = run(&["fk", "--side", "left", "--joint", "IndexPIP=10", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let json: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("JSON");
    assert_eq!(json["side"], "left");
    assert!(json["modality"].is_null() && json.get("q_rad").is_none());
    assert_eq!(json["clamped"].as_array().map(Vec::len), Some(0));
    assert_eq!(json["theta_rad"]["IndexPIP"].as_f64(), Some(10f64.to_radians()));
}

/// `synth-recording` prints proto3 JSON messages, one a line: the header, then the chunks.
#[test]
fn synth_recording_prints_a_header_and_numbered_chunks() {
    let out = run(&[
        "synth-recording",
        "--parent",
        "patients/p",
        "--joint",
        "ThumbMCP",
        "--side",
        "left",
        "--samples",
        "300",
        "--chunk",
        "100",
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let messages: Vec<serde_json::Value> = stdout(&out)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON message a line"))
        .collect();
    assert_eq!(messages.len(), 4);
    assert_eq!(
        messages[0],
        serde_json::json!({"header": {"parent": "patients/p", "joint": "JOINT_ID_THUMB_MCP", "side": "SIDE_LEFT"}})
    );
    for (k, m) in messages[1..].iter().enumerate() {
        assert_eq!(m["chunk"]["sequence"], k);
        let samples = m["chunk"]["orientations"].as_array().expect("orientations");
        assert_eq!(samples.len(), 100);
        assert!(samples[0]["tS"].is_f64() && samples[0]["distal"]["w"].is_f64());
    }

    let out = run(&["synth-recording", "--axis", "0", "0", "0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("zero axis"), "{}", stderr(&out));
}

#[test]
fn out_of_range_input_exits_with_2_and_names_the_joint() {
    let out = run(&["fk", "--modality", "circular", "--q", "IndexMCP_FE=100"]);
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(
        err.contains("IndexMCP_FE") && err.contains("100.000 deg") && err.contains("90.000 deg"),
        "{err}"
    );
    assert!(stdout(&out).is_empty());

    // Clamping is opt-in.
    let out = run(&["fk", "--modality", "circular", "--q", "IndexMCP_FE=100", "--clamp"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert!(stdout(&out).contains("IndexMCP_FE=90.000"));

    // Full joint angles are checked against the anatomical limits.
    let out = run(&["fk", "--joint", "IndexPIP=95"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("IndexPIP"), "{}", stderr(&out));

    // A dependent joint is not a coordinate; an unknown name is rejected; neither panics.
    let out = run(&["fk", "--q", "IndexPIP=10"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("not an independent coordinate"),
        "{}",
        stderr(&out)
    );
    let out = run(&["fk", "--q", "IndexKnuckle=10"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("IndexKnuckle"), "{}", stderr(&out));
    assert!(!stderr(&out).contains("panicked"));
}

#[test]
fn ik_converges_for_a_reachable_target() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let mut q = m.centre();
    q[0] = 30f64.to_radians(); // IndexMCP_FE
    q[1] = 8f64.to_radians(); // IndexMCP_AA
    let tip = model.tip_position(Finger::Index, &m.joint_angles(&q).unwrap()) * 1e3;
    let target = format!("{:.9},{:.9},{:.9}", tip.x, tip.y, tip.z);

    let out = run(&["ik", "--finger", "index", "--target", &target, "--tolerance", "1e-6"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.starts_with("status: Converged"), "{text}");
    assert!(text.contains("IndexMCP_FE") && text.contains("IndexDIP"), "{text}");
    assert!(text.contains("residual:") && text.contains("iterations:"), "{text}");

    // Far out of reach: the closest pose, not an error.
    let out = run(&["ik", "--finger", "index", "--target", "0.5,0,0", "--metres"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert!(stdout(&out).starts_with("status: BestEffort"));

    let out = run(&["ik", "--finger", "index", "--target", "1,2"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn workspace_of_the_index_tip_has_the_papers_sample_count() {
    let out = run(&["workspace", "--finger", "index"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("samples: 50096"), "{text}");
    assert!(text.contains("cm^3"), "{text}");

    let out = run(&["workspace", "--finger", "index", "--step-deg", "0"]);
    assert_eq!(out.status.code(), Some(2));
    let out = run(&["workspace", "--finger", "index", "--point", "MiddlePIP"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("MiddlePIP"));
}

/// A text log written to a pipe (a file, a log collector) carries no ANSI colour codes.
#[test]
fn text_log_to_a_pipe_has_no_colour_codes() {
    use std::io::{BufRead, BufReader};
    use std::process::Stdio;

    let dir = tempfile::tempdir().expect("a temp dir");
    let mut child = Command::new(env!("CARGO_BIN_EXE_handmodel"))
        .args(["serve", "--listen", "127.0.0.1:0", "--log-format", "text", "--database"])
        .arg(dir.path().join("hm.db"))
        .env_remove("NO_COLOR")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("the server starts");
    let stderr = child.stderr.take().expect("stderr is piped");
    let mut lines = Vec::new();
    for line in BufReader::new(stderr).lines() {
        let line = line.expect("utf-8 log line");
        let ready = line.contains("serving handmodel.v1");
        lines.push(line);
        if ready || lines.len() > 200 {
            break;
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    let log = lines.join("\n");
    assert!(
        log.contains("serving handmodel.v1"),
        "the server logged its start:\n{log}"
    );
    assert!(!log.contains('\u{1b}'), "no escape sequences in a piped log:\n{log:?}");
}
