//! Every RPC of the handmodel services, with what it needs: the authentication layer refuses a
//! method it does not know here, and a read-only key may call only the `Read` ones. A test
//! checks this table against the compiled proto, so a new RPC cannot slip past it.

/// What an RPC does to stored data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Reads or computes; allowed to read-only keys.
    Read,
    /// Creates, changes or deletes; needs a read-write key.
    Write,
}

/// A known RPC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Method {
    /// `/handmodel.v1.PatientService/CreatePatient`
    pub path: &'static str,
    /// `CreatePatient` (audit trail and logs).
    pub name: &'static str,
    pub access: Access,
}

/// The prefix of every path this service authenticates; health and reflection live elsewhere.
pub const PACKAGE_PREFIX: &str = "/handmodel.v1.";

macro_rules! methods {
    ($( $service:literal / $name:literal : $access:ident ),* $(,)?) => {
        &[$( Method {
            path: concat!("/handmodel.v1.", $service, "/", $name),
            name: $name,
            access: Access::$access,
        } ),*]
    };
}

pub const METHODS: &[Method] = methods![
    "PatientService" / "CreatePatient": Write,
    "PatientService" / "GetPatient": Read,
    "PatientService" / "ListPatients": Read,
    "PatientService" / "UpdatePatient": Write,
    "PatientService" / "DeletePatient": Write,
    "ModelService" / "CreateModelVersion": Write,
    "ModelService" / "GetModelVersion": Read,
    "ModelService" / "GetLatestModelVersion": Read,
    "ModelService" / "ListModelVersions": Read,
    "ModelService" / "ExportUrdf": Read,
    "KinematicsService" / "ForwardKinematics": Read,
    "KinematicsService" / "InverseKinematics": Read,
    "KinematicsService" / "BatchForwardKinematics": Read,
    "KinematicsService" / "BatchInverseKinematics": Read,
    "KinematicsService" / "Workspace": Read,
    "KinematicsService" / "StreamKinematics": Read,
    "CalibrationService" / "UploadRecording": Write,
    "CalibrationService" / "GetRecording": Read,
    "CalibrationService" / "ListRecordings": Read,
    "CalibrationService" / "DeleteRecording": Write,
    "CalibrationService" / "IdentifyAxis": Read,
    "CalibrationService" / "ApplyCalibration": Write,
    "SessionService" / "StartSession": Write,
    "SessionService" / "RecordSamples": Write,
    "SessionService" / "CloseSession": Write,
    "SessionService" / "GetSession": Read,
    "SessionService" / "ListSessions": Read,
    "SessionService" / "StreamSessionSamples": Read,
    "SessionService" / "GetProgress": Read,
    "SessionService" / "RenderProgressChart": Read,
    "SessionService" / "RenderProgressReport": Read,
    "SessionService" / "DeleteSession": Write,
    "ClinicService" / "GetCaller": Read,
];

/// The method of a request path, if it is one of ours.
pub fn lookup(path: &str) -> Option<&'static Method> {
    METHODS.iter().find(|m| m.path == path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    /// The table lists exactly the methods of the compiled handmodel.v1 services.
    #[test]
    fn table_matches_the_proto() {
        let set = prost_types::FileDescriptorSet::decode(crate::proto::FILE_DESCRIPTOR_SET).expect("descriptor set");
        let mut in_proto: Vec<String> = set
            .file
            .iter()
            .filter(|f| f.package() == "handmodel.v1")
            .flat_map(|f| {
                f.service.iter().flat_map(|s| {
                    s.method
                        .iter()
                        .map(move |m| format!("/handmodel.v1.{}/{}", s.name(), m.name()))
                })
            })
            .collect();
        let mut in_table: Vec<String> = METHODS.iter().map(|m| m.path.to_owned()).collect();
        in_proto.sort();
        in_table.sort();
        assert_eq!(in_table, in_proto);
        assert!(lookup("/handmodel.v1.PatientService/CreatePatient").is_some());
        assert!(lookup("/grpc.health.v1.Health/Check").is_none());
    }
}
