//! Property tests of the decoders of untrusted input (the CI counterpart of `fuzz/`):
//! arbitrary or corrupted bytes never panic a decoder, encode → decode round-trips
//! transitions with octree and point-cloud frames exactly, and truncated encodings are
//! rejected with an error. Seeded by proptest's deterministic default runner.

use std::sync::Arc;

use crate::config::train::TrainConfig;
use crate::obs::{
    Frame, Observation, PointCloud, Stages, Transition, Visual, ACTION_DIM, PROPRIO_DIM, STACK,
};
use crate::octree::{Octree, Precision, CHANNELS, LEAF_COUNT};
use crate::wire::{self, TransitionDecoder, TransitionEncoder};
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use prost::Message;
use proto::v1 as pb;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 256,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// A valid octree: 1..=64 distinct sorted keys, normals of norm < 1, d in [-1, 1], colours in [0, 1].
fn octree() -> impl Strategy<Value = Octree> {
    (1usize..=64)
        .prop_flat_map(|n| {
            let keys = proptest::sample::subsequence((0..LEAF_COUNT as u16).collect::<Vec<_>>(), n);
            let row = (
                prop::array::uniform3(-0.57f32..0.57),
                -1f32..=1.0,
                prop::array::uniform3(0f32..=1.0),
            )
                .prop_map(|(n, d, c)| [n[0], n[1], n[2], d, c[0], c[1], c[2]]);
            (keys, prop::collection::vec(row, n))
        })
        .prop_map(|(keys, features)| Octree { keys, features })
}

fn points() -> impl Strategy<Value = PointCloud> {
    (0usize..48, any::<bool>()).prop_flat_map(|(n, colour)| {
        let xyz = prop::collection::vec(-2f32..2.0, 3 * n);
        let rgb = prop::collection::vec(0f32..=1.0, if colour { 3 * n } else { 0 });
        (xyz, rgb).prop_map(|(xyz, rgb)| PointCloud { xyz, rgb })
    })
}

fn frame() -> impl Strategy<Value = Frame> {
    let visual = prop_oneof![
        3 => octree().prop_map(Visual::Octree),
        2 => points().prop_map(Visual::Points),
        1 => Just(Visual::None),
    ];
    (visual, prop::collection::vec(-10f32..10.0, PROPRIO_DIM))
        .prop_map(|(visual, vector)| Frame { visual, vector })
}

/// One step: the new frame, action, reward, whether the episode ends, whether the camera
/// "jumps" (`next_obs` is the new frame repeated instead of a shifted stack).
type Step = (Frame, [f32; ACTION_DIM], f32, bool, bool);

/// Steps of one actor over one or more episodes.
fn episode_steps() -> impl Strategy<Value = Vec<Step>> {
    let step = (
        frame(),
        prop::array::uniform5(-1f32..=1.0),
        -10f32..10.0,
        prop::bool::weighted(0.2),
        prop::bool::weighted(0.15),
    );
    prop::collection::vec(step, 1..8)
}

/// Builds transitions the way the environment does: `next_obs` of step t is `obs` of t + 1.
fn transitions(actor_id: u32, first: Frame, steps: Vec<Step>) -> Vec<Transition> {
    let mut obs = Observation::after_reset(Arc::new(first), STACK);
    let (mut episode, mut step) = (0u64, 0u32);
    let mut out = Vec::new();
    for (i, (frame, action, reward, done, jump)) in steps.into_iter().enumerate() {
        let newest = Arc::new(frame.clone());
        let next_obs = if jump {
            Observation::after_reset(newest, STACK)
        } else {
            obs.push(newest)
        };
        out.push(Transition {
            actor_id,
            episode_id: episode,
            step,
            policy_version: i as u64,
            obs: obs.clone(),
            action,
            reward,
            terminated: done,
            truncated: false,
            next_obs: next_obs.clone(),
            stages: Stages(Stages::REACH | if done { Stages::TOUCH } else { 0 }),
        });
        if done {
            (episode, step) = (episode + 1, 0);
            obs = Observation::after_reset(Arc::new(frame), STACK);
        } else {
            step += 1;
            obs = next_obs;
        }
    }
    out
}

/// Decodes bytes as every message that carries transitions, checking what is accepted.
fn decode_everything(bytes: &[u8]) {
    if let Ok(req) = pb::InsertRequest::decode(bytes) {
        let mut dec = TransitionDecoder::new();
        for t in &req.transitions {
            let validated = wire::transition_from_proto(t);
            match dec.decode(t) {
                Ok(tr) => {
                    assert!(validated.is_ok());
                    assert_eq!(
                        (tr.obs.frames.len(), tr.next_obs.frames.len()),
                        (STACK, STACK)
                    );
                    let again = TransitionDecoder::new()
                        .decode(&wire::encode_transition(&tr, false))
                        .unwrap();
                    assert_eq!(again, tr);
                }
                Err(e) => {
                    assert!(validated.is_err() || e.reason == wire::RejectReason::MissingFrames)
                }
            }
        }
    }
    if let Ok(t) = pb::Transition::decode(bytes) {
        let _ = TransitionDecoder::new().decode(&t);
    }
    if let Ok(b) = pb::Batch::decode(bytes) {
        let _ = wire::decode_batch(&b);
    }
    if let Ok(f) = pb::Frame::decode(bytes) {
        let _ = wire::frame_from_proto(&f);
    }
    if let Ok(tree) = Octree::decode(bytes) {
        assert!(tree.validate().is_ok());
    }
}

