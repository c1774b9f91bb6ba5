//! BridgeService: Reset, Observe, Step, EStop, GroundTruth, per backend.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::BRIDGE;
use cybo_proto::v1::bridge_service_client::BridgeServiceClient;
use cybo_proto::v1::{
    BaseCommand, BodyCommand, BodyEventKind, EStopRequest, GroundTruthRequest, ObserveRequest, ResetBodyRequest,
    StepBodyRequest, Twist2,
};

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Bridge).await?;
    assert_serving(&server.channel, &[BRIDGE]).await?;
    assert_reflected(&server.channel, &[BRIDGE]).await?;
    server.stop().await
}

fn invalid_field(result: Result<tonic::Response<impl std::fmt::Debug>, tonic::Status>, field: &str) {
    let status = result.expect_err("invalid request");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{}", status.message());
    assert!(status.message().starts_with(field), "want the field {field}, got: {}", status.message());
}

fn client(server: &Server) -> BridgeServiceClient<tonic::transport::Channel> {
    BridgeServiceClient::new(server.channel.clone()).max_decoding_message_size(64 << 20)
}

#[tokio::test]
async fn sim_needs_a_reset_and_names_bad_scenes() -> anyhow::Result<()> {
    let server = start(ServiceKind::Bridge).await?;
    let mut client = client(&server);
    let status = client.observe(ObserveRequest::default()).await.expect_err("no scene yet");
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    assert!(status.message().contains("Reset"), "{}", status.message());
    invalid_field(client.reset(ResetBodyRequest { scene: String::new(), seed: 1 }).await, "scene");
    let unknown = client.reset(ResetBodyRequest { scene: "moon-base".to_owned(), seed: 1 }).await;
    invalid_field(unknown, "scene");
    let broken = client.reset(ResetBodyRequest { scene: "[scene]\nname = 3\n".to_owned(), seed: 1 }).await;
    invalid_field(broken, "scene");
    server.stop().await
}

#[tokio::test]
async fn sim_lockstep_observe_step_and_ground_truth() -> anyhow::Result<()> {
    let server = start(ServiceKind::Bridge).await?;
    let mut client = client(&server);
    let reset = client.reset(ResetBodyRequest { scene: "fetch-bottle".to_owned(), seed: 5 }).await?.into_inner();
    assert_eq!(reset.scene, "fetch-bottle");
    assert!(!reset.instruction.is_empty());
    let obs = client.observe(ObserveRequest::default()).await?.into_inner();
    let frame = obs.frame.unwrap_or_default();
    let k = frame.intrinsics.unwrap_or_default();
    assert_eq!(frame.rgb.unwrap_or_default().data.len() as u32, k.width * k.height * 3);
    assert_eq!(frame.depth.unwrap_or_default().data.len() as u32, k.width * k.height * 2);
    assert!(!frame.labels.is_empty());
    let robot = obs.robot.unwrap_or_default();
    assert_eq!(robot.joints.len(), 29);
    let x0 = robot.base_pose.and_then(|p| p.position).map(|p| p.x).unwrap_or_default();

    // Time advances only when stepped, by exactly dt.
    let walk = BodyCommand {
        base: Some(BaseCommand { velocity: Some(Twist2 { vx: 0.3, vy: 0.0, wz: 0.0 }), gait_id: 0 }),
        ..Default::default()
    };
    for _ in 0..10 {
        client.step(StepBodyRequest { command: Some(walk.clone()), dt: 0.1 }).await?;
    }
    let state = client.observe(ObserveRequest { state_only: true }).await?.into_inner();
    assert!(state.frame.is_none());
    assert_eq!(state.stamp.map(|s| s.nanos), Some(1_000_000_000));
    let pose = state.robot.unwrap_or_default().base_pose.unwrap_or_default();
    let yaw_free_dx = pose.position.map(|p| p.x).unwrap_or_default() - x0;
    assert!(yaw_free_dx.abs() > 0.05, "the base moved: dx = {yaw_free_dx}");

    let gt = client.ground_truth(GroundTruthRequest::default()).await?.into_inner();
    assert!(!gt.goal_satisfied && !gt.goal.is_empty());
    assert!(gt.objects.iter().any(|o| o.category == "bottle"));
    server.stop().await
}

#[tokio::test]
async fn sim_rejects_bad_commands_naming_the_field() -> anyhow::Result<()> {
    let server = start(ServiceKind::Bridge).await?;
    let mut client = client(&server);
    client.reset(ResetBodyRequest { scene: "grasp-bottle".to_owned(), seed: 1 }).await?;
    let nan = BodyCommand {
        base: Some(BaseCommand { velocity: Some(Twist2 { vx: f64::NAN, vy: 0.0, wz: 0.0 }), gait_id: 0 }),
        ..Default::default()
    };
    invalid_field(client.step(StepBodyRequest { command: Some(nan), dt: 0.1 }).await, "command.base.velocity.vx");
    let gait = BodyCommand { base: Some(BaseCommand { velocity: None, gait_id: 40 }), ..Default::default() };
    invalid_field(client.step(StepBodyRequest { command: Some(gait), dt: 0.1 }).await, "command.base.gait_id");
    invalid_field(client.step(StepBodyRequest { command: None, dt: 0.1 }).await, "command");
    let ok = BodyCommand::default();
    invalid_field(client.step(StepBodyRequest { command: Some(ok.clone()), dt: -1.0 }).await, "dt");
    // E-stop latches: motion commands are ignored and reported.
    client.e_stop(EStopRequest { reason: "test".to_owned() }).await?;
    let walk = BodyCommand {
        base: Some(BaseCommand { velocity: Some(Twist2 { vx: 0.4, vy: 0.0, wz: 0.0 }), gait_id: 0 }),
        ..Default::default()
    };
    let before = client.observe(ObserveRequest { state_only: true }).await?.into_inner();
    let step = client.step(StepBodyRequest { command: Some(walk), dt: 0.5 }).await?.into_inner();
    assert!(step.events.iter().any(|e| e.kind == BodyEventKind::Estop as i32));
    let after = client.observe(ObserveRequest { state_only: true }).await?.into_inner();
    let x = |o: &cybo_proto::v1::Observation| {
        o.robot.as_ref().and_then(|r| r.base_pose.as_ref()).and_then(|p| p.position.as_ref()).map(|p| p.x)
    };
    assert_eq!(x(&before), x(&after), "no motion after the e-stop");
    server.stop().await
}

// The `g1` backend's contract (against a fake G1 on Unitree's SDK) is in `bridge_g1`.
