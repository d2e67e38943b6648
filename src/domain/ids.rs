//! Typed ids: a UUID that names one kind of thing, so that a patient's id cannot be passed where
//! a session's is expected. The UUID is private: an id is made from a UUID on purpose
//! ([`from_uuid`](PatientId::from_uuid), for a value that was stored or parsed as that kind of
//! id) or at random for a new resource.

use std::fmt;

use uuid::Uuid;

macro_rules! uuid_id {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub struct $name(Uuid);

        impl $name {
            /// The id whose value is `id`.
            pub const fn from_uuid(id: Uuid) -> $name {
                $name(id)
            }

            /// A new random (version 4) id.
            pub fn new_random() -> $name {
                $name(Uuid::new_v4())
            }

            pub const fn as_uuid(&self) -> Uuid {
                self.0
            }
        }

        impl fmt::Display for $name {
            /// The UUID, lowercase and hyphenated.
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                self.0.fmt(f)
            }
        }
    };
}

uuid_id!(
    /// A patient (`patients/{id}`).
    PatientId
);
uuid_id!(
    /// A calibration recording of a patient (`patients/{p}/recordings/{id}`).
    RecordingId
);
uuid_id!(
    /// A therapy session of a patient (`patients/{p}/sessions/{id}`).
    SessionId
);
uuid_id!(
    /// A clinic: the tenant that owns patients.
    ClinicId
);
uuid_id!(
    /// The public id of an API key.
    ApiKeyId
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_keep_their_uuid_and_print_it() {
        let u = Uuid::from_u128(0x1234_5678_9abc_4def_8000_0000_0000_0042);
        let id = SessionId::from_uuid(u);
        assert_eq!(id.as_uuid(), u);
        assert_eq!(id.to_string(), u.hyphenated().to_string());
        assert_ne!(PatientId::new_random(), PatientId::new_random());
    }
}
