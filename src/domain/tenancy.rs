//! Clinics, API keys and the caller of a request.
//!
//! An API key is `hm1.<key id>.<secret>`: the key id (a UUID in simple hex form) is public and
//! names the key in listings and the audit trail; the secret is 32 random bytes (base64url) of
//! which only the SHA-256 digest is stored. A fast hash is right here: the secret has 256 bits
//! of entropy, so there is nothing to brute-force, and a slow password hash would cost every call.

use std::fmt;

use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use rand::RngCore;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use uuid::Uuid;

pub use super::ids::{ApiKeyId, ClinicId};

/// What a key may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// Every RPC of the clinic's own resources.
    ReadWrite,
    /// Reads and computations only; writes answer PERMISSION_DENIED.
    ReadOnly,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::ReadWrite => "read_write",
            Role::ReadOnly => "read_only",
        }
    }

    pub fn parse(text: &str) -> Option<Role> {
        match text {
            "read_write" => Some(Role::ReadWrite),
            "read_only" => Some(Role::ReadOnly),
            _ => None,
        }
    }
}

/// SHA-256 of a key's secret: what the store keeps.
pub type SecretDigest = [u8; 32];

const TOKEN_PREFIX: &str = "hm1";
const SECRET_BYTES: usize = 32;

/// A key as presented by a client: its id and its secret.
pub struct ApiKeyToken {
    pub id: ApiKeyId,
    secret: [u8; SECRET_BYTES],
}

impl fmt::Debug for ApiKeyToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never print the secret.
        f.debug_struct("ApiKeyToken")
            .field("id", &self.id)
            .finish_non_exhaustive()
    }
}

impl ApiKeyToken {
    /// A new key with a random id and a 256-bit random secret (from the OS generator).
    pub fn generate() -> ApiKeyToken {
        let mut secret = [0u8; SECRET_BYTES];
        rand::rng().fill_bytes(&mut secret);
        ApiKeyToken {
            id: ApiKeyId::new_random(),
            secret,
        }
    }

    /// Parses `hm1.<32 hex>.<43 base64url>`; `None` for anything else.
    pub fn parse(text: &str) -> Option<ApiKeyToken> {
        let mut parts = text.split('.');
        let (prefix, id, secret) = (parts.next()?, parts.next()?, parts.next()?);
        if prefix != TOKEN_PREFIX || parts.next().is_some() || id.len() != 32 {
            return None;
        }
        let id = Uuid::try_parse(id).ok()?;
        let bytes = URL_SAFE_NO_PAD.decode(secret).ok()?;
        let secret: [u8; SECRET_BYTES] = bytes.try_into().ok()?;
        Some(ApiKeyToken {
            id: ApiKeyId::from_uuid(id),
            secret,
        })
    }

    /// The text a client sends (shown once, when the key is created).
    pub fn reveal(&self) -> String {
        format!(
            "{TOKEN_PREFIX}.{}.{}",
            self.id.as_uuid().simple(),
            URL_SAFE_NO_PAD.encode(self.secret)
        )
    }

    pub fn digest(&self) -> SecretDigest {
        Sha256::digest(self.secret).into()
    }

    /// Whether this token's secret has `stored` as its digest, in constant time.
    pub fn matches(&self, stored: &SecretDigest) -> bool {
        self.digest().ct_eq(stored).into()
    }
}

/// Who is calling: the clinic and key the request authenticated with. Every resource access is
/// scoped by `clinic`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caller {
    pub clinic: ClinicId,
    pub key: ApiKeyId,
    pub role: Role,
    /// The RPC's method name, for the audit trail.
    pub method: &'static str,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_round_trip_and_match_only_their_digest() {
        let key = ApiKeyToken::generate();
        let text = key.reveal();
        assert!(text.starts_with("hm1."));
        let parsed = ApiKeyToken::parse(&text).expect("parses");
        assert_eq!(parsed.id, key.id);
        assert!(parsed.matches(&key.digest()));
        let other = ApiKeyToken::generate();
        assert!(!parsed.matches(&other.digest()));
        assert!(
            !format!("{parsed:?}").contains(&text[37..]),
            "Debug must not show the secret"
        );
    }

    #[test]
    fn malformed_tokens_are_refused() {
        let good = ApiKeyToken::generate().reveal();
        let (head, secret) = good.rsplit_once('.').expect("three parts");
        for bad in [
            "",
            "hm1",
            "hm1..",
            "Bearer x",
            &good.replacen("hm1", "hm2", 1),
            &format!("{good}.x"),
            &format!("{head}.{}", &secret[1..]),
            &format!("{head}.{secret}A"),
            &good.replacen('.', "-", 1),
        ] {
            assert!(ApiKeyToken::parse(bad).is_none(), "{bad:?}");
        }
    }
}
