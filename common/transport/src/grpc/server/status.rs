//! `TrainingStatusService`: the learner writes its status with `Update`, the evaluator adds
//! its results with `ReportEvaluation`, tools and `/metrics` read it.

use std::sync::{Arc, Mutex};

use proto::v1 as pb;
use tonic::{Request, Response, Status};

/// The in-memory training status: the learner writes it with `Update`, tools `Get` it (and
/// `/metrics` reads it).
#[derive(Default)]
pub struct StatusService {
    status: Arc<Mutex<pb::TrainingStatus>>,
}

impl StatusService {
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
        Ok(Response::new(pb::UpdateStatusResponse {}))
    }
}
