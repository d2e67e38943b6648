//! The IK validation grid of seed paper 000 (reference README): 40 x 40 x 40 index poses.

use super::coupling::Modality;
use super::joint::JointId;
use super::model::HandModel;

fn linspace_deg(lo: f64, hi: f64, n: usize, i: usize) -> f64 {
    (lo + (hi - lo) * i as f64 / (n - 1) as f64).to_radians()
}

/// Number of grid points.
pub const PAPER_GRID_LEN: usize = 64_000;

/// Grid point `i` (0..64,000) as circular-grasp coordinates `q` of `model`: index AA in
/// linspace(-14.326, 14.936, 40) deg, MCP_FE in linspace(-9.254, 89.824, 40) deg, index CMC in
/// linspace(0.125, 4.976, 40) deg (through the palmar-arc coupling, on the little CMC coordinate);
/// the other coordinates at the centre of their range.
pub fn paper_grid_q(model: &HandModel, i: usize) -> Vec<f64> {
    let m = model.modality(Modality::Circular);
    let mut q = m.centre();
    let (a, rest) = (i % 40, i / 40);
    let (f, c) = (rest % 40, rest / 40);
    let set = |q: &mut Vec<f64>, joint: JointId, theta: f64| {
        let map = m.resolved().map(joint);
        if let Some(k) = map.coordinate {
            q[k] = (theta - map.b) / map.a;
        }
    };
    set(&mut q, JointId::IndexMCP_AA, linspace_deg(-14.326, 14.936, 40, a));
    set(&mut q, JointId::IndexMCP_FE, linspace_deg(-9.254, 89.824, 40, f));
    set(&mut q, JointId::IndexCMC, linspace_deg(0.125, 4.976, 40, c));
    q
}
