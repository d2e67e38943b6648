//! `fk`, `ik` and `workspace`: the kinematics core of the default hand model (the seed's median
//! male hand, or its mirror image), in text or, for `fk --json`, one JSON object.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use clap::Args;
use nalgebra::Vector3;
use serde::Serialize;

use super::args::{joint_list, parse_assignment, parse_finger, parse_point, parse_vec3};
use super::error::CliError;
use crate::kinematics::{
    Dependency, Finger, HandModel, HandPose, IkOptions, IkStatus, IkTarget, JointAngles, JointId, Modality,
    ModalityModel, SampledWorkspace, Side, WorkspaceOptions, WorkspacePoint, sample_workspace,
};

#[derive(Debug, Args)]
pub struct HandArgs {
    /// Which hand (the default model is the seed's median male hand).
    #[arg(long, value_enum, default_value = "right")]
    pub side: Side,
}

#[derive(Debug, Args)]
pub struct FkArgs {
    #[command(flatten)]
    pub hand: HandArgs,
    /// Modality whose independent coordinates `--q` sets (default circular when `--q` is given).
    /// Unspecified coordinates sit at the centre of their range.
    #[arg(long, value_enum, conflicts_with = "joint")]
    pub modality: Option<Modality>,
    /// Independent coordinate values, JOINT=VALUE (repeat, or separate with commas).
    #[arg(long = "q", value_name = "JOINT=VALUE", value_delimiter = ',', value_parser = parse_assignment, allow_hyphen_values = true)]
    pub q: Vec<(JointId, f64)>,
    /// Full joint angles, JOINT=VALUE (repeat, or separate with commas); other joints are 0.
    #[arg(long, value_name = "JOINT=VALUE", value_delimiter = ',', value_parser = parse_assignment, allow_hyphen_values = true, conflicts_with = "q")]
    pub joint: Vec<(JointId, f64)>,
    /// Values are radians (default: degrees).
    #[arg(long)]
    pub radians: bool,
    /// Clamp out-of-range values into the range of motion instead of rejecting them.
    #[arg(long)]
    pub clamp: bool,
    /// Also print the positions of all 24 joints.
    #[arg(long)]
    pub frames: bool,
    /// Print one JSON object (SI units, plus millimetres) instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct IkArgs {
    #[command(flatten)]
    pub hand: HandArgs,
    /// The fingertip to place (index, middle, ring, little, thumb).
    #[arg(long, value_parser = parse_finger)]
    pub finger: Finger,
    /// Target position X,Y,Z in the hand frame (millimetres unless `--metres`).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    pub target: Vector3<f64>,
    /// The target is in metres.
    #[arg(long, alias = "meters")]
    pub metres: bool,
    #[arg(long, value_enum, default_value = "circular")]
    pub modality: Modality,
    /// Position tolerance (m) for convergence (default: the library's, 1e-9 m).
    #[arg(long, value_name = "M", allow_hyphen_values = true)]
    pub tolerance: Option<f64>,
}

#[derive(Debug, Args)]
pub struct WorkspaceArgs {
    #[command(flatten)]
    pub hand: HandArgs,
    /// The finger (index, middle, ring, little, thumb).
    #[arg(long, value_parser = parse_finger)]
    pub finger: Finger,
    /// The traced point: `tip` or a joint of the finger (e.g. IndexPIP).
    #[arg(long, default_value = "tip", value_parser = parse_point)]
    pub point: WorkspacePoint,
    #[arg(long, value_enum, default_value = "circular")]
    pub modality: Modality,
    /// Angular step of the sampling grid (degrees).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
    pub step_deg: f64,
    /// Voxel edge for the volume estimate (millimetres).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
    pub voxel_mm: f64,
    /// Refuse grids with more samples than this.
    #[arg(long, default_value_t = 5_000_000)]
    pub max_samples: usize,
    /// Write the points (metres, hand frame) and their sampled coordinates (radians) as CSV.
    #[arg(long, value_name = "PATH")]
    pub csv: Option<PathBuf>,
}

fn build_model(hand: &HandArgs) -> Result<HandModel, CliError> {
    match hand.side {
        Side::Right => Ok(HandModel::default_median_male()),
        Side::Left => HandModel::builder()
            .side(Side::Left)
            .build()
            .map_err(|e| CliError::Failure(format!("building the left hand: {e}"))),
    }
}

fn deg(v: f64) -> f64 {
    v.to_degrees()
}

// ---------------------------------------------------------------------------------------------
// fk

/// The pose that `fk` evaluates and how it was given.
struct FkInput {
    modality: Option<Modality>,
    /// The modality's coordinates (rad) when given through a modality.
    q: Vec<f64>,
    theta: JointAngles,
    /// Values moved into range by `--clamp`: (joint, given, used), radians.
    clamped: Vec<(JointId, f64, f64)>,
}