fn encoded_request(ts: &[Transition]) -> Vec<u8> {
    let mut enc = TransitionEncoder::new();
    pb::InsertRequest {
        seq: 1,
        transitions: ts.iter().map(|t| enc.encode(t)).collect(),
    }
    .encode_to_vec()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        decode_everything(&bytes);
    }

    #[test]
    fn arbitrary_octree_bytes_never_panic(tag in 0u8..4, channels in 6u8..9, n in 0u16..40, body in prop::collection::vec(any::<u8>(), 0..1300)) {
        // A plausible header makes the decoder reach the key and feature checks.
        let mut bytes = vec![tag, channels];
        bytes.extend_from_slice(&n.to_le_bytes());
        bytes.extend_from_slice(&body);
        if let Ok(tree) = Octree::decode(&bytes) {
            prop_assert!(tree.validate().is_ok());
            let precision = if tag == 1 { Precision::F16 } else { Precision::F32 };
            prop_assert_eq!(tree.encode_with(precision), bytes);
        }
    }

    #[test]
    fn corrupted_transitions_never_panic(
        first in frame(), steps in episode_steps(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
    ) {
        let mut bytes = encoded_request(&transitions(1, first, steps));
        for (at, value) in edits {
            let i = at.index(bytes.len());
            bytes[i] = value;
        }
        decode_everything(&bytes);
    }

    #[test]
    fn arbitrary_config_text_never_panics(text in "\\PC{0,400}") {
        let _ = TrainConfig::parse(&text);
    }

    #[test]
    fn config_tables_with_arbitrary_values_never_panic(
        section in prop::sample::select(vec!["run", "env", "learner", "extractor", "replay", "env.vision", "env.physics"]),
        key in "[a-z_]{1,20}", value in prop_oneof![
            any::<i64>().prop_map(|v| v.to_string()),
            any::<f64>().prop_map(|v| format!("{v:?}")),
            Just("nan".to_string()), Just("-inf".to_string()),
            "\"[ -~]{0,20}\"", Just("[]".to_string()), Just("{}".to_string()),
        ],
    ) {
        let text = format!("[{section}]\n{key} = {value}\n");
        if let Ok(cfg) = TrainConfig::parse(&text) {
            let back = TrainConfig::parse(&toml::to_string(&cfg).unwrap()).unwrap();
            prop_assert_eq!(back, cfg);
        }
    }

    #[test]
    fn transitions_round_trip(first in frame(), steps in episode_steps(), actor_id in 0u32..1000) {
        let sent = transitions(actor_id, first, steps);
        let req = pb::InsertRequest::decode(encoded_request(&sent).as_slice()).unwrap();
        prop_assert_eq!(req.transitions.len(), sent.len());
        let mut dec = TransitionDecoder::new();
        for (wire_t, s) in req.transitions.iter().zip(&sent) {
            // After the first step of an episode only the new frame travels.
            prop_assert_eq!(wire_t.obs_from_previous, s.step > 0);
            prop_assert_eq!(&dec.decode(wire_t).unwrap(), s);
        }
        // A sampled batch carries the same transitions.
        let batch = pb::Batch::decode(wire::encode_batch(&sent).encode_to_vec().as_slice()).unwrap();
        prop_assert_eq!(wire::decode_batch(&batch).unwrap(), sent);
    }

    #[test]
    fn octree_encoding_round_trips(tree in octree()) {
        prop_assert_eq!(&Octree::decode(&tree.encode_with(Precision::F32)).unwrap(), &tree);
        let half = Octree::decode(&tree.encode()).unwrap();
        prop_assert_eq!(&half.keys, &tree.keys);
        for (a, b) in half.features.iter().zip(&tree.features) {
            for c in 0..CHANNELS {
                prop_assert!((a[c] - b[c]).abs() <= 2.5e-4, "channel {c}: {} vs {}", a[c], b[c]);
            }
        }
    }

    #[test]
    fn truncated_or_extended_octrees_are_rejected(tree in octree(), f16 in any::<bool>(), extra in any::<u8>()) {
        let bytes = tree.encode_with(if f16 { Precision::F16 } else { Precision::F32 });
        for len in 0..bytes.len() {
            prop_assert!(Octree::decode(&bytes[..len]).is_err(), "prefix of {len}/{} bytes accepted", bytes.len());
        }
        let mut longer = bytes.clone();
        longer.push(extra);
        prop_assert!(Octree::decode(&longer).is_err());
    }

    #[test]
    fn truncated_transitions_are_rejected(first in frame(), steps in episode_steps(), full_stack in any::<bool>()) {
        let t = transitions(3, first, steps).pop().unwrap();
        let msg = wire::encode_transition(&t, !full_stack && t.step > 0);
        let bytes = msg.encode_to_vec();
        // prost writes fields in tag order; the last four (reward .. stages) may be absent
        // when zero, so a cut in front of them is undetectable at this layer (the gRPC length
        // prefix catches it). Every cut before the end of `action` must be rejected.
        let head = pb::Transition { reward: 0.0, terminated: false, truncated: false, stages: 0, ..msg.clone() }.encode_to_vec();
        prop_assert_eq!(&bytes[..head.len()], head.as_slice());
        for len in 0..head.len() {
            let ok = pb::Transition::decode(&bytes[..len]).ok().and_then(|m| wire::transition_from_proto(&m).ok());
            prop_assert!(ok.is_none(), "prefix of {len}/{} bytes accepted", bytes.len());
        }
        // Transitions are length-delimited inside a request: a truncated request fails to
        // decode or holds only the complete leading transitions, never a partial one.
        let both = [msg.clone(), msg];
        let req = pb::InsertRequest { seq: 9, transitions: both.to_vec() }.encode_to_vec();
        for len in 0..req.len() {
            if let Ok(r) = pb::InsertRequest::decode(&req[..len]) {
                prop_assert!(r.transitions.len() < 2);
                prop_assert_eq!(r.transitions.as_slice(), &both[..r.transitions.len()]);
            }
        }
    }
}

