//! The conventions operators' tools expect, answered by real clients: the standard health
//! service (`grpc.health.v1`, as Kubernetes' gRPC probes and `replay health` ask it), server
//! reflection (as grpcurl lists the services without the `.proto` files) and a Prometheus
//! scrape of `/metrics`.

mod support;

use std::process::Command;

use support::*;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
use tonic_reflection::pb::v1::ServerReflectionRequest;

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// `GET /metrics` over plain HTTP/1.1, as Prometheus scrapes: the response's head and body.
fn scrape(addr: &str) -> (String, String) {
    use std::io::{Read, Write};
    let mut tcp = std::net::TcpStream::connect(addr).unwrap();
    write!(
        tcp,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    tcp.read_to_string(&mut reply).unwrap();
    let (head, body) = reply.split_once("\r\n\r\n").unwrap();
    (head.to_string(), body.to_string())
}

#[test]
fn health_answers_serving_and_reflection_lists_the_services() {
    let metrics = format!("127.0.0.1:{}", free_port());
    let server = Server::start(
        "grpc",
        &unique("health"),
        free_port(),
        &["--metrics-listen", &metrics, "--capacity", "777"],
    );
    let endpoint = server.endpoint.clone();
    runtime().block_on(async {
        let channel = transport::grpc::channel(&endpoint).unwrap();
        let mut health = HealthClient::new(channel.clone());
        for service in ["", "lunar_grasp.v1.Replay"] {
            let status = health
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .unwrap()
                .into_inner()
                .status();
            assert_eq!(status, ServingStatus::Serving, "{service:?}");
        }
        let unknown = health
            .check(HealthCheckRequest {
                service: "no.such.Service".into(),
            })
            .await
            .unwrap_err();
        assert_eq!(unknown.code(), tonic::Code::NotFound);

        let mut reflection = ServerReflectionClient::new(channel);
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut replies = reflection
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .unwrap()
            .into_inner();
        let Some(MessageResponse::ListServicesResponse(list)) =
            replies.message().await.unwrap().unwrap().message_response
        else {
            panic!("no service list");
        };
        let names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
        for want in [
            "lunar_grasp.v1.Replay",
            "lunar_grasp.v1.Weights",
            "lunar_grasp.v1.TrainingStatusService",
            "grpc.health.v1.Health",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
        }
        // A service's full description comes with it (what grpcurl `describe` shows).
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::FileContainingSymbol(
                "lunar_grasp.v1.Replay".into(),
            )),
        };
        let mut replies = reflection
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .unwrap()
            .into_inner();
        let reply = replies.message().await.unwrap().unwrap().message_response;
        assert!(
            matches!(reply, Some(MessageResponse::FileDescriptorResponse(ref f)) if !f.file_descriptor_proto.is_empty()),
            "{reply:?}"
        );
    });

    // Prometheus: the service's values under their documented names.
    let (head, body) = scrape(&metrics);
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.to_lowercase()
            .contains("content-type: application/openmetrics-text"),
        "{head}"
    );
    for line in [
        "lunar_grasp_replay_capacity 777.0",
        "lunar_grasp_replay_size 0.0",
        "lunar_grasp_replay_inserted_total 0",
        "# EOF",
    ] {
        assert!(body.lines().any(|l| l == line), "no `{line}` in:\n{body}");
    }

    // The containers' healthcheck: `replay health` exits 0 here, non-zero where none serves.
    let probe = |addr: &str| {
        Command::new(env!("CARGO_BIN_EXE_replay"))
            .args(["health", "--addr", addr, "--timeout-s", "3"])
            .output()
            .unwrap()
    };
    let up = probe(&endpoint);
    assert!(up.status.success(), "{up:?}");
    let down = probe(&format!("http://127.0.0.1:{}", free_port()));
    assert!(!down.status.success());
    assert!(!String::from_utf8_lossy(&down.stderr).is_empty());
}
