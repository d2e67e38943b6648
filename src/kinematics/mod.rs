//! Pure kinematics of the hand (no I/O): joints, chains, couplings, range of motion, forward
//! kinematics, Jacobians, inverse kinematics and workspace.

pub mod chain;
pub mod coupling;
pub mod defaults;
pub mod dh;
pub mod fk;
pub mod grid;
pub mod ik;
pub mod joint;
pub mod landmarks;
pub mod model;
pub mod rom;
pub mod segment_frame;
pub mod so3;
pub mod urdf;
pub mod workspace;

pub use chain::{Chain, Frame, TipJacobian};
pub use coupling::{Coupling, CouplingError, CouplingSet, Dependency, JointMap, Modality, ResolvedCoupling};
pub use fk::{CoordinateJacobian, HandPose, MAX_COORDINATES};
pub use ik::{IkError, IkOptions, IkSolution, IkStatus, IkTarget};
pub use joint::{Finger, JOINT_COUNT, JointAngles, JointId, UnknownName};
pub use model::{
    CoordinateError, FingerGeometry, GeometryRules, HandModel, HandModelBuilder, ModalityModel, ModelError, Side,
    ThumbGeometry,
};
pub use rom::{Bound, BoundSide, CoordinateBounds, JointLimits, LimitKind, LimitSource, RomError, RomViolation};
pub use workspace::{
    BoundingBox, DEFAULT_MAX_SAMPLES, GridAxis, SampledWorkspace, WorkspaceError, WorkspaceOptions, WorkspacePoint,
    sample_workspace,
};
