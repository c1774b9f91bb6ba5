//! Moved messages (`cybo_runtime::inproc`): an in-process caller of the
//! closed loop's per-tick methods (the bridge's `Observe` and `Step`,
//! grounding's `Ground`, the supervisor's `Evaluate`, execution's `Step`)
//! gets the same answers as a TCP caller, with the messages moved instead of
//! encoded, through the same stack (its validation, its errors, its refusal
//! after shutdown).

use crate::grounding_logic::{frame, request};
use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::methods::{BRIDGE_OBSERVE, BRIDGE_STEP, EXECUTION_STEP, GROUNDING_GROUND, SUPERVISOR_EVALUATE};
use cybo_proto::v1 as pb;
use cybo_proto::v1::bridge_service_client::BridgeServiceClient;
use cybo_proto::v1::grounding_service_client::GroundingServiceClient;
use cybo_runtime::TracedChannel;
use std::time::{Duration, Instant};

/// The in-process channel to `server`, once it has registered.
async fn in_process(server: &Server) -> anyhow::Result<TracedChannel> {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        if let Some(c) = TracedChannel::in_process(&server.addr.to_string()) {
            return Ok(c);
        }
        anyhow::ensure!(Instant::now() < deadline, "{} never registered", server.addr);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test]
async fn a_moved_observation_is_the_encoded_one() -> anyhow::Result<()> {
    // two bodies reset alike render the same frames
    let (a, b) = (start(ServiceKind::Bridge).await?, start(ServiceKind::Bridge).await?);
    let mut tcp = BridgeServiceClient::new(a.channel.clone()).max_decoding_message_size(64 << 20);
    let mut moved = in_process(&b).await?;
    assert!(moved.takes_local(BRIDGE_OBSERVE) && moved.takes_local(BRIDGE_STEP));
    assert!(!moved.takes_local("/cybo.v1.BridgeService/GroundTruth"));

    // the handler's own errors come back as they do over TCP
    let over_tcp = tcp.observe(pb::ObserveRequest::default()).await.expect_err("no scene yet");
    let local = moved
        .call_local::<_, pb::Observation>(BRIDGE_OBSERVE, pb::ObserveRequest::default())
        .await
        .expect_err("no scene");
    assert_eq!((local.code(), local.message()), (over_tcp.code(), over_tcp.message()));

    let reset = pb::ResetBodyRequest { scene: "tidy-desk".to_owned(), seed: 3 };
    tcp.reset(reset.clone()).await?;
    BridgeServiceClient::new(moved.clone()).reset(reset).await?;
    let walk = pb::StepBodyRequest {
        command: Some(pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: 0.2, vy: 0.0, wz: 0.1 }), gait_id: 0 }),
            ..Default::default()
        }),
        dt: 0.1,
    };
    for _ in 0..2 {
        let encoded = tcp.observe(pb::ObserveRequest::default()).await?.into_inner();
        let local: pb::Observation = moved.call_local(BRIDGE_OBSERVE, pb::ObserveRequest::default()).await?;
        let frame = local.frame.as_ref().ok_or_else(|| anyhow::anyhow!("a frame"))?;
        assert!(frame.depth.as_ref().is_some_and(|d| d.data.len() == 2 * 640 * 480));
        assert_eq!(local, encoded);
        let encoded = tcp.step(walk.clone()).await?.into_inner();
        let local: pb::StepBodyResponse = moved.call_local(BRIDGE_STEP, walk.clone()).await?;
        assert_eq!(local, encoded);
    }
    // a bad command: the same INVALID_ARGUMENT naming the field
    let bad = pb::StepBodyRequest { dt: -1.0, ..walk };
    let over_tcp = tcp.step(bad.clone()).await.expect_err("dt < 0");
    let local = moved.call_local::<_, pb::StepBodyResponse>(BRIDGE_STEP, bad).await.expect_err("dt < 0");
    assert_eq!((local.code(), local.message()), (over_tcp.code(), over_tcp.message()));

    // a method the server does not take moved is refused, not guessed at
    let truth = moved
        .call_local::<_, pb::GroundTruthResponse>("/cybo.v1.BridgeService/GroundTruth", pb::GroundTruthRequest {})
        .await
        .expect_err("GroundTruth is not moved");
    assert_eq!(truth.code(), tonic::Code::Unimplemented, "{truth:?}");

    b.trigger();
    let deadline = Instant::now() + Duration::from_secs(5);
    while cybo_runtime::inproc::is_registered(b.addr) {
        anyhow::ensure!(Instant::now() < deadline, "the registration never closed");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let refused = moved
        .call_local::<_, pb::Observation>(BRIDGE_OBSERVE, pb::ObserveRequest::default())
        .await
        .expect_err("stopping");
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    b.join().await?;
    a.stop().await
}

