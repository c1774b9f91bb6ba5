//! The supervisor service: evaluates a subtask's predicates on the stream of
//! workspace states and reports a verdict (`in_progress | done | blocked |
//! failed`, `uncertain`, per-predicate results, diagnostics) and, when
//! blocked or failed, the feedback record F_t (paper §III-C, §III-D).
//!
//! - [`eval`]: the pure synchronous core, `evaluate(history, subtask,
//!   workspace, robot) -> Verdict` (no I/O, no clock: time is the stamps);
//! - [`measure`]: φ(k, a; W_t) per predicate key;
//! - [`feedback`]: F_t from a verdict;
//! - [`vlm`]: optional semantic verification through the planner (off by default);
//! - [`docs`]: the predicate table of `docs/supervisor.md`, from the registry;
//! - this module: the gRPC service, which keeps one [`History`] per session
//!   and subtask.

pub mod docs;
pub mod eval;
pub mod feedback;
pub mod measure;
pub mod robot;
pub mod vlm;

use std::collections::HashMap;
use std::future::Future;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use cybo_model::{Subtask, ValidationErrors, WorkspaceState};
use cybo_proto::v1 as pb;
use cybo_proto::v1::supervisor_service_server::{SupervisorService, SupervisorServiceServer};
use cybo_proto::v1::{EvaluateRequest, EvaluateResponse, ResetSupervisorRequest, ResetSupervisorResponse};
use cybo_runtime::{Config, ServeError, ServeOptions, ServiceError};
use serde::{Deserialize, Serialize};
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

pub use eval::{EvalConfig, EvalError, Evaluator, History, evaluate};
pub use robot::RobotView;
pub use vlm::VlmConfig;

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::SUPERVISOR];

