//! Multi-process: the `replay` binary under bad input. Garbage and truncated gRPC messages
//! get an error status and the service stays up; a thousand bad requests in a row are counted
//! and leave nothing behind (no stored item, waiter or connection) and good requests served in
//! full; each kind of invalid transition is rejected with the gRPC status code of its reason
//! and a message naming the field, and nothing stored is lost. Loopback only, seeded, bounded
//! in time (a hang guard).

mod support;

use std::time::Duration;

use prost::Message;
use proto::v1 as pb;
use support::cases::bad_cases;
use support::{
    grpc_frame, replay_client, run_bounded, RawConnection, ReplayProcess, Rng, PATIENCE,
};
use tonic::transport::Channel;
use types::obs::Transition;
use types::synthetic::SyntheticActor;
use types::wire::{self, RejectReason};

const INSERT: &str = "/lunar_grasp.v1.Replay/Insert";
const SAMPLE: &str = "/lunar_grasp.v1.Replay/Sample";
const SAMPLE_STREAM: &str = "/lunar_grasp.v1.Replay/SampleStream";
const INFO: &str = "/lunar_grasp.v1.Replay/Info";
const CHECKPOINT: &str = "/lunar_grasp.v1.Replay/Checkpoint";
const PUBLISH: &str = "/lunar_grasp.v1.Weights/Publish";
const STATUS_UPDATE: &str = "/lunar_grasp.v1.TrainingStatusService/Update";

type Client = pb::replay_client::ReplayClient<Channel>;

/// Whether `bytes` fails to decode as the request message of `path` (only such bodies are
/// garbage to that endpoint: random bytes occasionally form a valid message).
fn undecodable(path: &str, bytes: &[u8]) -> bool {
    match path {
        INSERT => pb::InsertRequest::decode(bytes).is_err(),
        SAMPLE | SAMPLE_STREAM => pb::SampleRequest::decode(bytes).is_err(),
        INFO => pb::InfoRequest::decode(bytes).is_err(),
        CHECKPOINT => pb::CheckpointRequest::decode(bytes).is_err(),
        PUBLISH => pb::PolicyWeights::decode(bytes).is_err(),
        STATUS_UPDATE => pb::TrainingStatus::decode(bytes).is_err(),
        _ => unreachable!("{path}"),
    }
}

fn good_transitions(actor_id: u32, n: usize) -> Vec<Transition> {
    let mut actor = SyntheticActor::new(actor_id, 11, 40, 25);
    (0..n).map(|_| actor.next_transition()).collect()
}

use support::insert_request as request;

/// Sends `requests` on one insert stream and returns the responses (or the stream's status).
async fn insert(
    client: &mut Client,
    requests: Vec<pb::InsertRequest>,
) -> Result<Vec<pb::InsertResponse>, tonic::Status> {
    let mut stream = client
        .insert(tokio_stream::iter(requests))
        .await?
        .into_inner();
    let mut out = Vec::new();
    while let Some(r) = stream.message().await? {
        out.push(r);
    }
    Ok(out)
}

async fn size(client: &mut Client) -> u64 {
    client
        .info(pb::InfoRequest {})
        .await
        .expect("info")
        .into_inner()
        .size
}

/// Good traffic: `data` in insert requests of 10 transitions on one stream, then as many
/// samples of 32 as requests.
async fn good_round(client: &mut Client, data: &[Transition]) {
    let requests = data
        .chunks(10)
        .enumerate()
        .map(|(i, c)| request(i as u64, c))
        .collect();
    let acks = insert(client, requests).await.expect("good inserts");
    assert!(
        acks.iter().all(|a| a.rejections.is_empty()),
        "good transitions rejected"
    );
    for i in 0..acks.len() as u64 {
        let r = pb::SampleRequest {
            batch_size: 32,
            timeout_ms: PATIENCE.as_millis() as u32,
            request_id: i,
            ..Default::default()
        };
        let batch = client
            .sample(r)
            .await
            .expect("sample")
            .into_inner()
            .batch
            .expect("batch");
        assert_eq!(wire::decode_batch(&batch).expect("valid batch").len(), 32);
    }
}

/// Open descriptors (sockets included) of process `pid`.
fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count())
}

