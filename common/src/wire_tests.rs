use super::*;
use crate::transport::synthetic::SyntheticActor;
use prost::Message;

fn roundtrip(actor: &mut SyntheticActor, n: usize) -> (Vec<Transition>, Vec<pb::Transition>) {
    let mut enc = TransitionEncoder::new();
    let sent: Vec<Transition> = (0..n).map(|_| actor.next_transition()).collect();
    let wire = sent.iter().map(|t| enc.encode(t)).collect();
    (sent, wire)
}

#[test]
fn dedup_sends_about_one_frame_per_step_and_decodes_exactly() {
    let mut actor = SyntheticActor::new(3, 7, 50, 10);
    let (sent, wire) = roundtrip(&mut actor, 30);
    let frames: usize = wire.iter().map(|w| w.obs.len() + w.next_obs_stack.len() + w.next_frame.is_some() as usize).sum();
    // 3 episodes: 3 frames at each step 0, 1 frame at the 27 other steps.
    assert_eq!(frames, 3 * 3 + 27);
    let mut dec = TransitionDecoder::new();
    for (s, w) in sent.iter().zip(&wire) {
        let bytes = w.encode_to_vec();
        let back = dec.decode(&pb::Transition::decode(bytes.as_slice()).unwrap()).unwrap();
        assert_eq!(&back, s);
    }
}

#[test]
fn reference_without_predecessor_is_missing_frames() {
    let mut actor = SyntheticActor::new(1, 1, 20, 10);
    let (_, wire) = roundtrip(&mut actor, 3);
    let mut dec = TransitionDecoder::new();
    let e = dec.decode(&wire[2]).unwrap_err();
    assert_eq!(e.reason, RejectReason::MissingFrames);
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
}

fn base() -> pb::Transition {
    let mut actor = SyntheticActor::new(1, 2, 10, 10);
    encode_transition(&actor.next_transition(), false)
}

fn octree_mut(f: &mut pb::Frame) -> &mut pb::OctreeFrame {
    match f.visual.as_mut() {
        Some(pb::frame::Visual::Octree(o)) => o,
        _ => panic!("octree frame expected"),
    }
}

#[test]
fn rejects_unknown_version() {
    let mut t = base();
    t.wire_version = 2;
    let e = transition_from_proto(&t).unwrap_err();
    assert_eq!((e.reason, e.code()), (RejectReason::UnknownVersion, tonic::Code::Unimplemented));
}

#[test]
fn rejects_wrong_action_shape() {
    let mut t = base();
    t.action.pop();
    let e = transition_from_proto(&t).unwrap_err();
    assert_eq!(e.reason, RejectReason::BadShape);
    assert!(e.message.contains("action"), "{e}");
}

#[test]
fn rejects_wrong_stack_and_feature_shape() {
    let mut t = base();
    t.obs.pop();
    assert_eq!(transition_from_proto(&t).unwrap_err().reason, RejectReason::BadShape);
    let mut t = base();
    let o = octree_mut(&mut t.obs[0]);
    o.features = o.features.slice(4..);
    let e = transition_from_proto(&t).unwrap_err();
    assert!(e.message.starts_with("obs[0].octree.features"), "{e}");
}

#[test]
fn rejects_unsorted_and_out_of_range_keys() {
    let mut t = base();
    let o = octree_mut(&mut t.obs[1]);
    let mut keys = o.keys.to_vec();
    keys.swap(0, 2);
    keys.swap(1, 3);
    o.keys = keys.into();
    let e = transition_from_proto(&t).unwrap_err();
    assert!(e.message.contains("strictly increase"), "{e}");
    let mut t = base();
    let o = octree_mut(t.next_frame.as_mut().unwrap());
    let n = o.keys.len();
    let mut keys = o.keys.to_vec();
    keys[n - 2..].copy_from_slice(&5000u16.to_le_bytes());
    o.keys = keys.into();
    let e = transition_from_proto(&t).unwrap_err();
    assert!(e.message.contains("out of range"), "{e}");
}

#[test]
fn rejects_non_finite_values() {
    let mut t = base();
    t.reward = f32::NAN;
    assert_eq!(transition_from_proto(&t).unwrap_err().reason, RejectReason::NonFinite);
    let mut t = base();
    t.obs[0].vector[3] = f32::INFINITY;
    assert_eq!(transition_from_proto(&t).unwrap_err().reason, RejectReason::NonFinite);
    let mut t = base();
    let o = octree_mut(&mut t.obs[0]);
    let mut f = o.features.to_vec();
    f[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    o.features = f.into();
    let e = transition_from_proto(&t).unwrap_err();
    assert_eq!(e.reason, RejectReason::NonFinite);
    assert!(e.message.contains("obs[0].octree.features[2]"), "{e}");
}

#[test]
fn rejects_oversized_frames() {
    let mut t = base();
    t.obs[0].vector = vec![0.0; MAX_VECTOR + 1];
    assert_eq!(transition_from_proto(&t).unwrap_err().reason, RejectReason::Oversized);
    let mut t = base();
    let o = octree_mut(&mut t.obs[0]);
    o.keys = vec![0u8; (MAX_LEAVES + 1) * 2].into();
    assert_eq!(transition_from_proto(&t).unwrap_err().reason, RejectReason::Oversized);
}

#[test]
fn batch_shares_frames_and_roundtrips() {
    let mut actor = SyntheticActor::new(0, 5, 30, 50);
    let ts: Vec<Transition> = (0..8).map(|_| actor.next_transition()).collect();
    let b = encode_batch(&ts);
    // 8 consecutive steps of one episode: 2 initial frames (repeated) = 1 + 8 new ones.
    assert_eq!(b.frames.len(), 9);
    let back = decode_batch(&pb::Batch::decode(b.encode_to_vec().as_slice()).unwrap()).unwrap();
    assert_eq!(back, ts);
    assert!(Arc::ptr_eq(&back[0].next_obs.frames[0], &back[1].obs.frames[0]));
}
