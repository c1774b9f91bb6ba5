//! The gRPC `ExecutionService` around the execution core.
//!
//! This is the skeleton of issue 2: `Begin` already converts and validates
//! its subtask (`INVALID_ARGUMENT` with the field path), then every RPC
//! answers `UNIMPLEMENTED` naming what is missing; the coordinator that turns
//! a subtask, its handle and the robot state into body commands arrives with
//! issue 7.
//!
//! The module uses only the shared crates (`cybo-proto`, `cybo-model`,
//! `cybo-runtime`), not the rest of this crate, so it compiles on its own.

use cybo_proto::v1::execution_service_server::{ExecutionService, ExecutionServiceServer};
use cybo_proto::v1::{
    BeginRequest, BeginResponse, HaltRequest, HaltResponse, StepExecutionRequest, StepExecutionResponse,
};
use cybo_runtime::{Config, NotYet, ServeError, ServeOptions, ServiceError};
use std::future::Future;
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::EXECUTION];

/// The issue that brings the execution logic.
pub const LOGIC_ISSUE: u32 = 7;

/// The execution service's one error type at the gRPC boundary.
#[derive(Debug, thiserror::Error)]
pub enum ExecutionServiceError {
    /// A required request field is absent.
    #[error("missing field `{0}`")]
    Missing(&'static str),
    /// The request's subtask does not convert or validate.
    #[error("invalid subtask: {0}")]
    InvalidSubtask(cybo_model::ValidationErrors),
    /// The logic arrives with a later issue.
    #[error(transparent)]
    NotYet(#[from] NotYet),
}

impl ServiceError for ExecutionServiceError {
    fn code(&self) -> Code {
        match self {
            Self::Missing(_) | Self::InvalidSubtask(_) => Code::InvalidArgument,
            Self::NotYet(e) => e.code(),
        }
    }
}

impl From<ExecutionServiceError> for Status {
    fn from(e: ExecutionServiceError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

fn not_yet(rpc: &'static str, missing: &'static str) -> Status {
    ExecutionServiceError::NotYet(NotYet { rpc, missing, issue: LOGIC_ISSUE }).into()
}

/// The execution gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Execution {
    _config: cybo_runtime::config::ExecutionConfig,
}

impl Execution {
    /// An execution handler configured by `config.execution`.
    pub fn new(config: &Config) -> Self {
        Self { _config: config.execution.clone() }
    }
}

#[tonic::async_trait]
impl ExecutionService for Execution {
    async fn begin(&self, request: Request<BeginRequest>) -> Result<Response<BeginResponse>, Status> {
        let subtask = request.into_inner().subtask.ok_or(ExecutionServiceError::Missing("subtask"))?;
        let _subtask = cybo_model::Subtask::try_from(subtask).map_err(ExecutionServiceError::InvalidSubtask)?;
        Err(not_yet(
            "ExecutionService.Begin",
            "the coordinator that chooses a primitive for the subtask (approach with a gait, upper-body MPC manipulation)",
        ))
    }

    async fn step(&self, _request: Request<StepExecutionRequest>) -> Result<Response<StepExecutionResponse>, Status> {
        Err(not_yet(
            "ExecutionService.Step",
            "turning a tick into body commands (the gait policy and the upper-body MPC behind the coordinator)",
        ))
    }

    async fn halt(&self, _request: Request<HaltRequest>) -> Result<Response<HaltResponse>, Status> {
        Err(not_yet("ExecutionService.Halt", "the coordinator's command that brings the body to rest"))
    }
}

/// The execution tonic service.
pub fn service(config: &Config) -> ExecutionServiceServer<Execution> {
    ExecutionServiceServer::new(Execution::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config))
}

/// Serves execution on `listener` until `shutdown` resolves, then drains
/// within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}
