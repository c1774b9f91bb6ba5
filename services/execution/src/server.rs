//! The gRPC `ExecutionService` around the execution core
//! ([`crate::coordinator::Executor`]): one executor per session (one task on
//! one robot). The wire types are converted here, at the boundary; a bad
//! field becomes `INVALID_ARGUMENT` naming it.
//!
//! Subtask types: MANIPULATION and LOCOMOTION go to the executor.
//! PERCEPTION ("find the person") is handled here: the body turns in place
//! (the turn-left gait) until the target is grounded in view; the supervisor
//! judges `VISIBLE`.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use cybo_proto::v1 as pb;
use cybo_proto::v1::execution_service_server::{ExecutionService, ExecutionServiceServer};
use cybo_runtime::{Config, ServeError, ServeOptions, ServiceError};
use nalgebra::UnitQuaternion;
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

use crate::coordinator::{ExecStatus, Executor, ExecutorConfig, Reason, StepInput, TickOutput};
use crate::gait::ClipSelection;
use crate::kinematics::Side;
use crate::types::{
    Action, ArmRequest, Feedback, HandState, LocomotionSpec, ManipulationSpec, Obstacle, RobotState, Subtask,
    SubtaskKind, TargetHandle, VerdictStatus, Workspace,
};
use crate::{ErrorKind, ExecError};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::EXECUTION];

/// Largest message accepted (workspace states of cluttered scenes).
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;

/// Turn rate of a PERCEPTION subtask's search, rad/s.
pub const SEARCH_YAW_RATE: f64 = 0.5;
/// The turn-left gait clip used to search.
pub const SEARCH_GAIT: u32 = 10;
/// The turn-right gait clip (a search toward something on the right).
pub const SEARCH_GAIT_RIGHT: u32 = 11;
/// A search toward where its target was last seen turns at this gain
/// (rad/s per rad of heading error, capped at [`SEARCH_YAW_RATE`]) …
pub const SEARCH_TURN_GAIN: f64 = 1.5;
/// … and stops turning within this heading error, rad.
pub const SEARCH_FACING_RAD: f64 = 0.1;
/// Head pitch while searching, rad (down): with the G1 head camera at
/// ≈ 1.2 m and ±21° of vertical view, tabletops from ≈ 0.8 m to beyond 3 m
/// and the floor from ≈ 1.5 m are in view.
pub const SEARCH_HEAD_PITCH: f64 = 0.3;
/// Sessions kept; the least recently used is dropped beyond this.
pub const MAX_SESSIONS: usize = 64;

