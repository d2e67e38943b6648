//! Client-side helpers for the CLI, tools and tests that call the service: the API key as
//! `authorization: Bearer ...` on every request.

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Request, Status};

use crate::proto::kinematics_service_client::KinematicsServiceClient;
use crate::proto::model_service_client::ModelServiceClient;
use crate::proto::patient_service_client::PatientServiceClient;
use crate::proto::session_service_client::SessionServiceClient;

/// Adds the API key to each request.
#[derive(Clone)]
pub struct BearerAuth(MetadataValue<Ascii>);

impl BearerAuth {
    /// `None` when the key contains characters a header cannot carry.
    pub fn new(api_key: &str) -> Option<BearerAuth> {
        format!("Bearer {}", api_key.trim()).parse().ok().map(BearerAuth)
    }
}

impl Interceptor for BearerAuth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        req.metadata_mut().insert("authorization", self.0.clone());
        Ok(req)
    }
}

/// A channel that authenticates every call.
pub type AuthChannel = InterceptedService<Channel, BearerAuth>;

/// The handmodel clients on one channel and key.
#[derive(Clone)]
pub struct Clients {
    pub patients: PatientServiceClient<AuthChannel>,
    pub models: ModelServiceClient<AuthChannel>,
    pub kinematics: KinematicsServiceClient<AuthChannel>,
    pub sessions: SessionServiceClient<AuthChannel>,
}

impl Clients {
    /// Clients whose answers may be up to `max_message_bytes` long (batch streams send ~1 MB).
    pub fn new(channel: Channel, auth: BearerAuth, max_message_bytes: usize) -> Clients {
        Clients {
            patients: PatientServiceClient::with_interceptor(channel.clone(), auth.clone()),
            models: ModelServiceClient::with_interceptor(channel.clone(), auth.clone())
                .max_decoding_message_size(max_message_bytes),
            kinematics: KinematicsServiceClient::with_interceptor(channel.clone(), auth.clone())
                .max_decoding_message_size(max_message_bytes)
                .max_encoding_message_size(max_message_bytes),
            sessions: SessionServiceClient::with_interceptor(channel, auth)
                .max_decoding_message_size(max_message_bytes)
                .max_encoding_message_size(max_message_bytes),
        }
    }
}
