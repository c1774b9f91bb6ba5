//! The agent's one error enum, mapped to a gRPC code, an HTTP status and an
//! RFC 9457 problem-details document.

use cybo_runtime::ServiceError;
use http::StatusCode;
use serde::Serialize;
use tonic::Code;

/// Why an Agent API request failed.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The request is malformed (bad JSON, a missing or out-of-range field).
    #[error("{0}")]
    InvalidArgument(String),
    /// The instruction is longer than `agent.max_instruction_chars`.
    #[error("instruction is {len} characters long; at most {max} are accepted")]
    InstructionTooLong {
        /// Its length in characters.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The request body is larger than `agent.max_body_bytes`.
    #[error("request body exceeds {max} bytes")]
    BodyTooLarge {
        /// The limit.
        max: usize,
    },
    /// No task has this id.
    #[error("no task with id {0:?}")]
    TaskNotFound(String),
    /// No such route.
    #[error("no route {method} {path}")]
    RouteNotFound {
        /// The request method.
        method: String,
        /// The request path.
        path: String,
    },
    /// The robot already runs a task (one active task per robot).
    #[error("robot {robot:?} is busy with task {active_task_id}; cancel it or wait until it ends")]
    RobotBusy {
        /// The robot.
        robot: String,
        /// Its active task.
        active_task_id: String,
    },
    /// The task has already ended.
    #[error("task {task_id} has already ended ({state})")]
    TaskEnded {
        /// The task.
        task_id: String,
        /// Its final state.
        state: &'static str,
    },
    /// The task cannot be resumed from its state.
    #[error("task {task_id} is {state}; only INTERRUPTED tasks can be resumed")]
    NotResumable {
        /// The task.
        task_id: String,
        /// Its state.
        state: &'static str,
    },
    /// No or an unknown bearer token.
    #[error("{0}")]
    Unauthenticated(&'static str),
    /// The token lacks the scope.
    #[error("token {token:?} lacks the {scope} scope")]
    Forbidden {
        /// The token's name.
        token: String,
        /// The scope needed.
        scope: &'static str,
    },
    /// The agent is shutting down.
    #[error("the agent is shutting down")]
    ShuttingDown,
    /// The task store failed (details logged, never sent).
    #[error("task store: {0}")]
    Store(#[from] rusqlite::Error),
    /// A stored record could not be decoded (details logged, never sent).
    #[error("task store holds an undecodable record: {0}")]
    Corrupt(String),
    /// A task runner vanished.
    #[error("internal: {0}")]
    Internal(String),
}

impl AgentError {
    /// The short slug naming the problem type (`urn:cybo:problem:<slug>`).
    pub fn slug(&self) -> &'static str {
        match self {
            Self::InvalidArgument(_) => "invalid-argument",
            Self::InstructionTooLong { .. } => "instruction-too-long",
            Self::BodyTooLarge { .. } => "body-too-large",
            Self::TaskNotFound(_) => "task-not-found",
            Self::RouteNotFound { .. } => "route-not-found",
            Self::RobotBusy { .. } => "robot-busy",
            Self::TaskEnded { .. } => "task-ended",
            Self::NotResumable { .. } => "not-resumable",
            Self::Unauthenticated(_) => "unauthenticated",
            Self::Forbidden { .. } => "forbidden",
            Self::ShuttingDown => "shutting-down",
            Self::Store(_) | Self::Corrupt(_) | Self::Internal(_) => "internal",
        }
    }

    fn title(&self) -> &'static str {
        match self {
            Self::InvalidArgument(_) => "Invalid request",
            Self::InstructionTooLong { .. } => "Instruction too long",
            Self::BodyTooLarge { .. } => "Request body too large",
            Self::TaskNotFound(_) => "Task not found",
            Self::RouteNotFound { .. } => "Not found",
            Self::RobotBusy { .. } => "Robot busy",
            Self::TaskEnded { .. } => "Task already ended",
            Self::NotResumable { .. } => "Task not resumable",
            Self::Unauthenticated(_) => "Unauthenticated",
            Self::Forbidden { .. } => "Forbidden",
            Self::ShuttingDown => "Shutting down",
            Self::Store(_) | Self::Corrupt(_) | Self::Internal(_) => "Internal error",
        }
    }

    /// The RFC 9457 problem-details document of this error (internal errors
    /// are logged here, once, and answered with a generic detail).
    pub fn problem(&self, instance: Option<String>) -> Problem {
        let status = self.http_status();
        let detail = cybo_runtime::error::public_message(self);
        if cybo_runtime::error::is_internal(self.code()) {
            tracing::error!(error = %self, "internal error");
        }
        Problem {
            r#type: format!("urn:cybo:problem:{}", self.slug()),
            title: self.title().to_owned(),
            status: status.as_u16(),
            detail,
            instance,
            code: format!("{:?}", self.code()),
            active_task_id: match self {
                Self::RobotBusy { active_task_id, .. } => Some(active_task_id.clone()),
                _ => None,
            },
        }
    }
}

