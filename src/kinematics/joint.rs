//! Joint and finger identifiers of the seed model (DESIGN.md section 2).

use std::fmt;
use std::str::FromStr;

/// The five digits. The order is the order of the fingertips in every output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub enum Finger {
    Index,
    Middle,
    Ring,
    Little,
    Thumb,
}

impl Finger {
    pub const ALL: [Finger; 5] = [
        Finger::Index,
        Finger::Middle,
        Finger::Ring,
        Finger::Little,
        Finger::Thumb,
    ];
    /// The four long fingers, which share the paper's modified-DH chain.
    pub const LONG: [Finger; 4] = [Finger::Index, Finger::Middle, Finger::Ring, Finger::Little];

    pub const fn index(self) -> usize {
        self as usize
    }

    pub const fn name(self) -> &'static str {
        match self {
            Finger::Index => "Index",
            Finger::Middle => "Middle",
            Finger::Ring => "Ring",
            Finger::Little => "Little",
            Finger::Thumb => "Thumb",
        }
    }

    /// The joints of this finger's chain, proximal to distal.
    pub fn joints(self) -> &'static [JointId] {
        let start = self.first_joint() as usize;
        &JointId::ALL[start..start + self.joint_count()]
    }

    pub const fn joint_count(self) -> usize {
        match self {
            Finger::Thumb => 4,
            Finger::Index | Finger::Middle | Finger::Ring | Finger::Little => 5,
        }
    }

    const fn first_joint(self) -> JointId {
        match self {
            Finger::Index => JointId::IndexCMC,
            Finger::Middle => JointId::MiddleCMC,
            Finger::Ring => JointId::RingCMC,
            Finger::Little => JointId::LittleCMC,
            Finger::Thumb => JointId::ThumbTMC_FE,
        }
    }
}

impl fmt::Display for Finger {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Finger {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Finger::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownName(s.to_owned()))
    }
}

/// A name that is not one of the seed model's joints or fingers.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown name {0:?}")]
pub struct UnknownName(pub String);

macro_rules! joints {
    ($($name:ident => $finger:ident, $pos:expr;)*) => {
        /// The 24 joints, named as in the seed model; the discriminant indexes joint arrays.
        #[allow(non_camel_case_types)]
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
        pub enum JointId { $($name),* }

        impl JointId {
            pub const ALL: [JointId; 24] = [$(JointId::$name),*];

            pub const fn name(self) -> &'static str {
                match self { $(JointId::$name => stringify!($name)),* }
            }

            pub const fn finger(self) -> Finger {
                match self { $(JointId::$name => Finger::$finger),* }
            }

            /// Position of the joint in its finger's chain (0 = most proximal).
            pub const fn position_in_chain(self) -> usize {
                match self { $(JointId::$name => $pos),* }
            }
        }
    };
}

joints! {
    IndexCMC => Index, 0;
    IndexMCP_FE => Index, 1;
    IndexMCP_AA => Index, 2;
    IndexPIP => Index, 3;
    IndexDIP => Index, 4;
    MiddleCMC => Middle, 0;
    MiddleMCP_FE => Middle, 1;
    MiddleMCP_AA => Middle, 2;
    MiddlePIP => Middle, 3;
    MiddleDIP => Middle, 4;
    RingCMC => Ring, 0;
    RingMCP_FE => Ring, 1;
    RingMCP_AA => Ring, 2;
    RingPIP => Ring, 3;
    RingDIP => Ring, 4;
    LittleCMC => Little, 0;
    LittleMCP_FE => Little, 1;
    LittleMCP_AA => Little, 2;
    LittlePIP => Little, 3;
    LittleDIP => Little, 4;
    ThumbTMC_FE => Thumb, 0;
    ThumbTMC_AA => Thumb, 1;
    ThumbMCP => Thumb, 2;
    ThumbIP => Thumb, 3;
}

/// Number of joints in the hand.
pub const JOINT_COUNT: usize = 24;

impl JointId {
    pub const fn index(self) -> usize {
        self as usize
    }

    pub fn from_index(i: usize) -> Option<JointId> {
        JointId::ALL.get(i).copied()
    }
}

impl fmt::Display for JointId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for JointId {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        JointId::ALL
            .into_iter()
            .find(|j| j.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownName(s.to_owned()))
    }
}

/// Joint angles of all 24 joints in radians, indexed by [`JointId`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointAngles(pub [f64; JOINT_COUNT]);

impl JointAngles {
    pub const ZERO: JointAngles = JointAngles([0.0; JOINT_COUNT]);

    pub fn get(&self, j: JointId) -> f64 {
        self.0[j.index()]
    }

    pub fn set(&mut self, j: JointId, value: f64) {
        self.0[j.index()] = value;
    }

    /// The angles of one finger's chain, proximal to distal (unused slots zero).
    pub fn of_finger(&self, finger: Finger) -> [f64; 5] {
        let mut out = [0.0; 5];
        for (slot, j) in out.iter_mut().zip(finger.joints()) {
            *slot = self.get(*j);
        }
        out
    }
}

impl Default for JointAngles {
    fn default() -> Self {
        JointAngles::ZERO
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_joint_belongs_to_its_finger_chain_in_order() {
        for f in Finger::ALL {
            for (k, j) in f.joints().iter().enumerate() {
                assert_eq!(j.finger(), f);
                assert_eq!(j.position_in_chain(), k);
            }
        }
        let total: usize = Finger::ALL.iter().map(|f| f.joint_count()).sum();
        assert_eq!(total, JOINT_COUNT);
    }

    #[test]
    fn names_round_trip() {
        for j in JointId::ALL {
            assert_eq!(j.name().parse::<JointId>(), Ok(j));
            assert_eq!(JointId::from_index(j.index()), Some(j));
        }
        assert!("IndexKnuckle".parse::<JointId>().is_err());
        assert_eq!("thumb".parse::<Finger>(), Ok(Finger::Thumb));
    }
}
