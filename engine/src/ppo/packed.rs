//! Serde helpers that store numbers exactly and compactly in JSON: float vectors as base64 of
//! their little-endian bytes, episodes, weight histories and curves as packed records.

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serializer};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD;

/// Standard base64 with padding.
pub fn encode(bytes: &[u8]) -> String {
    STANDARD.encode(bytes)
}

/// Decodes [`encode`]; refuses any other text (wrong length, misplaced padding, other
/// characters, nonzero trailing bits).
pub fn decode(s: &str) -> Result<Vec<u8>, String> {
    STANDARD.decode(s).map_err(|e| format!("not base64: {e}"))
}

fn bytes_of<'de, D: Deserializer<'de>>(d: D, record: usize) -> Result<Vec<u8>, D::Error> {
    let b = decode(&String::deserialize(d)?).map_err(D::Error::custom)?;
    if !b.len().is_multiple_of(record) {
        return Err(D::Error::custom(format!("{} bytes are not whole {record}-byte records", b.len())));
    }
    Ok(b)
}

/// `Vec<f32>` as base64 of little-endian bytes.
pub mod f32s {
    use super::*;
    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&encode(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()))
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let b = bytes_of(d, 4)?;
        Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
}

/// `Vec<f64>` as base64 of little-endian bytes.
pub mod f64s {
    use super::*;
    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&encode(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()))
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        let b = bytes_of(d, 8)?;
        Ok(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect())
    }
}

/// One `f32` as its bit pattern (a `u32`), so that it round-trips exactly.
pub mod f32_bits {
    use super::*;
    pub fn serialize<S: Serializer>(v: &f32, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u32(v.to_bits())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(f32::from_bits(u32::deserialize(d)?))
    }
}

/// One `f64` as its bit pattern (a `u64`), so that it round-trips exactly.
pub mod f64_bits {
    use super::*;
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(v.to_bits())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(f64::from_bits(u64::deserialize(d)?))
    }
}

/// Episodes as base64 of 12-byte records: task (u32), return (f32), length (u32).
pub mod episodes {
    use super::*;
    use crate::ppo::Episode;
    use serde::ser::Error as _;
    use std::collections::VecDeque;
    pub fn serialize<S: Serializer>(v: &VecDeque<Episode>, s: S) -> Result<S::Ok, S::Error> {
        let mut b = Vec::with_capacity(v.len() * 12);
        for e in v {
            b.extend_from_slice(&u32::try_from(e.task).map_err(S::Error::custom)?.to_le_bytes());
            b.extend_from_slice(&e.ret.to_le_bytes());
            b.extend_from_slice(&e.length.to_le_bytes());
        }
        s.serialize_str(&encode(&b))
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<VecDeque<Episode>, D::Error> {
        let b = bytes_of(d, 12)?;
        let u = |c: &[u8]| [c[0], c[1], c[2], c[3]];
        Ok(b.chunks_exact(12)
            .map(|c| Episode {
                task: u32::from_le_bytes(u(&c[0..4])) as usize,
                ret: f32::from_le_bytes(u(&c[4..8])),
                length: u32::from_le_bytes(u(&c[8..12])),
            })
            .collect())
    }
}

/// The weight history of format-1 checkpoints as base64 of records: episodes (u64), length k
/// (u32), k f32s (read only: format 2 keeps a [`Curve`](super::record::Curve) instead).
pub mod history {
    use super::*;
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<(u64, Vec<f32>)>, D::Error> {
        let b = bytes_of(d, 1)?;
        let mut out = Vec::new();
        let mut rest = &b[..];
        while !rest.is_empty() {
            if rest.len() < 12 {
                return Err(D::Error::custom("a truncated weight history record"));
            }
            let e = u64::from_le_bytes(rest[..8].try_into().unwrap_or([0; 8]));
            let k = u32::from_le_bytes(rest[8..12].try_into().unwrap_or([0; 4])) as usize;
            rest = &rest[12..];
            if rest.len() / 4 < k {
                return Err(D::Error::custom("a truncated weight history record"));
            }
            let w = rest[..4 * k].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            rest = &rest[4 * k..];
            out.push((e, w));
        }
        Ok(out)
    }
}
