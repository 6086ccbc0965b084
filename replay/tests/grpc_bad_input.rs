//! Bad input over gRPC: each kind is rejected with a status naming the problem, nothing
//! bad is stored, nothing stored is lost, the service keeps serving.

mod support;

use std::time::Duration;

use proto::v1 as pb;
use support::*;
use tokio_stream::StreamExt;
use transport::grpc::{GrpcReplayAdmin, GrpcTransitionSink};
use transport::TransitionSink;
use types::wire::{encode_transition, RejectReason};

fn server_with_small_messages() -> Server {
    server_with(&[])
}

fn server_with(extra: &[&str]) -> Server {
    let dir = temp_dir("cfg");
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        "[replay]\nmax_message_mib = 1\nmin_size_to_sample = 20\nsamples_per_insert = 0.0\n",
    )
    .unwrap();
    let mut args = vec!["--config", cfg.to_str().unwrap()];
    args.extend_from_slice(extra);
    Server::start("grpc", &unique("bad"), free_port(), &args)
}

fn insert_raw(
    endpoint: &str,
    requests: Vec<pb::InsertRequest>,
) -> Vec<Result<pb::InsertResponse, tonic::Status>> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut client = pb::replay_client::ReplayClient::connect(endpoint.to_string())
            .await
            .unwrap()
            .max_encoding_message_size(64 << 20);
        let mut out = Vec::new();
        let n = requests.len();
        let mut stream = match client.insert(tokio_stream::iter(requests)).await {
            Ok(r) => r.into_inner(),
            Err(s) => return vec![Err(s)],
        };
        while out.len() < n {
            match stream.next().await {
                Some(r) => {
                    let end = r.is_err();
                    out.push(r);
                    if end {
                        break;
                    }
                }
                None => break,
            }
        }
        out
    })
}

#[test]
fn each_bad_transition_is_rejected_with_its_reason_and_code() {
    let server = server_with_small_messages();
    let ts = actor_transitions(5, 3);
    let good = encode_transition(&ts[0], false);
    let mut version = good.clone();
    version.wire_version = 9;
    let mut shape = good.clone();
    shape.action.push(0.0);
    let mut nan = good.clone();
    nan.reward = f32::NAN;
    let mut oversized = good.clone();
    oversized.obs[0].vector = vec![0.0; types::wire::MAX_VECTOR + 1];
    // Step 2 refers to step 1, which the service never received.
    let missing = encode_transition(&ts[2], true);
    let req = pb::InsertRequest {
        seq: 7,
        transitions: vec![good, version, shape, nan, oversized, missing],
    };
    let resp = insert_raw(&server.endpoint, vec![req]).remove(0).unwrap();
    assert_eq!(resp.seq, 7);
    let got: Vec<(u32, i32, i32)> = resp
        .rejections
        .iter()
        .map(|r| (r.index, r.reason, r.code))
        .collect();
    use tonic::Code;
    assert_eq!(
        got,
        vec![
            (
                1,
                RejectReason::UnknownVersion as i32,
                Code::Unimplemented as i32
            ),
            (
                2,
                RejectReason::BadShape as i32,
                Code::InvalidArgument as i32
            ),
            (
                3,
                RejectReason::NonFinite as i32,
                Code::InvalidArgument as i32
            ),
            (
                4,
                RejectReason::Oversized as i32,
                Code::ResourceExhausted as i32
            ),
            (
                5,
                RejectReason::MissingFrames as i32,
                Code::FailedPrecondition as i32
            ),
        ]
    );
    assert!(resp.rejections[0].message.contains("wire_version 9"));
    assert!(resp.rejections[1].message.contains("action"));
    assert!(resp.rejections[2].message.contains("reward"));
    assert!(resp.rejections[3].message.contains("vector"));
    assert_eq!((resp.accepted, resp.rejected), (1, 5));
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let stats = admin.info().unwrap();
    assert_eq!((stats.size, stats.total_rejected), (1, 5));
    assert_eq!(stats.rejected_by_reason["NON_FINITE"], 1);
}

#[test]
fn oversized_message_ends_the_stream_and_keeps_the_buffer() {
    let server = server_with_small_messages();
    let ts = actor_transitions(1, 2);
    let first = pb::InsertRequest {
        seq: 1,
        transitions: vec![encode_transition(&ts[0], false)],
    };
    assert!(insert_raw(&server.endpoint, vec![first]).remove(0).is_ok());
    // 2 MiB of points in one message: above the configured 1 MiB limit.
    let mut big = encode_transition(&ts[1], false);
    big.obs[0].visual = Some(pb::frame::Visual::Points(pb::PointCloudFrame {
        xyz: vec![0u8; 2 << 20].into(),
        rgb: Default::default(),
    }));
    let r = insert_raw(
        &server.endpoint,
        vec![pb::InsertRequest {
            seq: 2,
            transitions: vec![big],
        }],
    );
    let status = r
        .into_iter()
        .find_map(|r| r.err())
        .expect("oversized message must fail the stream");
    assert!(
        matches!(
            status.code(),
            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted | tonic::Code::Internal
        ),
        "{status}"
    );
    assert!(
        status.message().contains("too large") || status.message().contains("limit"),
        "{status}"
    );
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    assert_eq!(admin.info().unwrap().size, 1);
}

#[test]
fn sink_resends_in_full_after_a_rejected_predecessor() {
    let server = server_with(&["--min-size-to-sample", "1"]);
    let mut ts = actor_transitions(2, 8);
    ts[3].reward = f32::NAN;
    let mut sink = GrpcTransitionSink::connect(&server.endpoint).unwrap();
    for t in &ts {
        sink.send(t).unwrap();
    }
    let ack = sink.flush(Duration::from_secs(10)).unwrap();
    // The NaN transition and first attempts of successors that referred to it (MISSING_FRAMES;
    // how many depends on how the sink batched them) count as rejections; the successors
    // are resent in full and stored.
    assert_eq!(ack.accepted, 7);
    assert!((2..=5).contains(&ack.rejected), "{ack:?}");
    assert!(sink.last_error().unwrap().contains("reward"));
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let stats = admin.info().unwrap();
    assert_eq!(stats.size, 7);
    assert_eq!(stats.rejected_by_reason["NON_FINITE"], 1);
    assert!(stats.rejected_by_reason["MISSING_FRAMES"] >= 1);
    let mut learner = transport::grpc::GrpcBatchSource::connect(&server.endpoint).unwrap();
    for t in learner.sample_once(30, Duration::from_secs(5)).unwrap() {
        assert_ne!(t.step, 3);
        assert_eq!(&t, &ts[t.step as usize]);
    }
}
