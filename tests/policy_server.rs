//! `actor serve-policy` as a robot meets it (multi-process): the simulator actor's recorded
//! frames (`actor record`) replayed through the server give exactly its actions, for the octree
//! policy and for the perception network's; every malformed request is refused naming its field
//! (INVALID_ARGUMENT, or FAILED_PRECONDITION for a frame without points) and counted, with the
//! server answering on unchanged; the robot role's token is required; health needs no token.

mod support;

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use actor::record::RecordedFrame;
use proto::v1 as pb;
use support::{binary, run_bounded, wait_until, PATIENCE};
use tonic::{Code, Request};

struct Server {
    child: Child,
    addr: SocketAddr,
    metrics: SocketAddr,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_addr() -> SocketAddr {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
}

fn run(cmd: &mut Command) {
    let out = cmd.output().expect("spawn");
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A freshly initialised export of `config`'s policy, its episodes recorded, and the server.
fn start(config: &str, dir: &Path) -> (Server, Vec<Recorded>) {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join(config);
    let export = dir.join("policy.safetensors");
    run(Command::new(binary("learner"))
        .args(["init-policy", "--seed", "1", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&export));
    let frames = dir.join("frames");
    run(Command::new(binary("actor"))
        .arg("--config")
        .arg(&config)
        .args([
            "record",
            "--episodes",
            "2",
            "--steps",
            "8",
            "--seed",
            "4200",
            "--checkpoint",
        ])
        .arg(&export)
        .arg("--out")
        .arg(&frames));
    std::fs::write(dir.join("robot.token"), "robot-token-0123456789abcdef").unwrap();
    std::fs::write(dir.join("actor.token"), "actor-token-0123456789abcdef").unwrap();
    let (addr, metrics) = (free_addr(), free_addr());
    let child = Command::new(binary("actor"))
        .arg("--config")
        .arg(&config)
        .arg("serve-policy")
        .arg("--checkpoint")
        .arg(&export)
        .args([
            "--listen",
            &addr.to_string(),
            "--metrics-listen",
            &metrics.to_string(),
        ])
        .env("LUNAR_GRASP_ROBOT_TOKEN_FILE", dir.join("robot.token"))
        .env("LUNAR_GRASP_ACTOR_TOKEN_FILE", dir.join("actor.token"))
        .env_remove("LUNAR_GRASP_TOKEN")
        .env_remove("LUNAR_GRASP_TOKEN_FILE")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("server.log")).unwrap())
        .spawn()
        .expect("spawn serve-policy");
    let server = Server {
        child,
        addr,
        metrics,
    };
    wait_until("the policy server to listen", PATIENCE, || {
        std::net::TcpStream::connect(addr).is_ok()
    });
    (server, read_frames(&frames))
}

fn read_frames(dir: &Path) -> Vec<Recorded> {
    let f32s = |name: &str| -> Vec<f32> {
        std::fs::read(dir.join(name))
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    std::fs::read_to_string(dir.join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let f: RecordedFrame = serde_json::from_str(l).unwrap();
            let (d, c) = (f32s(&f.depth), f32s(&f.color));
            (f, d, c)
        })
        .collect()
}

/// A recorded frame with its depth and colour images.
type Recorded = (RecordedFrame, Vec<f32>, Vec<f32>);
/// Adds the bearer token, if any.
type Intercept = Box<dyn FnMut(Request<()>) -> Result<Request<()>, tonic::Status> + Send>;
type Client = pb::policy_client::PolicyClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Intercept>,
>;

async fn client(addr: SocketAddr, token: Option<&str>) -> Client {
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let header: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>> =
        token.map(|t| format!("Bearer {t}").parse().unwrap());
    let intercept: Intercept = Box::new(move |mut r: Request<()>| {
        if let Some(h) = &header {
            r.metadata_mut().insert("authorization", h.clone());
        }
        Ok(r)
    });
    pb::policy_client::PolicyClient::with_interceptor(channel, intercept)
        .max_encoding_message_size(64 << 20)
}

async fn replay_all(c: &mut Client, frames: &[Recorded]) -> usize {
    let mut checked = 0;
    for (f, depth, color) in frames {
        if f.step == 0 {
            c.reset(pb::ResetRequest {
                session_id: f.session.clone(),
            })
            .await
            .unwrap();
        }
        let reply = c.act(f.request(depth, color)).await.unwrap().into_inner();
        let action = reply.action.unwrap();
        assert_eq!(
            action.raw,
            f.action.to_vec(),
            "{} step {}",
            f.session,
            f.step
        );
        let stack = if f.step == 0 {
            pb::StackState::Started
        } else {
            pb::StackState::Continued
        };
        assert_eq!(reply.stack, stack as i32);
        checked += 1;
    }
    checked
}

fn scrape(addr: SocketAddr) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.write_all(b"GET /metrics HTTP/1.0\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    text
}

fn scratch(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("lg-policy-{name}-{}", std::process::id()))
}

