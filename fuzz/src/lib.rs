//! Oracles shared by the fuzz targets. Beyond "never panics", each checks that whatever a
//! decoder accepts is well formed and survives a re-encoding unchanged.

pub mod arbitrary_wire;


use types::obs::STACK;
use types::wire::{self, RejectReason, TransitionDecoder};
use prost::Message;
use proto::v1 as pb;

/// Decodes `data` as every message a peer can send that carries transitions or frames.
pub fn check_wire_bytes(data: &[u8]) {
    if let Ok(req) = pb::InsertRequest::decode(data) {
        check_transitions(&req.transitions);
    }
    if let Ok(t) = pb::Transition::decode(data) {
        check_transitions(std::slice::from_ref(&t));
    }
    if let Ok(batch) = pb::Batch::decode(data) {
        let _ = wire::decode_batch(&batch);
    }
    // The iceoryx2 batch reader gives prost's result on any bytes.
    let reference = pb::SampleResponse::decode(data).map(|r| {
        let batch = match r.error.is_empty() {
            true => wire::decode_batch(&r.batch.unwrap_or_default()).map_err(|e| e.to_string()),
            false => Err(r.error),
        };
        (r.request_id, batch)
    });
    match (wire::decode_sample_response(data), reference) {
        (Ok(a), Ok(b)) => assert_eq!(a, b, "direct and prost decoding differ"),
        (Err(_), Err(_)) => {}
        (a, b) => panic!("direct {:?} vs prost {:?}", a.is_ok(), b.is_ok()),
    }
}

/// Validates a stream of transitions (one actor connection) the way a receiver does, and
/// checks every accepted one.
pub fn check_transitions(transitions: &[pb::Transition]) {
    let mut decoder = TransitionDecoder::new();
    for t in transitions {
        let validated = wire::transition_from_proto(t);
        let resolved = decoder.decode(t);
        match (&validated, &resolved) {
            (Err(a), Err(b)) => assert_eq!(a, b, "resolution must report the validation error"),
            (Err(e), Ok(_)) => panic!("resolved a transition that validation rejects: {e}"),
            (Ok(_), Err(e)) => assert_eq!(e.reason, RejectReason::MissingFrames, "{e}"),
            (Ok(_), Ok(tr)) => check_accepted(tr),
        }
    }
}

/// An accepted transition has full stacks of finite values and round-trips through the
/// full encoding, the de-duplicating encoder and a sampled batch.
fn check_accepted(t: &types::obs::Transition) {
    assert_eq!(t.obs.frames.len(), STACK);
    assert_eq!(t.next_obs.frames.len(), STACK);
    assert!(t.action.iter().all(|v| v.is_finite()) && t.reward.is_finite());

    let bytes = wire::encode_transition(t, false).encode_to_vec();
    let msg = pb::Transition::decode(bytes.as_slice()).expect("own encoding decodes");
    let back = TransitionDecoder::new()
        .decode(&msg)
        .expect("own encoding validates");
    assert_eq!(&back, t, "full encoding round trip");

    // The iceoryx2 batch writer gives prost's bytes.
    let one = std::slice::from_ref(t);
    let mut direct = Vec::new();
    wire::SampleReply::batch(1, one, None).encode(&mut direct);
    let prost_bytes = pb::SampleResponse {
        request_id: 1,
        batch: Some(wire::encode_batch(one)),
        error: String::new(),
    }
    .encode_to_vec();
    assert!(direct == prost_bytes, "SampleReply differs from prost's encoding");

    let batch = wire::encode_batch(std::slice::from_ref(t)).encode_to_vec();
    let batch = pb::Batch::decode(batch.as_slice()).expect("own batch decodes");
    let sampled = wire::decode_batch(&batch).expect("own batch validates");
    assert_eq!(
        sampled.as_slice(),
        std::slice::from_ref(t),
        "batch round trip"
    );
}