impl ServiceError for AgentError {
    fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) | Self::InstructionTooLong { .. } => Code::InvalidArgument,
            Self::BodyTooLarge { .. } => Code::ResourceExhausted,
            Self::TaskNotFound(_) | Self::RouteNotFound { .. } => Code::NotFound,
            Self::RobotBusy { .. } | Self::TaskEnded { .. } | Self::NotResumable { .. } => Code::FailedPrecondition,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::Forbidden { .. } => Code::PermissionDenied,
            Self::ShuttingDown => Code::Unavailable,
            Self::Store(_) | Self::Corrupt(_) | Self::Internal(_) => Code::Internal,
        }
    }

    fn http_status(&self) -> StatusCode {
        match self {
            // A conflict with the robot's or the task's state, not a bad request.
            Self::RobotBusy { .. } | Self::TaskEnded { .. } | Self::NotResumable { .. } => StatusCode::CONFLICT,
            Self::BodyTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            other => cybo_runtime::error::http_status(other.code()),
        }
    }
}

impl From<AgentError> for tonic::Status {
    fn from(e: AgentError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// An RFC 9457 problem-details document (`application/problem+json`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Problem {
    /// A URN naming the problem type, e.g. `urn:cybo:problem:robot-busy`.
    pub r#type: String,
    /// Short summary of the type.
    pub title: String,
    /// The HTTP status.
    pub status: u16,
    /// What went wrong, for this occurrence.
    pub detail: String,
    /// The request path.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
    /// Extension: the gRPC code the same error has on the gRPC API.
    pub code: String,
    /// Extension: the task holding the robot (409 `robot-busy` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub active_task_id: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conflicts_are_409_and_name_the_active_task() {
        let e = AgentError::RobotBusy { robot: "g1".into(), active_task_id: "t-1".into() };
        assert_eq!(e.http_status(), StatusCode::CONFLICT);
        assert_eq!(e.code(), Code::FailedPrecondition);
        let p = e.problem(Some("/v1/tasks".into()));
        assert_eq!(p.status, 409);
        assert_eq!(p.active_task_id.as_deref(), Some("t-1"));
        assert!(p.detail.contains("t-1"));
        assert_eq!(p.r#type, "urn:cybo:problem:robot-busy");
    }

    #[test]
    fn internal_errors_hide_their_details() {
        let e = AgentError::Corrupt("row 7 of /secret/db".into());
        let p = e.problem(None);
        assert_eq!(p.status, 500);
        assert!(!p.detail.contains("secret"), "{}", p.detail);
    }

    #[test]
    fn auth_statuses() {
        assert_eq!(AgentError::Unauthenticated("no token").http_status(), StatusCode::UNAUTHORIZED);
        let f = AgentError::Forbidden { token: "r".into(), scope: "command" };
        assert_eq!(f.http_status(), StatusCode::FORBIDDEN);
        assert_eq!(AgentError::BodyTooLarge { max: 1 }.http_status(), StatusCode::PAYLOAD_TOO_LARGE);
    }
}
