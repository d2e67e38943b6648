//! Normal active ranges of motion (AAOS) per joint, the reference bands of the joint charts.
//!
//! Copied from `shared/reference/normal_rom_aaos.csv` (a copy sits next to this file; a test
//! checks the table against it) (AAOS, Greene and Heckman, as quoted in
//! clinical teaching sheets). Only the flexion / extension rows become arcs: a joint's normal
//! active arc is `[-hyperextension, flexion]` (extension 0 when the table gives none), clipped
//! to the default model's anatomical envelope so the band never reaches where the joint cannot
//! go. The abduction rows (finger MCP 20 deg, thumb CMC 70 deg) give one number for a motion
//! whose sign the model defines per finger, not an arc, and are not used.
//!
//! Joints without an arc here (the CMC joints of the long fingers, MCP abduction, the thumb's
//! TMC flexion and abduction) get the unaffected hand's range as their band when the patient has
//! exactly one affected hand and the other hand has a session of the same exercise, else none.

use std::sync::OnceLock;

use crate::kinematics::{HandModel, JOINT_COUNT, JointId};

/// One row of `normal_rom_aaos.csv`, degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AaosRow {
    pub joint: &'static str,
    pub motion: &'static str,
    pub normal_deg: f64,
    pub source: &'static str,
}

/// The rows of `normal_rom_aaos.csv` that give joint motions (the TAM / TPM rows are the TAM
/// normal, in `clinical`).
pub const AAOS_ROWS: [AaosRow; 11] = [
    row(
        "finger MCP",
        "flexion",
        90.0,
        "AAOS (Greene and Heckman) as quoted in clinical teaching sheets",
    ),
    row("finger MCP", "hyperextension", 45.0, "AAOS (very variable)"),
    row("finger MCP", "abduction", 20.0, "AAOS (sources vary)"),
    row("finger PIP", "flexion", 100.0, "AAOS"),
    row("finger PIP", "extension", 0.0, "AAOS"),
    row("finger DIP", "flexion", 90.0, "AAOS"),
    row(
        "finger DIP",
        "extension",
        0.0,
        "AAOS (some tables give 10 hyperextension)",
    ),
    row("thumb MCP", "flexion", 50.0, "AAOS"),
    row("thumb IP", "flexion", 80.0, "AAOS"),
    row("thumb IP", "hyperextension", 20.0, "AAOS"),
    row("thumb CMC", "abduction", 70.0, "AAOS"),
];

const fn row(joint: &'static str, motion: &'static str, normal_deg: f64, source: &'static str) -> AaosRow {
    AaosRow {
        joint,
        motion,
        normal_deg,
        source,
    }
}

/// The AAOS row name of a joint's flexion / extension, if the table has one.
fn aaos_joint(j: JointId) -> Option<&'static str> {
    use JointId::*;
    Some(match j {
        IndexMCP_FE | MiddleMCP_FE | RingMCP_FE | LittleMCP_FE => "finger MCP",
        IndexPIP | MiddlePIP | RingPIP | LittlePIP => "finger PIP",
        IndexDIP | MiddleDIP | RingDIP | LittleDIP => "finger DIP",
        ThumbMCP => "thumb MCP",
        ThumbIP => "thumb IP",
        IndexCMC | IndexMCP_AA | MiddleCMC | MiddleMCP_AA | RingCMC | RingMCP_AA | LittleCMC | LittleMCP_AA
        | ThumbTMC_FE | ThumbTMC_AA => return None,
    })
}

fn table_value(joint: &str, motion: &str) -> Option<f64> {
    AAOS_ROWS
        .iter()
        .find(|r| r.joint == joint && r.motion == motion)
        .map(|r| r.normal_deg)
}

/// The AAOS normal active arc of `j`, `(most extended, most flexed)` in degrees (extension
/// negative), clipped to the default model's anatomical envelope; `None` for joints the table
/// has no flexion row for.
pub fn aaos_arc_deg(j: JointId) -> Option<(f64, f64)> {
    arcs()[j.index()]
}

fn arcs() -> &'static [Option<(f64, f64)>; JOINT_COUNT] {
    static ARCS: OnceLock<[Option<(f64, f64)>; JOINT_COUNT]> = OnceLock::new();
    ARCS.get_or_init(|| {
        let envelope = HandModel::default_median_male().limits().anatomical;
        let mut out = [None; JOINT_COUNT];
        for j in JointId::ALL {
            let Some(name) = aaos_joint(j) else { continue };
            let Some(flexion) = table_value(name, "flexion") else {
                continue;
            };
            let extension = table_value(name, "hyperextension").unwrap_or(0.0);
            let (lo, hi) = envelope[j.index()];
            let (lo, hi) = (lo.to_degrees(), hi.to_degrees());
            let arc = ((-extension).max(lo), flexion.min(hi));
            out[j.index()] = (arc.1 > arc.0).then_some(arc);
        }
        out
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9
    }

    #[test]
    fn arcs_are_the_table_clipped_to_the_envelope() {
        // MCP: -45 hyperextension clipped to the envelope's -30.
        assert!(close(aaos_arc_deg(JointId::IndexMCP_FE).unwrap(), (-30.0, 90.0)));
        // PIP: flexion 100 clipped to 92.5; DIP 90 clipped to 80.
        assert!(close(aaos_arc_deg(JointId::RingPIP).unwrap(), (0.0, 92.5)));
        assert!(close(aaos_arc_deg(JointId::LittleDIP).unwrap(), (0.0, 80.0)));
        assert!(close(aaos_arc_deg(JointId::ThumbMCP).unwrap(), (0.0, 50.0)));
        // Thumb IP: 20 hyperextension clipped to the envelope's -10.
        assert!(close(aaos_arc_deg(JointId::ThumbIP).unwrap(), (-10.0, 80.0)));
        for j in [
            JointId::IndexCMC,
            JointId::IndexMCP_AA,
            JointId::ThumbTMC_FE,
            JointId::ThumbTMC_AA,
        ] {
            assert_eq!(aaos_arc_deg(j), None, "{j}");
        }
    }

    #[test]
    fn the_rows_are_those_of_the_shared_table() {
        let csv = include_str!("normal_rom_aaos.csv");
        let mut n = 0;
        for line in csv.lines().skip(1) {
            let cols: Vec<&str> = line.splitn(4, ',').collect();
            if cols[0].contains("TAM") || cols[0].contains("TPM") {
                continue;
            }
            let r = AAOS_ROWS[n];
            assert_eq!((r.joint, r.motion, r.source), (cols[0], cols[1], cols[3]), "{line}");
            assert_eq!(r.normal_deg, cols[2].parse::<f64>().unwrap());
            n += 1;
        }
        assert_eq!(n, AAOS_ROWS.len());
    }
}