#[test]
fn octree_policy_served_like_the_simulator_actor_and_bad_input_refused_by_name() {
    let dir = scratch("octree");
    let (server, frames) = start("configs/octree_e2e.toml", &dir);
    assert!(frames.len() >= 4, "{} frames", frames.len());
    run_bounded(PATIENCE * 4, async {
        let mut robot = client(server.addr, Some("robot-token-0123456789abcdef")).await;
        assert_eq!(replay_all(&mut robot, &frames).await, frames.len());

        let (good, depth, color) = &frames[1];
        let ok = good.request(depth, color);
        let mut cases: Vec<(&str, pb::ActRequest, Code)> = Vec::new();
        let mut r = ok.clone();
        r.depth = None;
        cases.push(("depth: missing", r, Code::InvalidArgument));
        let mut r = ok.clone();
        r.depth.as_mut().unwrap().height -= 1;
        cases.push(("depth.f32_m:", r, Code::InvalidArgument));
        let mut r = ok.clone();
        r.camera_pose.as_mut().unwrap().qw += 0.5;
        cases.push((
            "camera_pose: the quaternion's norm",
            r,
            Code::InvalidArgument,
        ));
        let mut r = ok.clone();
        r.joint_positions.truncate(6);
        cases.push(("joint_positions: 6 values", r, Code::InvalidArgument));
        let mut r = ok.clone();
        r.gripper = 0;
        cases.push(("gripper:", r, Code::InvalidArgument));
        let mut r = ok.clone();
        r.session_id.clear();
        cases.push(("session_id:", r, Code::InvalidArgument));
        let mut r = ok.clone();
        r.depth.as_mut().unwrap().data = Some(pb::depth_image::Data::U16Mm(
            vec![0u8; 2 * (good.width * good.height) as usize].into(),
        ));
        cases.push((
            "no depth point inside the observation volume",
            r,
            Code::FailedPrecondition,
        ));
        let mut r = ok.clone();
        r.intrinsics.as_mut().unwrap().fx = -1.0;
        cases.push(("intrinsics.fx:", r, Code::InvalidArgument));
        for (want, req, code) in cases {
            let e = robot.act(req).await.unwrap_err();
            assert_eq!(e.code(), code, "{want}: {e:?}");
            assert!(
                e.message().starts_with(want) || e.message().contains(want),
                "{want}: {}",
                e.message()
            );
        }
        // The server answers on as before: the whole replay again, identical.
        assert_eq!(replay_all(&mut robot, &frames).await, frames.len());
        let d = robot
            .describe(pb::DescribeRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!((d.observation.as_str(), d.joints), ("octree", 7));

        // Access control: no token, another role's token.
        let mut anyone = client(server.addr, None).await;
        assert_eq!(
            anyone.act(ok.clone()).await.unwrap_err().code(),
            Code::Unauthenticated
        );
        let mut actor = client(server.addr, Some("actor-token-0123456789abcdef")).await;
        assert_eq!(
            actor.act(ok.clone()).await.unwrap_err().code(),
            Code::PermissionDenied
        );
        // Health answers without a token.
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let health = tonic_health::pb::health_client::HealthClient::new(channel)
            .check(tonic_health::pb::HealthCheckRequest {
                service: "lunar_grasp.v1.Policy".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            health.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
    });
    let metrics = scrape(server.metrics);
    let acts = 2 * frames.len();
    assert!(
        metrics.contains(&format!("lunar_grasp_policy_acts_total {acts}")),
        "{metrics}"
    );
    assert!(
        metrics.contains("lunar_grasp_policy_refused_total{reason=\"bad_field\"} 7"),
        "{metrics}"
    );
    assert!(
        metrics.contains("lunar_grasp_policy_refused_total{reason=\"no_points\"} 1"),
        "{metrics}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn perception_network_policy_served_like_the_simulator_actor() {
    let dir = scratch("vision-fast");
    let (server, frames) = start("configs/vision_fast.toml", &dir);
    run_bounded(PATIENCE * 4, async {
        let mut robot = client(server.addr, Some("robot-token-0123456789abcdef")).await;
        assert_eq!(replay_all(&mut robot, &frames).await, frames.len());
        let d = robot
            .describe(pb::DescribeRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(d.observation, "estimated_state");
    });
    let _ = std::fs::remove_dir_all(&dir);
}
