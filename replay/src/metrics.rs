//! Prometheus metrics at `GET /metrics` (`replay.metrics_listen`; OpenMetrics text through
//! prometheus-client): the replay service's counters, rates and queue depths, read from its
//! stats at each scrape, and the training run's as the learner last reported them (the
//! learner serves no port of its own: everything goes through replay). `deploy/README.md`
//! describes each metric for dashboards.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;
use proto::v1 as pb;
use transport::auth::server::Refusals;
use transport::grpc::server::Counters;

use crate::core::Core;

const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// What a scrape reads.
#[derive(Clone)]
pub struct Sources {
    pub core: Arc<Core>,
    /// The learner's latest `TrainingStatus` (the status service's copy).
    pub training: Arc<Mutex<pb::TrainingStatus>>,
    /// What the weights and status services refused or dropped.
    pub counters: Arc<Counters>,
}

/// Serves `/metrics` on `listener` until the runtime stops.
pub async fn serve(listener: tokio::net::TcpListener, sources: Sources) -> anyhow::Result<()> {
    tracing::info!("metrics on http://{}/metrics", listener.local_addr()?);
    let app = axum::Router::new()
        .route("/metrics", axum::routing::get(scrape))
        .with_state(sources);
    axum::serve(listener, app).await?;
    Ok(())
}

async fn scrape(State(s): State<Sources>) -> impl IntoResponse {
    let stats = s.core.stats();
    let training = s.training.lock().unwrap_or_else(|p| p.into_inner()).clone();
    (
        [(header::CONTENT_TYPE, CONTENT_TYPE)],
        render(&stats, &training, &s.counters, &s.core.auth_refusals),
    )
}

