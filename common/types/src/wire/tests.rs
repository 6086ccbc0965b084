use super::*;
use crate::synthetic::SyntheticActor;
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
    let frames: usize = wire
        .iter()
        .map(|w| w.obs.len() + w.next_obs_stack.len() + w.next_frame.is_some() as usize)
        .sum();
    // 3 episodes: 3 frames at each step 0, 1 frame at the 27 other steps.
    assert_eq!(frames, 3 * 3 + 27);
    let mut dec = TransitionDecoder::new();
    for (s, w) in sent.iter().zip(&wire) {
        let bytes = w.encode_to_vec();
        let back = dec
            .decode(&pb::Transition::decode(bytes.as_slice()).unwrap())
            .unwrap();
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
    assert_eq!(e.reason, RejectReason::UnknownVersion);
}

#[test]
fn rejects_wrong_action_shape() {
    let mut t = base();
    t.action.pop();
    let e = transition_from_proto(&t).unwrap_err();
    assert_eq!(e.reason, RejectReason::BadShape);
    assert!(e.message.contains("action"), "{e}");
}

/// `transition.proto`: each action value is in [-1, 1]; the bounds themselves are accepted.
#[test]
fn rejects_actions_outside_their_range() {
    let mut t = base();
    t.action[2] = 9.0;
    let e = transition_from_proto(&t).unwrap_err();
    assert_eq!(e.reason, RejectReason::OutOfRange);
    assert!(e.message.contains("action[2] = 9"), "{e}");
    t.action = vec![1.0, -1.0, 0.0, 1.0, -1.0];
    assert!(transition_from_proto(&t).is_ok());
}

#[test]
fn rejects_wrong_stack_and_feature_shape() {
    let mut t = base();
    t.obs.pop();
    assert_eq!(
        transition_from_proto(&t).unwrap_err().reason,
        RejectReason::BadShape
    );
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
    assert_eq!(
        transition_from_proto(&t).unwrap_err().reason,
        RejectReason::NonFinite
    );
    let mut t = base();
    t.obs[0].vector[3] = f32::INFINITY;
    assert_eq!(
        transition_from_proto(&t).unwrap_err().reason,
        RejectReason::NonFinite
    );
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
    assert_eq!(
        transition_from_proto(&t).unwrap_err().reason,
        RejectReason::Oversized
    );
    let mut t = base();
    let o = octree_mut(&mut t.obs[0]);
    o.keys = vec![0u8; (MAX_LEAVES + 1) * 2].into();
    assert_eq!(
        transition_from_proto(&t).unwrap_err().reason,
        RejectReason::Oversized
    );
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
    assert!(Arc::ptr_eq(
        &back[0].next_obs.frames[0],
        &back[1].obs.frames[0]
    ));
}

/// Transitions with octree, point-cloud (with and without colour) and vector-only frames.
fn mixed_transitions() -> Vec<Transition> {
    use crate::synthetic::{octree_frame, SyntheticActor};
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut ts: Vec<Transition> = {
        let mut actor = SyntheticActor::new(3, 7, 40, 5);
        (0..12).map(|_| actor.next_transition()).collect()
    };
    let frames = [
        Frame {
            visual: Visual::Points(PointCloud {
                xyz: vec![0.1, -0.2, 0.3, 1.0, 2.0, 3.0],
                rgb: vec![0.5; 6],
            }),
            vector: vec![1.5; 10],
        },
        Frame {
            visual: Visual::Points(PointCloud {
                xyz: vec![0.25; 300],
                rgb: Vec::new(),
            }),
            vector: Vec::new(),
        },
        Frame {
            visual: Visual::None,
            vector: (0..520).map(|i| i as f32 * 0.01).collect(),
        },
        Frame {
            visual: Visual::Octree(Octree::default()),
            vector: Vec::new(),
        },
        octree_frame(&mut rng, 700),
    ];
    for (i, f) in frames.into_iter().enumerate() {
        ts[i].obs.frames[0] = Arc::new(f);
    }
    ts
}

