//! Pure math that personalises the model: hand-length scaling, and joint axes from IMU
//! recordings (orientation streams or raw gyro/accelerometer samples through a Madgwick filter).

pub mod accuracy;
pub mod gyro_hinge;
pub mod identify;
pub mod plausibility;
pub mod quality;
pub mod recording;
pub mod scaling;
pub mod synth;
