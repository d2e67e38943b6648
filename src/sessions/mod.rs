//! Therapy sessions (DESIGN.md section 6), the pure part: what a sample holds, how samples of
//! each kind become the 24 joint angles, the compact chunk blob, and the metrics computed once
//! when a session closes. No I/O here; the store keeps the blobs and the API streams them.
//!
//! * [`samples`]: sample kinds and layouts, per-sample checks, conversion to joint angles, flags.
//! * [`chunk`]: the stored blob of one chunk.
//! * [`metrics`]: the stored metrics of a closed session and their computation.
//! * [`imu`]: IMU orientations to joint angles through the model's (calibrated) axes.

pub mod chunk;
pub mod imu;
pub mod metrics;
pub mod samples;
