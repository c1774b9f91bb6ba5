//! The grounding service (paper §III-B): an observation and the task's entity
//! queries become a workspace state W_t (objects with centroid, extent,
//! orientation, confidence, tracks over time, pairwise relations) and the
//! target handle h_i. It also hosts the segmenter port (`SegmenterService`),
//! which the SAM3 server in `clients/sam3-server` implements too.
//!
//! Code map (pure synchronous cores, gRPC at the edge):
//! - [`frame`]: the wire frame validated once (field paths in every error), ray tables;
//! - [`mask`]: bitmap masks, the wire's RLE, erosion/dilation;
//! - [`segment`]: the segmenter port and its backends (`sim`, `remote`);
//! - [`lift`]: the hot path, mask + depth → centroid, boxes, normal, q;
//! - [`select`]: candidate scoring S_e(k);
//! - [`track`]: per-entity temporal filter, jump rejection, re-identification;
//! - [`ground`]: one request end to end, the sessions, [`GroundingSettings`].

pub mod frame;
pub mod ground;
pub mod lift;
pub mod mask;
pub mod segment;
pub mod select;
pub mod track;

use std::future::Future;
use std::sync::Arc;

use cybo_proto::v1::grounding_service_server::{GroundingService, GroundingServiceServer};
use cybo_proto::v1::segmenter_service_server::{SegmenterService, SegmenterServiceServer};
use cybo_proto::v1::{
    GroundRequest, GroundResponse, ResetGroundingRequest, ResetGroundingResponse, SegmentRequest, SegmentResponse,
};
use cybo_runtime::inproc::LocalMethods;
use cybo_runtime::{Config, ServeError, ServeOptions, ServiceError};
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

pub use ground::{GroundError, Grounder, GroundingSettings};
pub use segment::{RemoteSegmenter, Segmenter, SegmenterBackend, SimNoise, SimSegmenter};

use frame::FieldError;
use segment::SegmentError;

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::GROUNDING, cybo_proto::names::SEGMENTER];

/// The grounding service's one error type.
#[derive(Debug, thiserror::Error)]
pub enum GroundingError {
    /// A request field is missing or malformed (the message names its path).
    #[error(transparent)]
    InvalidArgument(#[from] FieldError),
    /// The segmenter backend cannot be reached or answered badly.
    #[error("{0}")]
    SegmenterUnavailable(String),
    /// The settings do not make a working service.
    #[error("invalid grounding settings: {0}")]
    Settings(String),
}

impl From<SegmentError> for GroundingError {
    fn from(e: SegmentError) -> Self {
        match e {
            SegmentError::Invalid(f) => Self::InvalidArgument(f),
            SegmentError::Unavailable(m) => Self::SegmenterUnavailable(format!("segmenter unavailable: {m}")),
        }
    }
}

impl From<GroundError> for GroundingError {
    fn from(e: GroundError) -> Self {
        match e {
            GroundError::Invalid(f) => Self::InvalidArgument(f),
            GroundError::Segment(s) => s.into(),
        }
    }
}

impl ServiceError for GroundingError {
    fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::SegmenterUnavailable(_) => Code::Unavailable,
            Self::Settings(_) => Code::FailedPrecondition,
        }
    }
}

