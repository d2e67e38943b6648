//! Pure math that personalises the model: hand-length scaling (and, in a later release, joint
//! axes from IMU recordings).

pub mod scaling;