/// The supervisor's one error type.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    /// A required request field is absent or empty.
    #[error("missing field `{0}`")]
    Missing(&'static str),
    /// The request's subtask does not convert or validate; paths are
    /// relative to the subtask (`success_conditions[0].args.support`).
    #[error("invalid subtask: {0}")]
    InvalidSubtask(ValidationErrors),
    /// The workspace state or robot state does not convert; paths start
    /// with the request field (`workspace.objects[0].confidence`).
    #[error("invalid request: {0}")]
    Invalid(ValidationErrors),
    /// The frame cannot be evaluated against this subtask's history.
    #[error(transparent)]
    Eval(#[from] EvalError),
}

impl ServiceError for SupervisorError {
    fn code(&self) -> Code {
        match self {
            Self::Missing(_) | Self::InvalidSubtask(_) | Self::Invalid(_) | Self::Eval(_) => Code::InvalidArgument,
        }
    }
}

impl From<SupervisorError> for Status {
    fn from(e: SupervisorError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// Settings of the supervisor service.
///
/// Not yet part of `cybo_runtime::Config` (whose `[supervisor]` section has
/// only `listen`); [`Supervisor::with_settings`] takes them directly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisorSettings {
    pub eval: EvalConfig,
    pub vlm: VlmConfig,
    /// Sessions kept; the least recently used one is dropped past this.
    pub max_sessions: usize,
}

impl Default for SupervisorSettings {
    fn default() -> Self {
        SupervisorSettings { eval: EvalConfig::default(), vlm: VlmConfig::default(), max_sessions: 256 }
    }
}

#[derive(Debug)]
struct Entry {
    wire: pb::Subtask,
    subtask: Subtask,
    history: History,
}

#[derive(Debug, Default)]
struct Session {
    last_used: u64,
    subtasks: HashMap<u32, Entry>,
}

#[derive(Debug, Default)]
struct Sessions {
    clock: u64,
    map: HashMap<String, Session>,
}

impl Sessions {
    fn session(&mut self, id: &str, max: usize) -> &mut Session {
        self.clock += 1;
        if !self.map.contains_key(id) && self.map.len() >= max.max(1) {
            let oldest = self.map.iter().min_by_key(|(_, s)| s.last_used).map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                tracing::info!(session = %k, "dropping least recently used supervisor session");
                self.map.remove(&k);
            }
        }
        let clock = self.clock;
        let s = self.map.entry(id.to_owned()).or_default();
        s.last_used = clock;
        s
    }
}

/// The supervisor's gRPC handler.
#[derive(Debug, Clone)]
pub struct Supervisor {
    evaluator: Arc<Evaluator>,
    settings: Arc<SupervisorSettings>,
    sessions: Arc<Mutex<Sessions>>,
    verifier: Arc<OnceLock<Option<vlm::Verifier>>>,
}

impl Default for Supervisor {
    fn default() -> Self {
        Supervisor::with_settings(SupervisorSettings::default())
    }
}

impl Supervisor {
    /// A supervisor configured by `config.supervisor` (default settings).
    pub fn new(_config: &Config) -> Self {
        Supervisor::default()
    }

    /// A supervisor with explicit settings.
    pub fn with_settings(settings: SupervisorSettings) -> Self {
        Supervisor {
            evaluator: Arc::new(Evaluator::new(settings.eval.clone())),
            settings: Arc::new(settings),
            sessions: Arc::default(),
            verifier: Arc::default(),
        }
    }

    fn verifier(&self) -> Option<&vlm::Verifier> {
        if !self.settings.vlm.enabled {
            return None;
        }
        self.verifier
            .get_or_init(|| match vlm::Verifier::new(&self.settings.vlm) {
                Ok(v) => Some(v),
                Err(e) => {
                    tracing::warn!(error = %e, "vlm verification disabled");
                    None
                }
            })
            .as_ref()
    }

    /// Evaluates one request synchronously (the gRPC handler adds the
    /// optional VLM call). Returns the subtask used, the verdict and the
    /// workspace state.
    fn evaluate_sync(
        &self,
        req: EvaluateRequest,
    ) -> Result<(Subtask, cybo_model::Verdict, WorkspaceState), SupervisorError> {
        let wire = req.subtask.ok_or(SupervisorError::Missing("subtask"))?;
        let subtask = Subtask::try_from(wire.clone()).map_err(SupervisorError::InvalidSubtask)?;
        if req.session_id.is_empty() {
            return Err(SupervisorError::Missing("session_id"));
        }
        let workspace = req.workspace.ok_or(SupervisorError::Missing("workspace"))?;
        let workspace =
            WorkspaceState::try_from(workspace).map_err(|e| SupervisorError::Invalid(e.prefixed("workspace")))?;
        let robot = req
            .robot
            .map(RobotView::try_from)
            .transpose()
            .map_err(|e| SupervisorError::Invalid(e.prefixed("robot")))?;
        let mut sessions = self.sessions.lock().unwrap_or_else(PoisonError::into_inner);
        let session = sessions.session(&req.session_id, self.settings.max_sessions);
        let id = wire.subtask_id;
        let entry = match session.subtasks.entry(id) {
            // The same subtask keeps its history; a changed one starts afresh.
            std::collections::hash_map::Entry::Occupied(o) if o.get().wire == wire => o.into_mut(),
            std::collections::hash_map::Entry::Occupied(mut o) => {
                o.insert(Entry { wire, subtask, history: History::new() });
                o.into_mut()
            }
            std::collections::hash_map::Entry::Vacant(v) => v.insert(Entry { wire, subtask, history: History::new() }),
        };
        let verdict = self.evaluator.evaluate(&mut entry.history, &entry.subtask, &workspace, robot.as_ref())?;
        Ok((entry.subtask.clone(), verdict, workspace))
    }
}

#[tonic::async_trait]
impl SupervisorService for Supervisor {
    async fn evaluate(&self, request: Request<EvaluateRequest>) -> Result<Response<EvaluateResponse>, Status> {
        let (subtask, mut verdict, workspace) = self.evaluate_sync(request.into_inner())?;
        if let Some(v) = self.verifier()
            && vlm::wanted(&verdict)
        {
            match v.verify(&subtask, &verdict).await {
                Ok((completed, rationale)) => vlm::apply(&mut verdict, completed, &rationale),
                Err(e) => tracing::warn!(error = %e, subtask = subtask.subtask_id, "vlm verification skipped"),
            }
        }
        let feedback = feedback::feedback(&subtask, &verdict, &workspace, 0);
        cybo_runtime::metrics::supervisor_verdict(verdict.status.as_str());
        Ok(Response::new(EvaluateResponse {
            verdict: Some((&verdict).into()),
            feedback: feedback.as_ref().map(Into::into),
        }))
    }

    async fn reset(
        &self,
        request: Request<ResetSupervisorRequest>,
    ) -> Result<Response<ResetSupervisorResponse>, Status> {
        let req = request.into_inner();
        if req.session_id.is_empty() {
            return Err(SupervisorError::Missing("session_id").into());
        }
        let mut sessions = self.sessions.lock().unwrap_or_else(PoisonError::into_inner);
        match req.subtask_id {
            None => {
                sessions.map.remove(&req.session_id);
            }
            Some(id) => {
                if let Some(s) = sessions.map.get_mut(&req.session_id) {
                    s.subtasks.remove(&id);
                }
            }
        }
        Ok(Response::new(ResetSupervisorResponse {}))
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
    run_with(config, SupervisorSettings::default(), listener, shutdown).await
}

/// [`run`] with explicit supervisor settings.
pub async fn run_with<F>(
    config: Config,
    settings: SupervisorSettings,
    listener: TcpListener,
    shutdown: F,
) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    let supervisor = Supervisor::with_settings(settings);
    let routes = Routes::new(SupervisorServiceServer::new(supervisor.clone()));
    // in-process callers get `Evaluate`'s messages moved, not encoded
    // (`cybo_runtime::inproc`); the answer is the supervisor's own
    let local = cybo_runtime::inproc::LocalMethods::new().unary(
        cybo_proto::methods::SUPERVISOR_EVALUATE,
        move |r: tonic::Request<cybo_proto::v1::EvaluateRequest>| {
            let s = supervisor.clone();
            async move { s.evaluate(r).await }
        },
    );
    cybo_runtime::serve_with_local(listener, routes, local, SERVICE_NAMES, &options, shutdown).await
}
