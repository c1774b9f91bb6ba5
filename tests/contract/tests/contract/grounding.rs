//! GroundingService (Ground, Reset) and SegmenterService (Segment), one server.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::{GROUNDING, SEGMENTER};

#[tokio::test]
async fn health_and_reflection_cover_both_services() -> anyhow::Result<()> {
    let server = start(ServiceKind::Grounding).await?;
    assert_serving(&server.channel, &[GROUNDING, SEGMENTER]).await?;
    assert_reflected(&server.channel, &[GROUNDING, SEGMENTER]).await?;
    server.stop().await
}
