//! The closed loop of one task (paper §III-D, Fig. 1): plan → for each
//! subtask, tick by tick in observation time: observe → ground → supervise →
//! execute → step the body; on failure the subtask's failure handlers, then a
//! retry within `max_retry`, then `Replan` with the feedback record F_t,
//! keeping completed subtasks.
//!
//! The loop talks to the other five services through their gRPC clients
//! only ([`Clients`]); it never reads the wall clock for decisions — elapsed
//! time is the difference of observation stamps.

use std::collections::{BTreeMap, BTreeSet};

use cybo_model::{
    Plan, Predicate, PredicateKey, PredicateValue, RecoveryAction, Subtask, SubtaskType, Target, Trigger,
};
use cybo_proto::v1 as pb;
use cybo_runtime::TracedChannel;
use pb::bridge_service_client::BridgeServiceClient;
use pb::execution_service_client::ExecutionServiceClient;
use pb::grounding_service_client::GroundingServiceClient;
use pb::planner_service_client::PlannerServiceClient;
use pb::supervisor_service_client::SupervisorServiceClient;
use tonic::transport::Channel;

/// Largest gRPC message the loop accepts (RGB-D frames are several MiB).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Why a task could not run to an outcome.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// A service answered with an error.
    #[error("{service}.{rpc} failed: {code:?}: {message}")]
    Upstream { service: &'static str, rpc: &'static str, code: tonic::Code, message: String },
    /// A service could not be reached.
    #[error("cannot connect to the {service} at {endpoint}: {source}")]
    Connect { service: &'static str, endpoint: String, source: tonic::transport::Error },
    /// A service answered without a field the loop needs.
    #[error("{service}.{rpc} answered without `{field}`")]
    Missing { service: &'static str, rpc: &'static str, field: &'static str },
    /// The planner returned a plan that does not validate.
    #[error("the planner returned an invalid plan: {0}")]
    InvalidPlan(cybo_model::ValidationErrors),
}

fn upstream(service: &'static str, rpc: &'static str) -> impl FnOnce(tonic::Status) -> EpisodeError {
    move |s| EpisodeError::Upstream { service, rpc, code: s.code(), message: s.message().to_owned() }
}

/// Addresses of the five services the loop drives.
#[derive(Debug, Clone)]
pub struct Endpoints {
    pub planner: String,
    pub grounding: String,
    pub supervisor: String,
    pub execution: String,
    pub bridge: String,
}

/// gRPC clients of the five services.
#[derive(Debug, Clone)]
pub struct Clients {
    pub planner: PlannerServiceClient<TracedChannel>,
    pub grounding: GroundingServiceClient<TracedChannel>,
    pub supervisor: SupervisorServiceClient<TracedChannel>,
    pub execution: ExecutionServiceClient<TracedChannel>,
    pub bridge: BridgeServiceClient<TracedChannel>,
    /// The channels of the clients, for the calls of every tick, which move
    /// their messages instead of encoding them when the server runs in this
    /// process ([`cybo_runtime::inproc`]).
    grounding_channel: TracedChannel,
    supervisor_channel: TracedChannel,
    execution_channel: TracedChannel,
    bridge_channel: TracedChannel,
}

/// Calls `method` on `channel` with the messages moved when its server
/// takes that, else through the generated client (`encoded`).
async fn moved_or_encoded<Req, Resp, Fut>(
    channel: &mut TracedChannel,
    method: &str,
    request: Req,
    encoded: impl FnOnce(Req) -> Fut,
) -> Result<Resp, tonic::Status>
where
    Req: Send + 'static,
    Resp: Send + 'static,
    Fut: std::future::Future<Output = Result<tonic::Response<Resp>, tonic::Status>>,
{
    if channel.takes_local(method) {
        return channel.call_local(method, request).await;
    }
    encoded(request).await.map(tonic::Response::into_inner)
}

/// A channel to `service` at `endpoint`: through the in-process transport
/// when that server runs in this process (`cybo up`, `cybo run`, `cybo
/// bench`), else HTTP/2 over TCP.
async fn channel(service: &'static str, endpoint: &str) -> Result<TracedChannel, EpisodeError> {
    if let Some(channel) = TracedChannel::in_process(endpoint) {
        tracing::debug!(service, endpoint, "in-process transport");
        return Ok(channel);
    }
    let uri = if endpoint.contains("://") { endpoint.to_owned() } else { format!("http://{endpoint}") };
    let connect_err = |source| EpisodeError::Connect { service, endpoint: endpoint.to_owned(), source };
    Channel::from_shared(uri)
        .map_err(|e| EpisodeError::Upstream {
            service,
            rpc: "connect",
            code: tonic::Code::InvalidArgument,
            message: format!("bad endpoint {endpoint:?}: {e}"),
        })?
        .tcp_nodelay(true)
        .connect()
        .await
        .map(TracedChannel::new)
        .map_err(connect_err)
}

impl Clients {
    /// Connects to every service.
    pub async fn connect(e: &Endpoints) -> Result<Self, EpisodeError> {
        let max = MAX_MESSAGE_BYTES;
        let grounding = channel("grounding", &e.grounding).await?;
        let supervisor = channel("supervisor", &e.supervisor).await?;
        let execution = channel("execution", &e.execution).await?;
        let bridge = channel("bridge", &e.bridge).await?;
        Ok(Clients {
            planner: PlannerServiceClient::new(channel("planner", &e.planner).await?)
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            grounding: GroundingServiceClient::new(grounding.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            supervisor: SupervisorServiceClient::new(supervisor.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            execution: ExecutionServiceClient::new(execution.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            bridge: BridgeServiceClient::new(bridge.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            grounding_channel: grounding,
            supervisor_channel: supervisor,
            execution_channel: execution,
            bridge_channel: bridge,
        })
    }

    /// `Bridge.Observe`, the frame moved when the bridge runs in this process.
    pub async fn observe(&mut self, request: pb::ObserveRequest) -> Result<pb::Observation, tonic::Status> {
        let method = cybo_proto::methods::BRIDGE_OBSERVE;
        moved_or_encoded(&mut self.bridge_channel, method, request, |r| self.bridge.observe(r)).await
    }

    /// `Bridge.Step`, moved when the bridge runs in this process.
    pub async fn step_body(&mut self, request: pb::StepBodyRequest) -> Result<pb::StepBodyResponse, tonic::Status> {
        let method = cybo_proto::methods::BRIDGE_STEP;
        moved_or_encoded(&mut self.bridge_channel, method, request, |r| self.bridge.step(r)).await
    }

    /// `Grounding.Ground`, the frame moved when grounding runs in this process.
    pub async fn ground(&mut self, request: pb::GroundRequest) -> Result<pb::GroundResponse, tonic::Status> {
        let method = cybo_proto::methods::GROUNDING_GROUND;
        moved_or_encoded(&mut self.grounding_channel, method, request, |r| self.grounding.ground(r)).await
    }

    /// `Supervisor.Evaluate`, moved when the supervisor runs in this process.
    pub async fn evaluate(&mut self, request: pb::EvaluateRequest) -> Result<pb::EvaluateResponse, tonic::Status> {
        let method = cybo_proto::methods::SUPERVISOR_EVALUATE;
        moved_or_encoded(&mut self.supervisor_channel, method, request, |r| self.supervisor.evaluate(r)).await
    }

    /// `Execution.Step`, moved when execution runs in this process.
    pub async fn execute(
        &mut self,
        request: pb::StepExecutionRequest,
    ) -> Result<pb::StepExecutionResponse, tonic::Status> {
        let method = cybo_proto::methods::EXECUTION_STEP;
        moved_or_encoded(&mut self.execution_channel, method, request, |r| self.execution.step(r)).await
    }
}

/// The detection vocabulary of the survey before planning: supports,
/// containers, people and common household objects. The survey prompts the
/// segmenter with each phrase (as an open-vocabulary detector would be
/// prompted) and tells the planner what it found. Specific names come
/// before general ones (`desk` before `table`): when one object answers
/// both with the same score, the first phrase names it.
pub const SURVEY_VOCABULARY: &[&str] = &[
    "desk",
    "coffee table",
    "counter",
    "shelf",
    "table",
    "tray",
    "basket",
    "bin",
    "box",
    "cup",
    "mug",
    "bottle",
    "can",
    "book",
    "apple",
    "orange",
    "banana",
    "bowl",
    "plate",
    "coffee",
    "vase",
    "plant pot",
    "person",
];

/// Settings of one episode, including the paper's ablations.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOptions {
    /// A subtask ends when execution reports its primitive complete; no
    /// stable-frame checks, no recovery (the paper's "W/O Supervisor").
    pub no_supervisor: bool,
    /// Overrides every predicate's `stable_frames` (e.g. 1).
    pub stable_frames: Option<u32>,
    /// Failures beyond the retry budget end the task instead of replanning.
    pub no_replan: bool,
    /// Simulation: scene to reset the body to (None: leave the body as is).
    pub scene: Option<String>,
    pub seed: u64,
    /// Observation time per tick, seconds (10 Hz by default).
    pub tick_sec: f64,
    /// Replans allowed per task.
    pub max_replans: u32,
    /// Observation-time cap for the whole task, seconds.
    pub max_task_sec: f64,
    /// Consecutive uncertain ticks before the entities are re-grounded.
    pub reground_after_uncertain: u32,
    /// Ticks to hold still for a re-observation.
    pub reobserve_ticks: u32,
    /// Phrases looked for before planning, to tell the planner what is
    /// around (the scene summary).
    pub survey_phrases: Vec<String>,
    /// Head pitches (rad, positive looks down) the survey looks from.
    pub survey_pitches: Vec<f64>,
    /// Frames grounded at each survey pitch (detections are noisy).
    pub survey_frames: u32,
    /// Base headings (rad, relative to the start, counter-clockwise) the
    /// survey also looks from, turning in place: the head only pitches, and
    /// the camera sees ±27.6° across.
    pub survey_yaws: Vec<f64>,
    /// Ticks spent looking for a subtask's target before it counts as not visible.
    pub acquire_ticks: u32,
    /// A MANIPULATION subtask whose success conditions hold while its
    /// primitive is still moving is let finish the motion for at most this
    /// many ticks (a pick is done at 5 cm; its lift goes on to carrying
    /// height, which clears what stands beside it).
    pub settle_ticks: u32,
    /// A LOCOMOTION subtask whose walk is complete (the body stands at its
    /// stance), or any subtask whose execution reports itself stuck (no
    /// stance, no path, out of reach), whose conditions still fail,
    /// certain, for this many ticks (uncertain: three times as many) fails
    /// then instead of at its timeout: standing still changes nothing but
    /// the noise, and the retry or replan can.
    pub arrival_ticks: u32,
    /// Before declaring the task done, re-check the lasting success
    /// conditions of its MANIPULATION subtasks (INSIDE, SUPPORTED_BY,
    /// UPRIGHT, CLEARED) in one PERCEPTION subtask per container or support
    /// ([`goal_checks`]): a later put-down can tip out what an earlier one
    /// placed. Not with `no_supervisor`.
    pub goal_recheck: bool,
    /// Times the goal re-check may re-open the subtasks of a condition
    /// found broken; past that, a broken condition ends the task failed.
    pub max_reopens: u32,
    /// Continue an interrupted task instead of planning afresh.
    pub resume: Option<Resume>,
}

/// Where an interrupted task stopped: its latest plan and what was done.
#[derive(Debug, Clone, PartialEq)]
pub struct Resume {
    pub plan: Plan,
    /// The plan's revision number.
    pub revision: u32,
    pub completed_subtask_ids: BTreeSet<u32>,
    pub retries: BTreeMap<u32, u32>,
}

impl Default for EpisodeOptions {
    fn default() -> Self {
        EpisodeOptions {
            no_supervisor: false,
            stable_frames: None,
            no_replan: false,
            scene: None,
            seed: 0,
            tick_sec: 0.1,
            max_replans: 3,
            max_task_sec: 600.0,
            reground_after_uncertain: 30,
            reobserve_ticks: 3,
            survey_phrases: SURVEY_VOCABULARY.iter().map(|s| (*s).to_owned()).collect(),
            survey_pitches: vec![0.25, 0.55],
            survey_frames: 3,
            survey_yaws: vec![0.6, -0.6],
            acquire_ticks: 20,
            settle_ticks: 20,
            arrival_ticks: 20,
            goal_recheck: true,
            max_reopens: 2,
            resume: None,
        }
    }
}

/// How an episode ended, with its bookkeeping.
#[derive(Debug, Clone, Default)]
pub struct EpisodeReport {
    /// The agent believes every subtask is done.
    pub agent_success: bool,
    /// The task was cancelled.
    pub cancelled: bool,
    pub outcome: String,
    /// The body's ground truth at the end (simulation only).
    pub ground_truth: Option<pb::GroundTruthResponse>,
    pub revisions: Vec<pb::PlanRevision>,
    pub subtasks: Vec<pb::SubtaskProgress>,
    pub retries: u32,
    pub replans: u32,
    pub recoveries: u32,
    pub ticks: u64,
    /// Frames grounded (ticks that rendered a frame, survey included).
    pub frames: u64,
    pub task_sec: f64,
    pub last_verdict: Option<pb::Verdict>,
}

impl EpisodeReport {
    /// Success as the ground truth says (falls back to the agent's belief
    /// on a body without ground truth).
    pub fn success(&self) -> bool {
        match &self.ground_truth {
            Some(gt) => gt.goal_satisfied,
            None => self.agent_success,
        }
    }

    /// The agent declared success while the ground truth disagrees.
    pub fn premature_done(&self) -> bool {
        self.agent_success && self.ground_truth.as_ref().is_some_and(|g| !g.goal_satisfied)
    }
}

/// What the loop reports as it goes.
pub trait EventSink: Send {
    fn emit(&mut self, event: pb::TaskEvent);
}

impl<F: FnMut(pb::TaskEvent) + Send> EventSink for F {
    fn emit(&mut self, event: pb::TaskEvent) {
        self(event)
    }
}

/// Tells the loop to stop; checked every tick.
pub trait CancelFlag: Send + Sync {
    fn cancelled(&self) -> bool;
}

impl CancelFlag for std::sync::atomic::AtomicBool {
    fn cancelled(&self) -> bool {
        self.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// How one attempt at a subtask ended.
enum SubtaskEnd {
    Done,
    Failed(Box<pb::Feedback>),
    Cancelled,
    OutOfTime,
}

fn stamp_sec(s: Option<&pb::Stamp>) -> f64 {
    s.map(|s| s.nanos as f64 * 1e-9).unwrap_or(0.0)
}

/// One task's loop state.
struct Episode<'a> {
    clients: &'a mut Clients,
    opts: &'a EpisodeOptions,
    task_id: String,
    sink: &'a mut dyn EventSink,
    cancel: &'a dyn CancelFlag,
    seq: u64,
    report: EpisodeReport,
    start_sec: Option<f64>,
    now_sec: f64,
    completed: BTreeSet<u32>,
    retries: BTreeMap<u32, u32>,
    revision: u32,
    scene: pb::SceneSummary,
    last_image: Option<pb::Image>,
    last_collision: bool,
    /// Chained digest of the body commands sent so far (`None` before the first).
    command_digest: Option<u64>,
}

/// FNV-1a (64-bit) over `bytes`, continuing from `state`.
fn fnv1a(state: u64, bytes: &[u8]) -> u64 {
    bytes.iter().fold(state, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// The next link of the command digest chain: the previous digest's bytes,
/// then the command's protobuf encoding.
pub fn chain_command_digest(previous: Option<u64>, command: &pb::BodyCommand) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    let h = previous.map_or(OFFSET, |p| fnv1a(OFFSET, &p.to_le_bytes()));
    fnv1a(h, &prost::Message::encode_to_vec(command))
}

impl Episode<'_> {
    fn emit(&mut self, kind: pb::TaskEventKind, message: impl Into<String>, fill: impl FnOnce(&mut pb::TaskEvent)) {
        self.seq += 1;
        let mut ev = pb::TaskEvent {
            task_id: self.task_id.clone(),
            seq: self.seq,
            stamp: Some(pb::Stamp { nanos: (self.now_sec * 1e9) as i64 }),
            kind: kind as i32,
            message: message.into(),
            command_digest: self.command_digest.map(|d| format!("{d:016x}")).unwrap_or_default(),
            ..Default::default()
        };
        fill(&mut ev);
        self.sink.emit(ev);
    }

    fn elapsed(&self) -> f64 {
        self.now_sec - self.start_sec.unwrap_or(self.now_sec)
    }

    async fn observe(&mut self) -> Result<pb::Observation, EpisodeError> {
        self.observe_with(false).await
    }

    /// The robot state without the images: for the ticks whose frame
    /// nobody grounds (the survey's turns, the head's moves), which the
    /// simulated body then does not render.
    async fn observe_state(&mut self) -> Result<pb::Observation, EpisodeError> {
        self.observe_with(true).await
    }

    async fn observe_with(&mut self, state_only: bool) -> Result<pb::Observation, EpisodeError> {
        let obs =
            self.clients.observe(pb::ObserveRequest { state_only }).await.map_err(upstream("bridge", "Observe"))?;
        self.now_sec = stamp_sec(obs.stamp.as_ref());
        if self.start_sec.is_none() {
            self.start_sec = Some(self.now_sec);
        }
        Ok(obs)
    }

    /// Grounds `obs`. The RGB-D frame moves into the request (it is not
    /// copied); the stamp and robot state stay in `obs` for the tick.
    async fn ground(
        &mut self,
        obs: &mut pb::Observation,
        queries: &[pb::EntityQuery],
    ) -> Result<pb::GroundResponse, EpisodeError> {
        self.report.frames += 1;
        let resp = self
            .clients
            .ground(pb::GroundRequest {
                session_id: self.task_id.clone(),
                observation: Some(pb::Observation {
                    stamp: obs.stamp,
                    frame: obs.frame.take(),
                    robot: obs.robot.clone(),
                }),
                queries: queries.to_vec(),
            })
            .await
            .map_err(upstream("grounding", "Ground"))?;
        if let Some(ws) = &resp.workspace {
            self.remember(ws);
        }
        Ok(resp)
    }

    /// Adds what was grounded to the scene summary the planner sees.
    fn remember(&mut self, ws: &pb::WorkspaceState) {
        for o in &ws.objects {
            if !o.visible || o.confidence <= 0.0 {
                continue;
            }
            let support = support_of(o, ws);
            let container = is_container(&o.category) || o.aliases.iter().any(|a| is_container(a));
            let phrases = std::iter::once(&o.phrase).chain(o.aliases.iter());
            // the grounded box's size, latest view (the planner picks the
            // roomiest container by it)
            let size = o.extent.filter(|v| [v.x, v.y, v.z].iter().all(|x| x.is_finite() && *x >= 0.0));
            match self.scene.entities.iter_mut().find(|e| e.r#ref == o.r#ref) {
                Some(e) => {
                    if support.is_some() {
                        e.support = support;
                    }
                    if size.is_some() {
                        e.size = size;
                    }
                    for p in phrases {
                        if !e.phrases.contains(p) {
                            e.phrases.push(p.clone());
                        }
                    }
                    e.container |= container;
                }
                None => {
                    let mut list: Vec<String> = Vec::new();
                    for p in phrases {
                        if !list.contains(p) {
                            list.push(p.clone());
                        }
                    }
                    self.scene.entities.push(pb::SceneEntity {
                        r#ref: o.r#ref.clone(),
                        category: o.category.clone(),
                        phrases: list,
                        support,
                        container,
                        size,
                    })
                }
            }
        }
    }

    async fn step_body(&mut self, command: pb::BodyCommand) -> Result<pb::StepBodyResponse, EpisodeError> {
        self.command_digest = Some(chain_command_digest(self.command_digest, &command));
        let resp = self
            .clients
            .step_body(pb::StepBodyRequest { command: Some(command), dt: self.opts.tick_sec })
            .await
            .map_err(upstream("bridge", "Step"))?;
        self.report.ticks += 1;
        cybo_runtime::metrics::agent_tick();
        self.now_sec = stamp_sec(resp.stamp.as_ref()).max(self.now_sec);
        for e in &resp.events {
            // Contacts and grasps are worth a line; collisions repeat while
            // pushing, so only the first of a run is reported.
            let kind = pb::BodyEventKind::try_from(e.kind).unwrap_or(pb::BodyEventKind::Unspecified);
            if kind == pb::BodyEventKind::Collision && self.last_collision {
                continue;
            }
            let msg = format!("body: {}", e.detail);
            self.emit(pb::TaskEventKind::Log, msg, |_| {});
        }
        self.last_collision = resp.events.iter().any(|e| e.kind == pb::BodyEventKind::Collision as i32);
        Ok(resp)
    }

    /// A command that keeps the body still during a subtask: the base
    /// stops; arm, hand and head targets are left as they are (the body
    /// holds its last setpoints). The subtask stays begun in execution.
    async fn hold_command(&mut self, _reason: &str) -> Result<pb::BodyCommand, EpisodeError> {
        Ok(pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2::default()), gait_id: 0 }),
            ..Default::default()
        })
    }

    /// Ends whatever execution is doing and brings the body to rest.
    async fn halt_command(&mut self, reason: &str) -> Result<pb::BodyCommand, EpisodeError> {
        let resp = self
            .clients
            .execution
            .halt(pb::HaltRequest { session_id: self.task_id.clone(), reason: reason.to_owned() })
            .await
            .map_err(upstream("execution", "Halt"))?
            .into_inner();
        Ok(resp.command.unwrap_or_default())
    }

    async fn hold_for(&mut self, ticks: u32, reason: &str) -> Result<(), EpisodeError> {
        for _ in 0..ticks {
            let cmd = self.hold_command(reason).await?;
            self.step_body(cmd).await?;
        }
        Ok(())
    }

    /// Tilts the head to `pitch` and holds the body still until the camera
    /// has settled (or a second of observation time has passed).
    async fn look(&mut self, pitch: f64) -> Result<pb::Observation, EpisodeError> {
        let mut state = self.observe_state().await?;
        for _ in 0..10 {
            let now = state.robot.as_ref().map(|r| r.head_pitch).unwrap_or(pitch);
            if (now - pitch).abs() < 0.02 {
                break;
            }
            let mut cmd = self.hold_command("look").await?;
            cmd.head_pitch = Some(pitch);
            self.step_body(cmd).await?;
            state = self.observe_state().await?;
        }
        // the frame from where the head came to rest (the same instant)
        self.observe().await
    }

    /// Looks around before planning: at each survey pitch, prompts the
    /// segmenter with the survey vocabulary (every instance), so the planner
    /// learns what is around. The head returns to its starting pitch.
    async fn survey(&mut self) -> Result<(), EpisodeError> {
        let start = self.observe().await?;
        let home = start.robot.as_ref().map(|r| r.head_pitch).unwrap_or(0.0);
        let queries: Vec<pb::EntityQuery> = self
            .opts
            .survey_phrases
            .iter()
            .map(|p| pb::EntityQuery {
                phrase: p.clone(),
                role: pb::EntityRole::Predicate as i32,
                all_instances: true,
                ..Default::default()
            })
            .collect();
        let pitches = self.opts.survey_pitches.clone();
        let start_yaw = yaw_of(&start);
        let yaws: Vec<f64> = std::iter::once(0.0).chain(self.opts.survey_yaws.iter().copied()).collect();
        for (i, yaw) in yaws.iter().enumerate() {
            if i > 0 {
                self.turn_to(start_yaw.map(|y| y + yaw)).await?;
            }
            for &pitch in &pitches {
                let mut obs = self.look(pitch).await?;
                if self.last_image.is_none() {
                    self.last_image = obs.frame.as_ref().and_then(|f| f.rgb.clone());
                }
                for frame in 0..self.opts.survey_frames.max(1) {
                    if frame > 0 {
                        let cmd = self.hold_command("survey").await?;
                        self.step_body(cmd).await?;
                        obs = self.observe().await?;
                    }
                    self.ground(&mut obs, &queries).await?;
                }
            }
        }
        if yaws.len() > 1 {
            self.turn_to(start_yaw).await?;
        }
        self.look(home).await?;
        Ok(())
    }

    /// Turns the base in place to heading `yaw` (rad, world), within
    /// 0.05 rad or 60 ticks; nothing when the heading is unknown.
    async fn turn_to(&mut self, yaw: Option<f64>) -> Result<(), EpisodeError> {
        let Some(yaw) = yaw else { return Ok(()) };
        for _ in 0..60 {
            let obs = self.observe_state().await?;
            let Some(now) = yaw_of(&obs) else { return Ok(()) };
            let err = (yaw - now + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            if err.abs() < 0.05 {
                break;
            }
            let mut cmd = self.hold_command("survey").await?;
            cmd.base = Some(pb::BaseCommand {
                velocity: Some(pb::Twist2 { vx: 0.0, vy: 0.0, wz: (2.0 * err).clamp(-0.6, 0.6) }),
                // the turn-left and turn-right gait clips
                gait_id: if err > 0.0 { 10 } else { 11 },
            });
            self.step_body(cmd).await?;
        }
        let cmd = self.hold_command("survey").await?;
        self.step_body(cmd).await?;
        Ok(())
    }

    fn add_revision(&mut self, plan: &Plan, reason: String) {
        self.revision += 1;
        let rev =
            pb::PlanRevision { revision: self.revision, plan: Some(pb::Plan::from(plan)), reason: reason.clone() };
        self.report.revisions.push(rev.clone());
        for st in &plan.subtasks {
            if !self.report.subtasks.iter().any(|s| s.subtask_id == st.subtask_id) {
                self.report.subtasks.push(pb::SubtaskProgress {
                    subtask_id: st.subtask_id,
                    name: st.name.clone(),
                    status: pb::SubtaskStatus::Unspecified as i32,
                    retries: 0,
                    revision: self.revision,
                });
            }
        }
        self.emit(pb::TaskEventKind::Plan, reason, |e| e.plan = Some(rev));
    }

    fn set_status(&mut self, st: &Subtask, status: pb::SubtaskStatus) {
        let retries = self.retries.get(&st.subtask_id).copied().unwrap_or(0);
        let revision = self.revision;
        let progress = match self.report.subtasks.iter_mut().find(|s| s.subtask_id == st.subtask_id) {
            Some(p) => {
                p.status = status as i32;
                p.retries = retries;
                p.clone()
            }
            None => {
                let p = pb::SubtaskProgress {
                    subtask_id: st.subtask_id,
                    name: st.name.clone(),
                    status: status as i32,
                    retries,
                    revision,
                };
                self.report.subtasks.push(p.clone());
                p
            }
        };
        let msg = format!("subtask {} ({}): {}", st.subtask_id, st.name, status.as_str_name());
        self.emit(pb::TaskEventKind::Subtask, msg, |e| e.subtask = Some(progress));
    }

    /// Runs one attempt at a subtask until done, failed, cancelled or out of time.
    async fn attempt(&mut self, st: &Subtask) -> Result<SubtaskEnd, EpisodeError> {
        let wire = pb::Subtask::from(st);
        let mut queries = entity_queries(st);
        add_supports(&mut queries, &self.scene);
        if st.kind == SubtaskType::Manipulation {
            add_neighbours(&mut queries, &self.scene);
        }
        self.clients
            .supervisor
            .reset(pb::ResetSupervisorRequest { session_id: self.task_id.clone(), subtask_id: Some(st.subtask_id) })
            .await
            .map_err(upstream("supervisor", "Reset"))?;

        let mut obs = self.observe().await?;
        let mut g = self.ground(&mut obs, &queries).await?;
        // A subtask with a target needs it (and its destination, if any)
        // grounded before execution can begin: look for them (head sweep,
        // holding still) for a while.
        let needs_handle = st.kind != SubtaskType::Perception;
        let mut looked = 0usize;
        while needs_handle && let Some((path, missing, missing_ref)) = ungrounded(st, &g) {
            let pitches = &self.opts.survey_pitches;
            if looked >= self.opts.acquire_ticks as usize || pitches.is_empty() {
                self.report.recoveries += 1;
                let v = pb::Verdict {
                    subtask_id: st.subtask_id,
                    status: pb::SubtaskStatus::Blocked as i32,
                    reason: format!("{missing:?} is not in view"),
                    predicates: vec![pb::PredicateResult {
                        path: path.to_owned(),
                        kind: pb::ConditionKind::Precondition as i32,
                        predicate: Some(pb::Predicate {
                            key: "VISIBLE".to_owned(),
                            args: vec![pb::PredicateArg { role: "object".to_owned(), r#ref: missing_ref }],
                            op: pb::Op::Eq as i32,
                            value: Some(pb::PredicateValue { kind: Some(pb::predicate_value::Kind::BoolValue(true)) }),
                            stable_frames: 1,
                            categories: vec![],
                        }),
                        measure: Some(0.0),
                        ..Default::default()
                    }],
                    ..Default::default()
                };
                return Ok(SubtaskEnd::Failed(Box::new(feedback_from(&wire, &v))));
            }
            let pitch = pitches[looked % pitches.len()];
            looked += 1;
            let mut cmd = self.hold_command("look for the target").await?;
            cmd.head_pitch = Some(pitch);
            self.step_body(cmd).await?;
            obs = self.observe().await?;
            g = self.ground(&mut obs, &queries).await?;
        }
        self.clients
            .execution
            .begin(pb::BeginRequest {
                session_id: self.task_id.clone(),
                subtask: Some(wire.clone()),
                handle: g.target.clone(),
                workspace: g.workspace.clone(),
                robot: obs.robot.clone(),
            })
            .await
            .map_err(upstream("execution", "Begin"))?;
        let begun_at = self.now_sec;
        let mut uncertain_ticks = 0u32;
        // consecutive ticks held still for a better look: bounded, since a
        // target out of view stays uncertain however long the body waits
        // (execution turns toward it)
        let mut held = 0u32;
        let mut last_status = pb::SubtaskStatus::Unspecified;
        let mut last_failing: Vec<String> = Vec::new();
        let mut first = true;
        let mut last_phase = String::new();
        let mut primitive_done = false;
        let mut settling = 0u32;
        let mut arrived_unmet = 0u32;
        // what execution said on the last tick when it cannot go on (no
        // stance, no path, unreachable): the body stands still meanwhile
        let mut stuck: Option<String> = None;
        loop {
            if self.cancel.cancelled() {
                return Ok(SubtaskEnd::Cancelled);
            }
            if self.elapsed() > self.opts.max_task_sec {
                return Ok(SubtaskEnd::OutOfTime);
            }
            if !first {
                obs = self.observe().await?;
                g = self.ground(&mut obs, &queries).await?;
            }
            first = false;
            let verdict = if self.opts.no_supervisor {
                None
            } else {
                let resp = self
                    .clients
                    .evaluate(pb::EvaluateRequest {
                        session_id: self.task_id.clone(),
                        subtask: Some(wire.clone()),
                        workspace: g.workspace.clone(),
                        robot: obs.robot.clone(),
                    })
                    .await
                    .map_err(upstream("supervisor", "Evaluate"))?;
                let v = resp.verdict.ok_or(EpisodeError::Missing {
                    service: "supervisor",
                    rpc: "Evaluate",
                    field: "verdict",
                })?;
                let status = pb::SubtaskStatus::try_from(v.status).unwrap_or(pb::SubtaskStatus::Unspecified);
                let failing: Vec<String> =
                    v.predicates.iter().filter(|p| !p.satisfied).map(|p| p.path.clone()).collect();
                if status != last_status || failing != last_failing {
                    let msg = verdict_line(st, &v);
                    let ev_verdict = v.clone();
                    self.emit(pb::TaskEventKind::Verdict, msg, |e| e.verdict = Some(ev_verdict));
                    last_status = status;
                    last_failing = failing;
                }
                self.report.last_verdict = Some(v.clone());
                match status {
                    pb::SubtaskStatus::Done
                        if st.kind != SubtaskType::Manipulation
                            || primitive_done
                            || settling >= self.opts.settle_ticks =>
                    {
                        return Ok(SubtaskEnd::Done);
                    }
                    pb::SubtaskStatus::Done => settling += 1,
                    pb::SubtaskStatus::Failed => {
                        let fb = resp.feedback.unwrap_or_else(|| feedback_from(&wire, &v));
                        return Ok(SubtaskEnd::Failed(Box::new(fb)));
                    }
                    _ => {}
                }
                let unmet = v.predicates.iter().any(|p| !p.satisfied);
                if !unmet {
                    arrived_unmet = 0;
                } else if (st.kind == SubtaskType::Locomotion && primitive_done) || stuck.is_some() {
                    arrived_unmet += 1;
                    // an uncertain verdict (the target not seen from where
                    // the body stands) gets three times as long: the
                    // re-observation may still find it
                    let limit = if v.uncertain { 3 * self.opts.arrival_ticks } else { self.opts.arrival_ticks };
                    if arrived_unmet >= limit {
                        let mut failed = v.clone();
                        failed.status = pb::SubtaskStatus::Failed as i32;
                        let standing = match &stuck {
                            Some(why) => format!("execution is stuck ({why})"),
                            None => "arrived".to_owned(),
                        };
                        failed.reason = format!(
                            "{standing}, but {} still fails after {arrived_unmet} ticks standing",
                            last_failing.join(", ")
                        );
                        self.emit(pb::TaskEventKind::Verdict, verdict_line(st, &failed), |e| {
                            e.verdict = Some(failed.clone())
                        });
                        return Ok(SubtaskEnd::Failed(Box::new(feedback_from(&wire, &failed))));
                    }
                }
                // Uncertain: pause briefly for a better look (re-observe),
                // then go on with the tracked estimates (the supervisor will
                // not declare done while uncertain); after a long run of
                // uncertain frames, re-ground the subtask's target and
                // destination (not the furniture they are measured against:
                // a desk seen whole from afar is only ever seen in part from
                // where the robot works).
                if v.uncertain && v.reobserve {
                    // only what is in view and still uncertain is re-grounded:
                    // a target out of view (walking around a table, say) keeps
                    // its last estimate, which a reset would throw away
                    let refs: Vec<String> = reground_refs(st)
                        .into_iter()
                        .filter(|r| {
                            g.workspace
                                .as_ref()
                                .is_some_and(|ws| ws.objects.iter().any(|o| &o.r#ref == r && o.stale_for == 0))
                        })
                        .collect();
                    if !refs.is_empty() {
                        uncertain_ticks += 1;
                    }
                    if uncertain_ticks >= self.opts.reground_after_uncertain && !refs.is_empty() {
                        self.report.recoveries += 1;
                        self.emit(
                            pb::TaskEventKind::Recovery,
                            format!("re-ground {} after {uncertain_ticks} uncertain ticks", refs.join(", ")),
                            |_| {},
                        );
                        self.reground(refs).await?;
                        uncertain_ticks = 0;
                        held = 0;
                    }
                    if held < self.opts.reobserve_ticks && st.kind == SubtaskType::Manipulation {
                        held += 1;
                        let cmd = self.hold_command("re-observe").await?;
                        self.step_body(cmd).await?;
                        continue;
                    }
                    Some(v)
                } else {
                    uncertain_ticks = 0;
                    held = 0;
                    Some(v)
                }
            };
            let step = self
                .clients
                .execute(pb::StepExecutionRequest {
                    session_id: self.task_id.clone(),
                    tick: obs.stamp,
                    robot: obs.robot.clone(),
                    workspace: g.workspace.clone(),
                    handle: g.target.clone(),
                    verdict: verdict.clone(),
                })
                .await
                .map_err(upstream("execution", "Step"))?;
            primitive_done |= step.primitive_complete;
            stuck = step.stuck.then(|| step.detail.clone());
            if step.phase != last_phase {
                let msg = format!("execution: {} ({})", step.phase, step.detail);
                self.emit(pb::TaskEventKind::Log, msg, |_| {});
                last_phase = step.phase.clone();
            }
            if self.opts.no_supervisor {
                if step.primitive_complete {
                    return Ok(SubtaskEnd::Done);
                }
                let overdue = self.now_sec - begun_at > st.timeout_sec;
                if step.stuck || overdue {
                    let v = pb::Verdict {
                        subtask_id: st.subtask_id,
                        status: pb::SubtaskStatus::Failed as i32,
                        reason: if step.stuck {
                            format!("execution is stuck: {}", step.detail)
                        } else {
                            "timeout".to_owned()
                        },
                        ..Default::default()
                    };
                    return Ok(SubtaskEnd::Failed(Box::new(feedback_from(&wire, &v))));
                }
            }
            let cmd = step.command.unwrap_or_default();
            self.step_body(cmd).await?;
        }
    }

    async fn reground(&mut self, refs: Vec<String>) -> Result<(), EpisodeError> {
        self.clients
            .grounding
            .reset(pb::ResetGroundingRequest { session_id: self.task_id.clone(), refs })
            .await
            .map_err(upstream("grounding", "Reset"))?;
        Ok(())
    }

    /// Applies the subtask's failure handlers that match the feedback.
    /// Returns `true` when one asks for a replan.
    async fn recover(&mut self, st: &Subtask, fb: &pb::Feedback, plan: &mut Plan) -> Result<bool, EpisodeError> {
        let status = pb::SubtaskStatus::try_from(fb.status).unwrap_or(pb::SubtaskStatus::Failed);
        let failing: Vec<&str> =
            fb.failing.iter().filter_map(|f| f.predicate.as_ref()).map(|p| p.key.as_str()).collect();
        let mut wants_replan = false;
        for h in &st.failure_handlers {
            let trigger_ok = match h.on {
                Trigger::Any => true,
                Trigger::Blocked => status == pb::SubtaskStatus::Blocked,
                Trigger::Failed => status == pb::SubtaskStatus::Failed,
                Trigger::Uncertain => fb.uncertain,
            };
            let key_ok = h.predicate.is_none_or(|k| failing.contains(&k.as_str()));
            if !(trigger_ok && key_ok) {
                continue;
            }
            self.report.recoveries += 1;
            let name = format!("{:?}", h.action).to_uppercase();
            self.emit(pb::TaskEventKind::Recovery, format!("subtask {}: {name}", st.subtask_id), |_| {});
            match h.action {
                RecoveryAction::Reobserve => {
                    let ticks = self.opts.reobserve_ticks;
                    self.hold_for(ticks, "re-observe").await?;
                }
                RecoveryAction::Reground => self.reground(st.entity_refs()).await?,
                RecoveryAction::Reposition => {
                    insert_reposition(plan, st, &mut self.retries);
                }
                RecoveryAction::Adapt | RecoveryAction::Retry => {}
                RecoveryAction::Replan => wants_replan = true,
            }
        }
        Ok(wants_replan)
    }

    async fn replan(&mut self, plan: &Plan, fb: pb::Feedback) -> Result<Plan, EpisodeError> {
        let resp = self
            .clients
            .planner
            .replan(pb::ReplanRequest {
                plan: Some(pb::Plan::from(plan)),
                feedback: Some(fb),
                completed_subtask_ids: self.completed.iter().copied().collect(),
                scene: Some(self.scene.clone()),
                image: self.last_image.clone(),
            })
            .await
            .map_err(upstream("planner", "Replan"))?
            .into_inner();
        let wire = resp.plan.ok_or(EpisodeError::Missing { service: "planner", rpc: "Replan", field: "plan" })?;
        let mut new = Plan::try_from(wire).map_err(EpisodeError::InvalidPlan)?;
        self.apply_overrides(&mut new);
        self.report.replans += 1;
        let why = if resp.rationale.is_empty() { "replan".to_owned() } else { format!("replan: {}", resp.rationale) };
        self.add_revision(&new, why);
        Ok(new)
    }

    fn apply_overrides(&self, plan: &mut Plan) {
        if let Some(n) = self.opts.stable_frames {
            for st in &mut plan.subtasks {
                for p in st.preconditions.iter_mut().chain(st.success_conditions.iter_mut()) {
                    p.stable_frames = n;
                }
            }
        }
    }

    async fn run(&mut self, instruction: &str) -> Result<(), EpisodeError> {
        let mut plan = match self.opts.resume.clone() {
            Some(r) => {
                // Resume: the stored plan, keeping what was done.
                self.completed = r.completed_subtask_ids;
                self.retries = r.retries;
                self.revision = r.revision.saturating_sub(1);
                self.observe().await?;
                let n = self.completed.len();
                self.add_revision(&r.plan, format!("resumed with {n} subtasks done"));
                r.plan
            }
            None => self.initial_plan(instruction).await?,
        };
        self.emit(pb::TaskEventKind::State, "running", |e| e.state = pb::TaskState::Running as i32);
        self.execute(&mut plan).await
    }

    async fn initial_plan(&mut self, instruction: &str) -> Result<Plan, EpisodeError> {
        self.emit(pb::TaskEventKind::State, "planning", |e| e.state = pb::TaskState::Planning as i32);
        self.survey().await?;
        let seen: Vec<String> = self
            .scene
            .entities
            .iter()
            .map(|e| match &e.support {
                Some(s) => format!("{} (on {s})", e.r#ref),
                None => e.r#ref.clone(),
            })
            .collect();
        let msg = if seen.is_empty() {
            "survey: nothing recognised".to_owned()
        } else {
            format!("survey: {}", seen.join(", "))
        };
        self.emit(pb::TaskEventKind::Log, msg, |_| {});
        let resp = self
            .clients
            .planner
            .plan(pb::PlanRequest {
                instruction: instruction.to_owned(),
                image: self.last_image.clone(),
                scene: Some(self.scene.clone()),
                task_id: self.task_id.clone(),
            })
            .await
            .map_err(upstream("planner", "Plan"))?
            .into_inner();
        let wire = resp.plan.ok_or(EpisodeError::Missing { service: "planner", rpc: "Plan", field: "plan" })?;
        let mut plan = Plan::try_from(wire).map_err(EpisodeError::InvalidPlan)?;
        self.apply_overrides(&mut plan);
        self.add_revision(&plan, format!("initial plan ({} backend)", resp.backend));
        Ok(plan)
    }

    async fn execute(&mut self, plan: &mut Plan) -> Result<(), EpisodeError> {
        // the goal re-checks, once appended: their ids and each condition's
        // source (rebuilt from the plan when a resumed task's stored plan
        // already has them)
        let mut rechecks: BTreeMap<u32, Vec<u32>> = recheck_sources(plan);
        let mut reopens = 0u32;
        'plan: loop {
            let pending: Vec<Subtask> =
                plan.subtasks.iter().filter(|s| !self.completed.contains(&s.subtask_id)).cloned().collect();
            for st in pending {
                loop {
                    self.set_status(&st, pb::SubtaskStatus::InProgress);
                    let span = cybo_runtime::telemetry::subtask_span(st.subtask_id, &st.name);
                    match tracing::Instrument::instrument(self.attempt(&st), span).await? {
                        SubtaskEnd::Done => {
                            self.completed.insert(st.subtask_id);
                            self.set_status(&st, pb::SubtaskStatus::Done);
                            break;
                        }
                        SubtaskEnd::Cancelled => {
                            self.report.cancelled = true;
                            self.report.outcome = "cancelled".to_owned();
                            return Ok(());
                        }
                        SubtaskEnd::OutOfTime => {
                            self.set_status(&st, pb::SubtaskStatus::Failed);
                            self.report.outcome =
                                format!("out of time after {:.1} s of observation time", self.elapsed());
                            return Ok(());
                        }
                        SubtaskEnd::Failed(_) if rechecks.contains_key(&st.subtask_id) => {
                            let sources = rechecks.get(&st.subtask_id).map(Vec::as_slice).unwrap_or_default();
                            let skip: Vec<u32> = rechecks.keys().copied().collect();
                            let broken = self
                                .report
                                .last_verdict
                                .as_ref()
                                .map(|v| broken_sources(v, sources))
                                .unwrap_or_default();
                            if broken.is_empty() {
                                // not seen well enough to say: the subtasks'
                                // own verdicts stand
                                self.emit(
                                    pb::TaskEventKind::Log,
                                    "goal re-check uncertain: keeping the subtasks' verdicts",
                                    |_| {},
                                );
                                self.completed.insert(st.subtask_id);
                                self.set_status(&st, pb::SubtaskStatus::Done);
                                break;
                            }
                            self.set_status(&st, pb::SubtaskStatus::Failed);
                            let lines: Vec<&str> = broken.iter().map(|(_, l)| l.as_str()).collect();
                            if reopens >= self.opts.max_reopens {
                                self.report.outcome = format!("goal re-check: {} no longer holds", lines.join(", "));
                                return Ok(());
                            }
                            reopens += 1;
                            self.report.recoveries += 1;
                            let mut again: Vec<u32> =
                                broken.iter().flat_map(|(src, _)| reopen_set(plan, *src, &skip)).collect();
                            again.sort_unstable();
                            again.dedup();
                            for id in &again {
                                self.completed.remove(id);
                            }
                            let ids: Vec<String> = again.iter().map(u32::to_string).collect();
                            self.emit(
                                pb::TaskEventKind::Recovery,
                                format!(
                                    "goal re-check: {} no longer holds: re-open subtasks {}",
                                    lines.join(", "),
                                    ids.join(", ")
                                ),
                                |_| {},
                            );
                            continue 'plan;
                        }
                        SubtaskEnd::Failed(mut fb) => {
                            // F_t carries the retries this subtask has used so far
                            fb.retries = self.retries.get(&st.subtask_id).copied().unwrap_or(0);
                            self.set_status(&st, pb::SubtaskStatus::Failed);
                            if self.opts.no_supervisor {
                                // The ablation has no recovery.
                                self.report.outcome =
                                    format!("subtask {} failed (no supervisor, no recovery)", st.subtask_id);
                                return Ok(());
                            }
                            let before = plan.subtasks.len();
                            let wants_replan = self.recover(&st, &fb, plan).await?;
                            if plan.subtasks.len() != before {
                                // A reposition subtask was inserted before
                                // this one (using one of its retries).
                                self.report.retries += 1;
                                let p = plan.clone();
                                self.add_revision(&p, format!("reposition before subtask {}", st.subtask_id));
                                continue 'plan;
                            }
                            let used = self.retries.entry(st.subtask_id).or_insert(0);
                            if !wants_replan && *used < st.max_retry {
                                *used += 1;
                                self.report.retries += 1;
                                let n = *used;
                                self.emit(
                                    pb::TaskEventKind::Recovery,
                                    format!("retry subtask {} ({n}/{})", st.subtask_id, st.max_retry),
                                    |_| {},
                                );
                                continue;
                            }
                            if self.opts.no_replan || self.report.replans >= self.opts.max_replans {
                                self.report.outcome = format!(
                                    "subtask {} failed after {} retries: {}",
                                    st.subtask_id,
                                    self.retries.get(&st.subtask_id).copied().unwrap_or(0),
                                    failing_summary(&fb)
                                );
                                return Ok(());
                            }
                            match self.replan(plan, *fb).await {
                                Ok(p) => *plan = p,
                                // The planner found no recovery (the subtask
                                // cannot succeed as the world is): the task
                                // ends failed, saying why, instead of erroring.
                                Err(EpisodeError::Upstream {
                                    service: "planner",
                                    code: tonic::Code::FailedPrecondition,
                                    message,
                                    ..
                                }) => {
                                    self.emit(
                                        pb::TaskEventKind::Recovery,
                                        format!("no recovery for subtask {}: {message}", st.subtask_id),
                                        |_| {},
                                    );
                                    self.report.outcome =
                                        format!("subtask {} failed with no recovery: {message}", st.subtask_id);
                                    return Ok(());
                                }
                                Err(e) => return Err(e),
                            }
                            continue 'plan;
                        }
                    }
                }
            }
            if rechecks.is_empty() && self.opts.goal_recheck && !self.opts.no_supervisor {
                let first = plan.subtasks.iter().map(|s| s.subtask_id).max().unwrap_or(0) + 1;
                let checks = goal_checks(plan, first);
                if !checks.is_empty() {
                    for (check, sources) in checks {
                        rechecks.insert(check.subtask_id, sources);
                        plan.subtasks.push(check);
                    }
                    self.apply_overrides(plan);
                    let p = plan.clone();
                    self.add_revision(&p, "re-check the placed objects before done".to_owned());
                    continue 'plan;
                }
            }
            break;
        }
        self.report.agent_success = true;
        self.report.outcome = "every subtask done".to_owned();
        Ok(())
    }
}

/// Observation-time budget of a goal re-check, seconds: time for the
/// PERCEPTION search to turn to the container and for its longest
/// stable-frame run (10 ticks, 1 s). One found uncertain — the contents of a
/// tray hide it, or what should be in it is out of view — keeps the
/// subtasks' verdicts.
const GOAL_CHECK_TIMEOUT_SEC: f64 = 8.0;

/// A predicate describing what a completed subtask left in the world (what
/// is where), as opposed to the body's state while it worked (HOLDING,
/// REACHABLE, HEIGHT_ABOVE, ...), which later subtasks change on purpose.
fn lasting(key: PredicateKey) -> bool {
    matches!(key, PredicateKey::Inside | PredicateKey::SupportedBy | PredicateKey::Upright | PredicateKey::Cleared)
}

/// The goal re-checks for `plan`, once every subtask is done: one
/// PERCEPTION subtask per place the MANIPULATION subtasks left something
/// (their destination, else their target), in plan order, with ids from
/// `first_id` on; its success conditions are the lasting success
/// conditions about that place, each with the id of the subtask it came
/// from. Empty when no subtask has such a condition.
pub fn goal_checks(plan: &Plan, first_id: u32) -> Vec<(Subtask, Vec<u32>)> {
    let mut groups: Vec<(Target, Vec<Predicate>, Vec<u32>)> = Vec::new();
    for st in plan.subtasks.iter().filter(|s| s.kind == SubtaskType::Manipulation) {
        let look = match &st.destination {
            Some(d) => Target {
                r#ref: d.r#ref.clone(),
                category: d.category.clone(),
                attributes: Vec::new(),
                relations: Vec::new(),
                phrase: d.phrase.clone(),
            },
            None => st.target.clone(),
        };
        for p in st.success_conditions.iter().filter(|p| lasting(p.key)) {
            if groups.iter().any(|(_, ps, _)| ps.contains(p)) {
                continue;
            }
            let at = match groups.iter().position(|(t, _, _)| t.r#ref == look.r#ref && t.phrase == look.phrase) {
                Some(i) => i,
                None => {
                    groups.push((look.clone(), Vec::new(), Vec::new()));
                    groups.len() - 1
                }
            };
            groups[at].1.push(p.clone());
            groups[at].2.push(st.subtask_id);
        }
    }
    let balanced = Predicate {
        key: PredicateKey::Balanced,
        args: Default::default(),
        op: cybo_model::Op::Eq,
        value: PredicateValue::Bool(true),
        stable_frames: 1,
        categories: Vec::new(),
    };
    groups
        .into_iter()
        .enumerate()
        .map(|(i, (target, conditions, sources))| {
            let name = format!("recheck_{}", target.r#ref.as_deref().unwrap_or(&target.phrase));
            let check = Subtask {
                subtask_id: first_id + i as u32,
                kind: SubtaskType::Perception,
                name,
                target,
                destination: None,
                manipulation: Default::default(),
                locomotion: Default::default(),
                preconditions: vec![balanced.clone()],
                success_conditions: conditions,
                failure_handlers: Vec::new(),
                timeout_sec: GOAL_CHECK_TIMEOUT_SEC,
                max_retry: 0,
            };
            (check, sources)
        })
        .collect()
}

/// The goal re-checks ([`goal_checks`]) already in `plan`, with the
/// MANIPULATION subtasks whose lasting conditions each one holds: what
/// `execute` keeps in memory after appending them, rebuilt from the plan
/// alone (a resumed task's stored plan has the checks, not the map).
pub fn recheck_sources(plan: &Plan) -> BTreeMap<u32, Vec<u32>> {
    plan.subtasks
        .iter()
        .filter(|c| c.kind == SubtaskType::Perception && c.name.starts_with("recheck_"))
        .filter_map(|check| {
            let sources: Vec<u32> = plan
                .subtasks
                .iter()
                .filter(|s| s.kind == SubtaskType::Manipulation)
                .filter(|s| s.success_conditions.iter().any(|p| lasting(p.key) && check.success_conditions.contains(p)))
                .map(|s| s.subtask_id)
                .collect();
            (!sources.is_empty()).then_some((check.subtask_id, sources))
        })
        .collect()
}

/// The subtasks to run again when a lasting condition of subtask `source`
/// no longer holds: it, the run of subtasks just before it about the same
/// target (the approach and the pick of the object it placed, and any
/// re-grounding or repositioning inserted among them), and the PERCEPTION
/// checks after it except those in `skip` (the re-checks). Sorted.
pub fn reopen_set(plan: &Plan, source: u32, skip: &[u32]) -> Vec<u32> {
    let Some(i) = plan.subtasks.iter().position(|s| s.subtask_id == source) else { return Vec::new() };
    let target = plan.subtasks[i].target.r#ref.as_deref();
    let mut out = vec![source];
    if target.is_some() {
        for st in plan.subtasks[..i].iter().rev() {
            if st.target.r#ref.as_deref() != target {
                break;
            }
            out.push(st.subtask_id);
        }
    }
    out.extend(
        plan.subtasks[i + 1..]
            .iter()
            .filter(|s| s.kind == SubtaskType::Perception && !skip.contains(&s.subtask_id))
            .map(|s| s.subtask_id),
    );
    out.sort_unstable();
    out.dedup();
    out
}

/// The subtasks whose lasting conditions the re-check `v` found broken for
/// certain (evaluated false and not uncertain: not merely not yet stable,
/// nor out of view), with those conditions' lines.
fn broken_sources(v: &pb::Verdict, sources: &[u32]) -> Vec<(u32, String)> {
    let mut out: Vec<(u32, String)> = Vec::new();
    for p in &v.predicates {
        if p.holds || p.uncertain || p.kind != pb::ConditionKind::Success as i32 {
            continue;
        }
        let index = p
            .path
            .strip_prefix("success_conditions[")
            .and_then(|r| r.strip_suffix(']'))
            .and_then(|n| n.parse::<usize>().ok());
        let Some(&src) = index.and_then(|i| sources.get(i)) else { continue };
        let line = p.predicate.as_ref().map(predicate_line).unwrap_or_else(|| p.path.clone());
        if !out.iter().any(|(s, l)| *s == src && *l == line) {
            out.push((src, line));
        }
    }
    out
}

/// Runs one task to its outcome. `task_id` also names the sessions the
/// grounding, supervisor and execution services keep.
pub async fn run_episode(
    clients: &mut Clients,
    task_id: &str,
    instruction: &str,
    opts: &EpisodeOptions,
    sink: &mut dyn EventSink,
    cancel: &dyn CancelFlag,
) -> Result<EpisodeReport, EpisodeError> {
    if let Some(scene) = &opts.scene {
        clients
            .bridge
            .reset(pb::ResetBodyRequest { scene: scene.clone(), seed: opts.seed })
            .await
            .map_err(upstream("bridge", "Reset"))?;
    }
    let mut ep = Episode {
        clients,
        opts,
        task_id: task_id.to_owned(),
        sink,
        cancel,
        seq: 0,
        report: EpisodeReport::default(),
        start_sec: None,
        now_sec: 0.0,
        completed: BTreeSet::new(),
        retries: BTreeMap::new(),
        revision: 0,
        scene: pb::SceneSummary::default(),
        last_image: None,
        last_collision: false,
        command_digest: None,
    };
    let result = ep.run(instruction).await;
    // Whatever happened, leave the body at rest.
    if let Ok(cmd) = ep.halt_command("task ended").await {
        let _ = ep.step_body(cmd).await;
    }
    result?;
    ep.report.task_sec = ep.elapsed();
    if opts.scene.is_some()
        && let Ok(gt) = ep.clients.bridge.ground_truth(pb::GroundTruthRequest {}).await
    {
        ep.report.ground_truth = Some(gt.into_inner());
    }
    let state = if ep.report.cancelled {
        pb::TaskState::Cancelled
    } else if ep.report.agent_success {
        pb::TaskState::Succeeded
    } else {
        pb::TaskState::Failed
    };
    let outcome = ep.report.outcome.clone();
    ep.emit(pb::TaskEventKind::State, outcome, |e| e.state = state as i32);
    Ok(ep.report)
}

/// What a subtask needs grounded before it can begin and is not: the target
/// (no handle), else the destination of a PLACE or HANDOVER (not in the
/// workspace state), as (field, phrase, ref).
fn ungrounded(st: &Subtask, g: &pb::GroundResponse) -> Option<(&'static str, String, String)> {
    if g.target.is_none() {
        return Some(("target", st.target.phrase.clone(), st.target.r#ref.clone().unwrap_or_default()));
    }
    let puts = matches!(st.manipulation.action, Some(cybo_model::Action::Place | cybo_model::Action::Handover));
    if st.kind != SubtaskType::Manipulation || !puts {
        return None;
    }
    let d = st.destination.as_ref()?;
    let found = g.workspace.as_ref().is_some_and(|ws| {
        ws.objects.iter().any(|o| match &d.r#ref {
            Some(r) => &o.r#ref == r,
            None => cybo_model::same_phrase(&o.phrase, &d.phrase),
        })
    });
    (!found).then(|| ("destination", d.phrase.clone(), d.r#ref.clone().unwrap_or_default()))
}

/// The entity queries E_i of a subtask (§III-B): target, destination,
/// relation references and predicate references.
pub fn entity_queries(st: &Subtask) -> Vec<pb::EntityQuery> {
    let mut out: Vec<pb::EntityQuery> = Vec::new();
    let wire = pb::Subtask::from(st);
    let target = wire.target.clone().unwrap_or_default();
    out.push(pb::EntityQuery {
        r#ref: target.r#ref.clone().unwrap_or_default(),
        phrase: target.phrase.clone(),
        category: target.category.clone().filter(|c| c != "unknown"),
        attributes: target.attributes.clone(),
        relations: target.relations.clone(),
        role: pb::EntityRole::Target as i32,
        ..Default::default()
    });
    if let Some(d) = &st.destination {
        out.push(pb::EntityQuery {
            r#ref: d.r#ref.clone().unwrap_or_default(),
            phrase: d.phrase.clone(),
            category: d.category.clone(),
            role: pb::EntityRole::Destination as i32,
            ..Default::default()
        });
    }
    let add = |r: &str, phrase: Option<&str>, role: pb::EntityRole, out: &mut Vec<pb::EntityQuery>| {
        if r.is_empty() || out.iter().any(|q| q.r#ref == r) {
            return;
        }
        let category = cybo_model::validate::groundable_category(r).map(str::to_owned);
        let phrase = phrase
            .map(str::to_owned)
            .or_else(|| category.as_ref().map(|c| c.replace('_', " ")))
            .unwrap_or_else(|| r.to_owned());
        out.push(pb::EntityQuery { r#ref: r.to_owned(), phrase, category, role: role as i32, ..Default::default() });
    };
    for rel in &st.target.relations {
        if let Some(r) = &rel.r#ref {
            add(r, rel.phrase.as_deref(), pb::EntityRole::Relation, &mut out);
        }
    }
    for (_, p) in st.predicates() {
        for r in p.args.values() {
            if !cybo_model::predicate::HAND_REFS.contains(&r.as_str()) {
                add(r, None, pb::EntityRole::Predicate, &mut out);
            }
        }
    }
    out
}

/// Adds, for every queried entity the survey saw resting on something, a
/// query for that support (the desk under the cup and under the basket),
/// and a query for every other piece of furniture the survey saw: execution
/// needs the furniture around a target to choose a stance and a path clear
/// of it, even when no predicate of the subtask names it.
pub fn add_supports(queries: &mut Vec<pb::EntityQuery>, scene: &pb::SceneSummary) {
    let mut i = 0;
    while i < queries.len() {
        let support = scene.entities.iter().find(|e| e.r#ref == queries[i].r#ref).and_then(|e| e.support.clone());
        if let Some(s) = support
            && !queries.iter().any(|q| q.r#ref == s)
            && let Some(e) = scene.entities.iter().find(|e| e.r#ref == s)
        {
            queries.push(pb::EntityQuery {
                r#ref: s.clone(),
                phrase: e.phrases.first().cloned().unwrap_or_else(|| e.category.replace('_', " ")),
                category: (!e.category.is_empty()).then(|| e.category.clone()),
                role: pb::EntityRole::Relation as i32,
                ..Default::default()
            });
        }
        i += 1;
    }
    // and every piece of furniture the survey saw (what the robot must walk
    // around, even when nothing queried was seen resting on it)
    for e in &scene.entities {
        let furniture = e.category.replace('_', " ");
        let is_furniture = FURNITURE.contains(&furniture.as_str())
            || e.phrases.iter().any(|p| FURNITURE.contains(&p.as_str()))
            || scene.entities.iter().any(|o| o.support.as_deref() == Some(e.r#ref.as_str()));
        if is_furniture && !queries.iter().any(|q| q.r#ref == e.r#ref) {
            queries.push(pb::EntityQuery {
                r#ref: e.r#ref.clone(),
                phrase: e.phrases.first().cloned().unwrap_or(furniture),
                category: (!e.category.is_empty()).then(|| e.category.clone()),
                role: pb::EntityRole::Relation as i32,
                ..Default::default()
            });
        }
    }
}

/// Adds a query for every other object the survey saw resting where a
/// queried one rests (the bottle beside the cup on the desk, the cup
/// already in the tray): an arm carrying something across the desk must
/// know what stands in its way, though no predicate names it (a cup carried
/// to a tray swept the bottle between them off the desk).
pub fn add_neighbours(queries: &mut Vec<pb::EntityQuery>, scene: &pb::SceneSummary) {
    let supports: Vec<String> = queries
        .iter()
        .filter_map(|q| scene.entities.iter().find(|e| e.r#ref == q.r#ref))
        .flat_map(|e| e.support.iter().cloned().chain(std::iter::once(e.r#ref.clone())))
        .collect();
    for e in &scene.entities {
        let Some(s) = &e.support else { continue };
        if supports.contains(s) && !queries.iter().any(|q| q.r#ref == e.r#ref) {
            queries.push(pb::EntityQuery {
                r#ref: e.r#ref.clone(),
                phrase: e.phrases.first().cloned().unwrap_or_else(|| e.category.replace('_', " ")),
                category: (!e.category.is_empty()).then(|| e.category.clone()),
                role: pb::EntityRole::Relation as i32,
                ..Default::default()
            });
        }
    }
}

/// Furniture names of the survey vocabulary: things that stand on the floor.
const FURNITURE: &[&str] = &["desk", "coffee table", "counter", "shelf", "table"];

/// Inserts a LOCOMOTION subtask that approaches `st`'s target right before
/// it, using one of `st`'s retries; `false` (and nothing inserted) when they
/// are used up.
/// (Unbounded, a target nowhere to be seen had the body walk to a new
/// stance and back until the task timed out: tabletop-sorting seed 5, 15
/// repositions in 500 s.)
fn insert_reposition(plan: &mut Plan, st: &Subtask, retries: &mut BTreeMap<u32, u32>) -> bool {
    let Some(pos) = plan.subtasks.iter().position(|s| s.subtask_id == st.subtask_id) else {
        return false;
    };
    let used = retries.entry(st.subtask_id).or_insert(0);
    if *used >= st.max_retry {
        return false;
    }
    *used += 1;
    let id = plan.subtasks.iter().map(|s| s.subtask_id).max().unwrap_or(0) + 1;
    let mut target = st.target.clone();
    target.relations.clear();
    let object = target.r#ref.clone();
    let mut success = Vec::new();
    if let Some(object) = object {
        success.push(cybo_model::Predicate {
            key: cybo_model::PredicateKey::Reachable,
            args: [("object".to_owned(), object)].into_iter().collect(),
            op: cybo_model::Op::Eq,
            value: cybo_model::PredicateValue::Bool(true),
            stable_frames: 3,
            categories: vec![],
        });
    }
    let reposition = Subtask {
        subtask_id: id,
        kind: SubtaskType::Locomotion,
        name: format!("reposition_for_{}", st.subtask_id),
        target,
        destination: None,
        manipulation: Default::default(),
        locomotion: cybo_model::Locomotion { gait: Some(cybo_model::Gait::Forward), ..Default::default() },
        preconditions: vec![],
        success_conditions: success,
        failure_handlers: vec![],
        timeout_sec: 30.0,
        max_retry: 1,
    };
    plan.subtasks.insert(pos, reposition);
    true
}

fn feedback_from(st: &pb::Subtask, v: &pb::Verdict) -> pb::Feedback {
    pb::Feedback {
        subtask: Some(st.clone()),
        status: v.status,
        failing: v
            .predicates
            .iter()
            .filter(|p| !p.satisfied)
            .map(|p| pb::FailingPredicate {
                path: p.path.clone(),
                predicate: p.predicate.clone(),
                args: vec![],
                measure: p.measure,
                margin: p.margin,
            })
            .collect(),
        diagnostics: v.diagnostics.clone(),
        uncertain: v.uncertain,
        stamp: v.stamp,
        // filled in by the loop, which counts retries
        retries: 0,
    }
}

/// `KEY(role=ref, ...)` of a predicate.
fn predicate_line(p: &pb::Predicate) -> String {
    let args: Vec<String> = p.args.iter().map(|a| format!("{}={}", a.role, a.r#ref)).collect();
    format!("{}({})", p.key, args.join(", "))
}

fn failing_summary(fb: &pb::Feedback) -> String {
    let names: Vec<String> = fb
        .failing
        .iter()
        .map(|f| {
            let key = f.predicate.as_ref().map(|p| p.key.as_str()).unwrap_or("?");
            match f.measure {
                Some(m) => format!("{} {key} (phi={m:.3})", f.path),
                None => format!("{} {key}", f.path),
            }
        })
        .collect();
    if names.is_empty() { "no failing predicate reported".to_owned() } else { names.join(", ") }
}

/// What a re-ground recovery resets: the subtask's target and destination,
/// else every entity it names.
fn reground_refs(st: &Subtask) -> Vec<String> {
    let own: Vec<String> = [st.target.r#ref.clone(), st.destination.as_ref().and_then(|d| d.r#ref.clone())]
        .into_iter()
        .flatten()
        .collect();
    if own.is_empty() { st.entity_refs() } else { own }
}

/// One line for a verdict: status and the failing predicates.
pub fn verdict_line(st: &Subtask, v: &pb::Verdict) -> String {
    let status = pb::SubtaskStatus::try_from(v.status).map(|s| s.as_str_name()).unwrap_or("?");
    let failing: Vec<String> = v
        .predicates
        .iter()
        .filter(|p| !p.satisfied)
        .map(|p| {
            let key = p.predicate.as_ref().map(|p| p.key.as_str()).unwrap_or("?");
            let m = p
                .measure
                .map(|m| {
                    format!(" phi={m:.3}{}", if p.unit.is_empty() { String::new() } else { format!(" {}", p.unit) })
                })
                .unwrap_or_default();
            let why = if p.uncertain && !p.detail.is_empty() { format!(" ({})", p.detail) } else { String::new() };
            format!("{key}{m} [{}/{}]{why}", p.stable_count, p.predicate.as_ref().map(|p| p.stable_frames).unwrap_or(0))
        })
        .collect();
    let mut line = format!("subtask {} {}: {}", st.subtask_id, st.name, status.trim_start_matches("SUBTASK_STATUS_"));
    if v.uncertain {
        line.push_str(" (uncertain)");
    }
    if !failing.is_empty() {
        line.push_str(" — failing: ");
        line.push_str(&failing.join(", "));
    }
    // what holds but is uncertain (the failing ones carry their reason above)
    let doubted: Vec<String> = v
        .predicates
        .iter()
        .filter(|p| p.satisfied && p.uncertain)
        .map(|p| {
            let key = p.predicate.as_ref().map(|p| p.key.as_str()).unwrap_or("?");
            if p.detail.is_empty() { key.to_owned() } else { format!("{key} ({})", p.detail) }
        })
        .collect();
    if !doubted.is_empty() {
        line.push_str(" — holding but uncertain: ");
        line.push_str(&doubted.join(", "));
    }
    line
}

/// The base heading of an observation (rad, world), when it has a base pose.
fn yaw_of(obs: &pb::Observation) -> Option<f64> {
    let q = obs.robot.as_ref()?.base_pose.as_ref()?.orientation.as_ref()?;
    Some((2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z)))
}

/// The ref of what `o` rests on, judged from the pairwise relations.
fn support_of(o: &pb::ObjectState, ws: &pb::WorkspaceState) -> Option<String> {
    ws.relations
        .iter()
        .filter(|r| r.a == o.r#ref && r.footprint_overlap >= 0.5 && r.height_gap.abs() <= 0.05)
        .min_by(|x, y| x.height_gap.abs().total_cmp(&y.height_gap.abs()))
        .map(|r| r.b.clone())
}

fn is_container(category: &str) -> bool {
    matches!(category, "tray" | "basket" | "bin" | "box" | "container")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(vx: f64) -> pb::BodyCommand {
        pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx, ..Default::default() }), gait_id: 0 }),
            ..Default::default()
        }
    }

    #[test]
    fn a_manipulation_also_grounds_what_stands_beside_its_objects() {
        let entity = |r: &str, support: Option<&str>| pb::SceneEntity {
            r#ref: r.to_owned(),
            category: r.trim_end_matches("_1").to_owned(),
            phrases: vec![],
            support: support.map(str::to_owned),
            container: false,
            size: None,
        };
        let scene = pb::SceneSummary {
            entities: vec![
                entity("desk_1", None),
                entity("cup_1", Some("desk_1")),
                entity("bottle_1", Some("desk_1")),
                entity("tray_1", Some("desk_1")),
                entity("can_1", Some("tray_1")),
                entity("apple_1", Some("shelf_1")),
                entity("shelf_1", None),
            ],
        };
        let q = |r: &str| pb::EntityQuery { r#ref: r.to_owned(), phrase: r.to_owned(), ..Default::default() };
        // carrying the cup to the tray
        let mut queries = vec![q("cup_1"), q("tray_1")];
        add_neighbours(&mut queries, &scene);
        let refs: Vec<&str> = queries.iter().map(|q| q.r#ref.as_str()).collect();
        assert_eq!(refs, ["cup_1", "tray_1", "bottle_1", "can_1"]);
    }

    #[test]
    fn supports_of_queried_entities_are_queried_too() {
        let entity = |r: &str, category: &str, support: Option<&str>| pb::SceneEntity {
            r#ref: r.to_owned(),
            category: category.to_owned(),
            phrases: vec![category.replace('_', " ")],
            support: support.map(str::to_owned),
            container: false,
            size: None,
        };
        let scene = pb::SceneSummary {
            entities: vec![
                entity("cup_1", "cup", Some("desk_1")),
                entity("basket_1", "basket", Some("desk_1")),
                entity("desk_1", "desk", None),
                entity("book_1", "book", Some("shelf_1")),
                entity("table_1", "table", None),
                entity("bottle_1", "bottle", None),
            ],
        };
        let query = |r: &str| pb::EntityQuery { r#ref: r.to_owned(), ..Default::default() };
        let mut q = vec![query("cup_1"), query("basket_1")];
        add_supports(&mut q, &scene);
        let refs: Vec<&str> = q.iter().map(|q| q.r#ref.as_str()).collect();
        assert_eq!(refs, ["cup_1", "basket_1", "desk_1", "table_1"], "the desk once, the other furniture, no objects");
        assert_eq!(q[2].phrase, "desk");
        assert_eq!(q[2].role, pb::EntityRole::Relation as i32);
        // an entity the survey never saw adds only the furniture
        let mut q = vec![query("vase_1")];
        add_supports(&mut q, &scene);
        let refs: Vec<&str> = q.iter().map(|q| q.r#ref.as_str()).collect();
        assert_eq!(refs, ["vase_1", "desk_1", "table_1"]);
    }

    #[test]
    fn a_place_waits_for_its_destination_and_a_walk_does_not() {
        let target = cybo_model::Target {
            r#ref: Some("cup_1".into()),
            category: None,
            attributes: vec![],
            relations: vec![],
            phrase: "cup".into(),
        };
        let mut place = Subtask {
            subtask_id: 3,
            kind: SubtaskType::Manipulation,
            name: "place_cup".into(),
            target,
            destination: Some(cybo_model::Destination {
                phrase: "tray".into(),
                r#ref: Some("tray_1".into()),
                category: None,
            }),
            manipulation: cybo_model::Manipulation { action: Some(cybo_model::Action::Place), ..Default::default() },
            locomotion: Default::default(),
            preconditions: vec![],
            success_conditions: vec![],
            failure_handlers: vec![],
            timeout_sec: 30.0,
            max_retry: 1,
        };
        let object = |r: &str| pb::ObjectState { r#ref: r.to_owned(), ..Default::default() };
        let grounded = |objects: Vec<pb::ObjectState>, target: bool| pb::GroundResponse {
            target: target.then(pb::TargetHandle::default),
            workspace: Some(pb::WorkspaceState { objects, ..Default::default() }),
        };
        let missing = ungrounded(&place, &grounded(vec![object("cup_1")], true));
        assert_eq!(missing, Some(("destination", "tray".to_owned(), "tray_1".to_owned())));
        assert_eq!(ungrounded(&place, &grounded(vec![object("cup_1"), object("tray_1")], true)), None);
        let no_target = ungrounded(&place, &grounded(vec![object("tray_1")], false));
        assert_eq!(no_target, Some(("target", "cup".to_owned(), "cup_1".to_owned())));
        // a walk to the tray begins without it
        place.kind = SubtaskType::Locomotion;
        assert_eq!(ungrounded(&place, &grounded(vec![object("cup_1")], true)), None);
    }

    fn pred(key: PredicateKey, args: &[(&str, &str)]) -> Predicate {
        Predicate {
            key,
            args: args.iter().map(|(r, v)| ((*r).to_owned(), (*v).to_owned())).collect(),
            op: cybo_model::Op::Eq,
            value: PredicateValue::Bool(true),
            stable_frames: 10,
            categories: vec![],
        }
    }

    fn step(id: u32, kind: SubtaskType, target: &str, dest: Option<&str>, success: Vec<Predicate>) -> Subtask {
        Subtask {
            subtask_id: id,
            kind,
            name: format!("step_{id}"),
            target: Target {
                r#ref: Some(target.to_owned()),
                category: None,
                attributes: vec![],
                relations: vec![],
                phrase: target.to_owned(),
            },
            destination: dest.map(|d| cybo_model::Destination {
                phrase: d.to_owned(),
                r#ref: Some(d.to_owned()),
                category: None,
            }),
            manipulation: Default::default(),
            locomotion: Default::default(),
            preconditions: vec![],
            success_conditions: success,
            failure_handlers: vec![],
            timeout_sec: 30.0,
            max_retry: 1,
        }
    }

    /// Tidy-desk's shape: approach, pick, place per object, then a check.
    fn tidy_plan() -> Plan {
        use PredicateKey::*;
        use SubtaskType::*;
        let mut subtasks = Vec::new();
        for (i, obj) in ["cup_1", "bottle_1"].into_iter().enumerate() {
            let base = 1 + 3 * i as u32;
            subtasks.push(step(base, Locomotion, obj, None, vec![pred(Reachable, &[("object", obj)])]));
            let held = vec![pred(Holding, &[("object", obj)]), pred(HeightAbove, &[("object", obj)])];
            subtasks.push(step(base + 1, Manipulation, obj, None, held));
            let placed = vec![pred(Inside, &[("object", obj), ("container", "tray_1")]), pred(GripperOpen, &[])];
            subtasks.push(step(base + 2, Manipulation, obj, Some("tray_1"), placed));
        }
        subtasks.push(step(7, Perception, "desk_1", None, vec![pred(Cleared, &[("support", "desk_1")])]));
        Plan { task_id: "t".into(), command: "tidy".into(), subtasks }
    }

    #[test]
    fn the_goal_rechecks_hold_what_the_placements_left_one_per_container() {
        let mut plan = tidy_plan();
        let checks = goal_checks(&plan, 8);
        assert_eq!(checks.len(), 1, "both go into the tray");
        let (check, sources) = &checks[0];
        assert_eq!(check.subtask_id, 8);
        assert_eq!(check.kind, SubtaskType::Perception);
        assert_eq!(check.target.r#ref.as_deref(), Some("tray_1"));
        // the two INSIDEs, not the HOLDING, HEIGHT_ABOVE or GRIPPER_OPEN of
        // the picks and places, nor the check's own CLEARED
        let keys: Vec<(PredicateKey, Option<&str>)> =
            check.success_conditions.iter().map(|p| (p.key, p.arg("object"))).collect();
        assert_eq!(keys, vec![(PredicateKey::Inside, Some("cup_1")), (PredicateKey::Inside, Some("bottle_1"))]);
        assert_eq!(sources, &vec![3, 6]);
        assert!(check.success_conditions.iter().all(|p| p.stable_frames == 10));
        // the bottle into a basket instead: a second check, looking there
        let six = plan.subtasks.iter_mut().find(|s| s.subtask_id == 6).expect("subtask 6");
        six.destination =
            Some(cybo_model::Destination { phrase: "basket".into(), r#ref: Some("basket_1".into()), category: None });
        six.success_conditions[0] = pred(PredicateKey::Inside, &[("object", "bottle_1"), ("container", "basket_1")]);
        let checks = goal_checks(&plan, 8);
        let looks: Vec<(u32, Option<&str>, &Vec<u32>)> =
            checks.iter().map(|(c, s)| (c.subtask_id, c.target.r#ref.as_deref(), s)).collect();
        assert_eq!(looks, vec![(8, Some("tray_1"), &vec![3]), (9, Some("basket_1"), &vec![6])]);
        // nothing placed: nothing to re-check
        let walk = Plan { subtasks: plan.subtasks[..1].to_vec(), ..plan.clone() };
        assert!(goal_checks(&walk, 2).is_empty());
    }

    /// A resumed task's stored plan has the re-checks: their sources come
    /// back from the plan alone, as `execute` had them in memory.
    #[test]
    fn the_rechecks_of_a_stored_plan_find_their_sources_again() {
        let mut plan = tidy_plan();
        assert!(recheck_sources(&plan).is_empty(), "none appended yet");
        let six = plan.subtasks.iter_mut().find(|s| s.subtask_id == 6).expect("subtask 6");
        six.destination =
            Some(cybo_model::Destination { phrase: "basket".into(), r#ref: Some("basket_1".into()), category: None });
        six.success_conditions[0] = pred(PredicateKey::Inside, &[("object", "bottle_1"), ("container", "basket_1")]);
        let checks = goal_checks(&plan, 8);
        let want: BTreeMap<u32, Vec<u32>> = checks.iter().map(|(c, s)| (c.subtask_id, s.clone())).collect();
        plan.subtasks.extend(checks.into_iter().map(|(c, _)| c));
        assert_eq!(recheck_sources(&plan), want);
        // a PERCEPTION subtask of the planner's own is not a re-check
        let mut look = step(10, SubtaskType::Perception, "tray_1", None, vec![]);
        look.name = "reground_tray".into();
        plan.subtasks.push(look);
        assert_eq!(recheck_sources(&plan), want);
    }

    /// A reposition uses one of the subtask's retries: once they are used up
    /// none is inserted (the failure goes on to a replan or ends the task).
    #[test]
    fn repositions_are_bounded_by_the_subtask_s_retries() {
        let mut plan = tidy_plan();
        let mut pick = plan.subtasks.iter().find(|s| s.subtask_id == 5).expect("subtask 5").clone();
        pick.max_retry = 2;
        let mut retries = BTreeMap::new();
        let n = plan.subtasks.len();
        assert!(insert_reposition(&mut plan, &pick, &mut retries));
        assert!(insert_reposition(&mut plan, &pick, &mut retries));
        assert!(!insert_reposition(&mut plan, &pick, &mut retries), "the third is one too many");
        assert_eq!(plan.subtasks.len(), n + 2);
        assert_eq!(retries.get(&5), Some(&2));
        // each goes right before the pick, under a fresh id
        let at = plan.subtasks.iter().position(|s| s.subtask_id == 5).expect("the pick");
        let before: Vec<&str> = plan.subtasks[at - 2..at].iter().map(|s| s.name.as_str()).collect();
        assert_eq!(before, ["reposition_for_5", "reposition_for_5"]);
        let mut ids: Vec<u32> = plan.subtasks.iter().map(|s| s.subtask_id).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), plan.subtasks.len());
        // a subtask not in the plan gets none, and uses no retry
        let mut gone = pick.clone();
        gone.subtask_id = 99;
        assert!(!insert_reposition(&mut plan, &gone, &mut retries));
        assert_eq!(retries.get(&99).copied().unwrap_or(0), 0);
    }

    #[test]
    fn a_broken_placement_reopens_its_approach_pick_and_place_and_the_checks_after_it() {
        let mut plan = tidy_plan();
        // the bottle's place (6) re-opens 4, 5, 6 and the desk check (7)
        assert_eq!(reopen_set(&plan, 6, &[8]), vec![4, 5, 6, 7]);
        // the cup's (3) stops at the previous object's subtasks
        assert_eq!(reopen_set(&plan, 3, &[8]), vec![1, 2, 3, 7]);
        // a re-ground of the bottle inserted before its pick is run again too
        let mut reground = step(9, SubtaskType::Perception, "bottle_1", None, vec![]);
        reground.name = "reground_bottle".into();
        plan.subtasks.insert(4, reground);
        assert_eq!(reopen_set(&plan, 6, &[8]), vec![4, 5, 6, 7, 9]);
        // the re-checks themselves are not re-opened, nor an unknown id anything
        for (check, _) in goal_checks(&plan, 10) {
            plan.subtasks.push(check);
        }
        assert_eq!(reopen_set(&plan, 6, &[10]), vec![4, 5, 6, 7, 9]);
        assert!(reopen_set(&plan, 42, &[10]).is_empty());
    }

    #[test]
    fn only_conditions_seen_false_for_certain_count_as_broken() {
        let result = |i: usize, holds: bool, uncertain: bool| pb::PredicateResult {
            path: format!("success_conditions[{i}]"),
            kind: pb::ConditionKind::Success as i32,
            predicate: Some(pb::Predicate {
                key: "INSIDE".into(),
                args: vec![pb::PredicateArg { role: "object".into(), r#ref: format!("obj_{i}") }],
                ..Default::default()
            }),
            holds,
            uncertain,
            ..Default::default()
        };
        let pre = pb::PredicateResult {
            path: "preconditions[0]".into(),
            kind: pb::ConditionKind::Precondition as i32,
            ..Default::default()
        };
        let v = pb::Verdict {
            predicates: vec![pre, result(0, true, false), result(1, false, true), result(2, false, false)],
            ..Default::default()
        };
        // 0 holds (maybe not yet stable), 1 is out of view: only 2 is broken
        assert_eq!(broken_sources(&v, &[3, 6, 9]), vec![(9, "INSIDE(object=obj_2)".to_owned())]);
        // a path beyond the sources is ignored
        assert!(broken_sources(&v, &[3, 6]).is_empty());
    }

    #[test]
    fn the_command_digest_chains_and_is_order_sensitive() {
        let (a, b) = (command(0.1), command(0.2));
        let ab = chain_command_digest(Some(chain_command_digest(None, &a)), &b);
        let ba = chain_command_digest(Some(chain_command_digest(None, &b)), &a);
        assert_eq!(ab, chain_command_digest(Some(chain_command_digest(None, &a)), &b), "deterministic");
        assert_ne!(ab, ba, "order matters");
        assert_ne!(chain_command_digest(None, &a), chain_command_digest(None, &b));
        // one command vs the same command twice
        let a1 = chain_command_digest(None, &a);
        assert_ne!(a1, chain_command_digest(Some(a1), &a));
        // FNV-1a 64 of the empty input is its offset basis
        assert_eq!(fnv1a(0xcbf2_9ce4_8422_2325, b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(0xcbf2_9ce4_8422_2325, b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