fn reject_duplicates(pairs: &[(JointId, f64)], flag: &str) -> Result<(), CliError> {
    for (i, (j, _)) in pairs.iter().enumerate() {
        if pairs[..i].iter().any(|(k, _)| k == j) {
            return Err(CliError::input(format!("{flag}: {j} is given twice")));
        }
    }
    Ok(())
}

/// Why `j`, given to `--q`, is not one of the modality's coordinates.
fn not_a_coordinate(m: &ModalityModel, j: JointId) -> CliError {
    let how = match m.resolved().dependency(j) {
        // Not reached: only joints without a coordinate index come here.
        Dependency::Independent { .. } => "it is an independent coordinate".to_owned(),
        Dependency::Coupled { coordinate, a, b } => format!(
            "it follows {}: theta = {a:.6} * q {} {:.6} rad",
            m.coordinates()[coordinate],
            if b < 0.0 { '-' } else { '+' },
            b.abs()
        ),
        Dependency::Frozen { value } => format!("it is frozen at {value:.6} rad ({:.3} deg)", deg(value)),
    };
    CliError::input(format!(
        "--q: {j} is not an independent coordinate of {} ({how}); its coordinates are {}",
        m.modality(),
        joint_list(m.coordinates())
    ))
}

fn fk_input(model: &HandModel, a: &FkArgs) -> Result<FkInput, CliError> {
    let unit = |v: f64| if a.radians { v } else { v.to_radians() };
    if a.modality.is_some() || !a.q.is_empty() {
        reject_duplicates(&a.q, "--q")?;
        let modality = a.modality.unwrap_or(Modality::Circular);
        let m = model.modality(modality);
        let mut q = m.centre();
        for &(j, v) in &a.q {
            let k = m.resolved().coordinate_index(j).ok_or_else(|| not_a_coordinate(m, j))?;
            q[k] = unit(v);
        }
        let mut clamped = Vec::new();
        if a.clamp {
            let given = q.clone();
            m.clamp(&mut q);
            for ((j, g), u) in m.coordinates().iter().zip(given).zip(&q) {
                if g != *u {
                    clamped.push((*j, g, *u));
                }
            }
        }
        let theta = m.joint_angles(&q).map_err(CliError::input)?;
        Ok(FkInput {
            modality: Some(modality),
            q,
            theta,
            clamped,
        })
    } else {
        reject_duplicates(&a.joint, "--joint")?;
        let mut theta = JointAngles::ZERO;
        for &(j, v) in &a.joint {
            theta.set(j, unit(v));
        }
        let mut clamped = Vec::new();
        if a.clamp {
            let given = theta;
            model.clamp_joint_angles(&mut theta);
            for j in JointId::ALL {
                if given.get(j) != theta.get(j) {
                    clamped.push((j, given.get(j), theta.get(j)));
                }
            }
        }
        model.check_joint_angles(&theta).map_err(CliError::input)?;
        Ok(FkInput {
            modality: None,
            q: Vec::new(),
            theta,
            clamped,
        })
    }
}

pub fn run_fk(a: &FkArgs) -> Result<String, CliError> {
    let model = build_model(&a.hand)?;
    let fk = fk_input(&model, a)?;
    let pose = model.forward(&fk.theta);
    if !fk.clamped.is_empty() && !a.json {
        for (j, g, u) in &fk.clamped {
            eprintln!("note: --clamp moved {j} from {:.3} deg to {:.3} deg", deg(*g), deg(*u));
        }
    }
    if a.json {
        return fk_json(&model, &fk, &pose, a.frames);
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "hand: {}; {}",
        model.side().as_str(),
        match fk.modality {
            Some(m) => format!("modality {m}"),
            None => "full joint angles".to_owned(),
        }
    );
    if let Some(m) = fk.modality {
        let q: Vec<String> = model
            .modality(m)
            .coordinates()
            .iter()
            .zip(&fk.q)
            .map(|(j, v)| format!("{j}={:.3}", deg(*v)))
            .collect();
        let _ = writeln!(out, "q (deg): {}", q.join(" "));
    }
    let _ = writeln!(out, "fingertips (hand frame):");
    for f in Finger::ALL {
        let _ = writeln!(out, "  {:<8} {}", f.name(), position(&pose.tip(f).translation.vector));
    }
    if a.frames {
        let _ = writeln!(out, "joints (hand frame; angle in deg):");
        for j in JointId::ALL {
            let _ = writeln!(
                out,
                "  {:<13} {:>8.3}  {}",
                j.name(),
                deg(fk.theta.get(j)),
                position(&pose.joint(j).translation.vector)
            );
        }
    }
    Ok(out)
}

