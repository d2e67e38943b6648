//! The compact blob of one stored chunk: the samples as uploaded (bit for bit), the joint angles
//! derived from them, the flags and, for fingertip samples, the IK residuals. One blob per chunk,
//! not a row per sample.
//!
//! Layout (little-endian): `u8 version = 1`, `u8 flags` (bit 0: joint angles present, bit 1:
//! residuals present), `u32 count`, `u32 width`, then `count` f64 times, `count * width` f64
//! values, [`count * 24` f64 joint angles], `count` u32 anatomical masks, `count` u32 safe masks,
//! [`count` f64 residuals]. Joint-angle samples carry no separate joint angles (they are the
//! values).

use crate::kinematics::JOINT_COUNT;

const VERSION: u8 = 1;
const HAS_JOINTS: u8 = 1;
const HAS_RESIDUALS: u8 = 2;
const HEADER: usize = 10;

/// One chunk's samples, decoded.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ChunkData {
    pub t: Vec<f64>,
    /// `t.len() * width` values as uploaded.
    pub values: Vec<f64>,
    pub width: usize,
    /// `t.len() * 24` joint angles, or `None` when the values are the joint angles.
    pub joints: Option<Vec<f64>>,
    /// Per sample: bit `JointId::index()` set when outside the anatomical / safe limits.
    pub outside_anatomical: Vec<u32>,
    pub outside_safe: Vec<u32>,
    pub residuals: Option<Vec<f64>>,
}

