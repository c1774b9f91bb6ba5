//! The grounding service: an observation and the task's entity queries become
//! a workspace state (objects with centroid, extent, orientation, confidence,
//! tracks over time, pairwise relations). It also hosts the segmenter port
//! (`SegmenterService`), which a SAM3 server implements too.
//!
//! This is the skeleton of issue 2: every RPC answers `UNIMPLEMENTED` naming
//! what is missing; segmentation, the 3D lift and tracking arrive with issue 4.

use cybo_proto::v1::grounding_service_server::{GroundingService, GroundingServiceServer};
use cybo_proto::v1::segmenter_service_server::{SegmenterService, SegmenterServiceServer};
use cybo_proto::v1::{
    GroundRequest, GroundResponse, ResetGroundingRequest, ResetGroundingResponse, SegmentRequest, SegmentResponse,
};
use cybo_runtime::{Config, NotYet, ServeError, ServeOptions, ServiceError};
use std::future::Future;
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::GROUNDING, cybo_proto::names::SEGMENTER];

/// The issue that brings the grounding logic.
pub const LOGIC_ISSUE: u32 = 4;

/// The grounding service's one error type.
#[derive(Debug, thiserror::Error)]
pub enum GroundingError {
    /// The logic arrives with a later issue.
    #[error(transparent)]
    NotYet(#[from] NotYet),
}

impl ServiceError for GroundingError {
    fn code(&self) -> Code {
        match self {
            Self::NotYet(e) => e.code(),
        }
    }
}

impl From<GroundingError> for Status {
    fn from(e: GroundingError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

fn not_yet(rpc: &'static str, missing: &'static str) -> GroundingError {
    GroundingError::NotYet(NotYet { rpc, missing, issue: LOGIC_ISSUE })
}

/// The grounding gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Grounding {
    _config: cybo_runtime::config::GroundingConfig,
}

impl Grounding {
    /// A grounding handler configured by `config.grounding`.
    pub fn new(config: &Config) -> Self {
        Self { _config: config.grounding.clone() }
    }
}

#[tonic::async_trait]
impl GroundingService for Grounding {
    async fn ground(&self, _request: Request<GroundRequest>) -> Result<Response<GroundResponse>, Status> {
        Err(not_yet(
            "GroundingService.Ground",
            "task-conditioned grounding (segmentation masks lifted to 3D, temporal filtering, candidate selection, relations)",
        )
        .into())
    }

    async fn reset(
        &self,
        _request: Request<ResetGroundingRequest>,
    ) -> Result<Response<ResetGroundingResponse>, Status> {
        Err(not_yet("GroundingService.Reset", "the per-session entity tracks that Reset clears").into())
    }
}

/// The segmenter port's gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Segmenter {
    _config: cybo_runtime::config::GroundingConfig,
}

impl Segmenter {
    /// A segmenter configured by `config.grounding`.
    pub fn new(config: &Config) -> Self {
        Self { _config: config.grounding.clone() }
    }
}

#[tonic::async_trait]
impl SegmenterService for Segmenter {
    async fn segment(&self, _request: Request<SegmentRequest>) -> Result<Response<SegmentResponse>, Status> {
        Err(not_yet(
            "SegmenterService.Segment",
            "the segmenter backends (`sim` from the instance-id image, and the SAM3 client)",
        )
        .into())
    }
}

/// The grounding tonic service.
pub fn service(config: &Config) -> GroundingServiceServer<Grounding> {
    GroundingServiceServer::new(Grounding::new(config))
}

/// The segmenter tonic service.
pub fn segmenter_service(config: &Config) -> SegmenterServiceServer<Segmenter> {
    SegmenterServiceServer::new(Segmenter::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config)).add_service(segmenter_service(config))
}

/// Serves grounding and the segmenter port on `listener` until `shutdown`
/// resolves, then drains within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}