impl From<GroundingError> for Status {
    fn from(e: GroundingError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// The segmenter backend the settings name.
pub fn segmenter_from_settings(settings: &GroundingSettings) -> Result<Arc<dyn Segmenter>, GroundingError> {
    let s = &settings.segmenter;
    Ok(match s.backend {
        SegmenterBackend::Sim => Arc::new(SimSegmenter::new(s.sim.clone(), s.score_threshold)),
        SegmenterBackend::Remote => {
            Arc::new(RemoteSegmenter::connect_lazy(&s.remote).map_err(|e| GroundingError::Settings(e.to_string()))?)
        }
    })
}

/// The grounding gRPC handler.
#[derive(Debug, Clone)]
pub struct Grounding {
    core: Arc<Grounder>,
}

impl Grounding {
    /// A grounding handler with the default settings (`sim` segmenter).
    pub fn new(_config: &Config) -> Self {
        let settings = GroundingSettings::default();
        let segmenter = Arc::new(SimSegmenter::new(settings.segmenter.sim.clone(), settings.segmenter.score_threshold));
        Self { core: Arc::new(Grounder::new(settings, segmenter)) }
    }

    /// A handler around a grounder (tests inject segmenters this way).
    pub fn from_core(core: Arc<Grounder>) -> Self {
        Self { core }
    }

    /// The grounder behind the handler.
    pub fn core(&self) -> &Arc<Grounder> {
        &self.core
    }
}

#[tonic::async_trait]
impl GroundingService for Grounding {
    async fn ground(&self, request: Request<GroundRequest>) -> Result<Response<GroundResponse>, Status> {
        let req = request.into_inner();
        let _timer = cybo_runtime::metrics::GROUNDING.start_timer();
        let resp = self.core.ground(&req).await.map_err(GroundingError::from)?;
        Ok(Response::new(resp))
    }

    async fn reset(&self, request: Request<ResetGroundingRequest>) -> Result<Response<ResetGroundingResponse>, Status> {
        let req = request.into_inner();
        self.core.reset(&req.session_id, &req.refs);
        Ok(Response::new(ResetGroundingResponse {}))
    }
}

/// The segmenter port's gRPC handler: the configured backend behind the
/// `SegmenterService` contract.
#[derive(Debug, Clone)]
pub struct Segmentation {
    backend: Arc<dyn Segmenter>,
    score_threshold: f64,
}

impl Segmentation {
    /// A segmenter handler with the default settings (`sim`).
    pub fn new(_config: &Config) -> Self {
        let s = GroundingSettings::default();
        Self {
            backend: Arc::new(SimSegmenter::new(s.segmenter.sim.clone(), s.segmenter.score_threshold)),
            score_threshold: s.segmenter.score_threshold,
        }
    }

    /// A handler around a backend.
    pub fn from_backend(backend: Arc<dyn Segmenter>, score_threshold: f64) -> Self {
        Self { backend, score_threshold }
    }
}

/// A checked segment request: image size, instance image, labels.
type CheckedSegment = (Option<(u32, u32)>, Option<frame::U16Image>, Vec<frame::Label>);

/// Checks a segment request; the phrases, image size and instance image.
fn check_segment_request(req: &SegmentRequest) -> Result<CheckedSegment, FieldError> {
    frame::check_segment_image(req.image.as_ref(), "image")?;
    if req.phrases.is_empty() {
        return Err(FieldError::new("phrases", "at least one phrase is required"));
    }
    for (i, p) in req.phrases.iter().enumerate() {
        if p.trim().is_empty() {
            return Err(FieldError::new(format!("phrases[{i}]"), "is empty"));
        }
    }
    if !(req.score_threshold.is_finite() && (0.0..=1.0).contains(&req.score_threshold)) {
        return Err(FieldError::new("score_threshold", format!("must be in [0, 1], got {}", req.score_threshold)));
    }
    let image = req.image.as_ref();
    let size = image.filter(|i| i.width > 0 && i.height > 0).map(|i| (i.width, i.height));
    let is_rgb = image.is_some_and(|i| i.encoding == cybo_proto::v1::ImageEncoding::Rgb8 as i32);
    let ids = match &req.instance_ids {
        Some(img) => Some(frame::instance_image_from_proto(img, if is_rgb { size } else { None }, "instance_ids")?),
        None => None,
    };
    let labels = frame::labels_from_proto(&req.labels, "labels")?;
    let size = if is_rgb { size } else { ids.as_ref().map(|i| (i.width, i.height)).or(size) };
    Ok((size, ids, labels))
}

#[tonic::async_trait]
impl SegmenterService for Segmentation {
    async fn segment(&self, request: Request<SegmentRequest>) -> Result<Response<SegmentResponse>, Status> {
        let req = request.into_inner();
        let (size, ids, labels) = check_segment_request(&req).map_err(GroundingError::from)?;
        let input = segment::SegmentInput {
            size: size.unwrap_or((0, 0)),
            image: req.image.as_ref(),
            phrases: &req.phrases,
            score_threshold: if req.score_threshold > 0.0 { req.score_threshold } else { self.score_threshold },
            instance_ids: ids.as_ref(),
            labels: &labels,
            stamp_nanos: req.stamp.map_or(0, |s| s.nanos),
            depth: None,
        };
        let out = self.backend.segment(&input).await.map_err(GroundingError::from)?;
        Ok(Response::new(segment::to_response(out)))
    }
}

/// The grounding tonic service (default settings).
pub fn service(config: &Config) -> GroundingServiceServer<Grounding> {
    service_for(Grounding::new(config))
}

/// The grounding tonic service around `grounding`.
pub fn service_for(grounding: Grounding) -> GroundingServiceServer<Grounding> {
    GroundingServiceServer::new(grounding).max_decoding_message_size(MAX_MESSAGE_BYTES)
}

/// The segmenter tonic service (default settings).
pub fn segmenter_service(config: &Config) -> SegmenterServiceServer<Segmentation> {
    SegmenterServiceServer::new(Segmentation::new(config)).max_decoding_message_size(MAX_MESSAGE_BYTES)
}

/// Largest request accepted: a 640×480 RGB-D frame with ids is ≈ 1.5 MB;
/// 1280×720 ≈ 4.6 MB.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Everything this server routes with the default settings (health and
/// reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config)).add_service(segmenter_service(config))
}

/// Everything this server routes with `settings`.
pub fn routes_with(settings: GroundingSettings) -> Result<Routes, GroundingError> {
    let (core, segmenter, threshold) = parts_with(settings)?;
    Ok(routes_for(core, segmenter, threshold))
}

/// The grounder, its segmenter backend and the score threshold.
type Parts = (Arc<Grounder>, Arc<dyn Segmenter>, f64);

/// The [`Parts`] `settings` make.
fn parts_with(settings: GroundingSettings) -> Result<Parts, GroundingError> {
    let segmenter = segmenter_from_settings(&settings)?;
    let threshold = settings.segmenter.score_threshold;
    Ok((Arc::new(Grounder::new(settings, segmenter.clone())), segmenter, threshold))
}

/// Routes around an existing grounder and segmenter backend.
pub fn routes_for(core: Arc<Grounder>, segmenter: Arc<dyn Segmenter>, score_threshold: f64) -> Routes {
    Routes::new(service_for(Grounding::from_core(core))).add_service(
        SegmenterServiceServer::new(Segmentation::from_backend(segmenter, score_threshold))
            .max_decoding_message_size(MAX_MESSAGE_BYTES),
    )
}

/// Serves grounding and the segmenter port on `listener` until `shutdown`
/// resolves, then drains within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    let grounding = Grounding::new(&config);
    let routes = Routes::new(service_for(grounding.clone())).add_service(segmenter_service(&config));
    cybo_runtime::serve_with_local(listener, routes, moved_methods(grounding), SERVICE_NAMES, &options, shutdown).await
}

