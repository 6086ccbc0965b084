//! `TrainingStatusService`: the learner writes its status with `Update`, the evaluator adds
//! its results with `ReportEvaluation`, tools and `/metrics` read it.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use proto::v1 as pb;
use tonic::{Request, Response, Status};

use super::Counters;

/// The in-memory training status: the learner writes it with `Update`, tools `Get` it (and
/// `/metrics` reads it). It keeps the newest `max_evaluations` evaluations.
pub struct StatusService {
    status: Arc<Mutex<pb::TrainingStatus>>,
    max_evaluations: usize,
    counters: Arc<Counters>,
}

impl StatusService {
    /// `max_evaluations`: `replay.max_evaluations`; those dropped counted in `counters`.
    pub fn new(max_evaluations: usize, counters: Arc<Counters>) -> Self {
        Self {
            status: Arc::default(),
            max_evaluations: max_evaluations.max(1),
            counters,
        }
    }

    /// The status as stored (shared: the service writes it, its holders read it).
    pub fn status(&self) -> Arc<Mutex<pb::TrainingStatus>> {
        self.status.clone()
    }
}

#[tonic::async_trait]
impl pb::training_status_service_server::TrainingStatusService for StatusService {
    async fn get(
        &self,
        _: Request<pb::GetStatusRequest>,
    ) -> Result<Response<pb::TrainingStatus>, Status> {
        Ok(Response::new(
            self.status
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        ))
    }
    async fn update(
        &self,
        request: Request<pb::TrainingStatus>,
    ) -> Result<Response<pb::UpdateStatusResponse>, Status> {
        let mut s = request.into_inner();
        if s.updated_unix_ms == 0 {
            s.updated_unix_ms = types::clock::unix_ms();
        }
        let mut stored = self.status.lock().unwrap_or_else(|p| p.into_inner());
        // Evaluations arrive separately (ReportEvaluation) and survive the learner's updates.
        s.evaluations = std::mem::take(&mut stored.evaluations);
        *stored = s;
        Ok(Response::new(pb::UpdateStatusResponse {}))
    }
    async fn report_evaluation(
        &self,
        request: Request<pb::Evaluation>,
    ) -> Result<Response<pb::UpdateStatusResponse>, Status> {
        let e = request.into_inner();
        if !(e.success_rate.is_finite() && e.mean_reward.is_finite()) || e.episodes == 0 {
            return Err(Status::invalid_argument(
                "evaluation needs episodes > 0 and finite results",
            ));
        }
        let mut stored = self.status.lock().unwrap_or_else(|p| p.into_inner());
        stored
            .evaluations
            .retain(|old| old.at_timesteps != e.at_timesteps);
        stored.evaluations.push(e);
        let over = stored
            .evaluations
            .len()
            .saturating_sub(self.max_evaluations);
        if over > 0 {
            stored.evaluations.drain(..over);
            let n = self
                .counters
                .evaluations_dropped
                .fetch_add(over as u64, Ordering::Relaxed)
                + over as u64;
            tracing::warn!(
                dropped_total = n,
                "dropped the oldest evaluation: replay.max_evaluations = {} are kept",
                self.max_evaluations
            );
        }
        Ok(Response::new(pb::UpdateStatusResponse {}))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pb::training_status_service_server::TrainingStatusService;

    #[test]
    fn evaluations_beyond_the_bound_drop_the_oldest_counted() {
        let counters = Arc::new(Counters::default());
        let s = StatusService::new(3, counters.clone());
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        for at_timesteps in 1..=5 {
            let e = pb::Evaluation {
                at_timesteps,
                episodes: 10,
                ..Default::default()
            };
            rt.block_on(s.report_evaluation(Request::new(e))).unwrap();
        }
        let kept: Vec<_> = s
            .status()
            .lock()
            .unwrap()
            .evaluations
            .iter()
            .map(|e| e.at_timesteps)
            .collect();
        assert_eq!(kept, [3, 4, 5]);
        assert_eq!(counters.evaluations_dropped.load(Ordering::Relaxed), 2);
    }
}
