//! `actor bench-serve`: the policy server's latency per `Act` as a robot sees it — the server
//! on loopback, frames the simulator rendered (the training camera's, with colour as f32), sent
//! one after another by a gRPC client in the same process — with the server's stages broken
//! down. Pin it to one core for the one-core figure: `taskset -c 0 actor … bench-serve`.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use proto::v1 as pb;
use serde_json::json;
use transport::grpc::server::Security;
use types::config::env::EvalProtocol;
use types::config::train::TrainConfig;
use types::stats::{mean, percentile};

use super::engine::{PolicyEngine, SessionLimits};
use crate::env::{clip_action, GraspEnv};
use crate::record::capture;
use crate::run::ActingPolicy;

/// Episodes the bench renders its frames from (sessions), each `FRAMES_PER_EPISODE` long.
const EPISODES: u64 = 4;
const FRAMES_PER_EPISODE: u32 = 10;

/// `requests` Acts (after `warmup` unmeasured ones) against a server of `checkpoint`; `camera`:
/// frames of another resolution (width, height; the same field of view), which the server
/// resamples to the training camera's.
pub fn bench(
    cfg: &TrainConfig,
    checkpoint: &Path,
    requests: usize,
    warmup: usize,
    seed: u64,
    camera: Option<(usize, usize)>,
) -> Result<serde_json::Value> {
    tch::set_num_threads(1);
    let limits = SessionLimits {
        max_sessions: 64,
        max_frame_age: std::time::Duration::from_secs(3600),
    };
    let engine = PolicyEngine::new(cfg, checkpoint, limits)?;
    let frames = render_requests(cfg, checkpoint, seed, camera)?;
    let bytes = frames
        .iter()
        .map(prost::Message::encoded_len)
        .sum::<usize>()
        / frames.len();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(super::serve_on(
            engine,
            Security::default(),
            listener,
            None,
            async {
                let _ = stop_rx.await;
            },
        ));
        let mut client = pb::policy_client::PolicyClient::connect(format!("http://{addr}"))
            .await
            .context("connecting to the bench's server")?
            .max_encoding_message_size(super::MAX_REQUEST_BYTES);
        let (mut round_trip, mut server_ms) = (Vec::new(), Vec::new());
        let mut stages: Vec<pb::StageTimings> = Vec::new();
        for i in 0..warmup + requests {
            let req = frames[i % frames.len()].clone();
            let start = Instant::now();
            let reply = client.act(req).await?.into_inner();
            let rtt = start.elapsed().as_secs_f64() * 1e3;
            if i >= warmup {
                round_trip.push(rtt);
                let t = reply.timings.unwrap_or_default();
                server_ms.push(t.total_ms);
                stages.push(t);
            }
        }
        let _ = stop_tx.send(());
        server.await??;
        let stage = |f: fn(&pb::StageTimings) -> f64| {
            let v: Vec<f64> = stages.iter().map(f).collect();
            json!({ "p50": percentile(&v, 50.0), "p99": percentile(&v, 99.0), "mean": mean(&v) })
        };
        Ok(json!({
            "observation": format!("{:?}", cfg.env.vision.observation).to_lowercase(),
            "requests": requests,
            "camera": frames.first().and_then(|f| f.depth.as_ref()).map(|d| format!("{}x{}", d.width, d.height)),
            "distinct_frames": frames.len(),
            "request_bytes": bytes,
            "round_trip_ms": {
                "p50": percentile(&round_trip, 50.0),
                "p99": percentile(&round_trip, 99.0),
                "mean": mean(&round_trip),
            },
            "server_ms": { "p50": percentile(&server_ms, 50.0), "p99": percentile(&server_ms, 99.0) },
            "stages_ms": {
                "decode": stage(|t| t.decode_ms),
                "resample": stage(|t| t.resample_ms),
                "cloud": stage(|t| t.cloud_ms),
                "normals": stage(|t| t.normals_ms),
                "octree": stage(|t| t.octree_ms),
                "points": stage(|t| t.points_ms),
                "perception": stage(|t| t.perception_ms),
                "policy": stage(|t| t.policy_ms),
            },
            "cpus_allowed": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        }))
    })
}

/// The requests of `EPISODES` episodes of the policy in the simulator (one session each).
fn render_requests(
    cfg: &TrainConfig,
    checkpoint: &Path,
    seed: u64,
    camera: Option<(usize, usize)>,
) -> Result<Vec<pb::ActRequest>> {
    let mut policy = ActingPolicy::for_run(cfg, seed, 0.0)?;
    policy.load_file(checkpoint)?;
    let mut env_cfg = cfg.env.clone();
    if let Some((w, h)) = camera {
        (env_cfg.vision.width, env_cfg.vision.height) = (w, h);
    }
    let mut env = GraspEnv::new(env_cfg, seed)?;
    env.set_evaluation(Some(EvalProtocol::Final));
    let mut out = Vec::new();
    for e in 0..EPISODES {
        env.reset(Some(seed + e));
        for step in 0..FRAMES_PER_EPISODE {
            let action = clip_action(policy.act(env.observation(), true)?);
            let (frame, depth, color) =
                capture(&mut env, "bench", action, format!("bench-{e}"), step);
            out.push(frame.request(&depth, &color));
            let r = env.step(action);
            if r.terminated || r.truncated {
                break;
            }
        }
    }
    Ok(out)
}
