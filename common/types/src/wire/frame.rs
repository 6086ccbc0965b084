//! Frames: octree and point-cloud payloads as packed little-endian bytes, with validation.

use super::*;

/// The little-endian bytes of `values` (a plain copy on little-endian targets).
fn le_bytes<T: LeBytes>(values: &[T]) -> Bytes {
    let mut out = Vec::with_capacity(std::mem::size_of_val(values));
    T::put_le(values, &mut out);
    Bytes::from(out)
}

/// The values whose little-endian bytes `bytes` holds (a whole number of them), copied once
/// (no zero-fill of the vector first).
#[cfg(target_endian = "little")]
fn copied<T: bytemuck::Pod>(bytes: &[u8]) -> Vec<T> {
    let n = bytes.len() / std::mem::size_of::<T>();
    debug_assert_eq!(n * std::mem::size_of::<T>(), bytes.len());
    let mut out = Vec::<T>::with_capacity(n);
    // SAFETY: `out` has room for n values (n * size_of::<T>() bytes), all of which are written
    // before `set_len`; any bytes are a valid T (`Pod`).
    unsafe {
        std::ptr::copy_nonoverlapping(
            bytes.as_ptr(),
            out.as_mut_ptr().cast::<u8>(),
            n * std::mem::size_of::<T>(),
        );
        out.set_len(n);
    }
    out
}

/// Decodes little-endian f32s (length already checked to be a multiple of 4).
pub(crate) fn le_f32s(bytes: &[u8]) -> Vec<f32> {
    let n = bytes.len() / 4;
    #[cfg(target_endian = "little")]
    {
        copied(&bytes[..n * 4])
    }
    #[cfg(not(target_endian = "little"))]
    {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }
}

fn read_f32s(field: &str, bytes: &[u8], out: &mut Vec<f32>) -> Result<(), WireError> {
    if bytes.len() % 4 != 0 {
        return Err(WireError::shape(format!(
            "{field}: {} bytes is not a multiple of 4",
            bytes.len()
        )));
    }
    *out = le_f32s(bytes);
    check_finite(field, out)
}

pub(crate) fn check_finite(field: &str, values: &[f32]) -> Result<(), WireError> {
    // Fast vectorisable pass first; locate the offender only on failure.
    if values
        .chunks(16)
        .all(|c| c.iter().fold(true, |ok, v| ok & v.is_finite()))
    {
        return Ok(());
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(WireError::new(
            RejectReason::NonFinite,
            format!("{field}[{i}] = {}", values[i]),
        )),
        None => Ok(()),
    }
}

/// Encodes one frame.
pub fn frame_to_proto(frame: &Frame) -> pb::Frame {
    let visual = match &frame.visual {
        Visual::Octree(o) => Some(pb::frame::Visual::Octree(pb::OctreeFrame {
            keys: le_bytes(&o.keys),
            features: le_bytes(o.features.as_flattened()),
        })),
        Visual::Points(p) => Some(pb::frame::Visual::Points(pb::PointCloudFrame {
            xyz: le_bytes(&p.xyz),
            rgb: le_bytes(&p.rgb),
        })),
        Visual::None => None,
    };
    pb::Frame {
        visual,
        vector: frame.vector.clone(),
    }
}

/// Length of a length-delimited field `tag` holding `len` bytes.
pub(crate) fn nested_len(tag: u32, len: usize) -> usize {
    prost::encoding::key_len(tag) + prost::encoding::encoded_len_varint(len as u64) + len
}

/// `encoded_len` of `frame_to_proto(frame)`, without building it.
pub(crate) fn frame_len(frame: &Frame) -> usize {
    let bytes = |tag, n: usize| if n == 0 { 0 } else { nested_len(tag, n) };
    let visual = match &frame.visual {
        Visual::Octree(o) => nested_len(
            1,
            bytes(1, o.keys.len() * 2) + bytes(2, o.features.len() * CHANNELS * 4),
        ),
        Visual::Points(p) => nested_len(2, bytes(1, p.xyz.len() * 4) + bytes(2, p.rgb.len() * 4)),
        Visual::None => 0,
    };
    visual + bytes(3, frame.vector.len() * 4)
}

/// Writes what `frame_to_proto(frame).encode_raw(buf)` writes, copying each payload once.
pub(crate) fn encode_frame(frame: &Frame, buf: &mut impl bytes::BufMut) {
    use prost::encoding::{encode_key, encode_varint, WireType};
    fn head(tag: u32, len: usize, buf: &mut impl bytes::BufMut) {
        encode_key(tag, WireType::LengthDelimited, buf);
        encode_varint(len as u64, buf);
    }
    fn field<T: LeBytes>(tag: u32, values: &[T], buf: &mut impl bytes::BufMut) {
        if !values.is_empty() {
            head(tag, std::mem::size_of_val(values), buf);
            T::put_le(values, buf);
        }
    }
    let len = |n: usize| if n == 0 { 0 } else { nested_len(1, n) };
    match &frame.visual {
        Visual::Octree(o) => {
            let flat = o.features.as_flattened();
            head(1, len(o.keys.len() * 2) + len(flat.len() * 4), buf);
            field(1, &o.keys, buf);
            field(2, flat, buf);
        }
        Visual::Points(p) => {
            head(2, len(p.xyz.len() * 4) + len(p.rgb.len() * 4), buf);
            field(1, &p.xyz, buf);
            field(2, &p.rgb, buf);
        }
        Visual::None => {}
    }
    field(3, &frame.vector, buf);
}

/// Numbers written little-endian: one copy of their memory on little-endian targets.
trait LeBytes: Sized + Copy {
    fn put_le(values: &[Self], buf: &mut impl bytes::BufMut);
}

