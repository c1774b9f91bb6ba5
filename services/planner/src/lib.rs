//! The planner service: an instruction (+ image, + scene summary) becomes a
//! validated plan; `Replan` revises a plan from the feedback record keeping
//! completed subtasks; `Verify` asks a VLM whether a subtask is done.
//!
//! - [`rules`]: the embedded rule planner (default, no network) and its
//!   deterministic recovery;
//! - [`vlm`]: the OpenAI-compatible and Ollama backends with strict
//!   structured output, retries and bounded repair;
//! - [`settings`]: the backend settings (`[planner]` in the config file);
//! - [`scene`]: the scene summary and the rule planner's vocabulary;
//! - [`image`]: the RGB frame as a JPEG data URL.
//!
//! Every plan this service returns has passed `cybo_model::validate_plan`.
//! Error codes ([`PlannerError`]): an instruction outside the rule grammar,
//! or a malformed request, is `INVALID_ARGUMENT`; an instruction understood
//! but not expandable with the scene given, a model refusal, or no valid
//! answer within the repair budget is `FAILED_PRECONDITION`; `Verify` on the
//! rules backend and an unreachable model server are `UNAVAILABLE`; a model
//! server timeout is `DEADLINE_EXCEEDED`; an answer cut off at the token
//! limit is `RESOURCE_EXHAUSTED`.

pub mod image;
pub mod rules;
pub mod scene;
pub mod settings;
pub mod vlm;

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::Arc;

use cybo_proto::v1 as pb;
use cybo_proto::v1::planner_service_server::{PlannerService, PlannerServiceServer};
use cybo_proto::v1::{PlanRequest, PlanResponse, ReplanRequest, ReplanResponse, VerifyRequest, VerifyResponse};
use cybo_runtime::{Config, ServeError, ServeOptions, ServiceError};
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

pub use rules::{RulesError, SUPPORTED};
pub use scene::Scene;
pub use settings::{BackendKind, PlannerSettings};
pub use vlm::VlmError;

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::PLANNER];

