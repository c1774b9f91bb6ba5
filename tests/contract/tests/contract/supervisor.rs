//! SupervisorService: Evaluate, Reset.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::SUPERVISOR;
use cybo_proto::v1::EvaluateRequest;
use cybo_proto::v1::supervisor_service_client::SupervisorServiceClient;

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    assert_serving(&server.channel, &[SUPERVISOR]).await?;
    assert_reflected(&server.channel, &[SUPERVISOR]).await?;
    server.stop().await
}

#[tokio::test]
async fn evaluate_validates_the_subtask() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    assert_invalid(client.evaluate(EvaluateRequest::default()).await, &["missing field `subtask`"]);
    let broken = EvaluateRequest { subtask: Some(broken_subtask()?), ..Default::default() };
    let mut needles = vec!["invalid subtask: "];
    needles.extend(BROKEN_PATHS);
    assert_invalid(client.evaluate(broken).await, &needles);
    server.stop().await
}
