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

/// Waits (bounded) until the server at `addr` has registered for in-process
/// callers, or, with `want` false, until it no longer is.
async fn until_registered(addr: std::net::SocketAddr, want: bool) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(5);
    while cybo_runtime::inproc::is_registered(addr) != want {
        anyhow::ensure!(Instant::now() < deadline, "registered at {addr} never became {want}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    Ok(())
}

/// The in-process transport (`cybo_runtime::inproc`): a server of this
/// process answers a channel made for its bound address through the same
/// tower stack a TCP client meets (same status, request ids, health), and
/// refuses new in-process calls once its shutdown begins.
#[tokio::test]
async fn an_in_process_channel_meets_the_same_stack_and_is_refused_after_shutdown() -> anyhow::Result<()> {
    let mut config = test_config();
    config.server.drain_timeout_ms = 300;
    let server = start_with(ServiceKind::Planner, config).await?;
    until_registered(server.addr, true).await?;
    let channel = cybo_runtime::TracedChannel::in_process(&format!("http://{}", server.addr))
        .ok_or_else(|| anyhow::anyhow!("an in-process channel to a registered server"))?;
    assert!(channel.is_in_process());

    let mut tcp = PlannerServiceClient::new(server.channel.clone());
    let mut local = PlannerServiceClient::new(channel.clone());
    let over_tcp = tcp.plan(PlanRequest::default()).await.expect_err("an empty instruction is refused");
    let mut request = tonic::Request::new(PlanRequest::default());
    request.metadata_mut().insert("x-request-id", "caller-7".parse()?);
    let in_process = local.plan(request).await.expect_err("an empty instruction is refused");
    assert_eq!(in_process.code(), over_tcp.code());
    assert_eq!(in_process.message(), over_tcp.message());
    assert_eq!(in_process.metadata().get("x-request-id").map(|v| v.to_str().ok()), Some(Some("caller-7")));
    let health = HealthClient::new(channel.clone())
        .check(HealthCheckRequest { service: PLANNER.to_owned() })
        .await?
        .into_inner();
    assert_eq!(health.status(), ServingStatus::Serving);

    server.trigger();
    until_registered(server.addr, false).await?;
    let refused = local.plan(PlanRequest::default()).await.expect_err("a stopping server takes no new calls");
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    assert!(cybo_runtime::TracedChannel::in_process(&server.addr.to_string()).is_none());
    server.join().await
}

#[tokio::test]
async fn with_in_process_off_a_server_is_reached_over_tcp_only() -> anyhow::Result<()> {
    let mut config = test_config();
    config.server.in_process = false;
    let server = start_with(ServiceKind::Supervisor, config).await?;
    assert_serving(&server.channel, &[cybo_proto::names::SUPERVISOR]).await?;
    assert!(!cybo_runtime::inproc::is_registered(server.addr));
    assert!(cybo_runtime::TracedChannel::in_process(&server.addr.to_string()).is_none());
    server.stop().await
}