/// Raw bodies that must all fail, for every endpoint: garbage payloads in correct frames,
/// truncated frames, bad framing.
fn bad_bodies(path: &str, rng: &mut Rng, valid: &[u8], garbage: usize) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    while out.len() < garbage {
        let len = 1 + rng.below(300);
        let bytes = rng.bytes(len);
        if undecodable(path, &bytes) {
            out.push((format!("garbage of {len} bytes"), grpc_frame(&bytes)));
        }
    }
    let framed = grpc_frame(valid);
    // The frame announces the whole message, the stream ends early.
    out.push((
        "frame cut in half".into(),
        framed[..framed.len() / 2 + 3].to_vec(),
    ));
    out.push((
        "frame without its last byte".into(),
        framed[..framed.len() - 1].to_vec(),
    ));
    out.push(("3 of 5 header bytes".into(), vec![0, 0, 0]));
    if path != INSERT {
        // No message at all (an empty client stream is a valid, empty insert stream).
        out.push(("empty body".into(), Vec::new()));
    }
    // A correct frame around a truncated message.
    for cut in [1, valid.len() / 3, valid.len() / 2, valid.len() - 1] {
        if cut > 0 && undecodable(path, &valid[..cut]) {
            out.push((
                format!("message cut at {cut}/{}", valid.len()),
                grpc_frame(&valid[..cut]),
            ));
        }
    }
    let mut compressed = framed.clone();
    compressed[0] = 1;
    out.push(("compressed flag without grpc-encoding".into(), compressed));
    let mut flag = framed.clone();
    flag[0] = 7;
    out.push(("invalid compression flag".into(), flag));
    out.push((
        "length 4 GiB".into(),
        [
            &[0u8, 0xFF, 0xFF, 0xFF, 0xFF][..],
            &valid[..valid.len().min(16)],
        ]
        .concat(),
    ));
    out
}

#[test]
fn garbage_and_truncated_grpc_messages_get_error_status() {
    let mut service = ReplayProcess::start("garbage", 64);
    let endpoint = service.endpoint();
    let addr = service.addr;
    run_bounded(2 * PATIENCE, async move {
        let mut client = replay_client(endpoint).await;
        insert(&mut client, vec![request(0, &good_transitions(1, 20))])
            .await
            .unwrap();
        let stored = size(&mut client).await;
        assert_eq!(stored, 20);

        let valid_insert = request(1, &good_transitions(2, 3)).encode_to_vec();
        let valid_sample = pb::SampleRequest {
            batch_size: 4,
            timeout_ms: 1000,
            request_id: 1,
            ..Default::default()
        }
        .encode_to_vec();
        let valid_status = pb::TrainingStatus {
            global_env_steps: 5,
            run_id: "r".into(),
            ..Default::default()
        }
        .encode_to_vec();
        let valid_weights = pb::PolicyWeights {
            version: 1,
            num_timesteps: 2,
            safetensors: types::synthetic::policy_export(64, 1).into(),
            curriculum: None,
        }
        .encode_to_vec();
        let valid_checkpoint = pb::CheckpointRequest {
            dir: "/nonexistent/x".into(),
        }
        .encode_to_vec();
        let cases = [
            (INSERT, valid_insert),
            (SAMPLE, valid_sample.clone()),
            (SAMPLE_STREAM, valid_sample),
            (CHECKPOINT, valid_checkpoint),
            (PUBLISH, valid_weights),
            (STATUS_UPDATE, valid_status),
        ];
        let mut rng = Rng(2024);
        let mut conn = RawConnection::connect(addr).await;
        let mut calls = 0;
        for (path, valid) in &cases {
            for (what, body) in bad_bodies(path, &mut rng, valid, 25) {
                let reply = tokio::time::timeout(PATIENCE, conn.call(path, body))
                    .await
                    .unwrap_or_else(|_| panic!("{path}, {what}: no answer"))
                    .unwrap_or_else(|e| panic!("{path}, {what}: HTTP/2 error {e}"));
                assert!(reply.is_error(), "{path}, {what}: accepted ({reply:?})");
                if what.starts_with("garbage") || what.starts_with("message cut") {
                    // A whole frame that does not parse: the sender's fault.
                    assert_eq!(
                        reply.grpc_status,
                        Some(tonic::Code::InvalidArgument as i32),
                        "{path}, {what}: {reply:?}"
                    );
                }
                calls += 1;
            }
        }
        // Garbage that is not HTTP/2 at all, on fresh connections.
        for len in [1, 24, 1000] {
            use tokio::io::{AsyncReadExt, AsyncWriteExt};
            let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
            let _ = tcp.write_all(&rng.bytes(len)).await;
            let mut sink = Vec::new();
            let _ = tokio::time::timeout(Duration::from_secs(2), tcp.read_to_end(&mut sink)).await;
        }
        // The service is up, on the old and on new connections, and lost nothing.
        let info = conn.call(INFO, grpc_frame(&[])).await.expect("raw info");
        assert!(!info.is_error(), "{info:?}");
        assert_eq!(
            size(&mut replay_client(format!("http://{addr}")).await).await,
            stored
        );
        eprintln!("{calls} bad raw calls answered with an error status");
    });
    service.assert_alive();
}

