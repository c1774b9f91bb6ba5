//! GroundingService (Ground, Reset) and SegmenterService (Segment), one server.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::{GROUNDING, SEGMENTER};
use cybo_proto::v1::grounding_service_client::GroundingServiceClient;
use cybo_proto::v1::segmenter_service_client::SegmenterServiceClient;
use cybo_proto::v1::{GroundRequest, ResetGroundingRequest, SegmentRequest};

#[tokio::test]
async fn health_and_reflection_cover_both_services() -> anyhow::Result<()> {
    let server = start(ServiceKind::Grounding).await?;
    assert_serving(&server.channel, &[GROUNDING, SEGMENTER]).await?;
    assert_reflected(&server.channel, &[GROUNDING, SEGMENTER]).await?;
    server.stop().await
}

#[tokio::test]
async fn every_rpc_is_unimplemented_until_issue_4() -> anyhow::Result<()> {
    let server = start(ServiceKind::Grounding).await?;
    let mut grounding = GroundingServiceClient::new(server.channel.clone());
    assert_unimplemented(grounding.ground(GroundRequest::default()).await, "GroundingService.Ground", 4);
    assert_unimplemented(grounding.reset(ResetGroundingRequest::default()).await, "GroundingService.Reset", 4);
    let mut segmenter = SegmenterServiceClient::new(server.channel.clone());
    assert_unimplemented(segmenter.segment(SegmentRequest::default()).await, "SegmenterService.Segment", 4);
    server.stop().await
}
