//! The serve helper's cross-cutting behaviour, seen from a client: request
//! ids, NOT_SERVING on shutdown, the bounded drain.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::PLANNER;
use cybo_proto::v1::PlanRequest;
use cybo_proto::v1::planner_service_client::PlannerServiceClient;
use std::time::{Duration, Instant};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

#[tokio::test]
async fn responses_carry_a_request_id_and_keep_the_callers() -> anyhow::Result<()> {
    let server = start(ServiceKind::Planner).await?;
    let mut client = PlannerServiceClient::new(server.channel.clone());
    let status = client.plan(PlanRequest::default()).await.expect_err("unimplemented");
    let made = status.metadata().get("x-request-id").map(|v| v.to_str().map(str::to_owned));
    assert!(matches!(made, Some(Ok(ref id)) if !id.is_empty()), "{made:?}");

    let mut request = tonic::Request::new(PlanRequest::default());
    request.metadata_mut().insert("x-request-id", "caller-42".parse()?);
    let status = client.plan(request).await.expect_err("unimplemented");
    assert_eq!(status.metadata().get("x-request-id").map(|v| v.to_str().ok()), Some(Some("caller-42")));
    server.stop().await
}

#[tokio::test]
async fn shutdown_turns_health_not_serving_and_drains_within_the_timeout() -> anyhow::Result<()> {
    let mut config = test_config();
    config.server.drain_timeout_ms = 300;
    let server = start_with(ServiceKind::Planner, config).await?;
    let mut health = HealthClient::new(server.channel.clone());
    // A watch stream stays open across the shutdown, so the drain has to time out.
    let mut watch = health.watch(HealthCheckRequest { service: PLANNER.to_owned() }).await?.into_inner();
    let first = watch.message().await?.map(|m| m.status());
    assert_eq!(first, Some(ServingStatus::Serving));

    let started = Instant::now();
    server.trigger();
    let next = watch.message().await?.map(|m| m.status());
    assert_eq!(next, Some(ServingStatus::NotServing));
    server.join().await?;
    let elapsed = started.elapsed();
    assert!(elapsed >= Duration::from_millis(250), "the open stream was drained, not cut: {elapsed:?}");
    assert!(elapsed < Duration::from_secs(3), "drain bounded by its timeout: {elapsed:?}");
    Ok(())
}

#[tokio::test]
async fn an_idle_server_stops_at_once() -> anyhow::Result<()> {
    let mut config = test_config();
    config.server.drain_timeout_ms = 10_000;
    let server = start_with(ServiceKind::Supervisor, config).await?;
    let started = Instant::now();
    server.stop().await?;
    assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
    Ok(())
}