fn position(p: &Vector3<f64>) -> String {
    format!(
        "[{:9.3}, {:9.3}, {:9.3}] mm   [{:.6}, {:.6}, {:.6}] m",
        p.x * 1e3,
        p.y * 1e3,
        p.z * 1e3,
        p.x,
        p.y,
        p.z
    )
}

/// A JSON object whose keys keep the given order (joints and fingers in their model order).
struct Ordered<T>(Vec<(&'static str, T)>);

impl<T: Serialize> Serialize for Ordered<T> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_map(self.0.iter().map(|(k, v)| (k, v)))
    }
}

/// `fk --json`. Numbers are full precision; a non-finite one (which validated input never
/// produces) is `null`.
#[derive(Serialize)]
struct FkJson {
    side: &'static str,
    /// `null` for full joint angles.
    modality: Option<&'static str>,
    /// The modality's coordinates (only with a modality).
    #[serde(skip_serializing_if = "Option::is_none")]
    q_rad: Option<Ordered<f64>>,
    clamped: Vec<ClampedJson>,
    theta_rad: Ordered<f64>,
    tips: Ordered<PointJson>,
    /// All 24 joints (only with `--frames`).
    #[serde(skip_serializing_if = "Option::is_none")]
    joints: Option<Ordered<PointJson>>,
}

#[derive(Serialize)]
struct ClampedJson {
    joint: &'static str,
    given_rad: f64,
    used_rad: f64,
}

/// A point in the hand frame.
#[derive(Serialize)]
struct PointJson {
    position_m: [f64; 3],
    position_mm: [f64; 3],
}

impl PointJson {
    fn new(p: &Vector3<f64>) -> PointJson {
        PointJson {
            position_m: [p.x, p.y, p.z],
            position_mm: [p.x * 1e3, p.y * 1e3, p.z * 1e3],
        }
    }
}

