//! `Weights`: the learner publishes policy weights, actors subscribe (a late joiner gets the
//! latest version at once).

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use proto::v1 as pb;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use super::replay::BoxStream;
use super::Counters;
use crate::weights_gate::WeightsGate;

/// Latest weights; subscribers watch it. Only weights the [`WeightsGate`] lets through (a
/// policy export of the run's layout, a newer version at most `max_gap` above the last) are
/// published.
pub struct WeightsService {
    latest: watch::Sender<Option<Arc<pb::PolicyWeights>>>,
    gate: Mutex<WeightsGate>,
    counters: Arc<Counters>,
}

impl WeightsService {
    /// `max_gap`: `replay.max_version_gap`; refusals counted in `counters`.
    pub fn new(max_gap: u64, counters: Arc<Counters>) -> Self {
        Self {
            latest: watch::channel(None).0,
            gate: Mutex::new(WeightsGate::new(max_gap)),
            counters,
        }
    }

    /// Why `w` must not reach the actors, if it must not.
    fn refusal(&self, w: &pb::PolicyWeights) -> Option<String> {
        let mut gate = self.gate.lock().unwrap_or_else(|p| p.into_inner());
        let refusal = gate.admit(w.version, &w.safetensors).err()?;
        if refusal.version_gap {
            self.counters
                .weights_version_gap
                .fetch_add(1, Ordering::Relaxed);
        }
        Some(refusal.why)
    }
}

#[tonic::async_trait]
impl pb::weights_server::Weights for WeightsService {
    async fn publish(
        &self,
        request: Request<pb::PolicyWeights>,
    ) -> Result<Response<pb::PublishResponse>, Status> {
        let peer = request.remote_addr();
        let w = request.into_inner();
        if let Some(why) = self.refusal(&w) {
            self.counters
                .weights_refused
                .fetch_add(1, Ordering::Relaxed);
            tracing::warn!(?peer, "refused Publish: {why}");
            return Err(Status::invalid_argument(why));
        }
        let version = w.version;
        self.latest.send_replace(Some(Arc::new(w)));
        Ok(Response::new(pb::PublishResponse {
            version,
            subscribers: self.latest.receiver_count() as u32,
        }))
    }

    type SubscribeStream = BoxStream<pb::PolicyWeights>;

    async fn subscribe(
        &self,
        request: Request<pb::SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeStream>, Status> {
        let mut after = request.into_inner().after_version;
        let mut rx = self.latest.subscribe();
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let current = rx.borrow_and_update().clone();
                if let Some(w) = current {
                    if w.version > after {
                        after = w.version;
                        if tx.send(Ok((*w).clone())).await.is_err() {
                            return;
                        }
                    }
                }
                if rx.changed().await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pb::weights_server::Weights;

    fn publish(s: &WeightsService, version: u64) -> Result<u64, Status> {
        let w = pb::PolicyWeights {
            version,
            num_timesteps: 1,
            safetensors: types::synthetic::policy_export(8, 1).into(),
            curriculum: None,
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        rt.block_on(s.publish(Request::new(w)))
            .map(|r| r.into_inner().version)
    }

    #[test]
    fn a_version_far_above_the_last_is_refused_and_later_ones_still_go_out() {
        let counters = Arc::new(Counters::default());
        let s = WeightsService::new(1_000, counters.clone());
        assert_eq!(publish(&s, 1).unwrap(), 1);
        for wild in [u64::MAX, 1_002] {
            let e = publish(&s, wild).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(
                e.message().contains("replay.max_version_gap = 1000"),
                "{}",
                e.message()
            );
        }
        assert_eq!(publish(&s, 1_001).unwrap(), 1_001);
        assert!(publish(&s, 1_001).is_err(), "not newer");
        assert_eq!(counters.weights_version_gap.load(Ordering::Relaxed), 2);
        assert_eq!(counters.weights_refused.load(Ordering::Relaxed), 3);
    }
}
