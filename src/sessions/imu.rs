//! placeholder: IMU orientations to joint angles (being written).
