//! BridgeService: Reset, Observe, Step, EStop, GroundTruth, per backend.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::BRIDGE;
use cybo_proto::v1::bridge_service_client::BridgeServiceClient;
use cybo_proto::v1::{EStopRequest, GroundTruthRequest, ObserveRequest, ResetBodyRequest, StepBodyRequest};
use cybo_runtime::config::BridgeBackend;

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Bridge).await?;
    assert_serving(&server.channel, &[BRIDGE]).await?;
    assert_reflected(&server.channel, &[BRIDGE]).await?;
    server.stop().await
}

async fn assert_all_unimplemented(client: &mut BridgeServiceClient<tonic::transport::Channel>, issue: u32) {
    let reset = ResetBodyRequest { scene: "tidy-desk".to_owned(), seed: 7 };
    assert_unimplemented(client.reset(reset).await, "BridgeService.Reset", issue);
    assert_unimplemented(client.observe(ObserveRequest::default()).await, "BridgeService.Observe", issue);
    assert_unimplemented(client.step(StepBodyRequest::default()).await, "BridgeService.Step", issue);
    assert_unimplemented(client.e_stop(EStopRequest::default()).await, "BridgeService.EStop", issue);
}

#[tokio::test]
async fn sim_backend_is_unimplemented_until_issue_3() -> anyhow::Result<()> {
    let server = start(ServiceKind::Bridge).await?;
    let mut client = BridgeServiceClient::new(server.channel.clone());
    assert_all_unimplemented(&mut client, 3).await;
    assert_unimplemented(client.ground_truth(GroundTruthRequest::default()).await, "BridgeService.GroundTruth", 3);
    server.stop().await
}

#[tokio::test]
async fn g1_backend_is_unimplemented_until_issue_9_and_has_no_ground_truth() -> anyhow::Result<()> {
    let mut config = test_config();
    config.bridge.backend = BridgeBackend::G1;
    let server = start_with(ServiceKind::Bridge, config).await?;
    let mut client = BridgeServiceClient::new(server.channel.clone());
    assert_all_unimplemented(&mut client, 9).await;
    let status = client.ground_truth(GroundTruthRequest::default()).await.expect_err("sim only");
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    assert!(status.message().contains("only with the `sim` backend"), "{}", status.message());
    server.stop().await
}