/// The exposition of one scrape.
pub fn render(
    stats: &pb::ReplayStats,
    training: &pb::TrainingStatus,
    counters: &Counters,
    refusals: &Refusals,
) -> String {
    let mut reg = Registry::with_prefix("lunar_grasp");
    let mut gauge = |name: &str, help: &str, value: f64| {
        let g = Gauge::<f64, std::sync::atomic::AtomicU64>::default();
        g.set(value);
        reg.register(name, help, g);
    };
    let limiter = stats.rate_limiter.unwrap_or_default();
    gauge(
        "replay_size",
        "Transitions in the table.",
        stats.size as f64,
    );
    gauge("replay_capacity", "Table capacity.", stats.capacity as f64);
    gauge(
        "replay_frames",
        "Distinct frames held.",
        stats.frames as f64,
    );
    gauge(
        "replay_frame_bytes",
        "Bytes of the frames held (payload and overhead; bounded by replay.max_bytes).",
        stats.frame_bytes as f64,
    );
    gauge(
        "replay_max_bytes",
        "The table's byte budget (replay.max_bytes).",
        stats.max_bytes as f64,
    );
    gauge(
        "replay_open_insert_streams",
        "gRPC insert streams open now.",
        stats.open_insert_streams as f64,
    );
    gauge(
        "replay_insert_rate",
        "Transitions stored per second (recent).",
        stats.insert_rate,
    );
    gauge(
        "replay_sample_rate",
        "Batches sampled per second (recent).",
        stats.sample_rate,
    );
    gauge(
        "replay_prefetched_batches",
        "Batches cut ahead of the learner.",
        stats.prefetched_batches as f64,
    );
    gauge(
        "replay_blocked_inserts",
        "Inserts the rate limiter holds back now.",
        limiter.blocked_inserts as f64,
    );
    gauge(
        "replay_blocked_samples",
        "Samples the rate limiter holds back now.",
        limiter.blocked_samples as f64,
    );
    gauge(
        "replay_can_insert",
        "1 when the rate limiter admits inserts.",
        limiter.can_insert as u8 as f64,
    );
    gauge(
        "replay_can_sample",
        "1 when the rate limiter admits samples.",
        limiter.can_sample as u8 as f64,
    );
    gauge(
        "replay_actors_alive",
        "Actors heard from within replay.actor_timeout_s.",
        stats.actors.iter().filter(|a| a.alive).count() as f64,
    );
    gauge(
        "training_policy_version",
        "Latest policy version the learner published.",
        training.policy_version as f64,
    );
    gauge(
        "training_env_steps_per_second",
        "Environment steps per second (learner's view).",
        training.env_steps_per_sec,
    );
    gauge(
        "training_gradient_steps_per_second",
        "Gradient steps per second.",
        training.gradient_steps_per_sec,
    );
    gauge(
        "training_success_rate",
        "rollout/success_rate of recent training episodes.",
        training.success_rate,
    );
    gauge(
        "training_mean_reward",
        "rollout/ep_rew_mean of recent training episodes.",
        training.mean_reward,
    );
    gauge(
        "training_live_actors",
        "Actors the learner's status counts alive.",
        training.live_actors as f64,
    );
    let mut counter = |name: &str, help: &str, value: u64| {
        let c = Counter::<u64>::default();
        c.inc_by(value);
        reg.register(name, help, c);
    };
    counter(
        "replay_inserted",
        "Transitions stored.",
        stats.total_inserted,
    );
    counter(
        "replay_sampled_batches",
        "Batches sampled.",
        stats.total_sampled_batches,
    );
    counter(
        "replay_evicted_for_bytes",
        "Items removed to keep replay.max_bytes.",
        stats.evicted_for_bytes,
    );
    counter(
        "replay_duplicates",
        "Resent transitions already stored (not stored twice).",
        stats.duplicates,
    );
    counter(
        "replay_auth_refused",
        "Requests refused for a missing or wrong token.",
        stats.auth_refused,
    );
    counter(
        "replay_unlisted_method_denied",
        "Requests refused as calling a method in no role's table.",
        refusals.unlisted.load(Ordering::Relaxed),
    );
    counter(
        "weights_refused",
        "Weights.Publish calls refused (not newer, version gap, not the run's policy).",
        counters.weights_refused.load(Ordering::Relaxed),
    );
    counter(
        "weights_version_gap_refused",
        "Weights.Publish calls refused as more than replay.max_version_gap above the last.",
        counters.weights_version_gap.load(Ordering::Relaxed),
    );
    counter(
        "training_evaluations_dropped",
        "Oldest evaluations dropped to keep replay.max_evaluations.",
        counters.evaluations_dropped.load(Ordering::Relaxed),
    );
    counter(
        "training_env_steps",
        "Environment steps of the run.",
        training.global_env_steps,
    );
    counter(
        "training_gradient_steps",
        "Gradient steps of the run.",
        training.gradient_steps,
    );
    let mut by = |name: &str, help: &str, label: &str, counts: &HashMap<String, u64>| {
        let family = Family::<Vec<(String, String)>, Counter>::default();
        let mut counts: Vec<_> = counts.iter().collect();
        counts.sort();
        for (value, n) in counts {
            family
                .get_or_create(&vec![(label.to_string(), value.clone())])
                .inc_by(*n);
        }
        reg.register(name, help, family);
    };
    by(
        "replay_rejected",
        "Transitions rejected, by reason.",
        "reason",
        &stats.rejected_by_reason,
    );
    by(
        "replay_limit_refused",
        "Streams, actors, messages and frames refused by a replay.* limit, by its name.",
        "limit",
        &stats.refused_by_limit,
    );
    by(
        "replay_permission_denied",
        "Requests refused as outside their credential's role, by role.",
        "role",
        &stats.permission_denied,
    );
    let mut out = String::new();
    encode(&mut out, &reg).expect("writing to a String cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scrape_names_every_value_with_its_type() {
        let stats = pb::ReplayStats {
            size: 7,
            total_inserted: 9,
            rejected_by_reason: [("BAD_SHAPE".to_string(), 2u64)].into_iter().collect(),
            permission_denied: [("actor".to_string(), 4u64)].into_iter().collect(),
            ..Default::default()
        };
        let training = pb::TrainingStatus {
            gradient_steps: 40,
            policy_version: 3,
            ..Default::default()
        };
        let counters = Counters::default();
        counters.weights_version_gap.store(5, Ordering::Relaxed);
        counters.evaluations_dropped.store(6, Ordering::Relaxed);
        let refusals = Refusals::default();
        refusals.unlisted.store(8, Ordering::Relaxed);
        let text = render(&stats, &training, &counters, &refusals);
        for line in [
            "# TYPE lunar_grasp_replay_size gauge",
            "lunar_grasp_replay_size 7.0",
            "# TYPE lunar_grasp_replay_inserted counter",
            "lunar_grasp_replay_inserted_total 9",
            "lunar_grasp_replay_rejected_total{reason=\"BAD_SHAPE\"} 2",
            "lunar_grasp_replay_permission_denied_total{role=\"actor\"} 4",
            "lunar_grasp_training_gradient_steps_total 40",
            "lunar_grasp_training_policy_version 3.0",
            "lunar_grasp_weights_version_gap_refused_total 5",
            "lunar_grasp_training_evaluations_dropped_total 6",
            "lunar_grasp_replay_unlisted_method_denied_total 8",
            "# EOF",
        ] {
            assert!(text.lines().any(|l| l == line), "no `{line}` in:\n{text}");
        }
    }
}
