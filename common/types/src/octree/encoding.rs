//! The compact binary form of an [`Octree`]: what travels to the replay service.
//!
//! Layout (all little-endian):
//!
//! | offset | size | content |
//! |---|---|---|
//! | 0 | 1 | format: 1 = features as f16 (IEEE binary16), 2 = features as f32 |
//! | 1 | 1 | channels per leaf (must be 7) |
//! | 2 | 2 | leaf count n (u16, 1..=4096) |
//! | 4 | 2n | Morton keys (u16), strictly increasing |
//! | 4 + 2n | 7n × (2 or 4) | features, leaf-major: [nx, ny, nz, d, r, g, b] per leaf |
//!
//! Size: 4 + 16 n bytes with f16 (16 bytes per leaf), 4 + 30 n bytes with f32 (30 per leaf).
//! f16 keeps about 3 significant digits (absolute error <= 2.5e-4 on values in [-1, 1]), far
//! below the sensor noise. A typical frame has 200-400 leaves: 3-7 KB instead of the
//! reference's fixed 60000 bytes. Decoding validates the result ([`Octree::validate`]).

use half::f16;

use super::{Octree, OctreeError, CHANNELS, LEAF_COUNT};

/// Number format of the features in an encoded octree.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Precision {
    /// IEEE binary16: 16 bytes per leaf (the default).
    #[default]
    F16,
    /// IEEE binary32, lossless: 30 bytes per leaf.
    F32,
}

impl Precision {
    fn tag(self) -> u8 {
        match self {
            Precision::F16 => 1,
            Precision::F32 => 2,
        }
    }

    fn feature_bytes(self) -> usize {
        match self {
            Precision::F16 => 2,
            Precision::F32 => 4,
        }
    }
}

/// Header bytes before the keys.
pub const HEADER_BYTES: usize = 4;

/// Encoded size of an octree with `leaves` leaves.
pub fn encoded_len(leaves: usize, precision: Precision) -> usize {
    HEADER_BYTES + leaves * (2 + CHANNELS * precision.feature_bytes())
}

impl Octree {
    /// The compact f16 encoding (see the module docs).
    pub fn encode(&self) -> Vec<u8> {
        self.encode_with(Precision::F16)
    }

    /// The encoding with the chosen feature precision.
    pub fn encode_with(&self, precision: Precision) -> Vec<u8> {
        let mut out = Vec::with_capacity(encoded_len(self.len(), precision));
        self.encode_into(precision, &mut out);
        out
    }

    /// Appends the encoding to `out`. Panics if the octree has more than 4096 leaves or
    /// mismatched lengths (impossible for a tree that passes [`Octree::validate`]).
    pub fn encode_into(&self, precision: Precision, out: &mut Vec<u8>) {
        assert_eq!(
            self.keys.len(),
            self.features.len(),
            "one feature row per key"
        );
        assert!(self.len() <= LEAF_COUNT, "at most {LEAF_COUNT} leaves");
        out.reserve(encoded_len(self.len(), precision));
        out.push(precision.tag());
        out.push(CHANNELS as u8);
        out.extend_from_slice(&(self.len() as u16).to_le_bytes());
        for k in &self.keys {
            out.extend_from_slice(&k.to_le_bytes());
        }
        for row in &self.features {
            for &v in row {
                match precision {
                    Precision::F16 => out.extend_from_slice(&f16::from_f32(v).to_le_bytes()),
                    Precision::F32 => out.extend_from_slice(&v.to_le_bytes()),
                }
            }
        }
    }

    /// Parses and validates an encoded octree; never panics on bad input.
    pub fn decode(bytes: &[u8]) -> Result<Octree, OctreeError> {
        let fmt = |m: String| OctreeError::Format(m);
        if bytes.len() < HEADER_BYTES {
            return Err(fmt(format!(
                "{} bytes is shorter than the {HEADER_BYTES}-byte header",
                bytes.len()
            )));
        }
        let precision = match bytes[0] {
            1 => Precision::F16,
            2 => Precision::F32,
            t => {
                return Err(fmt(format!(
                    "unknown format tag {t} (expected 1 = f16 or 2 = f32)"
                )))
            }
        };
        if bytes[1] as usize != CHANNELS {
            return Err(fmt(format!(
                "{} channels per leaf (expected {CHANNELS})",
                bytes[1]
            )));
        }
        let n = u16::from_le_bytes([bytes[2], bytes[3]]) as usize;
        if n == 0 || n > LEAF_COUNT {
            return Err(fmt(format!("leaf count {n} outside 1..={LEAF_COUNT}")));
        }
        let expected = encoded_len(n, precision);
        if bytes.len() != expected {
            return Err(fmt(format!(
                "{} bytes for {n} leaves (expected {expected})",
                bytes.len()
            )));
        }
        let key_bytes = &bytes[HEADER_BYTES..HEADER_BYTES + 2 * n];
        let keys = key_bytes
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        let feature_bytes = &bytes[HEADER_BYTES + 2 * n..];
        let width = precision.feature_bytes();
        let features = feature_bytes
            .chunks_exact(CHANNELS * width)
            .map(|row| {
                let mut f = [0f32; CHANNELS];
                for (c, v) in row.chunks_exact(width).zip(f.iter_mut()) {
                    *v = match precision {
                        Precision::F16 => f16::from_le_bytes([c[0], c[1]]).to_f32(),
                        Precision::F32 => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                    };
                }
                f
            })
            .collect();
        let tree = Octree { keys, features };
        tree.validate()?;
        Ok(tree)
    }
}