#[tokio::test]
async fn a_moved_ground_request_is_answered_and_checked_as_an_encoded_one() -> anyhow::Result<()> {
    let (a, b) = (start(ServiceKind::Grounding).await?, start(ServiceKind::Grounding).await?);
    let mut tcp = GroundingServiceClient::new(a.channel.clone());
    let mut moved = in_process(&b).await?;
    assert!(moved.takes_local(GROUNDING_GROUND));

    let encoded = tcp.ground(request(frame())).await?.into_inner();
    let local: pb::GroundResponse = moved.call_local(GROUNDING_GROUND, request(frame())).await?;
    assert!(local.target.is_some(), "{local:?}");
    assert_eq!(local, encoded);

    // bad input: the same INVALID_ARGUMENT naming the field
    let mut bad = request(frame());
    if let Some(f) = bad.observation.as_mut().and_then(|o| o.frame.as_mut()) {
        f.intrinsics = None;
    }
    let over_tcp = tcp.ground(bad.clone()).await.expect_err("no intrinsics");
    let local = moved.call_local::<_, pb::GroundResponse>(GROUNDING_GROUND, bad).await.expect_err("no intrinsics");
    assert_eq!(local.code(), tonic::Code::InvalidArgument);
    assert!(local.message().contains("observation.frame.intrinsics"), "{local:?}");
    assert_eq!(local.message(), over_tcp.message());
    b.stop().await?;
    a.stop().await
}

#[tokio::test]
async fn the_supervisor_and_execution_take_their_tick_moved() -> anyhow::Result<()> {
    let supervisor = start(ServiceKind::Supervisor).await?;
    let execution = start(ServiceKind::Execution).await?;
    let mut s = in_process(&supervisor).await?;
    let mut e = in_process(&execution).await?;
    assert!(s.takes_local(SUPERVISOR_EVALUATE) && e.takes_local(EXECUTION_STEP));
    // bad input answers as over TCP: INVALID_ARGUMENT naming the field
    let over_tcp = cybo_proto::v1::supervisor_service_client::SupervisorServiceClient::new(supervisor.channel.clone())
        .evaluate(pb::EvaluateRequest::default())
        .await
        .expect_err("no subtask");
    let local = s
        .call_local::<_, pb::EvaluateResponse>(SUPERVISOR_EVALUATE, pb::EvaluateRequest::default())
        .await
        .expect_err("no subtask");
    assert_eq!((local.code(), local.message()), (over_tcp.code(), over_tcp.message()));
    assert_eq!(local.code(), tonic::Code::InvalidArgument);
    let over_tcp = cybo_proto::v1::execution_service_client::ExecutionServiceClient::new(execution.channel.clone())
        .step(pb::StepExecutionRequest::default())
        .await
        .expect_err("no session");
    let local = e
        .call_local::<_, pb::StepExecutionResponse>(EXECUTION_STEP, pb::StepExecutionRequest::default())
        .await
        .expect_err("no session");
    assert_eq!((local.code(), local.message()), (over_tcp.code(), over_tcp.message()));
    execution.stop().await?;
    supervisor.stop().await
}
