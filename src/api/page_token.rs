//! Page tokens: the list position, signed with a server secret (HMAC-SHA256) so that a forged
//! or altered token is refused instead of being trusted as a cursor. Each token is bound to the
//! list it came from (its scope).

use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use hmac::digest::{Key, KeyInit};
use hmac::{Hmac, Mac};
use sha2::Sha256;

use super::error::ApiError;

const TAG_BYTES: usize = 16;

#[derive(Clone)]
pub struct PageTokens {
    key: [u8; 32],
}

impl PageTokens {
    pub fn new(key: [u8; 32]) -> PageTokens {
        PageTokens { key }
    }

    /// The keyed MAC. HMAC pads a key shorter than the hash's block with zeros, so the 32-byte key
    /// padded to the 64-byte block here gives the same MAC through the constructor that cannot fail.
    fn mac(&self) -> Hmac<Sha256> {
        let mut block = Key::<Hmac<Sha256>>::default();
        block[..self.key.len()].copy_from_slice(&self.key);
        <Hmac<Sha256> as KeyInit>::new(&block)
    }

    fn tag(&self, scope: &str, payload: &[u8]) -> [u8; TAG_BYTES] {
        let mut mac = self.mac();
        mac.update(scope.as_bytes());
        mac.update(&[0]);
        mac.update(payload);
        let full = mac.finalize().into_bytes();
        let mut out = [0u8; TAG_BYTES];
        out.copy_from_slice(&full[..TAG_BYTES]);
        out
    }

    pub fn encode(&self, scope: &str, payload: &str) -> String {
        let tag = self.tag(scope, payload.as_bytes());
        format!("{}.{}", URL_SAFE_NO_PAD.encode(payload), URL_SAFE_NO_PAD.encode(tag))
    }

    /// The payload of a token this server issued for `scope`.
    pub fn decode(&self, scope: &str, token: &str) -> Result<String, ApiError> {
        let (payload, tag) = token.split_once('.').ok_or(ApiError::BadPageToken)?;
        let payload = URL_SAFE_NO_PAD.decode(payload).map_err(|_| ApiError::BadPageToken)?;
        let tag = URL_SAFE_NO_PAD.decode(tag).map_err(|_| ApiError::BadPageToken)?;
        if tag.len() != TAG_BYTES {
            return Err(ApiError::BadPageToken);
        }
        let mut mac = self.mac();
        mac.update(scope.as_bytes());
        mac.update(&[0]);
        mac.update(&payload);
        // Constant-time comparison of the truncated tag.
        mac.verify_truncated_left(&tag).map_err(|_| ApiError::BadPageToken)?;
        String::from_utf8(payload).map_err(|_| ApiError::BadPageToken)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_padded_key_gives_the_mac_of_the_key_itself() {
        for key in [[0u8; 32], [7; 32], std::array::from_fn(|i| (i * 7 + 1) as u8)] {
            let mut from_slice = <Hmac<Sha256> as Mac>::new_from_slice(&key).unwrap();
            let mut padded = PageTokens::new(key).mac();
            from_slice.update(b"patients\x00123:abc");
            padded.update(b"patients\x00123:abc");
            assert_eq!(from_slice.finalize().into_bytes(), padded.finalize().into_bytes());
        }
    }

    #[test]
    fn tokens_round_trip_and_refuse_forgeries() {
        let t = PageTokens::new([7; 32]);
        let token = t.encode("patients", "123:abc");
        assert_eq!(t.decode("patients", &token).unwrap(), "123:abc");
        assert!(t.decode("models:x", &token).is_err());
        assert!(PageTokens::new([8; 32]).decode("patients", &token).is_err());
        let forged = format!(
            "{}.{}",
            URL_SAFE_NO_PAD.encode("0:zzz"),
            token.split_once('.').unwrap().1
        );
        assert!(t.decode("patients", &forged).is_err());
        for junk in ["", ".", "abc", "a.b", "%%%.%%%"] {
            assert!(t.decode("patients", junk).is_err());
        }
        let short = format!(
            "{}.{}",
            URL_SAFE_NO_PAD.encode("123:abc"),
            URL_SAFE_NO_PAD.encode([0u8; 1])
        );
        assert!(t.decode("patients", &short).is_err());
    }
}
