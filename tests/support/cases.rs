//! The invalid transitions of `tests/bad_input.rs`: each mutates a valid wire transition
//! and names the rejection reason and a fragment the service's message must contain.

use proto::v1 as pb;
use types::wire::RejectReason;

/// Mutates a valid wire transition into one bad case.
pub type Mutation = fn(&mut pb::Transition);

fn octree(f: &mut pb::Frame) -> &mut pb::OctreeFrame {
    match f.visual.as_mut() {
        Some(pb::frame::Visual::Octree(o)) => o,
        _ => panic!("synthetic frames are octrees"),
    }
}

pub fn bad_cases() -> Vec<(&'static str, Mutation, RejectReason, &'static str)> {
    use RejectReason::*;
    vec![
        (
            "4 action values",
            |t| t.action.truncate(4),
            BadShape,
            "action: 4 values",
        ),
        (
            "1 frame in obs",
            |t| t.obs.truncate(1),
            BadShape,
            "obs: 1 frames",
        ),
        (
            "short features",
            |t| {
                let o = octree(&mut t.obs[0]);
                o.features = o.features.slice(4..);
            },
            BadShape,
            "obs[0].octree.features",
        ),
        (
            "odd key bytes",
            |t| {
                let o = octree(t.next_frame.as_mut().unwrap());
                o.keys = o.keys.slice(1..);
            },
            BadShape,
            "next_frame.octree.keys",
        ),
        (
            "unsorted keys",
            |t| {
                let o = octree(&mut t.obs[1]);
                let mut k = o.keys.to_vec();
                k.swap(0, 2);
                k.swap(1, 3);
                o.keys = k.into();
            },
            BadShape,
            "obs[1].octree.keys[1]",
        ),
        (
            "key out of range",
            |t| {
                let o = octree(&mut t.obs[0]);
                let mut k = o.keys.to_vec();
                let n = k.len();
                k[n - 2..].copy_from_slice(&5000u16.to_le_bytes());
                o.keys = k.into();
            },
            BadShape,
            "out of range",
        ),
        (
            "no next observation",
            |t| t.next_frame = None,
            BadShape,
            "exactly one of next_frame and next_obs_stack",
        ),
        ("stage bits", |t| t.stages = 0x30, BadShape, "stages"),
        (
            "NaN reward",
            |t| t.reward = f32::NAN,
            NonFinite,
            "reward = NaN",
        ),
        (
            "infinite action",
            |t| t.action[2] = f32::INFINITY,
            NonFinite,
            "action[2] = inf",
        ),
        (
            "action out of range",
            |t| t.action[1] = 9.0,
            OutOfRange,
            "action[1] = 9 is outside [-1, 1]",
        ),
        (
            "3-value frame vector",
            |t| t.next_frame.as_mut().unwrap().vector.truncate(3),
            SchemaMismatch,
            "next_obs: a frame of octree + 3 values",
        ),
        (
            "NaN proprioception",
            |t| t.next_frame.as_mut().unwrap().vector[3] = f32::NAN,
            NonFinite,
            "next_frame.vector[3]",
        ),
        (
            "infinite feature",
            |t| {
                let o = octree(&mut t.obs[1]);
                let mut f = o.features.to_vec();
                f[8..12].copy_from_slice(&f32::NEG_INFINITY.to_le_bytes());
                o.features = f.into();
            },
            NonFinite,
            "obs[1].octree.features[2] = -inf",
        ),
        (
            "wire version 2",
            |t| t.wire_version = 2,
            UnknownVersion,
            "wire_version 2",
        ),
        (
            "wire version 0",
            |t| t.wire_version = 0,
            UnknownVersion,
            "wire_version 0",
        ),
        (
            "4097 leaves",
            |t| {
                let o = octree(&mut t.obs[0]);
                o.keys = vec![0u8; 2 * 4097].into();
                o.features = vec![0u8; 28 * 4097].into();
            },
            Oversized,
            "4097 leaves",
        ),
        (
            "long vector",
            |t| t.obs[0].vector = vec![0.0; 5000],
            Oversized,
            "obs[0].vector: 5000 values",
        ),
        (
            "reference without predecessor",
            |t| {
                t.episode_id = 777_777;
                t.step = 9;
                t.obs.clear();
                t.obs_from_previous = true;
            },
            MissingFrames,
            "resend the transition in full",
        ),
    ]
}
