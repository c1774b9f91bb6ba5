//! ExecutionService: Begin, Step, Halt.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::EXECUTION;
use cybo_proto::v1::execution_service_client::ExecutionServiceClient;
use cybo_proto::v1::{BeginRequest, HaltRequest, StepExecutionRequest};

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Execution).await?;
    assert_serving(&server.channel, &[EXECUTION]).await?;
    assert_reflected(&server.channel, &[EXECUTION]).await?;
    server.stop().await
}

#[tokio::test]
async fn begin_validates_the_subtask_then_is_unimplemented_until_issue_7() -> anyhow::Result<()> {
    let server = start(ServiceKind::Execution).await?;
    let mut client = ExecutionServiceClient::new(server.channel.clone());
    assert_invalid(client.begin(BeginRequest::default()).await, &["missing field `subtask`"]);
    let broken = BeginRequest { subtask: Some(broken_subtask()?), ..Default::default() };
    let mut needles = vec!["invalid subtask: "];
    needles.extend(BROKEN_PATHS);
    assert_invalid(client.begin(broken).await, &needles);
    let valid = BeginRequest { subtask: Some(appendix_subtask()?), ..Default::default() };
    assert_unimplemented(client.begin(valid).await, "ExecutionService.Begin", 7);
    server.stop().await
}

#[tokio::test]
async fn step_and_halt_are_unimplemented_until_issue_7() -> anyhow::Result<()> {
    let server = start(ServiceKind::Execution).await?;
    let mut client = ExecutionServiceClient::new(server.channel.clone());
    assert_unimplemented(client.step(StepExecutionRequest::default()).await, "ExecutionService.Step", 7);
    assert_unimplemented(client.halt(HaltRequest::default()).await, "ExecutionService.Halt", 7);
    server.stop().await
}
