//! The client of the standard gRPC health check (`grpc.health.v1.Health/Check`) of a
//! running replay service, for container and orchestrator probes.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

/// Asks `endpoint` about `service` ("" = the whole server); `Ok` when it answers SERVING.
pub fn check(endpoint: &str, service: &str, timeout: Duration) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut client = HealthClient::new(super::channel(endpoint)?);
        let request = HealthCheckRequest {
            service: service.to_string(),
        };
        let reply = tokio::time::timeout(timeout, client.check(request))
            .await
            .with_context(|| format!("{endpoint}: no health answer within {timeout:?}"))?
            .with_context(|| format!("{endpoint}: health of {service:?}"))?
            .into_inner();
        match reply.status() {
            ServingStatus::Serving => Ok(()),
            other => bail!("{endpoint}: {service:?} is {}", other.as_str_name()),
        }
    })
}