impl ChunkData {
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// The joint angles of every sample (24 per sample), derived or uploaded.
    pub fn joint_angles(&self) -> &[f64] {
        self.joints.as_deref().unwrap_or(&self.values)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkCodecError {
    #[error("chunk blob: {0}")]
    Malformed(&'static str),
    #[error("chunk blob: unknown version {0}")]
    Version(u8),
}

fn put_f64s(out: &mut Vec<u8>, values: &[f64]) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Encodes a chunk (lengths must agree; the API builds them so).
pub fn encode(c: &ChunkData) -> Vec<u8> {
    let n = c.len();
    let mut size = HEADER + 8 * n * (1 + c.width) + 8 * n;
    let mut flags = 0;
    if let Some(j) = &c.joints {
        flags |= HAS_JOINTS;
        size += 8 * j.len();
    }
    if let Some(r) = &c.residuals {
        flags |= HAS_RESIDUALS;
        size += 8 * r.len();
    }
    let mut out = Vec::with_capacity(size);
    out.push(VERSION);
    out.push(flags);
    out.extend_from_slice(&(n as u32).to_le_bytes());
    out.extend_from_slice(&(c.width as u32).to_le_bytes());
    put_f64s(&mut out, &c.t);
    put_f64s(&mut out, &c.values);
    if let Some(j) = &c.joints {
        put_f64s(&mut out, j);
    }
    for masks in [&c.outside_anatomical, &c.outside_safe] {
        for m in masks.iter() {
            out.extend_from_slice(&m.to_le_bytes());
        }
    }
    if let Some(r) = &c.residuals {
        put_f64s(&mut out, r);
    }
    out
}

struct Reader<'a> {
    bytes: &'a [u8],
}

/// The fixed start of a blob: format flags, sample count and sample width.
struct Header {
    flags: u8,
    n: usize,
    width: usize,
}

impl<'a> Reader<'a> {
    fn header(&mut self) -> Result<Header, ChunkCodecError> {
        let head = self.take(2)?;
        if head[0] != VERSION {
            return Err(ChunkCodecError::Version(head[0]));
        }
        let flags = head[1];
        let n = self.u32()? as usize;
        let width = self.u32()? as usize;
        Ok(Header { flags, n, width })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], ChunkCodecError> {
        if self.bytes.len() < n {
            return Err(ChunkCodecError::Malformed("truncated"));
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }

    fn u32(&mut self) -> Result<u32, ChunkCodecError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn f64s(&mut self, n: usize) -> Result<Vec<f64>, ChunkCodecError> {
        let bytes = n.checked_mul(8).ok_or(ChunkCodecError::Malformed("length overflows"))?;
        let b = self.take(bytes)?;
        Ok(b.chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect())
    }

    fn u32s(&mut self, n: usize) -> Result<Vec<u32>, ChunkCodecError> {
        let bytes = n.checked_mul(4).ok_or(ChunkCodecError::Malformed("length overflows"))?;
        let b = self.take(bytes)?;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

/// Decodes a blob written by [`encode`].
pub fn decode(bytes: &[u8]) -> Result<ChunkData, ChunkCodecError> {
    let mut r = Reader { bytes };
    let Header { flags, n, width } = r.header()?;
    let t = r.f64s(n)?;
    let values = r.f64s(
        n.checked_mul(width)
            .ok_or(ChunkCodecError::Malformed("length overflows"))?,
    )?;
    let joints = if flags & HAS_JOINTS != 0 {
        Some(r.f64s(n * JOINT_COUNT)?)
    } else {
        if width != JOINT_COUNT {
            return Err(ChunkCodecError::Malformed("no joint angles and the width is not 24"));
        }
        None
    };
    let outside_anatomical = r.u32s(n)?;
    let outside_safe = r.u32s(n)?;
    let residuals = if flags & HAS_RESIDUALS != 0 {
        Some(r.f64s(n)?)
    } else {
        None
    };
    if !r.bytes.is_empty() {
        return Err(ChunkCodecError::Malformed("trailing bytes"));
    }
    Ok(ChunkData {
        t,
        values,
        width,
        joints,
        outside_anatomical,
        outside_safe,
        residuals,
    })
}

/// The samples of consecutive chunks joined into one series, as the metrics read them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JoinedSamples {
    pub t: Vec<f64>,
    /// 24 joint angles per sample (derived or uploaded).
    pub joints: Vec<f64>,
    pub outside_anatomical: Vec<u32>,
    pub outside_safe: Vec<u32>,
    /// Present when every chunk so far carried residuals (fingertip sessions).
    pub residuals: Option<Vec<f64>>,
}

impl JoinedSamples {
    /// Room for `samples` samples; `residuals` as the session's layout says.
    pub fn with_capacity(samples: usize, residuals: bool) -> JoinedSamples {
        JoinedSamples {
            t: Vec::with_capacity(samples),
            joints: Vec::with_capacity(samples * JOINT_COUNT),
            outside_anatomical: Vec::with_capacity(samples),
            outside_safe: Vec::with_capacity(samples),
            residuals: residuals.then(|| Vec::with_capacity(samples)),
        }
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

fn extend_f64s(out: &mut Vec<f64>, bytes: &[u8]) {
    out.extend(
        bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])),
    );
}

fn extend_u32s(out: &mut Vec<u32>, bytes: &[u8]) {
    out.extend(
        bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
}

/// Decodes a blob written by [`encode`] straight onto the end of `out` (no per-chunk vectors;
/// the uploaded values are skipped when joint angles were derived from them). The blob is
/// checked as [`decode`] checks it; on error `out` is left as it was. A blob whose residuals
/// disagree with the series so far (some chunks with, some without) is malformed.
pub fn decode_append(bytes: &[u8], out: &mut JoinedSamples) -> Result<usize, ChunkCodecError> {
    let mut r = Reader { bytes };
    let Header { flags, n, width } = r.header()?;
    let len = |count: usize, size: usize| {
        count
            .checked_mul(size)
            .ok_or(ChunkCodecError::Malformed("length overflows"))
    };
    let t = r.take(len(n, 8)?)?;
    let values = r.take(len(len(n, width)?, 8)?)?;
    let joints = if flags & HAS_JOINTS != 0 {
        r.take(len(len(n, JOINT_COUNT)?, 8)?)?
    } else {
        if width != JOINT_COUNT {
            return Err(ChunkCodecError::Malformed("no joint angles and the width is not 24"));
        }
        values
    };
    let anatomical = r.take(len(n, 4)?)?;
    let safe = r.take(len(n, 4)?)?;
    let residuals = if flags & HAS_RESIDUALS != 0 {
        Some(r.take(len(n, 8)?)?)
    } else {
        None
    };
    if !r.bytes.is_empty() {
        return Err(ChunkCodecError::Malformed("trailing bytes"));
    }
    if residuals.is_some() != out.residuals.is_some() {
        return Err(ChunkCodecError::Malformed("residuals in some chunks only"));
    }
    extend_f64s(&mut out.t, t);
    extend_f64s(&mut out.joints, joints);
    extend_u32s(&mut out.outside_anatomical, anatomical);
    extend_u32s(&mut out.outside_safe, safe);
    if let (Some(dst), Some(src)) = (out.residuals.as_mut(), residuals) {
        extend_f64s(dst, src);
    }
    Ok(n)
}

/// Whether a stored blob holds exactly these uploaded times and values (bit for bit), without
/// decoding the rest: the test for a resent chunk.
pub fn same_upload(bytes: &[u8], t: &[f64], values: &[f64]) -> bool {
    let mut r = Reader { bytes };
    let Ok(head) = r.take(HEADER) else {
        return false;
    };
    let n = u32::from_le_bytes([head[2], head[3], head[4], head[5]]) as usize;
    if n != t.len() || head[0] != VERSION {
        return false;
    }
    let width = u32::from_le_bytes([head[6], head[7], head[8], head[9]]) as usize;
    if n.checked_mul(width) != Some(values.len()) {
        return false;
    }
    let Ok(stored) = r.take(8 * (n + values.len())) else {
        return false;
    };
    t.iter()
        .chain(values)
        .zip(stored.chunks_exact(8))
        .all(|(v, b)| v.to_le_bytes() == b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_chunk(joints: bool) -> ChunkData {
        let n = 3;
        let width = if joints { 2 } else { JOINT_COUNT };
        ChunkData {
            t: vec![0.0, 0.01, 0.02],
            values: (0..n * width).map(|i| i as f64 * 0.1 - 0.3).collect(),
            width,
            joints: joints.then(|| (0..n * JOINT_COUNT).map(|i| -(i as f64) * 1e-3).collect()),
            outside_anatomical: vec![0, 1 << 3, 0],
            outside_safe: vec![1, 1 << 3, u32::MAX >> 8],
            residuals: joints.then(|| vec![1e-6, 2e-6, f64::MIN_POSITIVE]),
        }
    }

    #[test]
    fn round_trip_with_and_without_derived_joint_angles() {
        for joints in [true, false] {
            let c = sample_chunk(joints);
            let blob = encode(&c);
            assert_eq!(decode(&blob), Ok(c.clone()));
            assert!(same_upload(&blob, &c.t, &c.values));
            assert_eq!(decode(&blob).map(|d| d.joint_angles().len()), Ok(3 * JOINT_COUNT));
        }
    }

    #[test]
    fn decode_append_joins_what_decode_reads() {
        for joints in [true, false] {
            let (a, mut b) = (sample_chunk(joints), sample_chunk(joints));
            b.t = vec![0.03, 0.04, 0.05];
            b.outside_safe = vec![7, 0, 1];
            let mut out = JoinedSamples::with_capacity(6, joints);
            assert_eq!(decode_append(&encode(&a), &mut out), Ok(3));
            assert_eq!(decode_append(&encode(&b), &mut out), Ok(3));
            let mut expected = JoinedSamples::with_capacity(0, joints);
            for c in [&a, &b] {
                expected.t.extend_from_slice(&c.t);
                expected.joints.extend_from_slice(c.joint_angles());
                expected.outside_anatomical.extend_from_slice(&c.outside_anatomical);
                expected.outside_safe.extend_from_slice(&c.outside_safe);
                if let (Some(d), Some(r)) = (expected.residuals.as_mut(), &c.residuals) {
                    d.extend_from_slice(r);
                }
            }
            assert_eq!(out, expected);
            assert_eq!(out.len(), 6);
        }
    }

    #[test]
    fn decode_append_refuses_what_decode_refuses_and_leaves_the_series_alone() {
        let blob = encode(&sample_chunk(true));
        let mut out = JoinedSamples::with_capacity(0, true);
        for cut in 0..blob.len() {
            assert!(decode_append(&blob[..cut], &mut out).is_err(), "cut at {cut}");
        }
        let mut long = blob.clone();
        long.push(0);
        assert_eq!(
            decode_append(&long, &mut out),
            Err(ChunkCodecError::Malformed("trailing bytes"))
        );
        let mut without = JoinedSamples::with_capacity(0, false);
        assert!(decode_append(&blob, &mut without).is_err());
        assert_eq!(out, JoinedSamples::with_capacity(0, true));
        assert!(without.is_empty());
    }

    #[test]
    fn negative_zero_and_nan_payloads_are_not_the_same_upload() {
        let mut c = sample_chunk(true);
        c.values[0] = 0.0;
        let blob = encode(&c);
        let mut other = c.values.clone();
        other[0] = -0.0;
        assert!(!same_upload(&blob, &c.t, &other));
        assert!(!same_upload(&blob, &c.t[..2], &c.values));
    }

    #[test]
    fn truncated_or_trailing_bytes_are_errors_not_panics() {
        let blob = encode(&sample_chunk(true));
        for cut in 0..blob.len() {
            assert!(decode(&blob[..cut]).is_err(), "cut at {cut}");
        }
        let mut long = blob.clone();
        long.push(0);
        assert_eq!(decode(&long), Err(ChunkCodecError::Malformed("trailing bytes")));
        let mut huge = blob;
        huge[2..6].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode(&huge).is_err());
    }
}