/// In-process callers get `Ground`'s request (the RGB-D frame) moved, not
/// encoded ([`cybo_runtime::inproc`]); the answer is [`Grounding`]'s own
/// `ground`, validation included.
fn moved_methods(grounding: Grounding) -> LocalMethods {
    LocalMethods::new().unary(cybo_proto::methods::GROUNDING_GROUND, move |r: Request<GroundRequest>| {
        let g = grounding.clone();
        async move { g.ground(r).await }
    })
}

/// Why [`run_with`] stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The settings do not make a working service.
    #[error(transparent)]
    Settings(#[from] GroundingError),
    /// The server failed.
    #[error(transparent)]
    Serve(#[from] ServeError),
}

/// Like [`run`], with grounding settings (segmenter backend, noise model,
/// lift, selection and tracking parameters).
pub async fn run_with<F>(
    config: Config,
    settings: GroundingSettings,
    listener: TcpListener,
    shutdown: F,
) -> Result<(), RunError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    let (core, segmenter, threshold) = parts_with(settings)?;
    let routes = routes_for(core.clone(), segmenter, threshold);
    let local = moved_methods(Grounding::from_core(core));
    cybo_runtime::serve_with_local(listener, routes, local, SERVICE_NAMES, &options, shutdown).await?;
    Ok(())
}
