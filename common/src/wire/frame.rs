//! Frames: octree and point-cloud payloads as packed little-endian bytes, with validation.

use super::*;

/// The little-endian bytes of `values` (a plain copy on little-endian targets).
fn f32_bytes(values: &[f32]) -> Bytes {
    #[cfg(target_endian = "little")]
    {
        // SAFETY: f32 has no padding and any bit pattern is a valid u8; u8 alignment is 1.
        let raw = unsafe {
            std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
        };
        Bytes::copy_from_slice(raw)
    }
    #[cfg(not(target_endian = "little"))]
    {
        Bytes::from(
            values
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<u8>>(),
        )
    }
}

/// Decodes little-endian f32s (length already checked to be a multiple of 4).
fn le_f32s(bytes: &[u8]) -> Vec<f32> {
    let n = bytes.len() / 4;
    #[cfg(target_endian = "little")]
    {
        let mut out = vec![0f32; n];
        // SAFETY: `out` has exactly n * 4 writable bytes; every bit pattern is a valid f32.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), out.as_mut_ptr().cast::<u8>(), n * 4)
        };
        out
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
        Visual::Octree(o) => {
            let keys: Vec<u8> = o.keys.iter().flat_map(|k| k.to_le_bytes()).collect();
            let flat: &[f32] = o.features.as_flattened();
            Some(pb::frame::Visual::Octree(pb::OctreeFrame {
                keys: Bytes::from(keys),
                features: f32_bytes(flat),
            }))
        }
        Visual::Points(p) => Some(pb::frame::Visual::Points(pb::PointCloudFrame {
            xyz: f32_bytes(&p.xyz),
            rgb: f32_bytes(&p.rgb),
        })),
        Visual::None => None,
    };
    pb::Frame {
        visual,
        vector: frame.vector.clone(),
    }
}

/// Decodes and validates one frame: shapes, finiteness, octree key order and range, sizes.
pub fn frame_from_proto(frame: &pb::Frame) -> Result<Frame, WireError> {
    if frame.vector.len() > MAX_VECTOR {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(
                ".vector: {} values (at most {MAX_VECTOR})",
                frame.vector.len()
            ),
        ));
    }
    check_finite(".vector", &frame.vector)?;
    let visual = match &frame.visual {
        None => Visual::None,
        Some(pb::frame::Visual::Octree(o)) => Visual::Octree(octree_from_proto(o)?),
        Some(pb::frame::Visual::Points(p)) => Visual::Points(points_from_proto(p)?),
    };
    Ok(Frame {
        visual,
        vector: frame.vector.clone(),
    })
}

fn octree_from_proto(o: &pb::OctreeFrame) -> Result<Octree, WireError> {
    if o.keys.len() % 2 != 0 {
        return Err(WireError::shape(format!(
            ".octree.keys: {} bytes is not a multiple of 2",
            o.keys.len()
        )));
    }
    let n = o.keys.len() / 2;
    if n > MAX_LEAVES {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(".octree: {n} leaves (at most {MAX_LEAVES})"),
        ));
    }
    if o.features.len() != n * CHANNELS * 4 {
        return Err(WireError::shape(format!(
            ".octree.features: {} bytes, expected {} ({n} leaves x {CHANNELS} f32)",
            o.features.len(),
            n * CHANNELS * 4
        )));
    }
    let keys: Vec<u16> = o
        .keys
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    // Keys strictly increase and the last is in range, so all are: one branch-free pass.
    let ordered = keys.windows(2).fold(true, |ok, w| ok & (w[0] < w[1]));
    if !ordered || keys.last().is_some_and(|&k| k as usize >= MAX_LEAVES) {
        return Err(key_error(&keys));
    }
    let mut features = vec![[0f32; CHANNELS]; n];
    #[cfg(target_endian = "little")]
    // SAFETY: `features` has exactly n * CHANNELS * 4 bytes (checked above); any bits are valid f32s.
    unsafe {
        std::ptr::copy_nonoverlapping(
            o.features.as_ptr(),
            features.as_mut_ptr().cast::<u8>(),
            o.features.len(),
        )
    };
    #[cfg(not(target_endian = "little"))]
    for (dst, c) in features
        .as_flattened_mut()
        .iter_mut()
        .zip(o.features.chunks_exact(4))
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

fn points_from_proto(p: &pb::PointCloudFrame) -> Result<PointCloud, WireError> {
    if p.xyz.len() % 12 != 0 {
        return Err(WireError::shape(format!(
            ".points.xyz: {} bytes is not a multiple of 12",
            p.xyz.len()
        )));
    }
    let n = p.xyz.len() / 12;
    if n > MAX_POINTS {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(".points: {n} points (at most {MAX_POINTS})"),
        ));
    }
    if !p.rgb.is_empty() && p.rgb.len() != p.xyz.len() {
        return Err(WireError::shape(format!(
            ".points.rgb: {} bytes, expected 0 or {} (3 f32 per point)",
            p.rgb.len(),
            p.xyz.len()
        )));
    }
    let mut xyz = Vec::new();
    read_f32s(".points.xyz", &p.xyz, &mut xyz)?;
    let mut rgb = Vec::new();
    read_f32s(".points.rgb", &p.rgb, &mut rgb)?;
    Ok(PointCloud { xyz, rgb })
}