/// One line: the JSON object and a newline.
fn fk_json(model: &HandModel, fk: &FkInput, pose: &HandPose, frames: bool) -> Result<String, CliError> {
    let json = FkJson {
        side: model.side().as_str(),
        modality: fk.modality.map(Modality::name),
        q_rad: fk.modality.map(|m| {
            let coordinates = model.modality(m).coordinates();
            Ordered(coordinates.iter().map(|j| j.name()).zip(fk.q.iter().copied()).collect())
        }),
        clamped: fk
            .clamped
            .iter()
            .map(|&(joint, given_rad, used_rad)| ClampedJson {
                joint: joint.name(),
                given_rad,
                used_rad,
            })
            .collect(),
        theta_rad: Ordered(JointId::ALL.iter().map(|j| (j.name(), fk.theta.get(*j))).collect()),
        tips: Ordered(
            Finger::ALL
                .iter()
                .map(|f| (f.name(), PointJson::new(&pose.tip(*f).translation.vector)))
                .collect(),
        ),
        joints: frames.then(|| {
            Ordered(
                JointId::ALL
                    .iter()
                    .map(|j| (j.name(), PointJson::new(&pose.joint(*j).translation.vector)))
                    .collect(),
            )
        }),
    };
    let mut out = serde_json::to_string(&json).map_err(|e| CliError::Failure(format!("cannot write the JSON: {e}")))?;
    out.push('\n');
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// ik

pub fn run_ik(a: &IkArgs) -> Result<String, CliError> {
    let model = build_model(&a.hand)?;
    let modality = a.modality;
    let target = if a.metres { a.target } else { a.target * 1e-3 };
    let mut options = IkOptions::default();
    if let Some(t) = a.tolerance {
        options.position_tolerance = t;
    }
    let solution = model
        .inverse(modality, &[IkTarget::position(a.finger, target)], None, &options)
        .map_err(CliError::input)?;
    let m = model.modality(modality);
    let mask = m.coordinates_of_finger(a.finger);
    let reached = model.tip_position(a.finger, &solution.theta);

    let mut out = String::new();
    let status = match solution.status {
        IkStatus::Converged => "Converged",
        IkStatus::BestEffort => "BestEffort",
    };
    let _ = writeln!(out, "status: {status}");
    let _ = writeln!(
        out,
        "hand: {}; modality {modality}; {} tip target {}",
        model.side().as_str(),
        a.finger,
        position(&target)
    );
    let _ = writeln!(out, "reached:   {}", position(&reached));
    let _ = writeln!(
        out,
        "residual: {:.3e} m ({:.6} mm); tolerance {:.1e} m",
        solution.position_residual,
        solution.position_residual * 1e3,
        options.position_tolerance
    );
    let _ = writeln!(
        out,
        "iterations: {} ({} start(s))",
        solution.iterations, solution.starts
    );
    let _ = writeln!(out, "q (deg):");
    for (k, (j, v)) in m.coordinates().iter().zip(solution.q()).enumerate() {
        let b = &m.bounds()[k];
        let mut notes = Vec::new();
        if mask & (1 << k) == 0 {
            notes.push("does not move this finger; centre".to_owned());
        }
        if solution.at_lower & (1 << k) != 0 {
            notes.push(format!("at lower bound ({})", b.lower.source));
        }
        if solution.at_upper & (1 << k) != 0 {
            notes.push(format!("at upper bound ({})", b.upper.source));
        }
        let notes = if notes.is_empty() {
            String::new()
        } else {
            format!("  [{}]", notes.join("; "))
        };
        let _ = writeln!(
            out,
            "  {:<13} {:>8.3}   range [{:.3}, {:.3}]{notes}",
            j.name(),
            deg(*v),
            deg(b.lower.value),
            deg(b.upper.value)
        );
    }
    let _ = writeln!(out, "{} joint angles (deg):", a.finger);
    for j in a.finger.joints() {
        let _ = writeln!(out, "  {:<13} {:>8.3}", j.name(), deg(solution.theta.get(*j)));
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// workspace

pub fn run_workspace(a: &WorkspaceArgs) -> Result<String, CliError> {
    let model = build_model(&a.hand)?;
    let modality = a.modality;
    let options = WorkspaceOptions {
        step: a.step_deg.to_radians(),
        voxel_edge: a.voxel_mm * 1e-3,
        max_samples: a.max_samples,
    };
    let ws = sample_workspace(&model, modality, a.finger, a.point, &options).map_err(CliError::input)?;
    if let Some(path) = &a.csv {
        write_csv(path, &ws)?;
    }
    let point = match ws.point {
        WorkspacePoint::Tip => format!("{} tip", ws.finger),
        WorkspacePoint::Joint(j) => format!("{j} origin"),
    };
    let mut out = String::new();
    let _ = writeln!(
        out,
        "workspace of the {point}; {} hand; modality {modality}; step {} deg",
        model.side().as_str(),
        a.step_deg
    );
    let _ = writeln!(out, "samples: {}", ws.sample_count());
    for axis in &ws.axes {
        let _ = writeln!(
            out,
            "  {:<13} {:>5} samples over [{:.3}, {:.3}] deg",
            axis.joint.name(),
            axis.count,
            deg(axis.lower),
            deg(axis.upper)
        );
    }
    if ws.axes.is_empty() {
        let _ = writeln!(out, "  (no coordinate of {modality} moves the {} finger)", ws.finger);
    }
    let bb = &ws.bounding_box;
    let _ = writeln!(out, "bounding box (hand frame, mm):");
    let _ = writeln!(
        out,
        "  min    [{:9.3}, {:9.3}, {:9.3}]",
        bb.min.x * 1e3,
        bb.min.y * 1e3,
        bb.min.z * 1e3
    );
    let _ = writeln!(
        out,
        "  max    [{:9.3}, {:9.3}, {:9.3}]",
        bb.max.x * 1e3,
        bb.max.y * 1e3,
        bb.max.z * 1e3
    );
    let e = bb.extent();
    let _ = writeln!(
        out,
        "  extent [{:9.3}, {:9.3}, {:9.3}]",
        e.x * 1e3,
        e.y * 1e3,
        e.z * 1e3
    );
    let _ = writeln!(
        out,
        "volume (voxel count): {:.3} cm^3 ({} occupied voxels of {} mm)",
        ws.volume * 1e6,
        ws.occupied_voxels,
        a.voxel_mm
    );
    if let Some(path) = &a.csv {
        let _ = writeln!(out, "points written to {}", path.display());
    }
    Ok(out)
}

fn write_csv(path: &PathBuf, ws: &SampledWorkspace) -> Result<(), CliError> {
    let fail = |e: std::io::Error| CliError::Failure(format!("cannot write {}: {e}", path.display()));
    let file = std::fs::File::create(path).map_err(fail)?;
    let mut w = std::io::BufWriter::new(file);
    let mut header = String::from("x_m,y_m,z_m");
    for axis in &ws.axes {
        let _ = write!(header, ",{}_rad", axis.joint);
    }
    writeln!(w, "{header}").map_err(fail)?;
    for (k, p) in ws.points.iter().enumerate() {
        let q = ws.sample_q(k);
        let mut line = format!("{},{},{}", p.x, p.y, p.z);
        for axis in &ws.axes {
            let _ = write!(line, ",{}", q[axis.coordinate]);
        }
        writeln!(w, "{line}").map_err(fail)?;
    }
    w.flush().map_err(fail)
}
