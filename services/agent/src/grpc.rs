//! The gRPC `cybo.v1.AgentService`: the same manager and rules as the HTTP
//! API; the bearer token travels in the `authorization` metadata.

use crate::auth::Auth;
use crate::error::AgentError;
use crate::runner::Manager;
use cybo_proto::v1 as pb;
use cybo_proto::v1::agent_service_server::AgentService;
use cybo_runtime::config::TokenScope;
use std::pin::Pin;
use std::sync::Arc;
use tokio_stream::{Stream, StreamExt, wrappers::ReceiverStream};
use tonic::{Request, Response, Status};

/// The gRPC handler.
#[derive(Debug, Clone)]
pub struct Agent {
    manager: Arc<Manager>,
    auth: Auth,
}

impl Agent {
    /// A handler over `manager`.
    pub fn new(manager: Arc<Manager>, auth: Auth) -> Self {
        Self { manager, auth }
    }

    fn authorize<T>(&self, request: &Request<T>, scope: TokenScope) -> Result<(), Status> {
        let header = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        self.auth.check(header, scope).map_err(Status::from)
    }
}

/// The event stream of `WatchTask`.
pub type EventStream = Pin<Box<dyn Stream<Item = Result<pb::TaskEvent, Status>> + Send>>;

#[tonic::async_trait]
impl AgentService for Agent {
    async fn submit_task(
        &self,
        request: Request<pb::SubmitTaskRequest>,
    ) -> Result<Response<pb::SubmitTaskResponse>, Status> {
        self.authorize(&request, TokenScope::Command)?;
        let r = request.into_inner();
        let submit = self.manager.validate(&r.instruction, &r.robot, r.options.unwrap_or_default())?;
        let task = self.manager.submit(submit)?;
        Ok(Response::new(pb::SubmitTaskResponse { task_id: task.task_id }))
    }

    async fn get_task(&self, request: Request<pb::GetTaskRequest>) -> Result<Response<pb::Task>, Status> {
        self.authorize(&request, TokenScope::Read)?;
        let id = request.into_inner().task_id;
        if id.is_empty() {
            return Err(AgentError::InvalidArgument("task_id: must not be empty".to_owned()).into());
        }
        Ok(Response::new(self.manager.get(&id)?))
    }

    type WatchTaskStream = EventStream;

    async fn watch_task(
        &self,
        request: Request<pb::WatchTaskRequest>,
    ) -> Result<Response<Self::WatchTaskStream>, Status> {
        self.authorize(&request, TokenScope::Read)?;
        let r = request.into_inner();
        if r.task_id.is_empty() {
            return Err(AgentError::InvalidArgument("task_id: must not be empty".to_owned()).into());
        }
        let rx = self.manager.watch(&r.task_id, r.after_seq)?;
        let stream = ReceiverStream::new(rx).map(Ok::<_, Status>);
        Ok(Response::new(Box::pin(stream)))
    }

    async fn cancel_task(
        &self,
        request: Request<pb::CancelTaskRequest>,
    ) -> Result<Response<pb::CancelTaskResponse>, Status> {
        self.authorize(&request, TokenScope::Command)?;
        let id = request.into_inner().task_id;
        if id.is_empty() {
            return Err(AgentError::InvalidArgument("task_id: must not be empty".to_owned()).into());
        }
        let task = self.manager.cancel(&id).await?;
        Ok(Response::new(pb::CancelTaskResponse { task: Some(task) }))
    }

    async fn list_tasks(
        &self,
        request: Request<pb::ListTasksRequest>,
    ) -> Result<Response<pb::ListTasksResponse>, Status> {
        self.authorize(&request, TokenScope::Read)?;
        let r = request.into_inner();
        if r.page_size > crate::store::MAX_PAGE_SIZE {
            return Err(
                AgentError::InvalidArgument(format!("page_size: at most {}", crate::store::MAX_PAGE_SIZE)).into()
            );
        }
        let (tasks, next_page_token) = self.manager.list(r.page_size, &r.page_token)?;
        Ok(Response::new(pb::ListTasksResponse { tasks, next_page_token }))
    }
}
