//! A flood of insert streams through one credential (`replay soak --flood`, and the flood test):
//! each stream leases an actor id of its own and sends the largest requests the service admits
//! (full-size octree frames, both stacks in full, up to the request size) as fast as HTTP/2 flow
//! control lets it, never waiting for an acknowledgement. A refused or ended stream is opened
//! again after a pause, so the flood keeps every place the limits leave it.

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use prost::Message;
use proto::v1 as pb;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use transport::auth::ClientOptions;
use types::synthetic::SyntheticActor;
use types::wire::{self, MAX_LEAVES};

/// What floods.
#[derive(Clone, Debug)]
pub struct FloodConfig {
    pub endpoint: String,
    /// The credential every stream uses.
    pub client: ClientOptions,
    /// Streams kept open (or retried) at once, each on a connection of its own.
    pub streams: usize,
    /// Stream `i` leases actor id `first_actor_id + i`.
    pub first_actor_id: u32,
    /// Bytes of each request (as many transitions as fit, at least one).
    pub request_bytes: usize,
}

/// What the flood did so far.
#[derive(Debug, Default, Serialize)]
pub struct FloodCounters {
    /// Streams open now.
    pub open: AtomicU64,
    /// Streams the service refused when they opened (RESOURCE_EXHAUSTED: a stream limit).
    pub refused: AtomicU64,
    /// Streams the service ended after they opened.
    pub ended: AtomicU64,
    /// Bytes of the requests handed to HTTP/2.
    pub sent_bytes: AtomicU64,
    /// Requests acknowledged.
    pub acknowledged: AtomicU64,
}

/// A running flood; [`Flood::stop`] (or dropping it) ends it.
pub struct Flood {
    stop: Arc<AtomicBool>,
    pub counters: Arc<FloodCounters>,
    rt: Option<tokio::runtime::Runtime>,
}

/// An actor's next request: `per_request` copies of a full transition, at the steps after the
/// last it sent (on any of its streams, so none is a duplicate), numbered by its first step.
fn request(template: &pb::Transition, per_request: usize, steps: &AtomicU32) -> pb::InsertRequest {
    let first = steps.fetch_add(per_request as u32, Ordering::Relaxed) + 1;
    let transitions = (first..first + per_request as u32)
        .map(|step| pb::Transition {
            step,
            ..template.clone()
        })
        .collect();
    pb::InsertRequest {
        seq: first as u64,
        transitions,
    }
}

impl Flood {
    pub fn start(c: FloodConfig) -> Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("flood")
            .enable_all()
            .build()
            .context("flood runtime")?;
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(FloodCounters::default());
        for i in 0..c.streams {
            let actor_id = c.first_actor_id + i as u32;
            // The largest frame there is: every leaf of the octree occupied.
            let t = SyntheticActor::new(actor_id, 1, MAX_LEAVES, u32::MAX).next_transition();
            let template = wire::encode_transition(&t, false);
            let per_request = (c.request_bytes / template.encoded_len().max(1)).max(1);
            let channel = {
                let _g = rt.enter();
                transport::grpc::auth_channel(&c.endpoint, &c.client)?
            };
            let (stop, counters) = (stop.clone(), counters.clone());
            rt.spawn(async move {
                let steps = Arc::new(AtomicU32::new(0));
                while !stop.load(Ordering::Relaxed) {
                    let mut client = pb::replay_client::ReplayClient::new(channel.clone())
                        .max_encoding_message_size(usize::MAX);
                    let (tx, rx) = mpsc::channel(1);
                    let requests = {
                        let (template, stop, counters, steps) = (
                            template.clone(),
                            stop.clone(),
                            counters.clone(),
                            steps.clone(),
                        );
                        tokio::spawn(async move {
                            while !stop.load(Ordering::Relaxed) {
                                let req = request(&template, per_request, &steps);
                                let bytes = req.encoded_len() as u64;
                                if tx.send(req).await.is_err() {
                                    break;
                                }
                                counters.sent_bytes.fetch_add(bytes, Ordering::Relaxed);
                            }
                        })
                    };
                    match client.insert(ReceiverStream::new(rx)).await {
                        Err(_) => {
                            counters.refused.fetch_add(1, Ordering::Relaxed);
                        }
                        Ok(replies) => {
                            counters.open.fetch_add(1, Ordering::Relaxed);
                            let mut replies = replies.into_inner();
                            while let Ok(Some(_)) = replies.message().await {
                                counters.acknowledged.fetch_add(1, Ordering::Relaxed);
                                if stop.load(Ordering::Relaxed) {
                                    break;
                                }
                            }
                            counters.open.fetch_sub(1, Ordering::Relaxed);
                            counters.ended.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    requests.abort();
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            });
        }
        Ok(Self {
            stop,
            counters,
            rt: Some(rt),
        })
    }

    pub fn sent_bytes(&self) -> u64 {
        self.counters.sent_bytes.load(Ordering::Relaxed)
    }

    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(rt) = self.rt.take() {
            rt.shutdown_timeout(Duration::from_secs(2));
        }
    }
}

impl Drop for Flood {
    fn drop(&mut self) {
        self.shutdown();
    }
}
