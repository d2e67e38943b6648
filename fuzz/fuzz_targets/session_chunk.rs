//! Arbitrary stored session chunk blobs -> `sessions::chunk::decode`, `decode_append` and
//! `same_upload`: never panic; a blob that decodes re-encodes to bytes that decode to the same
//! chunk (bit for bit); `decode_append` accepts exactly what `decode` accepts (for a series with
//! or without residuals) and appends the same samples; `same_upload` recognises the decoded
//! upload and leaves a refused append's series as it was.
#![no_main]

use handmodel::sessions::chunk::{ChunkData, JoinedSamples, decode, decode_append, encode, same_upload};
use libfuzzer_sys::fuzz_target;

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn same(a: &ChunkData, b: &ChunkData) -> bool {
    bits(&a.t) == bits(&b.t)
        && bits(&a.values) == bits(&b.values)
        && a.width == b.width
        && a.joints.as_deref().map(bits) == b.joints.as_deref().map(bits)
        && a.outside_anatomical == b.outside_anatomical
        && a.outside_safe == b.outside_safe
        && a.residuals.as_deref().map(bits) == b.residuals.as_deref().map(bits)
}

fuzz_target!(|bytes: &[u8]| {
    let decoded = decode(bytes);
    for residuals in [false, true] {
        let mut joined = JoinedSamples::with_capacity(0, residuals);
        let appended = decode_append(bytes, &mut joined);
        match (&decoded, appended) {
            (Ok(c), Ok(n)) => {
                assert_eq!(n, c.len());
                assert_eq!(c.residuals.is_some(), residuals);
                assert_eq!(bits(&joined.t), bits(&c.t));
                assert_eq!(bits(&joined.joints), bits(c.joint_angles()));
                assert_eq!(joined.outside_anatomical, c.outside_anatomical);
                assert_eq!(joined.outside_safe, c.outside_safe);
            }
            // Only the residual rule of a series may refuse what decode accepts.
            (Ok(c), Err(_)) => assert_ne!(c.residuals.is_some(), residuals),
            (Err(_), Ok(_)) => panic!("decode_append accepted a blob decode refuses"),
            (Err(_), Err(_)) => {
                assert!(joined.t.is_empty() && joined.joints.is_empty());
                assert!(joined.outside_anatomical.is_empty() && joined.outside_safe.is_empty());
            }
        }
    }
    if let Ok(c) = decoded {
        assert!(same_upload(bytes, &c.t, &c.values));
        let again = decode(&encode(&c)).expect("an encoded chunk decodes");
        assert!(same(&c, &again));
    }
});
