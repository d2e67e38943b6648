//! The use cases, transport-free (DESIGN.md section 1): what the api handlers, the CLI and the
//! tools call. Takes and returns domain types; imports the core and the store, never tonic,
//! prost or the generated proto types.

pub mod bounded_cache;
pub mod calibration;
pub mod clock;
pub mod error;
pub mod ingest;
pub mod live;
pub mod model_cache;
pub mod models;
pub mod patients;
pub mod progress;
pub mod sessions;
#[cfg(test)]
pub(crate) mod test_support;

pub use error::{ServiceError, ServiceResult};
