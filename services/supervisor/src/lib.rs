//! The supervisor service: evaluates a subtask's predicates on the stream of
//! workspace states and reports a verdict (`in_progress | done | blocked |
//! failed`, `uncertain`, per-predicate results, diagnostics).
//!
//! This is the skeleton of issue 2: `Evaluate` already converts and validates
//! its subtask (`INVALID_ARGUMENT` with the field path) and then answers
//! `UNIMPLEMENTED`; predicate evaluation over stable frames and the
//! per-session history arrive with issue 5.

use cybo_proto::v1::supervisor_service_server::{SupervisorService, SupervisorServiceServer};
use cybo_proto::v1::{EvaluateRequest, EvaluateResponse, ResetSupervisorRequest, ResetSupervisorResponse};
use cybo_runtime::{Config, NotYet, ServeError, ServeOptions, ServiceError};
use std::future::Future;
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::SUPERVISOR];

/// The issue that brings the supervisor's logic.
pub const LOGIC_ISSUE: u32 = 5;

/// The supervisor's one error type.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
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

impl ServiceError for SupervisorError {
    fn code(&self) -> Code {
        match self {
            Self::Missing(_) | Self::InvalidSubtask(_) => Code::InvalidArgument,
            Self::NotYet(e) => e.code(),
        }
    }
}

impl From<SupervisorError> for Status {
    fn from(e: SupervisorError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// The supervisor's gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Supervisor {
    _config: cybo_runtime::config::SupervisorConfig,
}

impl Supervisor {
    /// A supervisor configured by `config.supervisor`.
    pub fn new(config: &Config) -> Self {
        Self { _config: config.supervisor.clone() }
    }
}

fn not_yet(rpc: &'static str, missing: &'static str) -> SupervisorError {
    SupervisorError::NotYet(NotYet { rpc, missing, issue: LOGIC_ISSUE })
}

#[tonic::async_trait]
impl SupervisorService for Supervisor {
    async fn evaluate(&self, request: Request<EvaluateRequest>) -> Result<Response<EvaluateResponse>, Status> {
        let subtask = request.into_inner().subtask.ok_or(SupervisorError::Missing("subtask"))?;
        let _subtask = cybo_model::Subtask::try_from(subtask).map_err(SupervisorError::InvalidSubtask)?;
        Err(not_yet(
            "SupervisorService.Evaluate",
            "predicate evaluation over stable frames (the predicate registry's geometric measures, status, diagnostics, feedback)",
        )
        .into())
    }

    async fn reset(
        &self,
        _request: Request<ResetSupervisorRequest>,
    ) -> Result<Response<ResetSupervisorResponse>, Status> {
        Err(not_yet("SupervisorService.Reset", "the per-session predicate history that Reset clears").into())
    }
}

/// The supervisor's tonic service.
pub fn service(config: &Config) -> SupervisorServiceServer<Supervisor> {
    SupervisorServiceServer::new(Supervisor::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config))
}

/// Serves the supervisor on `listener` until `shutdown` resolves, then drains
/// within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}
