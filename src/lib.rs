//! handmodel: personalised kinematic hand models served over gRPC.
//!
//! Layers (DESIGN.md section 1): `kinematics`, `calibration` and `domain` are pure; `store`
//! persists; `api` is the tonic surface and `cli` the command line; `config`, `telemetry` and
//! `startup` wire the server.

pub mod api;
pub mod calibration;
pub mod cli;
pub mod client;
pub mod config;
pub mod domain;
pub mod kinematics;
pub mod net;
pub mod progress;
pub mod service;
pub mod sessions;
pub mod startup;
pub mod store;
pub mod telemetry;

/// The generated protobuf and gRPC code of `proto/handmodel/v1`.
pub mod proto {
    #![allow(clippy::all, clippy::pedantic)]
    tonic::include_proto!("handmodel.v1");

    /// Encoded descriptor set of the API, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("handmodel_descriptor");
}