#[test]
fn a_thousand_bad_requests_are_counted_and_leave_nothing_behind() {
    let mut service = ReplayProcess::start("flood", 64);
    let (endpoint, addr, pid) = (service.endpoint(), service.addr, service.pid());
    run_bounded(2 * PATIENCE, async move {
        let mut client = replay_client(endpoint).await;
        let data = good_transitions(1, 1000);
        good_round(&mut client, &data).await;
        let before = client.info(pb::InfoRequest {}).await.unwrap().into_inner();
        let fds = open_fds(pid);

        let mut rng = Rng(99);
        let mut conn = RawConnection::connect(addr).await;
        let valid = request(0, &data[..2]).encode_to_vec();
        let mut raw = 0;
        while raw < 600 {
            let path = [INSERT, SAMPLE][raw % 2];
            let body = if raw % 3 == 0 {
                grpc_frame(&valid[..valid.len() / 2])
            } else {
                let len = 1 + rng.below(200);
                let b = rng.bytes(len);
                if !undecodable(path, &b) {
                    continue;
                }
                grpc_frame(&b)
            };
            let reply = conn.call(path, body).await.expect("raw call");
            assert!(reply.is_error(), "bad request {raw} accepted: {reply:?}");
            raw += 1;
        }
        // The service holds the raw connection's socket while it is open.
        let during = open_fds(pid);
        assert!(during > fds, "descriptors: {fds} before, {during} during");
        drop(conn);
        // 400 requests of invalid transitions in a row on one insert stream.
        let mut bad = wire::encode_transition(&data[0], false);
        bad.reward = f32::NAN;
        let requests = (0..400)
            .map(|seq| pb::InsertRequest {
                seq,
                transitions: vec![bad.clone()],
            })
            .collect();
        let acks = insert(&mut client, requests)
            .await
            .expect("stream of rejected transitions");
        assert_eq!(acks.len(), 400);
        assert!(acks.iter().all(|a| a.rejections.len() == 1));

        // Counted, nothing stored, nobody left waiting on the rate limiter.
        let after = client.info(pb::InfoRequest {}).await.unwrap().into_inner();
        assert_eq!(after.total_rejected, before.total_rejected + 400);
        let non_finite = |i: &pb::ReplayStats| {
            i.rejected_by_reason
                .get(RejectReason::NonFinite.as_str_name())
                .copied()
                .unwrap_or(0)
        };
        assert_eq!(non_finite(&after), non_finite(&before) + 400);
        assert_eq!(
            (after.size, after.total_inserted),
            (before.size, before.total_inserted)
        );
        let limiter = after.rate_limiter.unwrap_or_default();
        assert_eq!((limiter.blocked_inserts, limiter.blocked_samples), (0, 0));
        // The raw connection and its 600 streams are released (the hang guard: the bound).
        while open_fds(pid) > fds {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        // New good traffic is served in full and stored.
        good_round(&mut client, &good_transitions(2, 1000)).await;
        let info = client.info(pb::InfoRequest {}).await.unwrap().into_inner();
        assert_eq!(
            (info.size, info.total_inserted, info.total_rejected),
            (
                before.size + 1000,
                before.total_inserted + 1000,
                after.total_rejected
            )
        );
    });
    service.assert_alive();
}

#[test]
fn bad_transitions_are_rejected_by_name_and_nothing_stored_is_lost() {
    let mut service = ReplayProcess::start("transitions", 1);
    let endpoint = service.endpoint();
    run_bounded(2 * PATIENCE, async move {
        let mut client = replay_client(endpoint).await;
        let good = good_transitions(1, 60);
        insert(&mut client, vec![request(0, &good[..50])])
            .await
            .unwrap();
        assert_eq!(size(&mut client).await, 50);

        let cases = bad_cases();
        let base = wire::encode_transition(&good[50], false);
        let requests = cases
            .iter()
            .enumerate()
            .map(|(i, (_, mutate, _, _))| {
                let mut t = base.clone();
                mutate(&mut t);
                pb::InsertRequest {
                    seq: i as u64,
                    transitions: vec![t],
                }
            })
            .collect();
        let acks = insert(&mut client, requests).await.expect("insert stream");
        assert_eq!(acks.len(), cases.len());
        for ((name, _, reason, fragment), ack) in cases.iter().zip(&acks) {
            let [r] = ack.rejections.as_slice() else {
                panic!("{name}: expected one rejection, got {ack:?}")
            };
            assert_eq!(r.index, 0, "{name}");
            assert_eq!(r.reason, *reason as i32, "{name}: {}", r.message);
            assert_eq!(
                r.code,
                transport::grpc::reason_code(*reason) as i32,
                "{name}"
            );
            assert!(
                r.message.contains(fragment),
                "{name}: message {:?} does not name {fragment:?}",
                r.message
            );
        }
        assert_eq!(
            size(&mut client).await,
            50,
            "a rejected transition changed the table"
        );

        // Good neighbours of a bad transition in one request are stored.
        let mut mixed = request(100, &good[50..53]);
        mixed.transitions[1].action.clear();
        let ack = insert(&mut client, vec![mixed]).await.unwrap().remove(0);
        assert_eq!(
            ack.rejections.iter().map(|r| r.index).collect::<Vec<_>>(),
            vec![1]
        );
        assert_eq!(size(&mut client).await, 52);

        // A message over the service's 1 MiB limit ends the stream with a status naming it.
        let mut big = base.clone();
        let cloud = pb::PointCloudFrame {
            xyz: vec![0u8; 12 * 100_000].into(),
            rgb: Default::default(),
        };
        big.next_frame.as_mut().unwrap().visual = Some(pb::frame::Visual::Points(cloud));
        let huge = pb::InsertRequest {
            seq: 200,
            transitions: vec![big],
        };
        assert!(huge.encoded_len() > 1 << 20);
        let status = insert(&mut client, vec![huge])
            .await
            .expect_err("oversized message accepted");
        assert_eq!(status.code(), tonic::Code::OutOfRange, "{status}");
        assert!(status.message().contains("too large"), "{status}");

        let info = client.info(pb::InfoRequest {}).await.unwrap().into_inner();
        assert_eq!(info.size, 52);
        assert_eq!(info.total_rejected, cases.len() as u64 + 1);
        for reason in [
            RejectReason::BadShape,
            RejectReason::NonFinite,
            RejectReason::UnknownVersion,
            RejectReason::Oversized,
            RejectReason::MissingFrames,
        ] {
            let expected = cases.iter().filter(|c| c.2 == reason).count() as u64
                + (reason == RejectReason::BadShape) as u64;
            assert_eq!(
                info.rejected_by_reason.get(reason.as_str_name()).copied(),
                Some(expected),
                "{reason:?}"
            );
        }
        // What is stored is exactly what was accepted: every sampled transition is one of the good ones.
        let stored: Vec<&Transition> = good[..50].iter().chain([&good[50], &good[52]]).collect();
        for i in 0..5 {
            let r = pb::SampleRequest {
                batch_size: 64,
                timeout_ms: PATIENCE.as_millis() as u32,
                request_id: i,
                ..Default::default()
            };
            let batch = client.sample(r).await.unwrap().into_inner().batch.unwrap();
            for t in wire::decode_batch(&batch).unwrap() {
                assert!(
                    stored.contains(&&t),
                    "sampled a transition that was never accepted: actor {} step {}",
                    t.actor_id,
                    t.step
                );
            }
        }
    });
    service.assert_alive();
}
