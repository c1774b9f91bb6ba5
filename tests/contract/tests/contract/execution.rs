//! ExecutionService: Begin, Step, Halt.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::EXECUTION;
use cybo_proto::v1::execution_service_client::ExecutionServiceClient;
use cybo_proto::v1::{
    BeginRequest, HaltRequest, JointState, Pose, Quat, RobotState, Stamp, StepExecutionRequest, Vec3,
};

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Execution).await?;
    assert_serving(&server.channel, &[EXECUTION]).await?;
    assert_reflected(&server.channel, &[EXECUTION]).await?;
    server.stop().await
}

fn robot() -> RobotState {
    RobotState {
        stamp: Some(Stamp { nanos: 1_000_000_000 }),
        joints: cybo_g1::JOINT_NAMES
            .iter()
            .map(|n| JointState { name: (*n).to_owned(), ..Default::default() })
            .collect(),
        base_pose: Some(Pose {
            position: Some(Vec3 { x: 0.0, y: 0.0, z: 0.793 }),
            orientation: Some(Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
        }),
        ..Default::default()
    }
}

#[tokio::test]
async fn begin_validates_the_subtask_and_the_robot_state() -> anyhow::Result<()> {
    let server = start(ServiceKind::Execution).await?;
    let mut client = ExecutionServiceClient::new(server.channel.clone());
    assert_invalid(client.begin(BeginRequest::default()).await, &["missing field `subtask`"]);
    let broken = BeginRequest { subtask: Some(broken_subtask()?), ..Default::default() };
    let mut needles = vec!["invalid subtask: "];
    needles.extend(BROKEN_PATHS);
    assert_invalid(client.begin(broken).await, &needles);
    let no_robot = BeginRequest { subtask: Some(appendix_subtask()?), ..Default::default() };
    assert_invalid(client.begin(no_robot).await, &["missing field `robot`"]);
    let mut nan = robot();
    nan.joints[17].position = f64::NAN;
    let bad = BeginRequest { subtask: Some(appendix_subtask()?), robot: Some(nan), ..Default::default() };
    assert_invalid(client.begin(bad).await, &["robot.joints[17].position"]);
    // A manipulation subtask without a grounded target handle.
    let no_handle = BeginRequest {
        session_id: "s".to_owned(),
        subtask: Some(appendix_subtask()?),
        robot: Some(robot()),
        ..Default::default()
    };
    assert_invalid(client.begin(no_handle).await, &["target"]);
    server.stop().await
}

#[tokio::test]
async fn step_needs_begin_and_halt_stands_still() -> anyhow::Result<()> {
    let server = start(ServiceKind::Execution).await?;
    let mut client = ExecutionServiceClient::new(server.channel.clone());
    let step = StepExecutionRequest { session_id: "none".to_owned(), robot: Some(robot()), ..Default::default() };
    let status = client.step(step).await.expect_err("no subtask begun");
    assert_eq!(status.code(), tonic::Code::FailedPrecondition, "{}", status.message());
    let halt = client.halt(HaltRequest { session_id: "none".to_owned(), reason: "test".to_owned() }).await?;
    let base = halt.into_inner().command.and_then(|c| c.base).and_then(|b| b.velocity).unwrap_or_default();
    assert_eq!((base.vx, base.vy, base.wz), (0.0, 0.0, 0.0));
    server.stop().await
}
