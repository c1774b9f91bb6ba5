//! AgentService: SubmitTask, GetTask, WatchTask, CancelTask, ListTasks.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::AGENT;
use cybo_proto::v1::agent_service_client::AgentServiceClient;
use cybo_proto::v1::{CancelTaskRequest, GetTaskRequest, ListTasksRequest, SubmitTaskRequest, WatchTaskRequest};

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Agent).await?;
    assert_serving(&server.channel, &[AGENT]).await?;
    assert_reflected(&server.channel, &[AGENT]).await?;
    server.stop().await
}

#[tokio::test]
async fn every_rpc_is_unimplemented_until_issue_8() -> anyhow::Result<()> {
    let server = start(ServiceKind::Agent).await?;
    let mut client = AgentServiceClient::new(server.channel.clone());
    let submit = SubmitTaskRequest { instruction: "Help me tidy up the desk.".to_owned(), ..Default::default() };
    assert_unimplemented(client.submit_task(submit).await, "AgentService.SubmitTask", 8);
    assert_unimplemented(client.get_task(GetTaskRequest::default()).await, "AgentService.GetTask", 8);
    assert_unimplemented(client.watch_task(WatchTaskRequest::default()).await, "AgentService.WatchTask", 8);
    assert_unimplemented(client.cancel_task(CancelTaskRequest::default()).await, "AgentService.CancelTask", 8);
    assert_unimplemented(client.list_tasks(ListTasksRequest::default()).await, "AgentService.ListTasks", 8);
    server.stop().await
}
