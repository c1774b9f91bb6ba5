//! The planner service: an instruction (+ image, + scene summary) becomes a
//! validated plan; `Replan` revises a plan from the feedback record keeping
//! completed subtasks; `Verify` asks a VLM whether a subtask is done.
//!
//! This is the skeleton of issue 2: incoming plans and subtasks are already
//! converted and validated (`INVALID_ARGUMENT` with the field path), and each
//! RPC then answers `UNIMPLEMENTED` naming what is missing; the rule planner,
//! the VLM backends and replanning arrive with issue 6.

use cybo_proto::v1::planner_service_server::{PlannerService, PlannerServiceServer};
use cybo_proto::v1::{PlanRequest, PlanResponse, ReplanRequest, ReplanResponse, VerifyRequest, VerifyResponse};
use cybo_runtime::{Config, NotYet, ServeError, ServeOptions, ServiceError};
use std::future::Future;
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::PLANNER];

/// The issue that brings the planner's logic.
pub const LOGIC_ISSUE: u32 = 6;

/// The planner's one error type.
#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    /// A required request field is absent.
    #[error("missing field `{0}`")]
    Missing(&'static str),
    /// The request's plan does not convert or validate.
    #[error("invalid plan: {0}")]
    InvalidPlan(cybo_model::ValidationErrors),
    /// The request's subtask does not convert or validate.
    #[error("invalid subtask: {0}")]
    InvalidSubtask(cybo_model::ValidationErrors),
    /// The logic arrives with a later issue.
    #[error(transparent)]
    NotYet(#[from] NotYet),
}

impl ServiceError for PlannerError {
    fn code(&self) -> Code {
        match self {
            Self::Missing(_) | Self::InvalidPlan(_) | Self::InvalidSubtask(_) => Code::InvalidArgument,
            Self::NotYet(e) => e.code(),
        }
    }
}

impl From<PlannerError> for Status {
    fn from(e: PlannerError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// The planner's gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Planner {
    _config: cybo_runtime::config::PlannerConfig,
}

impl Planner {
    /// A planner configured by `config.planner`.
    pub fn new(config: &Config) -> Self {
        Self { _config: config.planner.clone() }
    }
}

fn not_yet(rpc: &'static str, missing: &'static str) -> PlannerError {
    PlannerError::NotYet(NotYet { rpc, missing, issue: LOGIC_ISSUE })
}

#[tonic::async_trait]
impl PlannerService for Planner {
    async fn plan(&self, _request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        Err(not_yet(
            "PlannerService.Plan",
            "compiling an instruction into a plan (the embedded rule planner and the VLM backends)",
        )
        .into())
    }

    async fn replan(&self, request: Request<ReplanRequest>) -> Result<Response<ReplanResponse>, Status> {
        let plan = request.into_inner().plan.ok_or(PlannerError::Missing("plan"))?;
        let _plan = cybo_model::Plan::try_from(plan).map_err(PlannerError::InvalidPlan)?;
        Err(not_yet(
            "PlannerService.Replan",
            "revising a plan from the feedback record while keeping completed subtasks",
        )
        .into())
    }

    async fn verify(&self, request: Request<VerifyRequest>) -> Result<Response<VerifyResponse>, Status> {
        let subtask = request.into_inner().subtask.ok_or(PlannerError::Missing("subtask"))?;
        let _subtask = cybo_model::Subtask::try_from(subtask).map_err(PlannerError::InvalidSubtask)?;
        Err(not_yet("PlannerService.Verify", "semantic verification of a subtask by a VLM backend").into())
    }
}

/// The planner's tonic service.
pub fn service(config: &Config) -> PlannerServiceServer<Planner> {
    PlannerServiceServer::new(Planner::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config))
}

/// Serves the planner on `listener` until `shutdown` resolves, then drains
/// within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}
