//! The agent service: the closed loop of one task at a time per robot
//! (plan, ground, supervise, execute, recover, replan), the public Agent API
//! and the task store.
//!
//! This is the skeleton of issue 2: every RPC answers `UNIMPLEMENTED` naming
//! what is missing; the loop, the task store and the HTTP/JSON API arrive
//! with issue 8.

pub mod episode;

use cybo_proto::v1::agent_service_server::{AgentService, AgentServiceServer};
use cybo_proto::v1::{
    CancelTaskRequest, CancelTaskResponse, GetTaskRequest, ListTasksRequest, ListTasksResponse, SubmitTaskRequest,
    SubmitTaskResponse, Task, TaskEvent, WatchTaskRequest,
};
use cybo_runtime::{Config, NotYet, ServeError, ServeOptions, ServiceError};
use std::future::Future;
use tokio::net::TcpListener;
use tonic::codegen::tokio_stream;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::AGENT];

/// The issue that brings the agent's logic.
pub const LOGIC_ISSUE: u32 = 8;

/// The agent's one error type.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The logic arrives with a later issue.
    #[error(transparent)]
    NotYet(#[from] NotYet),
}

impl ServiceError for AgentError {
    fn code(&self) -> Code {
        match self {
            Self::NotYet(e) => e.code(),
        }
    }
}

impl From<AgentError> for Status {
    fn from(e: AgentError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

fn not_yet(rpc: &'static str, missing: &'static str) -> Status {
    AgentError::NotYet(NotYet { rpc, missing, issue: LOGIC_ISSUE }).into()
}

/// The agent's gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Agent {
    _config: cybo_runtime::config::AgentConfig,
}

impl Agent {
    /// An agent configured by `config.agent`.
    pub fn new(config: &Config) -> Self {
        Self { _config: config.agent.clone() }
    }
}

const NO_STORE: &str = "the task store (tasks are not kept yet)";

#[tonic::async_trait]
impl AgentService for Agent {
    async fn submit_task(&self, _request: Request<SubmitTaskRequest>) -> Result<Response<SubmitTaskResponse>, Status> {
        Err(not_yet(
            "AgentService.SubmitTask",
            "the closed loop that runs a task (plan, ground, supervise, execute, recover, replan) and the task store",
        ))
    }

    async fn get_task(&self, _request: Request<GetTaskRequest>) -> Result<Response<Task>, Status> {
        Err(not_yet("AgentService.GetTask", NO_STORE))
    }

    type WatchTaskStream = tokio_stream::Empty<Result<TaskEvent, Status>>;

    async fn watch_task(&self, _request: Request<WatchTaskRequest>) -> Result<Response<Self::WatchTaskStream>, Status> {
        Err(not_yet("AgentService.WatchTask", "the task event stream (tasks and their events are not kept yet)"))
    }

    async fn cancel_task(&self, _request: Request<CancelTaskRequest>) -> Result<Response<CancelTaskResponse>, Status> {
        Err(not_yet("AgentService.CancelTask", NO_STORE))
    }

    async fn list_tasks(&self, _request: Request<ListTasksRequest>) -> Result<Response<ListTasksResponse>, Status> {
        Err(not_yet("AgentService.ListTasks", NO_STORE))
    }
}

/// The agent's tonic service.
pub fn service(config: &Config) -> AgentServiceServer<Agent> {
    AgentServiceServer::new(Agent::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config))
}

/// Serves the agent on `listener` until `shutdown` resolves, then drains
/// within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}