/// `SampleReply` writes exactly the bytes prost writes for the same response, for octree,
/// point-cloud and vector-only frames (with and without colour, empty and not).
#[test]
fn sample_reply_encodes_like_prost() {
    let ts = mixed_transitions();
    let limiter = pb::RateLimiterState {
        inserts: 9,
        samples: 640,
        samples_per_insert: 64.0,
        can_insert: true,
        ..Default::default()
    };
    for (id, limiter) in [(7u64 << 40 | 3, Some(limiter)), (0, None)] {
        let reply = SampleReply::batch(id, &ts, limiter);
        let mut batch = encode_batch(&ts);
        batch.rate_limiter = limiter;
        let expected = pb::SampleResponse {
            request_id: id,
            batch: Some(batch),
            error: String::new(),
        }
        .encode_to_vec();
        let mut got = Vec::new();
        reply.encode(&mut got);
        assert_eq!(reply.encoded_len(), expected.len());
        assert!(got == expected, "bytes differ");
    }
    let err = SampleReply::error(5, "shutting down".into());
    let mut got = Vec::new();
    err.encode(&mut got);
    let expected = pb::SampleResponse {
        request_id: 5,
        batch: None,
        error: "shutting down".into(),
    };
    assert_eq!(got, expected.encode_to_vec());
    assert_eq!(err.encoded_len(), got.len());
}

/// The reference decoding: prost, then `decode_batch`.
fn prost_reply(buf: &[u8]) -> Result<DecodedReply, prost::DecodeError> {
    let resp = pb::SampleResponse::decode(buf)?;
    let batch = if resp.error.is_empty() {
        decode_batch(&resp.batch.unwrap_or_default()).map_err(|e| e.to_string())
    } else {
        Err(resp.error)
    };
    Ok((resp.request_id, batch))
}

fn same(
    a: &Result<DecodedReply, prost::DecodeError>,
    b: &Result<DecodedReply, prost::DecodeError>,
) -> bool {
    match (a, b) {
        (Ok(a), Ok(b)) => a == b,
        (Err(_), Err(_)) => true,
        _ => false,
    }
}

#[test]
fn direct_decoding_gives_what_was_sampled() {
    let ts = mixed_transitions();
    let mut buf = Vec::new();
    SampleReply::batch(42, &ts, None).encode(&mut buf);
    let (id, batch) = decode_sample_response(&buf).unwrap();
    assert_eq!(id, 42);
    let batch = batch.unwrap();
    assert_eq!(batch, ts);
    assert!(Arc::ptr_eq(
        &batch[5].next_obs.frames[0],
        &batch[6].obs.frames[0]
    ));
    // Non-canonical encodings (a field twice: the last wins) take prost's path.
    let mut twice = buf.clone();
    pb::SampleResponse {
        request_id: 7,
        ..Default::default()
    }
    .encode(&mut twice)
    .unwrap();
    assert_eq!(decode_sample_response(&twice).unwrap().0, 7);
    // A batch that decodes but is invalid is refused with the frame named.
    let mut bad = ts.clone();
    Arc::make_mut(&mut bad[0].obs.frames[0]).vector[0] = f32::NAN;
    let mut buf = Vec::new();
    SampleReply::batch(1, &bad, None).encode(&mut buf);
    let err = decode_sample_response(&buf).unwrap().1.unwrap_err();
    assert!(
        err.contains("frames[0]") && err.contains(".vector[0]"),
        "{err}"
    );
    assert!(same(&decode_sample_response(&buf), &prost_reply(&buf)));
}

proptest::proptest! {
    /// Truncated or corrupted replies decode exactly as prost decodes them (or fail as it
    /// fails), and never panic.
    #[test]
    fn direct_decoding_agrees_with_prost_on_damaged_input(
        cut in 0usize..200,
        flips in proptest::collection::vec((0usize..1 << 20, 0u8..=255), 0..4),
    ) {
        use std::sync::OnceLock;
        static BUF: OnceLock<Vec<u8>> = OnceLock::new();
        let buf = BUF.get_or_init(|| {
            let ts = mixed_transitions();
            let mut buf = Vec::new();
            SampleReply::batch(9, &ts[..6], Some(pb::RateLimiterState::default())).encode(&mut buf);
            buf
        });
        let mut damaged = buf.clone();
        for (at, byte) in flips {
            let at = at % damaged.len();
            damaged[at] = byte;
        }
        damaged.truncate(damaged.len().saturating_sub(cut));
        proptest::prop_assert!(same(&decode_sample_response(&damaged), &prost_reply(&damaged)));
    }
}
