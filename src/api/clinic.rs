//! `ClinicService`: who the caller is and which limits apply, for client software to check its
//! key at setup. Answered from the authentication context alone: nothing stored is read.

use tonic::{Request, Response, Status};

use super::auth::context;
use super::rpc;
use crate::domain::Role;
use crate::proto;
use crate::proto::clinic_service_server::ClinicService;

pub struct Clinics {
    /// The server's limits, as configured at start.
    pub limits: proto::ServerLimits,
}

fn role_to_proto(role: Role) -> proto::KeyRole {
    match role {
        Role::ReadWrite => proto::KeyRole::ReadWrite,
        Role::ReadOnly => proto::KeyRole::ReadOnly,
    }
}

#[tonic::async_trait]
impl ClinicService for Clinics {
    async fn get_caller(&self, req: Request<proto::GetCallerRequest>) -> Result<Response<proto::Caller>, Status> {
        rpc("GetCaller", async {
            let caller = context(&req)?.caller;
            Ok(proto::Caller {
                clinic_id: caller.clinic.to_string(),
                key_id: caller.key.to_string(),
                role: role_to_proto(caller.role) as i32,
                limits: Some(self.limits),
            })
        })
        .await
    }
}