/// The execution service's one error type at the gRPC boundary.
#[derive(Debug, thiserror::Error)]
pub enum ExecutionServiceError {
    /// A required request field is absent.
    #[error("missing field `{0}`")]
    Missing(&'static str),
    /// The request's subtask does not convert or validate.
    #[error("invalid subtask: {0}")]
    InvalidSubtask(cybo_model::ValidationErrors),
    /// A field is malformed.
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    /// The executor refused.
    #[error(transparent)]
    Exec(#[from] ExecError),
    /// `Step` before `Begin`.
    #[error("no subtask begun in session {0:?}: call Begin first")]
    NoSession(String),
}

impl ServiceError for ExecutionServiceError {
    fn code(&self) -> Code {
        match self {
            Self::Missing(_) | Self::InvalidSubtask(_) | Self::Invalid { .. } => Code::InvalidArgument,
            Self::NoSession(_) => Code::FailedPrecondition,
            Self::Exec(e) => match e.kind() {
                ErrorKind::InvalidArgument => Code::InvalidArgument,
                ErrorKind::FailedPrecondition => Code::FailedPrecondition,
                ErrorKind::Internal => Code::Internal,
            },
        }
    }
}

impl From<ExecutionServiceError> for Status {
    fn from(e: ExecutionServiceError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

type Res<T> = Result<T, ExecutionServiceError>;

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ExecutionServiceError {
    ExecutionServiceError::Invalid { field: field.into(), reason: reason.into() }
}

/// What a session is doing.
#[derive(Debug)]
enum Job {
    /// The executor runs the subtask.
    Exec,
    /// A PERCEPTION search for this ref (or phrase).
    Search { r#ref: String, phrase: String },
}

#[derive(Debug)]
struct Session {
    executor: Executor,
    job: Option<Job>,
    subtask: Option<cybo_model::Subtask>,
    last_state: Option<RobotState>,
    used: u64,
}

/// The execution gRPC handler.
#[derive(Debug, Clone)]
pub struct Execution {
    cfg: ExecutorConfig,
    sessions: Arc<Mutex<BTreeMap<String, Session>>>,
    clock: Arc<std::sync::atomic::AtomicU64>,
}

impl Default for Execution {
    fn default() -> Self {
        Self::with_config(ExecutorConfig::default())
    }
}

impl Execution {
    /// An execution handler configured by `config.execution`.
    pub fn new(_config: &Config) -> Self {
        Self::default()
    }

    /// With explicit executor parameters.
    pub fn with_config(cfg: ExecutorConfig) -> Self {
        Self { cfg, sessions: Arc::new(Mutex::new(BTreeMap::new())), clock: Arc::new(0.into()) }
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, Session>> {
        self.sessions.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn begin_inner(&self, req: pb::BeginRequest) -> Res<pb::BeginResponse> {
        let wire = req.subtask.ok_or(ExecutionServiceError::Missing("subtask"))?;
        let subtask = cybo_model::Subtask::try_from(wire).map_err(ExecutionServiceError::InvalidSubtask)?;
        let robot = req.robot.as_ref().ok_or(ExecutionServiceError::Missing("robot"))?;
        let state = robot_from_pb(robot, "robot")?;
        let ws = req.workspace.unwrap_or_default();
        let mut sessions = self.lock();
        let used = self.clock.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        if !sessions.contains_key(&req.session_id) && sessions.len() >= MAX_SESSIONS {
            let oldest = sessions.iter().min_by_key(|(_, s)| s.used).map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                sessions.remove(&k);
            }
        }
        if !sessions.contains_key(&req.session_id) {
            let executor = Executor::new(self.cfg.clone())?;
            sessions
                .insert(req.session_id.clone(), Session { executor, job: None, subtask: None, last_state: None, used });
        }
        let session = sessions
            .get_mut(&req.session_id)
            .ok_or_else(|| ExecutionServiceError::NoSession(req.session_id.clone()))?;
        session.used = used;
        session.last_state = Some(state.clone());
        if subtask.kind == cybo_model::SubtaskType::Perception {
            session.job = Some(Job::Search {
                r#ref: subtask.target.r#ref.clone().unwrap_or_default(),
                phrase: subtask.target.phrase.clone(),
            });
            session.subtask = Some(subtask);
            return Ok(pb::BeginResponse { primitive: "search".to_owned() });
        }
        let core = subtask_to_core(&subtask)?;
        let target_ref = subtask.target.r#ref.clone();
        let target = req.handle.as_ref().map(|h| handle_from_pb(h, &ws, "handle")).transpose()?;
        let destination = destination_of(&subtask, &ws)?;
        let world = workspace_from_pb(&ws, target_ref.as_deref(), &state)?;
        let info = session.executor.begin(&core, target.as_ref(), destination.as_ref(), &world, &state)?;
        session.job = Some(Job::Exec);
        session.subtask = Some(subtask);
        let what = match core.manipulation {
            Some(m) if core.kind == SubtaskKind::Manipulation => format!("{:?}", m.action).to_lowercase(),
            _ => "walk".to_owned(),
        };
        let primitive =
            if info.approach && core.kind == SubtaskKind::Manipulation { format!("approach+{what}") } else { what };
        Ok(pb::BeginResponse { primitive })
    }

    fn step_inner(&self, req: pb::StepExecutionRequest) -> Res<pb::StepExecutionResponse> {
        let robot = req.robot.as_ref().ok_or(ExecutionServiceError::Missing("robot"))?;
        let state = robot_from_pb(robot, "robot")?;
        let ws = req.workspace.unwrap_or_default();
        let mut sessions = self.lock();
        let session = sessions
            .get_mut(&req.session_id)
            .ok_or_else(|| ExecutionServiceError::NoSession(req.session_id.clone()))?;
        session.last_state = Some(state.clone());
        let subtask =
            session.subtask.clone().ok_or_else(|| ExecutionServiceError::NoSession(req.session_id.clone()))?;
        match &session.job {
            Some(Job::Search { r#ref, phrase }) => {
                let sought = |o: &pb::ObjectState| (!r#ref.is_empty() && &o.r#ref == r#ref) || &o.phrase == phrase;
                let found = ws.objects.iter().any(|o| o.visible && o.confidence > 0.5 && sought(o));
                let done_by_supervisor =
                    req.verdict.as_ref().is_some_and(|v| v.status == pb::SubtaskStatus::Done as i32);
                let complete = found || done_by_supervisor;
                // where it was last seen, if it was (a stale estimate is kept)
                let last_seen = ws
                    .objects
                    .iter()
                    .enumerate()
                    .find(|(_, o)| o.centroid.is_some() && sought(o))
                    .map(|(i, o)| vec3(&format!("workspace.objects[{i}].centroid"), o.centroid.as_ref()))
                    .transpose()?
                    .map(nalgebra::Vector3::from);
                let look = search_step(&state, last_seen.as_ref(), complete);
                let command = pb::BodyCommand {
                    stamp: robot.stamp,
                    base: Some(pb::BaseCommand {
                        velocity: Some(pb::Twist2 { vx: 0.0, vy: 0.0, wz: look.wz }),
                        gait_id: look.gait_id,
                    }),
                    head_pitch: Some(look.head_pitch),
                    ..Default::default()
                };
                Ok(pb::StepExecutionResponse {
                    command: Some(command),
                    phase: if complete { "search/found".to_owned() } else { "search/turning".to_owned() },
                    primitive_complete: complete,
                    ..Default::default()
                })
            }
            Some(Job::Exec) => {
                let target = req.handle.as_ref().map(|h| handle_from_pb(h, &ws, "handle")).transpose()?;
                let destination = destination_of(&subtask, &ws)?;
                let world = workspace_from_pb(&ws, subtask.target.r#ref.as_deref(), &state)?;
                let feedback = feedback_from_pb(req.verdict.as_ref());
                let out = session.executor.step(StepInput {
                    state: &state,
                    world: &world,
                    target: target.as_ref(),
                    destination: destination.as_ref(),
                    feedback,
                })?;
                let mut resp = tick_to_pb(&out, &state, robot.stamp);
                // Gaze: keep the object of interest in view (the target, or
                // the destination while holding something).
                let holding = state.left_hand.holding == Some(true) || state.right_hand.holding == Some(true);
                let look_at = if holding { destination.as_ref().or(target.as_ref()) } else { target.as_ref() };
                if let (Some(c), Some(t)) = (resp.command.as_mut(), look_at) {
                    c.head_pitch = gaze_pitch(&state, &t.center());
                }
                Ok(resp)
            }
            None => Err(ExecutionServiceError::NoSession(req.session_id.clone())),
        }
    }

    fn halt_inner(&self, req: pb::HaltRequest) -> Res<pb::HaltResponse> {
        let mut sessions = self.lock();
        let stand = pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2::default()), gait_id: 0 }),
            ..Default::default()
        };
        let Some(session) = sessions.get_mut(&req.session_id) else {
            // Nothing begun: standing still is the safe command.
            return Ok(pb::HaltResponse { command: Some(stand) });
        };
        session.job = None;
        session.subtask = None;
        let Some(state) = session.last_state.clone() else {
            return Ok(pb::HaltResponse { command: Some(stand) });
        };
        let out = session.executor.halt(&state)?;
        let mut resp = tick_to_pb(&out, &state, None);
        if let Some(c) = resp.command.as_mut()
            && c.base.is_none()
        {
            c.base = stand.base;
        }
        Ok(pb::HaltResponse { command: resp.command })
    }
}

#[tonic::async_trait]
impl ExecutionService for Execution {
    async fn begin(&self, request: Request<pb::BeginRequest>) -> Result<Response<pb::BeginResponse>, Status> {
        Ok(Response::new(self.begin_inner(request.into_inner())?))
    }

    async fn step(
        &self,
        request: Request<pb::StepExecutionRequest>,
    ) -> Result<Response<pb::StepExecutionResponse>, Status> {
        Ok(Response::new(self.step_inner(request.into_inner())?))
    }

    async fn halt(&self, request: Request<pb::HaltRequest>) -> Result<Response<pb::HaltResponse>, Status> {
        Ok(Response::new(self.halt_inner(request.into_inner())?))
    }
}

fn finite(field: &str, v: f64) -> Res<f64> {
    if v.is_finite() { Ok(v) } else { Err(invalid(field, format!("must be a finite number, got {v}"))) }
}

fn vec3(field: &str, v: Option<&pb::Vec3>) -> Res<[f64; 3]> {
    let v = v.ok_or_else(|| invalid(field, "is required"))?;
    Ok([finite(&format!("{field}.x"), v.x)?, finite(&format!("{field}.y"), v.y)?, finite(&format!("{field}.z"), v.z)?])
}

fn yaw_of(q: Option<&pb::Quat>) -> f64 {
    match q {
        Some(q) if (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z) > 1e-12 => {
            let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
            uq.euler_angles().2
        }
        _ => 0.0,
    }
}

/// The wire robot state in the core's form (joints by name into the 29-DoF order).
pub fn robot_from_pb(r: &pb::RobotState, field: &str) -> Res<RobotState> {
    let stamp = r.stamp.map(|s| s.nanos as f64 * 1e-9).unwrap_or(0.0);
    let pose = r.base_pose.as_ref().ok_or_else(|| invalid(format!("{field}.base_pose"), "is required"))?;
    let base_position = vec3(&format!("{field}.base_pose.position"), pose.position.as_ref())?;
    let o = pose.orientation.unwrap_or(pb::Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 });
    let mut q = vec![0.0; crate::types::G1_JOINTS];
    let mut dq = vec![0.0; crate::types::G1_JOINTS];
    let mut seen = [false; crate::types::G1_JOINTS];
    for (i, j) in r.joints.iter().enumerate() {
        let idx = cybo_g1::index(&j.name)
            .ok_or_else(|| invalid(format!("{field}.joints[{i}].name"), format!("unknown joint {:?}", j.name)))?;
        q[idx] = finite(&format!("{field}.joints[{i}].position"), j.position)?;
        dq[idx] = finite(&format!("{field}.joints[{i}].velocity"), j.velocity)?;
        seen[idx] = true;
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(invalid(
            format!("{field}.joints"),
            format!("needs all {} G1 joints; {} is missing", crate::types::G1_JOINTS, cybo_g1::JOINT_NAMES[missing]),
        ));
    }
    let mut hands = [HandState::default(); 2];
    for (i, h) in r.hands.iter().enumerate() {
        let slot = match pb::HandSide::try_from(h.side) {
            Ok(pb::HandSide::Left) => 0,
            Ok(pb::HandSide::Right) => 1,
            _ => return Err(invalid(format!("{field}.hands[{i}].side"), "must be LEFT or RIGHT")),
        };
        hands[slot] = HandState {
            closure: finite(&format!("{field}.hands[{i}].closure"), h.closure)?,
            holding: Some(h.has_object),
        };
    }
    let gyro = r.imu.as_ref().and_then(|i| i.gyroscope).map(|g| [g.x, g.y, g.z]).unwrap_or([0.0; 3]);
    let state = RobotState {
        stamp,
        base_position,
        base_orientation: [o.w, o.x, o.y, o.z],
        gyro,
        q,
        dq,
        left_hand: hands[0],
        right_hand: hands[1],
    };
    state.validate()?;
    Ok(state)
}

/// Size and yaw of an entity as one box: the oriented box's own extents
/// with its yaw, else the world-axes `extent` with yaw 0 (`extent` is the
/// axis-aligned box's: with the oriented box's yaw it would describe a box
/// turned twice — a table seen at 90° came out 1.2 m deep and 0.6 m wide).
fn box_of(obb: Option<&pb::OrientedBox>, extent: Option<&pb::Vec3>, field: &str) -> Res<([f64; 3], f64)> {
    match obb.filter(|b| b.half_extents.is_some()) {
        Some(b) => {
            let h = vec3(&format!("{field}.obb.half_extents"), b.half_extents.as_ref())?;
            Ok(([2.0 * h[0], 2.0 * h[1], 2.0 * h[2]], yaw_of(b.orientation.as_ref())))
        }
        None => Ok((vec3(&format!("{field}.extent"), extent)?, 0.0)),
    }
}

fn handle_from_pb(h: &pb::TargetHandle, ws: &pb::WorkspaceState, field: &str) -> Res<TargetHandle> {
    let (extent, yaw) = match ws.objects.iter().find(|o| o.r#ref == h.r#ref).and_then(|o| o.obb.as_ref()) {
        Some(b) => box_of(Some(b), h.extent.as_ref(), "workspace.objects[target]")?,
        None => (vec3(&format!("{field}.extent"), h.extent.as_ref())?, 0.0),
    };
    let t = TargetHandle {
        ref_id: h.r#ref.clone(),
        centroid: vec3(&format!("{field}.centroid"), h.centroid.as_ref())?,
        extent,
        yaw,
        confidence: h.confidence,
    };
    t.validate(field)?;
    Ok(t)
}

fn object_handle(o: &pb::ObjectState, field: &str) -> Res<TargetHandle> {
    let (extent, yaw) = box_of(o.obb.as_ref(), o.extent.as_ref(), field)?;
    let t = TargetHandle {
        ref_id: o.r#ref.clone(),
        centroid: vec3(&format!("{field}.centroid"), o.centroid.as_ref())?,
        extent,
        yaw,
        confidence: o.confidence,
    };
    t.validate(field)?;
    Ok(t)
}

/// The destination entity of a subtask in the workspace: by ref, else by phrase.
fn destination_of(st: &cybo_model::Subtask, ws: &pb::WorkspaceState) -> Res<Option<TargetHandle>> {
    let Some(d) = &st.destination else { return Ok(None) };
    let found = ws.objects.iter().enumerate().find(|(_, o)| match &d.r#ref {
        Some(r) => &o.r#ref == r,
        None => cybo_model::same_phrase(&o.phrase, &d.phrase),
    });
    found.map(|(i, o)| object_handle(o, &format!("workspace.objects[{i}]"))).transpose()
}

/// Every grounded entity but the target as an obstacle box, boxes resting
/// on nothing extended to the floor ([`Workspace::settle_on_floor`]).
/// While a hand holds something, small boxes in mid-air within reach of the
/// base are what it carries, not obstacles ([`Workspace::drop_carried`]).
fn workspace_from_pb(ws: &pb::WorkspaceState, target: Option<&str>, state: &RobotState) -> Res<Workspace> {
    let mut obstacles = Vec::with_capacity(ws.objects.len());
    for (i, o) in ws.objects.iter().enumerate() {
        if Some(o.r#ref.as_str()) == target {
            continue;
        }
        let field = format!("workspace.objects[{i}]");
        let (center, half, yaw) = match &o.obb {
            Some(b) => (
                vec3(&format!("{field}.obb.center"), b.center.as_ref())?,
                vec3(&format!("{field}.obb.half_extents"), b.half_extents.as_ref())?,
                yaw_of(b.orientation.as_ref()),
            ),
            None => {
                let c = vec3(&format!("{field}.centroid"), o.centroid.as_ref())?;
                let e = vec3(&format!("{field}.extent"), o.extent.as_ref())?;
                (c, [e[0] / 2.0, e[1] / 2.0, e[2] / 2.0], 0.0)
            }
        };
        obstacles.push(Obstacle { id: o.r#ref.clone(), center, half_extents: half, yaw });
    }
    let mut ws = Workspace { obstacles };
    if state.left_hand.holding == Some(true) || state.right_hand.holding == Some(true) {
        ws.drop_carried([state.base_position[0], state.base_position[1]]);
    }
    ws.settle_on_floor();
    Ok(ws)
}

fn subtask_to_core(st: &cybo_model::Subtask) -> Res<Subtask> {
    let kind = match st.kind {
        cybo_model::SubtaskType::Manipulation => SubtaskKind::Manipulation,
        cybo_model::SubtaskType::Locomotion | cybo_model::SubtaskType::Perception => SubtaskKind::Locomotion,
    };
    let manipulation = match (st.kind, st.manipulation.action) {
        (cybo_model::SubtaskType::Manipulation, Some(a)) => Some(ManipulationSpec {
            arm: match st.manipulation.arm {
                Some(cybo_model::Arm::Left) => ArmRequest::Left,
                Some(cybo_model::Arm::Right) => ArmRequest::Right,
                Some(cybo_model::Arm::Both) => ArmRequest::Both,
                None => ArmRequest::Auto,
            },
            action: match a {
                cybo_model::Action::Reach => Action::Reach,
                // PICK is GRASP then LIFT; the core's GRASP ends lifted clear of the support.
                cybo_model::Action::Grasp => Action::Grasp,
                cybo_model::Action::Pick => Action::Pick,
                cybo_model::Action::Lift => Action::Lift,
                cybo_model::Action::Place => Action::Place,
                cybo_model::Action::Release => Action::Release,
                cybo_model::Action::Handover => Action::Handover,
                cybo_model::Action::Retract => Action::Retract,
            },
            use_upper_body_mpc: st.manipulation.use_upper_body_mpc.unwrap_or(true),
        }),
        (cybo_model::SubtaskType::Manipulation, None) => {
            return Err(invalid("subtask.manipulation.action", "required for a MANIPULATION subtask"));
        }
        _ => None,
    };
    let gait_id = match (st.locomotion.gait_id, st.locomotion.gait) {
        (Some(id), _) => Some(i64::from(id)),
        (None, Some(g)) => g.clips().first().map(|c| i64::from(*c)),
        (None, None) => None,
    };
    Ok(Subtask {
        subtask_id: st.subtask_id,
        kind,
        manipulation,
        locomotion: LocomotionSpec { gait_id, clip: ClipSelection::Canonical, goal: None },
        timeout_sec: st.timeout_sec,
    })
}

/// Head pitch range the gaze uses, rad (positive looks down).
pub const GAZE_PITCH_RANGE: (f64, f64) = (-0.3, 1.3);

/// One tick of a PERCEPTION subtask's search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchStep {
    /// Base turn rate, rad/s (positive: left).
    pub wz: f64,
    /// Gait clip (0: stand).
    pub gait_id: u32,
    /// Head pitch, rad (down).
    pub head_pitch: f64,
}

/// The search's command: once its target is found, stand; toward where it
/// was last seen when that is known, turning the shorter way and looking
/// at it (a goal re-check that spun left at the basket took 8 s to come
/// round to the tray beside it, and ended without a look); else turn left
/// at [`SEARCH_YAW_RATE`] with the head at [`SEARCH_HEAD_PITCH`].
pub fn search_step(state: &RobotState, last_seen: Option<&nalgebra::Vector3<f64>>, found: bool) -> SearchStep {
    let stand = |head_pitch| SearchStep { wz: 0.0, gait_id: 0, head_pitch };
    match (found, last_seen) {
        (true, Some(p)) => stand(gaze_pitch(state, p).unwrap_or(SEARCH_HEAD_PITCH)),
        (true, None) => stand(SEARCH_HEAD_PITCH),
        (false, Some(p)) => {
            let here = state.pose2();
            let error = crate::types::wrap_angle((p.y - here.y).atan2(p.x - here.x) - here.yaw);
            let head_pitch = gaze_pitch(state, p).unwrap_or(SEARCH_HEAD_PITCH);
            if error.abs() <= SEARCH_FACING_RAD {
                return stand(head_pitch);
            }
            let wz = (SEARCH_TURN_GAIN * error).clamp(-SEARCH_YAW_RATE, SEARCH_YAW_RATE);
            SearchStep { wz, gait_id: if wz > 0.0 { SEARCH_GAIT } else { SEARCH_GAIT_RIGHT }, head_pitch }
        }
        (false, None) => SearchStep { wz: SEARCH_YAW_RATE, gait_id: SEARCH_GAIT, head_pitch: SEARCH_HEAD_PITCH },
    }
}

/// The head pitch (depression of the optical axis, rad) that looks at
/// `point` from the current camera position; `None` when the camera pose is
/// unknown.
pub fn gaze_pitch(state: &RobotState, point: &nalgebra::Vector3<f64>) -> Option<f64> {
    let cam = cybo_g1::camera_in_pelvis(&state.q).ok()?;
    let cam_world = state.pelvis() * cam;
    let d = point - cam_world.translation.vector;
    let horizontal = d.x.hypot(d.y).max(0.05);
    Some((-d.z).atan2(horizontal).clamp(GAZE_PITCH_RANGE.0, GAZE_PITCH_RANGE.1))
}

fn feedback_from_pb(v: Option<&pb::Verdict>) -> Feedback {
    let Some(v) = v else { return Feedback::nominal() };
    let status = match pb::SubtaskStatus::try_from(v.status) {
        Ok(pb::SubtaskStatus::Done) => VerdictStatus::Done,
        Ok(pb::SubtaskStatus::Blocked) => VerdictStatus::Blocked,
        Ok(pb::SubtaskStatus::Failed) => VerdictStatus::Failed,
        _ => VerdictStatus::InProgress,
    };
    let failing = |kind: pb::ConditionKind| {
        v.predicates.iter().any(|p| p.kind == kind as i32 && !p.satisfied && p.measure.is_some())
    };
    let handed_over =
        v.predicates.iter().any(|p| p.holds && p.predicate.as_ref().is_some_and(|k| k.key == "HANDED_OVER"));
    // A precondition counts as unmet for repositioning only when it is a reach problem.
    let reach_fails = v.predicates.iter().any(|p| {
        p.kind == pb::ConditionKind::Precondition as i32
            && !p.satisfied
            && p.predicate.as_ref().is_some_and(|k| k.key == "REACHABLE")
    });
    Feedback { status, preconditions_met: !reach_fails, safety_ok: !failing(pb::ConditionKind::Invariant), handed_over }
}

fn tick_to_pb(out: &TickOutput, state: &RobotState, stamp: Option<pb::Stamp>) -> pb::StepExecutionResponse {
    let base = pb::BaseCommand {
        velocity: Some(pb::Twist2 { vx: out.base.velocity.vx, vy: out.base.velocity.vy, wz: out.base.velocity.wz }),
        gait_id: u32::from(out.base.gait.get()),
    };
    let joints = arms_to_trajectory(out, state.stamp);
    let hands = out
        .hands
        .iter()
        .map(|h| pb::HandCommand {
            side: match h.side {
                Side::Left => pb::HandSide::Left,
                Side::Right => pb::HandSide::Right,
            } as i32,
            closure: h.closure.clamp(0.0, 1.0),
        })
        .collect();
    let command = pb::BodyCommand { stamp, base: Some(base), joints, hands, head_pitch: None };
    let stuck = matches!(
        out.status,
        ExecStatus::Failed(_) | ExecStatus::NeedsRecovery(Reason::Unreachable | Reason::NoStance | Reason::NoPath)
    );
    let action = out.action.map(|a| format!("{a:?}").to_lowercase()).unwrap_or_else(|| "walk".to_owned());
    let t = &out.telemetry;
    let telemetry = vec![
        pb::Telemetry { name: "tracking_error".into(), value: t.tracking_error, unit: "m".into() },
        pb::Telemetry { name: "following_error".into(), value: t.following_error, unit: "m".into() },
        pb::Telemetry { name: "mpc_solve_time".into(), value: t.solve_time, unit: "s".into() },
        pb::Telemetry { name: "path_remaining".into(), value: t.path_remaining, unit: "m".into() },
    ];
    pb::StepExecutionResponse {
        command: Some(command),
        phase: format!("{action}/{:?}", out.phase).to_lowercase(),
        primitive_complete: out.complete,
        stuck,
        detail: format!("{:?}", out.status),
        telemetry,
    }
}

/// The arms' stamped setpoints as one joint trajectory (times relative to
/// the state's stamp); arms are merged point by point.
fn arms_to_trajectory(out: &TickOutput, now: f64) -> Option<pb::JointTrajectory> {
    if out.arms.is_empty() {
        return None;
    }
    let mut names: Vec<String> = Vec::new();
    for a in &out.arms {
        for &i in &a.joint_indices {
            if let Some(n) = cybo_g1::JOINT_NAMES.get(i) {
                names.push((*n).to_owned());
            }
        }
    }
    let n_points = out.arms.iter().map(|a| a.points.len()).min().unwrap_or(0);
    let mut points = Vec::with_capacity(n_points);
    let mut last_t = -1.0;
    for k in 0..n_points {
        let t = out.arms[0].points[k].t - now;
        if t <= last_t {
            continue;
        }
        last_t = t;
        let mut positions = Vec::with_capacity(names.len());
        let mut velocities = Vec::with_capacity(names.len());
        for a in &out.arms {
            positions.extend_from_slice(&a.points[k].q);
            velocities.extend_from_slice(&a.points[k].dq);
        }
        points.push(pb::JointTrajectoryPoint { time_from_start: t.max(0.0), positions, velocities });
    }
    if points.is_empty() {
        return None;
    }
    Some(pb::JointTrajectory { joint_names: names, points, kp: vec![], kd: vec![] })
}

/// The execution tonic service.
pub fn service(config: &Config) -> ExecutionServiceServer<Execution> {
    service_for(Execution::new(config))
}

/// The tonic service around `execution`.
pub fn service_for(execution: Execution) -> ExecutionServiceServer<Execution> {
    ExecutionServiceServer::new(execution)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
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
    let execution = Execution::new(&config);
    let routes = Routes::new(service_for(execution.clone()));
    // in-process callers get `Step`'s messages moved, not encoded
    // (`cybo_runtime::inproc`); the answer is execution's own
    let local = cybo_runtime::inproc::LocalMethods::new().unary(
        cybo_proto::methods::EXECUTION_STEP,
        move |r: tonic::Request<cybo_proto::v1::StepExecutionRequest>| {
            let e = execution.clone();
            async move { e.step(r).await }
        },
    );
    cybo_runtime::serve_with_local(listener, routes, local, SERVICE_NAMES, &options, shutdown).await
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Standing at the origin facing +x (yaw 0), arms and legs at zero.
    fn standing() -> RobotState {
        RobotState {
            stamp: 0.0,
            base_position: [0.0, 0.0, 0.79],
            base_orientation: [1.0, 0.0, 0.0, 0.0],
            gyro: [0.0; 3],
            q: vec![0.0; crate::types::G1_JOINTS],
            dq: vec![0.0; crate::types::G1_JOINTS],
            left_hand: HandState { closure: 0.0, holding: Some(false) },
            right_hand: HandState { closure: 0.0, holding: Some(false) },
        }
    }

    #[test]
    fn a_search_turns_the_shorter_way_toward_where_its_target_was_last_seen_and_looks_at_it() {
        let state = standing();
        // a tray on a desk behind-right: turn right, capped
        let right = search_step(&state, Some(&nalgebra::Vector3::new(-0.5, -1.0, 0.78)), false);
        assert_eq!((right.wz, right.gait_id), (-SEARCH_YAW_RATE, SEARCH_GAIT_RIGHT), "{right:?}");
        // slightly left: a proportional turn left
        let left = search_step(&state, Some(&nalgebra::Vector3::new(1.0, 0.2, 0.78)), false);
        assert!(left.wz > 0.0 && left.wz < SEARCH_YAW_RATE && left.gait_id == SEARCH_GAIT, "{left:?}");
        // ahead, below the camera: stand and look down at it
        let ahead = search_step(&state, Some(&nalgebra::Vector3::new(0.8, 0.02, 0.78)), false);
        assert_eq!((ahead.wz, ahead.gait_id), (0.0, 0));
        let gaze = gaze_pitch(&state, &nalgebra::Vector3::new(0.8, 0.02, 0.78));
        assert_eq!(Some(ahead.head_pitch), gaze);
        assert!(ahead.head_pitch > 0.0, "looks down: {ahead:?}");
        // never seen: the blind turn left
        let blind = search_step(&state, None, false);
        assert_eq!(blind, SearchStep { wz: SEARCH_YAW_RATE, gait_id: SEARCH_GAIT, head_pitch: SEARCH_HEAD_PITCH });
        // found: stand
        let found = search_step(&state, Some(&nalgebra::Vector3::new(-0.5, -1.0, 0.78)), true);
        assert_eq!((found.wz, found.gait_id), (0.0, 0));
    }

    fn v(x: f64, y: f64, z: f64) -> pb::Vec3 {
        pb::Vec3 { x, y, z }
    }

    #[test]
    fn a_turned_table_is_one_box_and_the_place_point_is_on_it() -> Res<()> {
        // a 0.6 m (x) by 1.2 m (y) table whose gravity-aligned box came out
        // turned by 90°: local half extents (0.6, 0.3), world extent (0.6, 1.2)
        let q = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let o = pb::ObjectState {
            r#ref: "table_1".into(),
            centroid: Some(v(2.5, 0.0, 0.375)),
            extent: Some(v(0.6, 1.2, 0.75)),
            obb: Some(pb::OrientedBox {
                center: Some(v(2.5, 0.0, 0.375)),
                half_extents: Some(v(0.6, 0.3, 0.375)),
                orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
            }),
            confidence: 0.9,
            ..Default::default()
        };
        let t = object_handle(&o, "workspace.objects[0]")?;
        assert_eq!(t.extent, [1.2, 0.6, 0.75]);
        // from a stance in front of its near edge (x = 2.2), the object goes
        // down on the table, inset from that edge
        let [x, y] = crate::primitives::place_point(&t, &nalgebra::Vector3::new(1.6, 0.0, 0.8));
        assert!((x - (2.2 + crate::primitives::PLACE_INSET)).abs() < 1e-9, "x = {x}");
        assert!(y.abs() < 1e-9, "y = {y}");
        // without an oriented box the world extent is taken with yaw 0
        let plain = pb::ObjectState { obb: None, ..o };
        let t = object_handle(&plain, "workspace.objects[0]")?;
        assert_eq!((t.extent, t.yaw), ([0.6, 1.2, 0.75], 0.0));
        Ok(())
    }
}
