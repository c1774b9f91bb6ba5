//! PlannerService: Plan, Replan, Verify.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::PLANNER;
use cybo_proto::v1::planner_service_client::PlannerServiceClient;
use cybo_proto::v1::{Feedback, ReplanRequest, VerifyRequest};

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Planner).await?;
    assert!(server.addr.ip().is_loopback() && server.addr.port() != 0, "{}", server.addr);
    assert_serving(&server.channel, &[PLANNER]).await?;
    assert_reflected(&server.channel, &[PLANNER]).await?;
    server.stop().await
}

#[tokio::test]
async fn replan_validates_the_plan_first() -> anyhow::Result<()> {
    let server = start(ServiceKind::Planner).await?;
    let mut client = PlannerServiceClient::new(server.channel.clone());

    assert_invalid(client.replan(ReplanRequest::default()).await, &["missing field `plan`"]);

    let broken = ReplanRequest { plan: Some(broken_plan()?), ..Default::default() };
    let paths: Vec<String> = BROKEN_PATHS.iter().map(|p| format!("subtasks[0].{p}")).collect();
    let mut needles = vec!["invalid plan: "];
    needles.extend(paths.iter().map(String::as_str));
    assert_invalid(client.replan(broken).await, &needles);

    let no_feedback = ReplanRequest {
        plan: Some(appendix_plan()?),
        feedback: Some(Feedback::default()),
        completed_subtask_ids: vec![],
        ..Default::default()
    };
    assert_invalid(client.replan(no_feedback).await, &["feedback.subtask"]);
    server.stop().await
}

#[tokio::test]
async fn verify_validates_the_subtask_first() -> anyhow::Result<()> {
    let server = start(ServiceKind::Planner).await?;
    let mut client = PlannerServiceClient::new(server.channel.clone());
    assert_invalid(client.verify(VerifyRequest::default()).await, &["missing field `subtask`"]);
    let broken = VerifyRequest { subtask: Some(broken_subtask()?), ..Default::default() };
    let mut needles = vec!["invalid subtask: "];
    needles.extend(BROKEN_PATHS);
    assert_invalid(client.verify(broken).await, &needles);
    // The default rules backend has no VLM to verify with.
    let valid = VerifyRequest { subtask: Some(appendix_subtask()?), ..Default::default() };
    let status = client.verify(valid).await.expect_err("rules backend");
    assert_eq!(status.code(), tonic::Code::Unavailable, "{}", status.message());
    server.stop().await
}