macro_rules! le_bytes {
    ($t:ty, $put:ident) => {
        impl LeBytes for $t {
            fn put_le(values: &[Self], buf: &mut impl bytes::BufMut) {
                #[cfg(target_endian = "little")]
                // SAFETY: plain numbers have no padding; any bytes are valid u8s.
                buf.put_slice(unsafe {
                    std::slice::from_raw_parts(
                        values.as_ptr().cast::<u8>(),
                        std::mem::size_of_val(values),
                    )
                });
                #[cfg(not(target_endian = "little"))]
                values.iter().for_each(|&v| buf.$put(v));
            }
        }
    };
}
le_bytes!(u16, put_u16_le);
le_bytes!(f32, put_f32_le);

/// A frame's visual part as its encoded byte fields.
pub(crate) enum VisualBytes<'a> {
    None,
    Octree { keys: &'a [u8], features: &'a [u8] },
    Points { xyz: &'a [u8], rgb: &'a [u8] },
}

/// Decodes and validates one frame: shapes, finiteness, octree key order and range, sizes.
pub fn frame_from_proto(frame: &pb::Frame) -> Result<Frame, WireError> {
    let visual = match &frame.visual {
        None => VisualBytes::None,
        Some(pb::frame::Visual::Octree(o)) => VisualBytes::Octree {
            keys: &o.keys,
            features: &o.features,
        },
        Some(pb::frame::Visual::Points(p)) => VisualBytes::Points {
            xyz: &p.xyz,
            rgb: &p.rgb,
        },
    };
    frame_from_parts(visual, frame.vector.clone())
}

/// [`frame_from_proto`] on the frame's fields.
pub(crate) fn frame_from_parts(visual: VisualBytes, vector: Vec<f32>) -> Result<Frame, WireError> {
    if vector.len() > MAX_VECTOR {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(".vector: {} values (at most {MAX_VECTOR})", vector.len()),
        ));
    }
    check_finite(".vector", &vector)?;
    let visual = match visual {
        VisualBytes::None => Visual::None,
        VisualBytes::Octree { keys, features } => {
            Visual::Octree(octree_from_bytes(keys, features)?)
        }
        VisualBytes::Points { xyz, rgb } => Visual::Points(points_from_bytes(xyz, rgb)?),
    };
    Ok(Frame { visual, vector })
}

fn octree_from_bytes(keys: &[u8], features: &[u8]) -> Result<Octree, WireError> {
    if keys.len() % 2 != 0 {
        return Err(WireError::shape(format!(
            ".octree.keys: {} bytes is not a multiple of 2",
            keys.len()
        )));
    }
    let n = keys.len() / 2;
    if n > MAX_LEAVES {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(".octree: {n} leaves (at most {MAX_LEAVES})"),
        ));
    }
    if features.len() != n * CHANNELS * 4 {
        return Err(WireError::shape(format!(
            ".octree.features: {} bytes, expected {} ({n} leaves x {CHANNELS} f32)",
            features.len(),
            n * CHANNELS * 4
        )));
    }
    #[cfg(target_endian = "little")]
    let keys: Vec<u16> = copied(keys);
    #[cfg(not(target_endian = "little"))]
    let keys: Vec<u16> = keys
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    // Keys strictly increase and the last is in range, so all are: one branch-free pass.
    let ordered = keys.windows(2).fold(true, |ok, w| ok & (w[0] < w[1]));
    if !ordered || keys.last().is_some_and(|&k| k as usize >= MAX_LEAVES) {
        return Err(key_error(&keys));
    }
    #[cfg(target_endian = "little")]
    let features: Vec<[f32; CHANNELS]> = copied(features);
    #[cfg(not(target_endian = "little"))]
    let (bytes, mut features) = (features, vec![[0f32; CHANNELS]; n]);
    #[cfg(not(target_endian = "little"))]
    for (dst, c) in features
        .as_flattened_mut()
        .iter_mut()
        .zip(bytes.chunks_exact(4))
    {
        *dst = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    check_finite(".octree.features", features.as_flattened())?;
    Ok(Octree { keys, features })
}

/// Names the first bad key (slow path, only on rejection).
fn key_error(keys: &[u16]) -> WireError {
    for (i, &k) in keys.iter().enumerate() {
        if k as usize >= MAX_LEAVES {
            return WireError::shape(format!(
                ".octree.keys[{i}]: key {k} out of range (< {MAX_LEAVES})"
            ));
        }
        if i > 0 && k <= keys[i - 1] {
            return WireError::shape(format!(
                ".octree.keys[{i}]: key {k} not greater than previous key {} (must strictly increase)",
                keys[i - 1]
            ));
        }
    }
    WireError::shape(".octree.keys: invalid")
}

fn points_from_bytes(xyz_bytes: &[u8], rgb_bytes: &[u8]) -> Result<PointCloud, WireError> {
    if xyz_bytes.len() % 12 != 0 {
        return Err(WireError::shape(format!(
            ".points.xyz: {} bytes is not a multiple of 12",
            xyz_bytes.len()
        )));
    }
    let n = xyz_bytes.len() / 12;
    if n > MAX_POINTS {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(".points: {n} points (at most {MAX_POINTS})"),
        ));
    }
    if !rgb_bytes.is_empty() && rgb_bytes.len() != xyz_bytes.len() {
        return Err(WireError::shape(format!(
            ".points.rgb: {} bytes, expected 0 or {} (3 f32 per point)",
            rgb_bytes.len(),
            xyz_bytes.len()
        )));
    }
    let mut xyz = Vec::new();
    read_f32s(".points.xyz", xyz_bytes, &mut xyz)?;
    let mut rgb = Vec::new();
    read_f32s(".points.rgb", rgb_bytes, &mut rgb)?;
    Ok(PointCloud { xyz, rgb })
}