/// Writes the seed corpora and the config dictionary of `fuzz/` (run by hand after a wire
/// or config change: `cargo test --release --test decoder_properties -- --ignored`).
#[test]
#[ignore]
fn write_fuzz_seeds() {
    use proptest::test_runner::TestRunner;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds");
    let write = |target: &str, name: String, bytes: &[u8]| {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), bytes).unwrap();
    };
    let mut runner = TestRunner::deterministic();
    for i in 0..8 {
        let first = frame().new_tree(&mut runner).unwrap().current();
        let steps = episode_steps().new_tree(&mut runner).unwrap().current();
        let ts = transitions(i, first, steps);
        write(
            "transition_bytes",
            format!("request_{i}.bin"),
            &encoded_request(&ts),
        );
        write(
            "transition_bytes",
            format!("full_{i}.bin"),
            &wire::encode_transition(&ts[0], false).encode_to_vec(),
        );
        write(
            "transition_bytes",
            format!("batch_{i}.bin"),
            &wire::encode_batch(&ts).encode_to_vec(),
        );
        let tree = octree().new_tree(&mut runner).unwrap().current();
        write("octree_decode", format!("f16_{i}.bin"), &tree.encode());
        write(
            "octree_decode",
            format!("f32_{i}.bin"),
            &tree.encode_with(Precision::F32),
        );
    }
    let default = toml::to_string(&TrainConfig::default()).unwrap();
    write("config_parse", "default.toml".into(), default.as_bytes());
    write("config_parse", "empty.toml".into(), b"");
    for entry in std::fs::read_dir(root.join("../../configs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            write(
                "config_parse",
                format!("configs_{name}"),
                &std::fs::read(&path).unwrap(),
            );
        }
    }
    // Every table and key name of the config, for libFuzzer's -dict.
    let mut words: Vec<String> = default
        .lines()
        .filter_map(|l| {
            l.strip_prefix('[')
                .map(|s| s.trim_end_matches(']').to_string())
                .or_else(|| l.split_once(" = ").map(|(k, _)| k.to_string()))
        })
        .collect();
    words.extend(["true", "false", "nan", "inf", "=", "[", "]", "\"", "\n"].map(String::from));
    words.sort();
    words.dedup();
    // libFuzzer's dictionary syntax: quoted, with \\, \" and \xNN escapes only.
    let quote = |w: &str| {
        w.replace('\\', "\\\\")
            .replace('"', "\\\"")
            .replace('\n', "\\x0A")
    };
    let dict: String = words
        .iter()
        .map(|w| format!("\"{}\"\n", quote(w)))
        .collect();
    std::fs::write(root.join("../config.dict"), dict).unwrap();
}

/// A frame reference after a transition at step u32::MAX has no predecessor to resolve:
/// MISSING_FRAMES. (Found by `fuzz/transition_fields`: the predecessor's `step + 1`
/// overflows there, a panic in builds with overflow checks, e.g. `cargo test` without
/// `--release`.)
#[test]
fn reference_after_the_last_step_is_missing_frames() {
    let mut rng = proptest::test_runner::TestRunner::deterministic();
    let first = frame().new_tree(&mut rng).unwrap().current();
    let steps = episode_steps().new_tree(&mut rng).unwrap().current();
    let mut t = transitions(5, first, steps).remove(0);
    t.step = u32::MAX;
    let mut dec = TransitionDecoder::new();
    dec.decode(&wire::encode_transition(&t, false)).unwrap();
    let mut next = wire::encode_transition(&t, true);
    next.step = 3;
    let e = dec.decode(&next).unwrap_err();
    assert_eq!(e.reason, wire::RejectReason::MissingFrames, "{e}");
}
