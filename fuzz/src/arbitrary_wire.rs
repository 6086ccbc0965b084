//! Fuzzer-driven protobuf transitions: valid-looking most of the time, with each field
//! sometimes wrong in the ways a buggy or hostile sender gets it wrong.

use arbitrary::{Result, Unstructured};
use bytes::Bytes;
use types::obs::{ACTION_DIM, PROPRIO_DIM, STACK};
use types::octree::{CHANNELS, LEAF_COUNT};
use proto::v1 as pb;

/// Up to 6 transitions of up to 3 actors; often a continuation of the previous one
/// (same actor and episode, next step, `obs_from_previous`).
pub fn transitions(u: &mut Unstructured) -> Result<Vec<pb::Transition>> {
    let n = u.int_in_range(1..=6)?;
    let mut out: Vec<pb::Transition> = Vec::with_capacity(n);
    for _ in 0..n {
        let mut t = transition(u)?;
        if let (Some(prev), true) = (out.last(), u.ratio(1, 2)?) {
            t.actor_id = prev.actor_id;
            t.episode_id = prev.episode_id;
            t.step = prev.step.wrapping_add(1);
            t.obs_from_previous = true;
            t.obs.clear();
        }
        out.push(t);
    }
    Ok(out)
}

fn transition(u: &mut Unstructured) -> Result<pb::Transition> {
    let wire_version = if u.ratio(15, 16)? {
        proto::WIRE_VERSION
    } else {
        u.arbitrary()?
    };
    let stack = |u: &mut Unstructured| -> Result<Vec<pb::Frame>> {
        let n = if u.ratio(7, 8)? {
            STACK
        } else {
            u.int_in_range(0..=STACK + 1)?
        };
        (0..n).map(|_| frame(u)).collect()
    };
    let obs = stack(u)?;
    let (next_frame, next_obs_stack) = match u.int_in_range(0..=7)? {
        0 => (None, stack(u)?),
        1 => (Some(frame(u)?), stack(u)?),
        2 => (None, Vec::new()),
        _ => (Some(frame(u)?), Vec::new()),
    };
    let action_len = if u.ratio(7, 8)? {
        ACTION_DIM
    } else {
        u.int_in_range(0..=ACTION_DIM + 1)?
    };
    Ok(pb::Transition {
        wire_version,
        actor_id: u.int_in_range(0..=2)?,
        episode_id: u.int_in_range(0..=2)?,
        step: if u.ratio(7, 8)? {
            u.int_in_range(0..=3)?
        } else {
            u.arbitrary()?
        },
        policy_version: u.arbitrary()?,
        obs,
        obs_from_previous: u.ratio(1, 8)?,
        next_frame,
        next_obs_stack,
        action: (0..action_len).map(|_| number(u)).collect::<Result<_>>()?,
        reward: number(u)?,
        terminated: u.arbitrary()?,
        truncated: u.arbitrary()?,
        stages: if u.ratio(7, 8)? {
            u.int_in_range(0..=15)?
        } else {
            u.arbitrary()?
        },
    })
}

/// Mostly ordinary values, sometimes NaN, infinities, extremes or any bit pattern.
fn number(u: &mut Unstructured) -> Result<f32> {
    Ok(match u.int_in_range(0..=15)? {
        0 => f32::NAN,
        1 => f32::INFINITY,
        2 => f32::NEG_INFINITY,
        3 => f32::MAX,
        4 => -0.0,
        5 => f32::from_bits(u.arbitrary()?),
        _ => u.int_in_range(-1000i32..=1000)? as f32 / 1000.0,
    })
}

fn f32_bytes(values: &[f32]) -> Bytes {
    values
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect::<Vec<u8>>()
        .into()
}

/// Sometimes drops or adds a byte, so lengths stop being multiples of the element size.
fn jitter(u: &mut Unstructured, mut bytes: Vec<u8>) -> Result<Bytes> {
    if u.ratio(1, 16)? {
        if u.arbitrary()? {
            bytes.pop();
        } else {
            bytes.push(u.arbitrary()?);
        }
    }
    Ok(bytes.into())
}

fn frame(u: &mut Unstructured) -> Result<pb::Frame> {
    let visual = match u.int_in_range(0..=5)? {
        0 => None,
        1 | 2 => Some(pb::frame::Visual::Points(points(u)?)),
        _ => Some(pb::frame::Visual::Octree(octree(u)?)),
    };
    let len = if u.ratio(7, 8)? {
        PROPRIO_DIM
    } else {
        u.int_in_range(0..=16)?
    };
    Ok(pb::Frame {
        visual,
        vector: (0..len).map(|_| number(u)).collect::<Result<_>>()?,
    })
}

fn octree(u: &mut Unstructured) -> Result<pb::OctreeFrame> {
    let n = u.int_in_range(0..=12usize)?;
    let mut keys: Vec<u16> = Vec::with_capacity(n);
    if u.ratio(7, 8)? {
        // Strictly increasing, occasionally running past the last valid key.
        let mut k: u32 = u.int_in_range(0..=64)?;
        for _ in 0..n {
            keys.push(k.min(u16::MAX as u32) as u16);
            k += if u.ratio(1, 16)? {
                u.int_in_range(0..=LEAF_COUNT as u32)?
            } else {
                u.int_in_range(1..=300)?
            };
        }
    } else {
        for _ in 0..n {
            keys.push(u.arbitrary()?);
        }
    }
    let rows = if u.ratio(15, 16)? {
        n
    } else {
        u.int_in_range(0..=n + 1)?
    };
    let features: Vec<f32> = (0..rows * CHANNELS)
        .map(|_| number(u))
        .collect::<Result<_>>()?;
    let key_bytes = keys.iter().flat_map(|k| k.to_le_bytes()).collect();
    Ok(pb::OctreeFrame {
        keys: jitter(u, key_bytes)?,
        features: jitter(u, f32_bytes(&features).to_vec())?,
    })
}

fn points(u: &mut Unstructured) -> Result<pb::PointCloudFrame> {
    let n = u.int_in_range(0..=16usize)?;
    let xyz: Vec<f32> = (0..3 * n).map(|_| number(u)).collect::<Result<_>>()?;
    let rgb: Vec<f32> = match u.int_in_range(0..=3)? {
        0 => Vec::new(),
        1 => (0..u.int_in_range(0..=3 * n + 3)?)
            .map(|_| number(u))
            .collect::<Result<_>>()?,
        _ => (0..3 * n).map(|_| number(u)).collect::<Result<_>>()?,
    };
    Ok(pb::PointCloudFrame {
        xyz: jitter(u, f32_bytes(&xyz).to_vec())?,
        rgb: jitter(u, f32_bytes(&rgb).to_vec())?,
    })
}