/// The issue that brought the planner's logic.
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
    /// The request's image cannot be sent to a model.
    #[error("invalid image: {0}")]
    InvalidImage(#[from] image::ImageError),
    /// The rule planner produced nothing.
    #[error(transparent)]
    Rules(#[from] RulesError),
    /// A VLM backend produced nothing usable.
    #[error(transparent)]
    Vlm(#[from] VlmError),
    /// The RPC needs a VLM backend.
    #[error(
        "{0} needs a VLM backend; the rules backend has no vision model (set planner.backend = \"openai\" or \"ollama\")"
    )]
    NeedsVlm(&'static str),
    /// The backend could not be set up.
    #[error("planner backend setup failed: {0}")]
    Setup(String),
    /// The request's scene summary carries an invalid value.
    #[error("invalid scene summary: {0}")]
    InvalidScene(String),
}

impl ServiceError for PlannerError {
    fn code(&self) -> Code {
        match self {
            Self::Missing(_)
            | Self::InvalidPlan(_)
            | Self::InvalidSubtask(_)
            | Self::InvalidImage(_)
            | Self::InvalidScene(_) => Code::InvalidArgument,
            Self::Rules(RulesError::Unsupported { .. }) => Code::InvalidArgument,
            Self::Rules(RulesError::Scene { .. } | RulesError::Replan(_)) => Code::FailedPrecondition,
            Self::Rules(RulesError::Bug(_)) => Code::Internal,
            Self::Vlm(e) => match e {
                VlmError::Timeout { .. } => Code::DeadlineExceeded,
                VlmError::Unavailable { .. } | VlmError::Protocol(..) => Code::Unavailable,
                VlmError::Rejected { .. } | VlmError::Refused(_) | VlmError::Invalid { .. } => Code::FailedPrecondition,
                VlmError::Truncated { .. } => Code::ResourceExhausted,
            },
            Self::NeedsVlm(_) => Code::Unavailable,
            Self::Setup(_) => Code::FailedPrecondition,
        }
    }
}

impl From<PlannerError> for Status {
    fn from(e: PlannerError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// The request's scene summary (none: empty), checked
/// ([`scene::validate_summary`]).
fn scene_of(summary: Option<pb::SceneSummary>) -> Result<Scene, PlannerError> {
    let summary = summary.unwrap_or_default();
    scene::validate_summary(&summary).map_err(PlannerError::InvalidScene)?;
    Ok(Scene::from(&summary))
}

/// A plan with where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    pub plan: cybo_model::Plan,
    /// `rules`, `openai` or `ollama`.
    pub backend: &'static str,
    /// Model calls spent, repairs included (1 for rules).
    pub attempts: u32,
    /// Replan only: what changed.
    pub rationale: String,
}

#[derive(Debug)]
enum Backend {
    Rules,
    Vlm(vlm::VlmClient),
}

/// The planner's gRPC handler.
#[derive(Debug, Clone)]
pub struct Planner {
    _config: cybo_runtime::config::PlannerConfig,
    settings: PlannerSettings,
    backend: Arc<Backend>,
}

impl Default for Planner {
    fn default() -> Self {
        Self::new(&Config::default())
    }
}

impl Planner {
    /// A planner configured by `config.planner`, on the rules backend.
    pub fn new(config: &Config) -> Self {
        Self {
            _config: config.planner.clone(),
            settings: PlannerSettings::default(),
            backend: Arc::new(Backend::Rules),
        }
    }

    /// A planner on the backend of `settings`; `env` supplies the API key
    /// variable.
    pub fn with_settings(
        config: &Config,
        settings: &PlannerSettings,
        env: &BTreeMap<String, String>,
    ) -> Result<Self, PlannerError> {
        settings.check().map_err(PlannerError::Setup)?;
        let backend = match settings.backend {
            BackendKind::Rules => Backend::Rules,
            _ => Backend::Vlm(vlm::VlmClient::new(settings, env).map_err(PlannerError::Setup)?),
        };
        Ok(Self { _config: config.planner.clone(), settings: settings.clone(), backend: Arc::new(backend) })
    }

    /// The backend's name.
    pub fn backend(&self) -> &'static str {
        match &*self.backend {
            Backend::Rules => "rules",
            Backend::Vlm(c) => c.backend(),
        }
    }

    fn jpeg(&self, image: Option<&pb::Image>, field: &str) -> Result<Option<Vec<u8>>, PlannerError> {
        match image {
            Some(img) if !img.data.is_empty() && self.settings.send_image => {
                Ok(Some(image::to_jpeg(img, self.settings.jpeg_quality, field)?))
            }
            _ => Ok(None),
        }
    }

    /// Instruction (+ image, + scene) → a validated plan.
    pub async fn plan_instruction(
        &self,
        instruction: &str,
        scene: &Scene,
        task_id: &str,
        image: Option<&pb::Image>,
    ) -> Result<Planned, PlannerError> {
        if instruction.trim().is_empty() {
            return Err(PlannerError::Missing("instruction"));
        }
        match &*self.backend {
            Backend::Rules => {
                let plan = rules::compile(instruction, scene, task_id)?;
                Ok(Planned { plan, backend: "rules", attempts: 1, rationale: String::new() })
            }
            Backend::Vlm(c) => {
                let task_id =
                    if task_id.trim().is_empty() { rules::task_id_for(instruction) } else { task_id.trim().to_owned() };
                let jpeg = self.jpeg(image, "image")?;
                let a = c.plan(instruction.trim(), scene, &task_id, jpeg).await?;
                Ok(Planned { plan: a.value, backend: c.backend(), attempts: a.attempts, rationale: String::new() })
            }
        }
    }

    /// A revised plan from the feedback record, keeping completed subtasks.
    pub async fn replan_plan(
        &self,
        plan: &cybo_model::Plan,
        feedback: &pb::Feedback,
        completed: &[u32],
        scene: &Scene,
        image: Option<&pb::Image>,
    ) -> Result<Planned, PlannerError> {
        match &*self.backend {
            Backend::Rules => {
                let r = rules::replan::replan(plan, feedback, completed, scene)?;
                Ok(Planned { plan: r.plan, backend: "rules", attempts: 1, rationale: r.rationale })
            }
            Backend::Vlm(c) => {
                let jpeg = self.jpeg(image, "image")?;
                let a = c.replan(plan, feedback, completed, scene, jpeg).await?;
                let rationale = format!("revised by the {} backend from the feedback record", c.backend());
                Ok(Planned { plan: a.value, backend: c.backend(), attempts: a.attempts, rationale })
            }
        }
    }
}

#[tonic::async_trait]
impl PlannerService for Planner {
    async fn plan(&self, request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        let req = request.into_inner();
        let scene = scene_of(req.scene)?;
        let p = self.plan_instruction(&req.instruction, &scene, &req.task_id, req.image.as_ref()).await?;
        tracing::info!(task_id = %p.plan.task_id, backend = p.backend, attempts = p.attempts, subtasks = p.plan.subtasks.len(), "planned");
        Ok(Response::new(PlanResponse {
            plan: Some(pb::Plan::from(&p.plan)),
            backend: p.backend.to_owned(),
            attempts: p.attempts,
        }))
    }

    async fn replan(&self, request: Request<ReplanRequest>) -> Result<Response<ReplanResponse>, Status> {
        let req = request.into_inner();
        let plan = req.plan.ok_or(PlannerError::Missing("plan"))?;
        let plan = cybo_model::Plan::try_from(plan).map_err(PlannerError::InvalidPlan)?;
        let feedback = req.feedback.ok_or(PlannerError::Missing("feedback"))?;
        if feedback.subtask.is_none() {
            return Err(PlannerError::Missing("feedback.subtask").into());
        }
        let scene = scene_of(req.scene)?;
        let p = self.replan_plan(&plan, &feedback, &req.completed_subtask_ids, &scene, req.image.as_ref()).await?;
        tracing::info!(task_id = %p.plan.task_id, backend = p.backend, attempts = p.attempts, "replanned");
        Ok(Response::new(ReplanResponse {
            plan: Some(pb::Plan::from(&p.plan)),
            backend: p.backend.to_owned(),
            attempts: p.attempts,
            rationale: p.rationale,
        }))
    }

    async fn verify(&self, request: Request<VerifyRequest>) -> Result<Response<VerifyResponse>, Status> {
        let req = request.into_inner();
        let subtask = req.subtask.ok_or(PlannerError::Missing("subtask"))?;
        let subtask = cybo_model::Subtask::try_from(subtask).map_err(PlannerError::InvalidSubtask)?;
        let Backend::Vlm(c) = &*self.backend else {
            return Err(PlannerError::NeedsVlm("PlannerService.Verify").into());
        };
        let jpeg = self.jpeg(req.image.as_ref(), "image")?;
        let a = c.verify(&subtask, jpeg, &req.diagnostics).await.map_err(PlannerError::from)?;
        let (completed, rationale) = a.value;
        Ok(Response::new(VerifyResponse { completed, rationale }))
    }
}

/// The planner's tonic service (rules backend).
pub fn service(config: &Config) -> PlannerServiceServer<Planner> {
    PlannerServiceServer::new(Planner::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config))
}

/// Serves the planner (rules backend) on `listener` until `shutdown`
/// resolves, then drains within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}

/// Serves `planner` (any backend) on `listener` until `shutdown` resolves.
pub async fn run_with<F>(config: Config, planner: Planner, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    let routes = Routes::new(PlannerServiceServer::new(planner));
    cybo_runtime::serve(listener, routes, SERVICE_NAMES, &options, shutdown).await
}

/// `cybo plan "INSTRUCTION" [--scene S]`: the plan as pretty JSON.
///
/// `scene` is the summary of the scene's entities (the CLI builds it from
/// the scene file; the planner never reads scene files); `settings` picks
/// the backend (rules by default) and `env` supplies the API key variable.
pub async fn plan_command(
    instruction: &str,
    scene: &pb::SceneSummary,
    settings: &PlannerSettings,
    env: &BTreeMap<String, String>,
) -> Result<String, PlannerError> {
    let planner = Planner::with_settings(&Config::default(), settings, env)?;
    let p = planner.plan_instruction(instruction, &Scene::from(scene), "", None).await?;
    Ok(p.plan.to_json_pretty())
}
