//! The coordinator (issue 7 item 6): one subtask at a time, switching
//! between the locomotion skill and the upper-body manipulation controller
//! by subtask type and supervisor feedback.
//!
//! * LOCOMOTION: walk to the explicit goal, or to the stance in front of the
//!   target (grid A* path, path follower, gait from the table; carry-and-walk
//!   while holding).
//! * MANIPULATION: if the target is out of reach from where the robot
//!   stands (or the supervisor reports an unmet precondition), reposition
//!   first; then run the primitive's phase machine on the chosen arm(s) with
//!   the upper-body MPC (or the DLS fallback when `use_upper_body_mpc` is
//!   false). A stage whose goal stops improving while still out of tolerance
//!   triggers one reposition, then is reported unreachable.
//! * The arm pauses (holds its measured posture) while a safety predicate
//!   fails, and pauses with a recovery request when the measured hand
//!   diverges from the commanded one for several ticks.
//!
//! [`Executor::begin`], [`Executor::step`] and [`Executor::halt`] are what
//! the gRPC `Begin` / `Step` / `Halt` call. Each `step` returns body commands
//! for the next tick: a base velocity with its gait id, stamped arm joint
//! setpoints (the bridge interpolates them), hand closures, the primitive's
//! phase and completion, and telemetry.

use crate::error::{ExecError, Result};
use crate::g1::G1Arm;
use crate::gait::{BaseVelocity, GaitId, Primitive};
use crate::kinematics::{ArmKinematics, Side};
use crate::mpc::{BodyPoint, DlsIk, HalfSpace, MpcConfig, MpcStatus, MpcTarget, UpperBodyMpc};
use crate::nav::{FollowerConfig, NavConfig, PathFollower, plan_path, stance_pose, stance_pose_keeping};
use crate::primitives::{Goal, Phase, Scene, Stage, bimanual_offset, first_reach_point, stages};
use crate::types::{
    Action, ArmCommand, ArmRequest, BaseCommand, Feedback, HandCommand, Obstacle, RobotState, SetPoint, Subtask,
    SubtaskKind, TargetHandle, Telemetry, VerdictStatus, Workspace,
};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Executor parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExecutorConfig {
    /// Agent tick, s of observation time.
    pub tick_dt: f64,
    /// Arm setpoints sent per tick (at the MPC's `dt`); covering about two ticks.
    pub setpoints_ahead: usize,
    /// MPC parameters.
    pub mpc: MpcConfig,
    /// Fallback IK parameters.
    pub ik: DlsIk,
    /// Stance and path planning.
    pub nav: NavConfig,
    /// Path following.
    pub follower: FollowerConfig,
    /// Include the waist (yaw, roll, pitch) in the arm chains. Limitation:
    /// with BOTH arms each chain plans the waist on its own and both send
    /// waist setpoints; use it with one arm.
    pub include_waist: bool,
    /// Following error (decayed sum over ticks of commanded minus measured
    /// hand position) that counts as a tracking fault, m.
    pub tracking_fault: f64,
    /// Per-tick decay of that sum (forgives a small steady lag).
    pub tracking_decay: f64,
    /// Consecutive faulty ticks before the arm pauses.
    pub tracking_fault_ticks: u32,
    /// Seconds without progress before a stage counts as stalled.
    pub stall_time: f64,
    /// Repositions allowed per subtask.
    pub max_repositions: u32,
    /// Fraction of the arm's reach used when judging reachability.
    pub reach_fraction: f64,
    /// Clearance of the hand above the support surface, m.
    pub hand_clearance: f64,
    /// Clearance of the elbow above the support surface, m.
    pub elbow_clearance: f64,
    /// Largest forward lean of the torso (waist pitch), rad, that a one-arm
    /// primitive may use to reach a hand goal beyond the upright arm's
    /// comfortable reach; 0 disables leaning. Applies to arm models that
    /// declare a lean joint (the arm-only G1 chains) and only without
    /// `include_waist`.
    pub max_lean: f64,
    /// Fraction of the arm's reach that counts as comfortable: a hand goal
    /// farther than this from the shoulder makes the torso lean.
    pub lean_reach_fraction: f64,
    /// Speed of the lean, rad/s.
    pub lean_speed: f64,
    /// Move an arm the primitive does not use (and that holds nothing) to
    /// its stowed posture ([`ArmKinematics::stowed_posture`]) instead of
    /// leaving it where it was: a G1 forearm held forward is at a desk's
    /// height, over its edge when the body stands at it, and sweeps what
    /// stands there when the body turns or leans.
    pub stow_idle_arms: bool,
}

impl Default for ExecutorConfig {
    fn default() -> Self {
        Self {
            tick_dt: 0.1,
            setpoints_ahead: 4,
            mpc: MpcConfig::default(),
            ik: DlsIk::default(),
            nav: NavConfig::default(),
            follower: FollowerConfig::default(),
            include_waist: false,
            tracking_fault: 0.05,
            tracking_decay: 0.9,
            tracking_fault_ticks: 2,
            stall_time: 2.0,
            max_repositions: 2,
            reach_fraction: 0.85,
            hand_clearance: 0.015,
            elbow_clearance: 0.03,
            // the G1's waist pitch reaches 0.52 rad
            max_lean: 0.5,
            lean_reach_fraction: 0.75,
            lean_speed: 0.8,
            stow_idle_arms: true,
        }
    }
}

/// Why execution is not simply running.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Reason {
    /// A safety predicate failed (arm held).
    Safety,
    /// The measured hand diverged from the commanded one (arm held).
    TrackingError,
    /// A goal is out of reach even after repositioning.
    Unreachable,
    /// No stance clear of furniture reaches the target.
    NoStance,
    /// No collision-free path to the stance.
    NoPath,
    /// The hand closed on nothing.
    GraspMissed,
    /// `timeout_sec` of observation time elapsed.
    Timeout,
    /// The supervisor reported failure.
    SupervisorFailed,
}

/// Execution status of one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum ExecStatus {
    /// Working.
    Running,
    /// The primitive completed (or the supervisor reported done).
    Succeeded,
    /// Motion held; resumes by itself when the cause clears.
    Paused(Reason),
    /// Motion held; the agent should run a recovery (re-observe, re-ground, replan).
    NeedsRecovery(Reason),
    /// Gave up.
    Failed(Reason),
}

/// What one tick returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TickOutput {
    /// Observation time of the state this answers, s.
    pub stamp: f64,
    /// Base command (zero velocity when standing).
    pub base: BaseCommand,
    /// Arm setpoints, one entry per commanded arm.
    pub arms: Vec<ArmCommand>,
    /// Hand closures.
    pub hands: Vec<HandCommand>,
    /// The primitive running (`None` for a LOCOMOTION subtask).
    pub action: Option<Action>,
    /// Its phase.
    pub phase: Phase,
    /// Whether the primitive (or the walk) is complete.
    pub complete: bool,
    /// Status.
    pub status: ExecStatus,
    /// Telemetry.
    pub telemetry: Telemetry,
}

/// What `begin` decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BeginInfo {
    /// Arms chosen.
    pub arms: Vec<Side>,
    /// Whether the robot walks first.
    pub approach: bool,
    /// The gait id the plan asked for, validated.
    pub gait: Option<GaitId>,
}

/// Per-tick input.
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a> {
    /// Robot state.
    pub state: &'a RobotState,
    /// Workspace obstacles.
    pub world: &'a Workspace,
    /// Re-grounded target handle, if grounding produced one this tick.
    pub target: Option<&'a TargetHandle>,
    /// Re-grounded destination handle.
    pub destination: Option<&'a TargetHandle>,
    /// Supervisor feedback.
    pub feedback: Feedback,
}

#[derive(Debug)]
struct ArmRun {
    side: Side,
    u_prev: Vec<f64>,
    commanded_hand: Option<Vector3<f64>>,
    fault_ticks: u32,
    lag: Vector3<f64>,
    stage_origin: Option<Vector3<f64>>,
    /// Horizontal offset of the hand from the held object's centre, taken
    /// when a put-down stage begins: the object, not the hand, goes over
    /// the destination (a grasp closes a few cm off the object's centre).
    held_offset: Option<Vector3<f64>>,
}

/// Largest hand-to-held-object offset a put-down corrects for, m (more is a
/// grounding error, not a grasp offset).
pub const MAX_HELD_OFFSET: f64 = 0.1;

/// The hand's horizontal offset from the held object `t`, at most [`MAX_HELD_OFFSET`].
fn held_offset(hand_world: &Vector3<f64>, t: &TargetHandle) -> Vector3<f64> {
    let mut d = hand_world - t.center();
    d.z = 0.0;
    let n = d.norm();
    if n > MAX_HELD_OFFSET { d * (MAX_HELD_OFFSET / n) } else { d }
}

#[derive(Debug)]
enum Mode {
    /// `restance`: a walk to have a closer look at a far target; on arrival
    /// the stance is chosen again from what is seen from there.
    /// `progress`: the pose the base last moved (or turned) from and when
    /// (a walk blocked just short of its goal ends there).
    Walk {
        follower: PathFollower,
        then_manipulate: bool,
        restance: bool,
        progress: (crate::types::Pose2, f64),
    },
    Manipulate,
    Finished(ExecStatus),
}

#[derive(Debug)]
struct Active {
    subtask: Subtask,
    gait: Option<GaitId>,
    target: Option<TargetHandle>,
    destination: Option<TargetHandle>,
    started: f64,
    mode: Mode,
    arms: Vec<ArmRun>,
    stages: Vec<Stage>,
    /// Whether the arm held the object when the stages were built (their
    /// shape depends on it).
    staged_holding: bool,
    /// The free point of the destination chosen for the put-down (see
    /// [`free_spot`]), kept while the place lasts: a later refresh that no
    /// longer sees what stood at the planned point (a bottle hidden by the
    /// carried can) must not send the can back onto it.
    free_point: Option<[f64; 2]>,
    /// The stage whose goal was last built from the latest grounding.
    refreshed: Option<usize>,
    stage: usize,
    stage_started: f64,
    best_error: f64,
    best_at: f64,
    repositions: u32,
    holding: bool,
    closure: f64,
    /// Torso lean (waist pitch) the primitive holds, rad.
    lean: f64,
}

impl Active {
    /// Makes `stage` the running one from `stamp`: its progress bookkeeping
    /// starts afresh, and so do the arms' per-stage references.
    fn start_stage(&mut self, stage: usize, stamp: f64) {
        self.stage = stage;
        self.stage_started = stamp;
        self.best_error = f64::INFINITY;
        self.best_at = stamp;
        for r in &mut self.arms {
            r.stage_origin = None;
            r.held_offset = None;
        }
    }
}

/// The execution core. Build once per robot; `begin` a subtask, `step` every tick.
#[derive(Debug)]
pub struct Executor {
    cfg: ExecutorConfig,
    arms: [Box<dyn ArmKinematics>; 2],
    mpc: [UpperBodyMpc; 2],
    active: Option<Active>,
    /// Per hand, while it holds something: the grasp frame's orientation
    /// when it closed, with the pelvis heading taken out. Carrying stages
    /// track it (heading re-applied), so a bottle lifted and carried stays
    /// as upright as it was grasped instead of tilting with a
    /// position-only arm (22° was seen, enough to sweep a basket's rim).
    carry_orientation: [Option<UnitQuaternion<f64>>; 2],
}

fn side_index(s: Side) -> usize {
    match s {
        Side::Left => 0,
        Side::Right => 1,
    }
}

impl Executor {
    /// An executor for the G1 (arm chains from `cybo-g1`).
    pub fn new(cfg: ExecutorConfig) -> Result<Self> {
        let w = cfg.include_waist;
        Self::with_arms(cfg, Box::new(G1Arm::new(Side::Left, w)), Box::new(G1Arm::new(Side::Right, w)))
    }

    /// An executor for any pair of arm models (left, right).
    pub fn with_arms(cfg: ExecutorConfig, left: Box<dyn ArmKinematics>, right: Box<dyn ArmKinematics>) -> Result<Self> {
        if !(cfg.tick_dt.is_finite() && cfg.tick_dt > 0.0) {
            return Err(ExecError::invalid("config.tick_dt", "must be positive"));
        }
        let mpc =
            [UpperBodyMpc::new(left.as_ref(), cfg.mpc.clone())?, UpperBodyMpc::new(right.as_ref(), cfg.mpc.clone())?];
        Ok(Self { cfg, arms: [left, right], mpc, active: None, carry_orientation: [None, None] })
    }

    /// The configuration.
    pub fn config(&self) -> &ExecutorConfig {
        &self.cfg
    }

    /// The arm model of `side`.
    pub fn arm(&self, side: Side) -> &dyn ArmKinematics {
        self.arms[side_index(side)].as_ref()
    }

    /// Starts a subtask. A MANIPULATION subtask (and a LOCOMOTION one
    /// without an explicit goal) needs a target handle; PLACE and HANDOVER
    /// need a destination. Errors name the field.
    pub fn begin(
        &mut self,
        subtask: &Subtask,
        target: Option<&TargetHandle>,
        destination: Option<&TargetHandle>,
        world: &Workspace,
        state: &RobotState,
    ) -> Result<BeginInfo> {
        let gait = subtask.validate()?;
        state.validate()?;
        validate_world(world)?;
        if let Some(t) = target {
            t.validate("target")?;
        }
        if let Some(d) = destination {
            d.validate("destination")?;
        }
        let needs_target = subtask.kind == SubtaskKind::Manipulation || subtask.locomotion.goal.is_none();
        if needs_target && target.is_none() {
            return Err(ExecError::invalid("target", "this subtask needs a grounded target handle"));
        }
        let manip = subtask.manipulation;
        if let Some(m) = manip
            && subtask.kind == SubtaskKind::Manipulation
            && matches!(m.action, Action::Place | Action::Handover)
            && destination.is_none()
        {
            return Err(ExecError::invalid("destination", format!("{:?} needs a grounded destination", m.action)));
        }
        for m in &mut self.mpc {
            m.reset();
        }
        let holding_side = [Side::Left, Side::Right].into_iter().find(|s| state.hand(*s).holding == Some(true));
        let mut active = Active {
            subtask: subtask.clone(),
            gait,
            target: target.cloned(),
            destination: destination.cloned(),
            started: state.stamp,
            mode: Mode::Manipulate,
            arms: Vec::new(),
            stages: Vec::new(),
            staged_holding: false,
            free_point: None,
            refreshed: None,
            stage: 0,
            stage_started: state.stamp,
            best_error: f64::INFINITY,
            best_at: state.stamp,
            repositions: 0,
            holding: holding_side.is_some(),
            closure: if holding_side.is_some() { 1.0 } else { 0.0 },
            // a lean held from the previous primitive (grasp → lift) is kept
            lean: self.arms[0].lean_joint().and_then(|j| state.q.get(j).copied()).unwrap_or(0.0),
        };
        let mut info = BeginInfo { arms: Vec::new(), approach: false, gait };
        match subtask.kind {
            SubtaskKind::Locomotion => {
                let goal = match subtask.locomotion.goal {
                    Some(g) => g,
                    None => {
                        let t = target.ok_or_else(|| ExecError::invalid("target", "missing"))?;
                        let side = holding_side.unwrap_or(Side::Right);
                        let obstacles = obstacle_refs(world, &[t.ref_id.as_str()]);
                        // already standing where a stance would be: stay (from
                        // this close the table's near edge is below the view,
                        // and a step forward may be a step into it)
                        let here = state.pose2();
                        let l = here.to_local([t.centroid[0], t.centroid[1]]);
                        let nav = &self.cfg.nav;
                        let placed = (nav.reach_range[0]..=nav.reach_range[1]).contains(&l[0])
                            && l[1].abs() <= nav.lateral_offset + 0.1
                            && crate::nav::footprint_clearance(&obstacles, [here.x, here.y])
                                >= nav.robot_radius + nav.clearance;
                        // a target across the room is seen coarsely (its table's
                        // box too): go and look before choosing a stance, which
                        // may otherwise be behind the table
                        let far = here.dist([t.centroid[0], t.centroid[1]]) > CLOSER_LOOK_ALWAYS_M;
                        let stance = if placed {
                            Some(here)
                        } else if far {
                            None
                        } else {
                            stance_pose([t.centroid[0], t.centroid[1]], side, here, &obstacles, nav)
                        };
                        let stance = match stance {
                            None if far && closer_look(t, state, &obstacles, nav).is_none() => {
                                stance_pose([t.centroid[0], t.centroid[1]], side, here, &obstacles, nav)
                            }
                            s => s,
                        };
                        match stance {
                            Some(p) => p,
                            None => match closer_look(t, state, &obstacles, &self.cfg.nav) {
                                // far off, a table's box is coarse: go and look
                                Some(p) => {
                                    active.mode = self.walk_to(world, state, p, false, &active);
                                    if let Mode::Walk { restance, .. } = &mut active.mode {
                                        *restance = true;
                                    }
                                    info.approach = true;
                                    self.active = Some(active);
                                    return Ok(info);
                                }
                                // none with the clearance: one at the robot's radius
                                // (`nav::stance_pose_keeping`), before giving up
                                None if let Some(p) = stance_pose_keeping(
                                    [t.centroid[0], t.centroid[1]],
                                    side,
                                    here,
                                    &obstacles,
                                    nav,
                                    nav.robot_radius,
                                ) =>
                                {
                                    p
                                }
                                None => {
                                    tracing::warn!(
                                        target = ?t.centroid,
                                        obstacles = ?obstacles.iter().map(|o| (&o.id, o.center, o.half_extents)).collect::<Vec<_>>(),
                                        "no stance clear of the obstacles"
                                    );
                                    active.mode = Mode::Finished(ExecStatus::NeedsRecovery(Reason::NoStance));
                                    self.active = Some(active);
                                    return Ok(info);
                                }
                            },
                        }
                    }
                };
                active.mode = self.walk_to(world, state, goal, false, &active);
                info.approach = true;
            }
            SubtaskKind::Manipulation => {
                let m = manip.ok_or_else(|| ExecError::invalid("subtask.manipulation", "missing"))?;
                let t = target.ok_or_else(|| ExecError::invalid("target", "missing"))?;
                let sides = self.choose_arms(m.arm, m.action, t, destination, world, state, holding_side);
                active.arms = sides
                    .iter()
                    .map(|s| ArmRun {
                        side: *s,
                        u_prev: vec![0.0; self.arms[side_index(*s)].dof()],
                        commanded_hand: None,
                        fault_ticks: 0,
                        lag: Vector3::zeros(),
                        stage_origin: None,
                        held_offset: None,
                    })
                    .collect();
                info.arms = sides.clone();
                let scene_holding = active.holding;
                let support = support_top(world, t);
                let scene = Scene {
                    target: t,
                    destination,
                    support_top: support,
                    pelvis: Vector3::from(state.base_position),
                    holding: scene_holding,
                };
                active.stages = stages(m.action, &scene).ok_or_else(|| ExecError::invalid("destination", "missing"))?;
                active.staged_holding = scene_holding;
                // a put-down into a container that already holds things:
                // its free point is chosen now, so that the stance is taken
                // for it (a can sent 10 cm past a bottle to the tray's far
                // side, from a stance for its near side, stopped 4 cm short
                // and was lowered onto the bottle)
                if scene_holding
                    && m.action == Action::Place
                    && let Some(d) = destination
                {
                    // the arm comes down to it from the stance for the container's
                    // centre, where the walk there goes (from where the base
                    // stands now when there is none)
                    let base = self
                        .stance_for(&Vector3::from(d.centroid), sides[0], world, state, t)
                        .map_or([state.base_position[0], state.base_position[1]], |s| [s.x, s.y]);
                    active.free_point = free_spot(&mut active.stages, t, d, world, base, None);
                }
                // reposition first when the first goal is out of reach
                // (the free point's, where a stance reaches it)
                let planned = first_reach_point(m.action, &scene);
                let first = match (active.free_point, destination) {
                    (Some([x, y]), Some(d))
                        if self.stance_for(&Vector3::new(x, y, d.centroid[2]), sides[0], world, state, t).is_some() =>
                    {
                        Vector3::new(x, y, d.centroid[2])
                    }
                    _ => planned,
                };
                let lean = sides.len() == 1;
                let reachable = sides.iter().all(|s| self.reachable(*s, state, &first, lean));
                if !reachable && !matches!(m.action, Action::Retract | Action::Release | Action::Lift) {
                    if self.cfg.max_repositions == 0 {
                        active.mode = Mode::Finished(ExecStatus::NeedsRecovery(Reason::Unreachable));
                        self.active = Some(active);
                        return Ok(info);
                    }
                    match self.stance_for(&first, sides[0], world, state, t) {
                        Some(goal) => {
                            active.mode = self.walk_to(world, state, goal, true, &active);
                            active.repositions += 1;
                            info.approach = true;
                        }
                        None => active.mode = Mode::Finished(ExecStatus::NeedsRecovery(Reason::NoStance)),
                    }
                } else if let Some(yaw) =
                    self.face_first(m.action, t, destination, state, holding_side.is_some(), sides[0])
                {
                    // within reach but out of the camera's view (the last
                    // place left the body facing the tray): turn to face it
                    // first, or it cannot be seen, confirmed or grasped
                    tracing::debug!(yaw, "turning to face the target first");
                    active.mode = turn_in_place(state, yaw, &self.cfg.follower);
                    info.approach = true;
                }
            }
        }
        self.active = Some(active);
        Ok(info)
    }

    /// The heading to turn to before a manipulation whose object of
    /// interest (the destination of a place while holding, else the
    /// target) lies outside the camera's view; `None` when it is in view or
    /// the action does not look at it.
    fn face_first(
        &self,
        action: Action,
        target: &TargetHandle,
        destination: Option<&TargetHandle>,
        state: &RobotState,
        holding: bool,
        side: Side,
    ) -> Option<f64> {
        let look = match action {
            Action::Retract | Action::Release | Action::Lift => return None,
            Action::Place if holding => destination?,
            _ => target,
        };
        crate::nav::facing_yaw([look.centroid[0], look.centroid[1]], side, state.pose2(), &self.cfg.nav)
    }

    /// One tick.
    pub fn step(&mut self, input: StepInput<'_>) -> Result<TickOutput> {
        let state = input.state;
        state.validate()?;
        validate_world(input.world)?;
        if let Some(t) = input.target {
            t.validate("target")?;
        }
        if let Some(d) = input.destination {
            d.validate("destination")?;
        }
        let mut active = self.active.take().ok_or_else(|| ExecError::FailedPrecondition("step before begin".into()))?;
        if let Some(t) = input.target {
            active.target = Some(t.clone());
        }
        if let Some(d) = input.destination {
            active.destination = Some(d.clone());
        }
        let out = self.tick(&mut active, input).map(|mut out| {
            self.stow_idle(&mut out, state);
            out
        });
        self.active = Some(active);
        out
    }

    /// Adds a command taking each arm that `out` leaves alone, and whose
    /// hand holds nothing, towards its stowed posture (only the arm's own
    /// joints: a chain that includes the waist shares it with the other).
    /// Only while the subtask runs: a pause, a recovery or an end holds
    /// every arm where it is.
    fn stow_idle(&self, out: &mut TickOutput, state: &RobotState) {
        if !self.cfg.stow_idle_arms || out.status != ExecStatus::Running {
            return;
        }
        for side in [Side::Left, Side::Right] {
            if out.arms.iter().any(|c| c.side == side) || state.hand(side).holding == Some(true) {
                continue;
            }
            let arm = self.arms[side_index(side)].as_ref();
            let Some(stow) = arm.stowed_posture() else { continue };
            let other = self.arms[1 - side_index(side)].joint_indices();
            let own: Vec<usize> = (0..arm.dof()).filter(|&c| !other.contains(&arm.joint_indices()[c])).collect();
            let q: Vec<f64> = arm.joint_indices().iter().map(|&j| state.q[j]).collect();
            let dt = self.cfg.mpc.dt;
            let (positions, velocities) =
                joint_ramp(&q, &stow, arm, self.cfg.mpc.max_joint_speed, dt, self.cfg.setpoints_ahead);
            let pick = |v: &Vec<f64>| own.iter().map(|&c| v[c]).collect::<Vec<f64>>();
            let positions: Vec<Vec<f64>> = positions.iter().map(pick).collect();
            let velocities: Vec<Vec<f64>> = velocities.iter().map(pick).collect();
            out.arms.push(ArmCommand {
                side,
                joint_indices: own.iter().map(|&c| arm.joint_indices()[c]).collect(),
                points: setpoints(state.stamp, dt, self.cfg.setpoints_ahead, &positions, &velocities),
            });
        }
    }

    /// Brings the body to rest: zero base velocity, arms held at their
    /// measured posture, and forgets the subtask.
    pub fn halt(&mut self, state: &RobotState) -> Result<TickOutput> {
        state.validate()?;
        let sides: Vec<Side> =
            self.active.as_ref().map(|a| a.arms.iter().map(|r| r.side).collect()).unwrap_or_default();
        let mut out = self.hold(state, &sides, Phase::Done, None, ExecStatus::Succeeded);
        out.complete = true;
        self.active = None;
        Ok(out)
    }

    fn tick(&mut self, a: &mut Active, input: StepInput<'_>) -> Result<TickOutput> {
        let state = input.state;
        let fb = input.feedback;
        let sides: Vec<Side> = a.arms.iter().map(|r| r.side).collect();
        let action = a.subtask.manipulation.map(|m| m.action);
        if let Mode::Finished(st) = a.mode {
            let mut out = self.hold(state, &sides, Phase::Done, action, st);
            out.complete = st == ExecStatus::Succeeded;
            self.set_closure(&mut out, a);
            return Ok(out);
        }
        if state.stamp - a.started > a.subtask.timeout_sec {
            a.mode = Mode::Finished(ExecStatus::Failed(Reason::Timeout));
            return Ok(self.hold(state, &sides, Phase::Done, action, ExecStatus::Failed(Reason::Timeout)));
        }
        // Done by geometry while only a finishing motion is left (the lift
        // to carrying height, the retreat from a put-down object): finish it
        let finishing = matches!(a.mode, Mode::Manipulate)
            && a.stages.get(a.stage..).is_some_and(|rest| {
                !rest.is_empty()
                    && rest.iter().all(|s| matches!(s.phase, Phase::Lift | Phase::Retreat | Phase::Retract))
            });
        match fb.status {
            VerdictStatus::Done if finishing => {}
            VerdictStatus::Done => {
                a.mode = Mode::Finished(ExecStatus::Succeeded);
                let mut out = self.hold(state, &sides, Phase::Done, action, ExecStatus::Succeeded);
                out.complete = true;
                self.set_closure(&mut out, a);
                return Ok(out);
            }
            VerdictStatus::Failed => {
                a.mode = Mode::Finished(ExecStatus::Failed(Reason::SupervisorFailed));
                return Ok(self.hold(state, &sides, Phase::Done, action, ExecStatus::Failed(Reason::SupervisorFailed)));
            }
            _ => {}
        }
        if !fb.safety_ok {
            let phase = self.current_phase(a);
            let mut out = self.hold(state, &sides, phase, action, ExecStatus::Paused(Reason::Safety));
            self.set_closure(&mut out, a);
            for r in &mut a.arms {
                r.commanded_hand = None;
                r.lag = Vector3::zeros();
                r.u_prev.iter_mut().for_each(|v| *v = 0.0);
            }
            return Ok(out);
        }
        if a.holding || [Side::Left, Side::Right].iter().any(|s| state.hand(*s).holding == Some(true)) {
            a.holding = true;
        }
        // taken before it was presented (the person reached for it as the
        // robot came up): stop, open the empty hand and retract
        if action == Some(Action::Handover)
            && a.holding
            && !a.arms.is_empty()
            && a.arms.iter().all(|r| state.hand(r.side).holding == Some(false))
            && let Some(release) = a.stages.iter().position(|s| s.phase == Phase::Release)
            && a.stage < release
        {
            tracing::debug!(stage = ?a.stages.get(a.stage).map(|s| s.phase), "taken early: releasing");
            a.mode = Mode::Manipulate;
            a.stage = release;
            a.refreshed = None;
            a.stage_started = state.stamp;
            a.best_error = f64::INFINITY;
            a.best_at = state.stamp;
        }
        // walking
        if let Mode::Walk { follower, then_manipulate, restance, progress } = &mut a.mode {
            for r in &mut a.arms {
                r.commanded_hand = None;
                r.lag = Vector3::zeros();
                r.fault_ticks = 0;
            }
            let clip = a.subtask.locomotion.clip;
            let mut cmd = follower.step(state.pose2(), a.holding, clip, self.cfg.tick_dt);
            // blocked just short of the goal (a table's edge was seen a few
            // centimetres too far off): this is as close as the base gets
            // the base has moved (or turned) since the last reference pose
            let here = state.pose2();
            let moved = here.dist([progress.0.x, progress.0.y]) >= BLOCKED_PROGRESS_M
                || crate::types::wrap_angle(here.yaw - progress.0.yaw).abs() >= BLOCKED_TURN_RAD;
            if moved {
                *progress = (here, state.stamp);
            } else if !cmd.arrived && cmd.remaining <= BLOCKED_SHORT_M && state.stamp - progress.1 > BLOCKED_AFTER_S {
                tracing::debug!(remaining = cmd.remaining, "walk blocked short of its goal: arrived");
                cmd.arrived = true;
                cmd.velocity = BaseVelocity::default();
            }
            let then = *then_manipulate;
            let again = *restance;
            let mut out = self.hold(state, &sides, Phase::Approach, action, ExecStatus::Running);
            out.base = BaseCommand { velocity: cmd.velocity, gait: cmd.gait };
            out.telemetry.path_remaining = cmd.remaining;
            self.set_closure(&mut out, a);
            if cmd.arrived {
                if again {
                    // closer now: choose the stance from what is seen from here
                    let t = input.target.or(a.target.as_ref());
                    let side = [Side::Left, Side::Right]
                        .into_iter()
                        .find(|s| state.hand(*s).holding == Some(true))
                        .unwrap_or(Side::Right);
                    let stance = t.and_then(|t| {
                        let obstacles = obstacle_refs(input.world, &[t.ref_id.as_str()]);
                        stance_pose([t.centroid[0], t.centroid[1]], side, state.pose2(), &obstacles, &self.cfg.nav)
                    });
                    a.mode = match stance {
                        Some(goal) => self.walk_to(input.world, state, goal, false, a),
                        None => Mode::Finished(ExecStatus::NeedsRecovery(Reason::NoStance)),
                    };
                    return Ok(out);
                }
                if then {
                    a.mode = Mode::Manipulate;
                    a.stage_started = state.stamp;
                    a.best_error = f64::INFINITY;
                    a.best_at = state.stamp;
                } else {
                    a.mode = Mode::Finished(ExecStatus::Succeeded);
                    out.complete = true;
                    out.status = ExecStatus::Succeeded;
                    out.phase = Phase::Done;
                }
            }
            return Ok(out);
        }
        // manipulation
        if !fb.preconditions_met
            && a.repositions < self.cfg.max_repositions
            && let Some(goal) = self.reposition_goal(a, input)
        {
            a.mode = self.walk_to(input.world, state, goal, true, a);
            a.repositions += 1;
            let mut out = self.hold(state, &sides, Phase::Approach, action, ExecStatus::Running);
            self.set_closure(&mut out, a);
            return Ok(out);
        }
        self.manipulate(a, input)
    }

    /// The grasp frame's world orientation of `side`'s hand with the pelvis
    /// heading removed.
    fn hand_heading_free(&self, side: Side, state: &RobotState) -> UnitQuaternion<f64> {
        let arm = self.arms[side_index(side)].as_ref();
        let q: Vec<f64> = arm.joint_indices().iter().map(|&j| state.q[j]).collect();
        let world = state.pelvis().rotation * arm.base_correction(&state.q).rotation * arm.fk(&q).rotation;
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -state.pose2().yaw) * world
    }

    /// Rebuilds the goal of the stage that starts now from the latest
    /// grounding and the pelvis where it stands now: the destination may
    /// have been re-measured (or nudged) since `begin`, and the approach walk
    /// has moved the pelvis the place point is chosen from.
    fn refresh_stage(&self, a: &mut Active, input: &StepInput<'_>) {
        a.refreshed = Some(a.stage);
        let (Some(m), Some(t)) = (a.subtask.manipulation, a.target.as_ref()) else { return };
        let scene = Scene {
            target: t,
            destination: a.destination.as_ref(),
            support_top: support_top(input.world, t),
            pelvis: Vector3::from(input.state.base_position),
            holding: a.staged_holding,
        };
        if let Some(mut fresh) = stages(m.action, &scene)
            && fresh.len() == a.stages.len()
            && fresh.get(a.stage).map(|s| s.phase) == a.stages.get(a.stage).map(|s| s.phase)
        {
            if a.staged_holding || a.holding {
                if let Some(d) = a.destination.as_ref() {
                    let base = [input.state.base_position[0], input.state.base_position[1]];
                    a.free_point = free_spot(&mut fresh, t, d, input.world, base, a.free_point);
                }
                clear_the_way(&mut fresh, a.stage, t, input.world);
                lift_over_neighbours(&mut fresh, a.stage, t, input.world);
            }
            // The put-down spot moved since the hand went over it: go back
            // over the new one at carrying height rather than lower onto it
            // on a slant past what stands in the container.
            let over_at = a.stages.iter().position(|s| s.phase == Phase::OverDestination);
            if let (Some(over_at), Some(Goal::HandTo { position: new, .. }), Some(Goal::HandTo { position: old, .. })) =
                (over_at, fresh.get(a.stage).map(|s| s.goal), a.stages.get(a.stage).map(|s| s.goal))
                && a.stages[a.stage].phase == Phase::Lower
                && (new.x - old.x).hypot(new.y - old.y) > LOWER_SPOT_SHIFT_M
            {
                tracing::debug!(from = ?[old.x, old.y], to = ?[new.x, new.y], "the put-down spot moved: over it again");
                for i in over_at..=a.stage {
                    a.stages[i].goal = fresh[i].goal;
                }
                a.start_stage(over_at, input.state.stamp);
                a.refreshed = Some(over_at);
                return;
            }
            if let (Some(new), Some(old)) = (fresh.get(a.stage), a.stages.get_mut(a.stage)) {
                old.goal = new.goal;
            }
        }
    }

    fn manipulate(&mut self, a: &mut Active, input: StepInput<'_>) -> Result<TickOutput> {
        let state = input.state;
        let action = a.subtask.manipulation.map(|m| m.action);
        let use_mpc = a.subtask.manipulation.is_some_and(|m| m.use_upper_body_mpc);
        let sides: Vec<Side> = a.arms.iter().map(|r| r.side).collect();
        if a.refreshed != Some(a.stage) {
            self.refresh_stage(a, &input);
        }
        let Some(stage) = a.stages.get(a.stage).copied() else {
            a.mode = Mode::Finished(ExecStatus::Succeeded);
            let mut out = self.hold(state, &sides, Phase::Done, action, ExecStatus::Succeeded);
            out.complete = true;
            self.set_closure(&mut out, a);
            return Ok(out);
        };
        a.closure = stage.closure;
        let target = a.target.clone();
        let pelvis = state.pelvis();
        let left_axis = pelvis.rotation * Vector3::y();
        let hs_world = self.halfspaces_world(a, input.world);
        let mut out = self.hold(state, &sides, stage.phase, action, ExecStatus::Running);
        out.arms.clear();
        let mut worst_err: f64 = 0.0;
        let mut all_done = true;
        let mut solve_time = 0.0;
        let mut mpc_status = None;
        let mut fault = false;
        let dt = self.cfg.mpc.dt;
        // A one-arm primitive leans the torso for hand goals beyond the
        // upright arm's comfortable reach, and straightens up to rest.
        let lean_joint = match a.arms.as_slice() {
            [only] => self.lean_joint(self.arms[side_index(only.side)].as_ref()),
            _ => None,
        };
        if let (Some(_), [only]) = (lean_joint, a.arms.as_slice()) {
            let arm = self.arms[side_index(only.side)].as_ref();
            match stage.goal {
                Goal::HandTo { position, .. } => a.lean = self.lean_for(arm, state, &position),
                Goal::Rest => a.lean = 0.0,
                Goal::Raise { .. } | Goal::RaiseTo { .. } | Goal::Hand { .. } | Goal::WaitTake => {}
            }
        }
        let lean_now = lean_joint.and_then(|j| state.q.get(j).copied()).unwrap_or(0.0);
        let lean_target = if lean_joint.is_some() { a.lean } else { lean_now };
        let lean_speed = self.cfg.lean_speed;
        let lean_at = |t: f64| ramp_toward(lean_now, lean_target, lean_speed, t - state.stamp);
        for run in &mut a.arms {
            let i = side_index(run.side);
            let arm = self.arms[i].as_ref();
            let q: Vec<f64> = arm.joint_indices().iter().map(|&j| state.q[j]).collect();
            // the chain's base at the measured waist (the torso may lean)
            let base = arm.base_correction(&state.q);
            let hand_world = state.pelvis_to_world(&(base * Point3::from(arm.fk(&q).translation.vector)).coords);
            // following error against what we commanded for now
            // following error: the decayed sum of (where we sent the hand − where it is)
            if let Some(c) = run.commanded_hand {
                run.lag = run.lag * self.cfg.tracking_decay + (c - hand_world);
                if run.lag.norm() > self.cfg.tracking_fault {
                    run.fault_ticks += 1;
                } else {
                    run.fault_ticks = 0;
                }
                out.telemetry.following_error = out.telemetry.following_error.max(run.lag.norm());
            }
            if run.fault_ticks >= self.cfg.tracking_fault_ticks {
                fault = true;
            }
            let origin = *run.stage_origin.get_or_insert(hand_world);
            let offset = match (a.subtask.manipulation.map(|m| m.arm), &target) {
                (Some(ArmRequest::Both), Some(t)) => bimanual_offset(run.side, t, left_axis),
                (_, Some(t)) if a.holding && matches!(stage.phase, Phase::OverDestination | Phase::Lower) => {
                    *run.held_offset.get_or_insert_with(|| held_offset(&hand_world, t))
                }
                _ => Vector3::zeros(),
            };
            let goal_world: Option<Vector3<f64>>;
            let mut tol = 0.02;
            let mut rest = false;
            match stage.goal {
                Goal::HandTo { position, tolerance } => {
                    goal_world = Some(position + offset);
                    tol = tolerance;
                }
                Goal::Raise { dz, tolerance } => {
                    goal_world = Some(origin + Vector3::z() * dz);
                    tol = tolerance;
                }
                Goal::RaiseTo { z, tolerance } => {
                    goal_world = Some(Vector3::new(origin.x, origin.y, z.max(origin.z)));
                    tol = tolerance;
                }
                Goal::Rest => {
                    goal_world = None;
                    rest = true;
                }
                Goal::Hand { .. } | Goal::WaitTake => goal_world = None,
            }
            let (points, err) = if let Some(gw) = goal_world {
                let goal_p = base.inverse_transform_point(&Point3::from(state.world_to_pelvis(&gw))).coords;
                let hs: Vec<HalfSpace> = hs_world.iter().map(|h| h.to_chain(state, &base)).collect();
                // carrying: keep the grasp's orientation (heading follows the pelvis)
                let orientation = match (a.holding, self.carry_orientation[i]) {
                    (true, Some(r)) => {
                        let heading = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), state.pose2().yaw);
                        Some((state.pelvis().rotation * base.rotation).inverse() * heading * r)
                    }
                    _ => None,
                };
                let t = MpcTarget { position: goal_p, orientation };
                let (positions, velocities) = if use_mpc {
                    let sol = self.mpc[i].solve(arm, &q, &run.u_prev, &t, &hs)?;
                    solve_time += sol.solve_time;
                    mpc_status = Some(match (mpc_status, sol.status) {
                        (Some(MpcStatus::Solved) | None, s) => s,
                        (Some(prev), _) => prev,
                    });
                    (sol.positions, sol.velocities)
                } else {
                    let mut pos = Vec::new();
                    let mut vel = Vec::new();
                    let mut qq = q.clone();
                    for _ in 0..self.cfg.setpoints_ahead.max(1) {
                        let (n, v) = self.cfg.ik.step(arm, &qq, &t, &hs, dt)?;
                        qq = n.clone();
                        pos.push(n);
                        vel.push(v);
                    }
                    (pos, vel)
                };
                let err = (hand_world - gw).norm();
                (setpoints(state.stamp, dt, self.cfg.setpoints_ahead, &positions, &velocities), err)
            } else if rest {
                let r = arm.rest_posture();
                let (positions, velocities) =
                    joint_ramp(&q, &r, arm, self.cfg.mpc.max_joint_speed, dt, self.cfg.setpoints_ahead);
                // at rest when the arm is and the torso has straightened up
                let err = q.iter().zip(&r).map(|(a, b)| (a - b).abs()).fold((lean_now - lean_target).abs(), f64::max);
                (setpoints(state.stamp, dt, self.cfg.setpoints_ahead, &positions, &velocities), err)
            } else {
                (vec![SetPoint { t: state.stamp, q: q.clone(), dq: vec![0.0; q.len()] }], 0.0)
            };
            run.u_prev = points.first().map(|p| p.dq.clone()).unwrap_or_else(|| vec![0.0; q.len()]);
            // hand position we expect at the next tick
            let next_t = state.stamp + self.cfg.tick_dt;
            let next_q = points
                .iter()
                .min_by(|x, y| (x.t - next_t).abs().total_cmp(&(y.t - next_t).abs()))
                .map(|p| p.q.clone())
                .unwrap_or(q.clone());
            // the base there too: the torso may be leaning meanwhile
            let next_base = match lean_joint {
                Some(j) => arm.base_correction(&with_joint(&state.q, j, lean_at(next_t))),
                None => base,
            };
            run.commanded_hand =
                Some(state.pelvis_to_world(&(next_base * Point3::from(arm.fk(&next_q).translation.vector)).coords));
            worst_err = worst_err.max(err);
            let done = match stage.goal {
                Goal::HandTo { .. } | Goal::Raise { .. } | Goal::RaiseTo { .. } => err <= tol,
                Goal::Rest => err <= 0.05,
                Goal::Hand { duration, closure } => {
                    let reported = state.hand(run.side).closure;
                    state.stamp - a.stage_started >= duration - 1e-9 && (reported - closure).abs() < 0.25
                }
                Goal::WaitTake => input.feedback.handed_over || state.hand(run.side).holding == Some(false),
            };
            all_done &= done;
            out.arms.push(ArmCommand { side: run.side, joint_indices: arm.joint_indices().to_vec(), points });
        }
        // the lean rides on the arm's command, at the same setpoint times
        if let (Some(j), Some(cmd)) = (lean_joint, out.arms.first_mut()) {
            cmd.joint_indices.push(j);
            for p in &mut cmd.points {
                let v = lean_at(p.t);
                let moving = (lean_target - v).abs() > 1e-9;
                p.q.push(v);
                p.dq.push(if moving { lean_speed.copysign(lean_target - v) } else { 0.0 });
            }
        }
        out.telemetry.tracking_error = worst_err;
        out.telemetry.solve_time = solve_time;
        out.telemetry.mpc_status = mpc_status;
        self.set_closure(&mut out, a);
        if fault {
            let mut held =
                self.hold(state, &sides, stage.phase, action, ExecStatus::NeedsRecovery(Reason::TrackingError));
            held.telemetry = out.telemetry;
            self.set_closure(&mut held, a);
            for r in &mut a.arms {
                r.fault_ticks = 0;
                r.lag = Vector3::zeros();
                r.commanded_hand = None;
            }
            return Ok(held);
        }
        // progress bookkeeping for stall detection on hand goals
        let moving_goal = matches!(stage.goal, Goal::HandTo { .. } | Goal::Raise { .. } | Goal::RaiseTo { .. });
        if worst_err < a.best_error - 0.002 {
            a.best_error = worst_err;
            a.best_at = state.stamp;
        }
        // lowering stalled a few centimetres above contact (a low table at
        // the edge of the arm's reach): let go from there
        let low_enough = stage.phase == Phase::Lower
            && worst_err <= LOWER_STALL_RELEASE_M
            && state.stamp - a.best_at > self.cfg.stall_time;
        if low_enough {
            tracing::debug!(error = worst_err, "lowering stalled near contact: releasing from here");
        }
        if all_done || low_enough {
            if stage.phase == Phase::Close {
                let missed = a.arms.iter().any(|r| state.hand(r.side).holding == Some(false));
                if missed {
                    a.mode = Mode::Finished(ExecStatus::NeedsRecovery(Reason::GraspMissed));
                    out.status = ExecStatus::NeedsRecovery(Reason::GraspMissed);
                    return Ok(out);
                }
                a.holding = true;
                for r in &a.arms {
                    let i = side_index(r.side);
                    self.carry_orientation[i] = Some(self.hand_heading_free(r.side, state));
                }
            }
            if stage.phase == Phase::Release {
                a.holding = false;
                for r in &a.arms {
                    self.carry_orientation[side_index(r.side)] = None;
                }
            }
            tracing::debug!(
                phase = ?stage.phase,
                error = worst_err,
                took = state.stamp - a.stage_started,
                goal = ?stage.goal,
                target = ?target.as_ref().map(|t| t.centroid),
                offset = ?a.arms.first().and_then(|r| r.held_offset).map(|o| [o.x, o.y, o.z]),
                "stage done"
            );
            a.start_stage(a.stage + 1, state.stamp);
            if a.stage >= a.stages.len() {
                a.mode = Mode::Finished(ExecStatus::Succeeded);
                out.complete = true;
                out.status = ExecStatus::Succeeded;
                out.phase = Phase::Done;
            }
        } else if moving_goal && state.stamp - a.best_at > self.cfg.stall_time {
            // stalled out of tolerance: reposition once more, else unreachable
            tracing::debug!(
                phase = ?stage.phase,
                error = worst_err,
                goal = ?stage.goal,
                halfspaces = ?hs_world.iter().map(|h| (h.point, [h.normal.x, h.normal.y, h.normal.z], h.offset)).collect::<Vec<_>>(),
                "stage stalled"
            );
            if a.repositions < self.cfg.max_repositions
                && let Some(goal) = self.reposition_goal(a, input)
            {
                a.mode = self.walk_to(input.world, state, goal, true, a);
                a.repositions += 1;
                a.best_error = f64::INFINITY;
                a.best_at = state.stamp;
                return Ok(out);
            }
            a.mode = Mode::Finished(ExecStatus::NeedsRecovery(Reason::Unreachable));
            out.status = ExecStatus::NeedsRecovery(Reason::Unreachable);
        }
        Ok(out)
    }

    fn current_phase(&self, a: &Active) -> Phase {
        match &a.mode {
            Mode::Walk { .. } => Phase::Approach,
            Mode::Finished(_) => Phase::Done,
            Mode::Manipulate => a.stages.get(a.stage).map(|s| s.phase).unwrap_or(Phase::Done),
        }
    }

    fn set_closure(&self, out: &mut TickOutput, a: &Active) {
        out.hands = a.arms.iter().map(|r| HandCommand { side: r.side, closure: a.closure }).collect();
    }

    /// Zero base velocity, arms held at their measured posture.
    fn hold(
        &self,
        state: &RobotState,
        sides: &[Side],
        phase: Phase,
        action: Option<Action>,
        status: ExecStatus,
    ) -> TickOutput {
        let arms = sides
            .iter()
            .map(|s| {
                let arm = self.arms[side_index(*s)].as_ref();
                let q: Vec<f64> = arm.joint_indices().iter().map(|&j| state.q[j]).collect();
                ArmCommand {
                    side: *s,
                    joint_indices: arm.joint_indices().to_vec(),
                    points: vec![SetPoint { t: state.stamp, dq: vec![0.0; q.len()], q }],
                }
            })
            .collect();
        TickOutput {
            stamp: state.stamp,
            base: BaseCommand { velocity: BaseVelocity::default(), gait: Primitive::ForwardWalk.canonical() },
            arms,
            hands: Vec::new(),
            action,
            phase,
            complete: false,
            status,
            telemetry: Telemetry { arms: sides.to_vec(), ..Telemetry::default() },
        }
    }

    fn walk_to(
        &self,
        world: &Workspace,
        state: &RobotState,
        goal: crate::types::Pose2,
        then_manipulate: bool,
        a: &Active,
    ) -> Mode {
        let ignore: Vec<&str> = a.target.iter().map(|t| t.ref_id.as_str()).collect();
        let obstacles = obstacle_refs(world, &ignore);
        let start = state.pose2();
        match plan_path([start.x, start.y], [goal.x, goal.y], &obstacles, &self.cfg.nav) {
            Ok(path) => {
                tracing::debug!(
                    start = ?[start.x, start.y],
                    goal = ?[goal.x, goal.y, goal.yaw],
                    path = ?path,
                    obstacles = ?obstacles.iter().map(|o| &o.id).collect::<Vec<_>>(),
                    world = ?world.obstacles.iter().map(|o| (&o.id, o.center, o.half_extents)).collect::<Vec<_>>(),
                    "walking to the stance"
                );
                let forced = a.gait.map(|g| g.primitive());
                Mode::Walk {
                    follower: PathFollower::new(path, goal.yaw, self.cfg.follower.clone(), forced),
                    then_manipulate,
                    restance: false,
                    progress: (state.pose2(), state.stamp),
                }
            }
            Err(error) => {
                tracing::warn!(
                    %error,
                    start = ?[start.x, start.y],
                    goal = ?[goal.x, goal.y],
                    obstacles = ?obstacles.iter().map(|o| (&o.id, o.center, o.half_extents)).collect::<Vec<_>>(),
                    "no path to the stance"
                );
                Mode::Finished(ExecStatus::NeedsRecovery(Reason::NoPath))
            }
        }
    }

    /// Whether `p_world` is within reach of `side`'s arm from where the base
    /// stands, leaning the torso if `lean` allows it.
    fn reachable(&self, side: Side, state: &RobotState, p_world: &Vector3<f64>, lean: bool) -> bool {
        let arm = self.arms[side_index(side)].as_ref();
        let p = state.world_to_pelvis(p_world);
        let pitch = if lean { self.lean_for(arm, state, p_world) } else { 0.0 };
        let shoulder = self.shoulder_at(arm, state, pitch);
        (p - shoulder).norm() <= arm.reach() * self.cfg.reach_fraction && p.x > 0.05
    }

    /// Whether `arm` can lean its torso under this configuration.
    fn lean_joint(&self, arm: &dyn ArmKinematics) -> Option<usize> {
        if self.cfg.include_waist || self.cfg.max_lean.is_nan() || self.cfg.max_lean <= 0.0 {
            return None;
        }
        arm.lean_joint()
    }

    /// The shoulder of `arm` (pelvis frame) with the torso leaning `pitch`
    /// and the other waist joints as measured.
    fn shoulder_at(&self, arm: &dyn ArmKinematics, state: &RobotState, pitch: f64) -> Vector3<f64> {
        let Some(j) = self.lean_joint(arm) else { return arm.shoulder() };
        (arm.base_correction(&with_joint(&state.q, j, pitch)) * Point3::from(arm.shoulder())).coords
    }

    /// The smallest lean (on a grid of `max_lean / 8`) that brings
    /// `goal_world` within the comfortable reach of `arm`, else `max_lean`;
    /// 0 when the arm cannot lean.
    fn lean_for(&self, arm: &dyn ArmKinematics, state: &RobotState, goal_world: &Vector3<f64>) -> f64 {
        if self.lean_joint(arm).is_none() {
            return 0.0;
        }
        let goal = state.world_to_pelvis(goal_world);
        let comfortable = arm.reach() * self.cfg.lean_reach_fraction;
        const STEPS: u32 = 8;
        (0..=STEPS)
            .map(|k| self.cfg.max_lean * f64::from(k) / f64::from(STEPS))
            .find(|&pitch| (goal - self.shoulder_at(arm, state, pitch)).norm() <= comfortable)
            .unwrap_or(self.cfg.max_lean)
    }

    #[allow(clippy::too_many_arguments)]
    fn choose_arms(
        &self,
        request: ArmRequest,
        action: Action,
        t: &TargetHandle,
        destination: Option<&TargetHandle>,
        world: &Workspace,
        state: &RobotState,
        holding: Option<Side>,
    ) -> Vec<Side> {
        match request {
            ArmRequest::Left => vec![Side::Left],
            ArmRequest::Right => vec![Side::Right],
            ArmRequest::Both => vec![Side::Left, Side::Right],
            ArmRequest::Auto => {
                if let Some(h) = holding {
                    return vec![h];
                }
                let scene = Scene {
                    target: t,
                    destination,
                    support_top: support_top(world, t),
                    pelvis: Vector3::from(state.base_position),
                    holding: false,
                };
                let p = state.world_to_pelvis(&first_reach_point(action, &scene));
                let margin = |s: Side| {
                    let arm = self.arms[side_index(s)].as_ref();
                    arm.reach() - (p - arm.shoulder()).norm()
                };
                if margin(Side::Left) > margin(Side::Right) { vec![Side::Left] } else { vec![Side::Right] }
            }
        }
    }

    fn stance_for(
        &self,
        p: &Vector3<f64>,
        side: Side,
        world: &Workspace,
        state: &RobotState,
        target: &TargetHandle,
    ) -> Option<crate::types::Pose2> {
        // The destination stays an obstacle when it stands on the floor (a
        // table, a person): the stance keeps clear of it, and the goal point
        // on a large one is near its edge (`primitives::place_point`). The
        // walk there avoids the same set.
        let obstacles = obstacle_refs(world, &[target.ref_id.as_str()]);
        stance_pose([p.x, p.y], side, state.pose2(), &obstacles, &self.cfg.nav)
    }

    fn reposition_goal(&self, a: &Active, input: StepInput<'_>) -> Option<crate::types::Pose2> {
        let t = a.target.as_ref()?;
        let side = a.arms.first()?.side;
        let goal = match a.stages.get(a.stage).map(|s| s.goal) {
            Some(Goal::HandTo { position, .. }) => position,
            _ => t.center(),
        };
        self.stance_for(&goal, side, input.world, input.state, t)
    }

    /// Half-spaces for the arms, world frame: hand and elbow above the
    /// support under the target, and the hand clear of the nearest other object.
    fn halfspaces_world(&self, a: &Active, world: &Workspace) -> Vec<WorldHalfSpace> {
        let Some(t) = a.target.as_ref() else { return Vec::new() };
        let mut out = Vec::new();
        // carrying to a destination, the floor for the hand is what the
        // destination stands on, not whatever is under the carried object
        // (the rim held an orange 9 cm over the basket's floor; a bottle's
        // top held a cup lifted over it): the way there is cleared by
        // raising the carry (`clear_the_way`)
        let top = match a.destination.as_ref() {
            Some(d) if a.holding => support_top(world, d),
            _ => support_top(world, t),
        };
        if top.is_finite() {
            out.push(WorldHalfSpace {
                point: BodyPoint::Hand,
                normal: Vector3::z(),
                offset: top + self.cfg.hand_clearance,
            });
            out.push(WorldHalfSpace {
                point: BodyPoint::Elbow,
                normal: Vector3::z(),
                offset: top + self.cfg.elbow_clearance,
            });
        }
        let skip: Vec<&str> = [Some(t.ref_id.as_str()), a.destination.as_ref().map(|d| d.ref_id.as_str())]
            .into_iter()
            .flatten()
            .collect();
        let c = t.center();
        let mut near: Vec<(&Obstacle, f64)> = world
            .obstacles
            .iter()
            .filter(|o| !skip.contains(&o.id.as_str()) && keeps_hand_off(o, top))
            .map(|o| (o, (Vector3::from(o.center) - c).norm()))
            .filter(|(_, d)| *d < 0.5)
            .collect();
        near.sort_by(|x, y| x.1.total_cmp(&y.1));
        for (o, _) in near.into_iter().take(self.cfg.mpc.max_halfspaces.saturating_sub(out.len())) {
            // the face plane that best separates the target from the obstacle
            let best = o
                .faces()
                .into_iter()
                .filter(|(n, _)| n.z.abs() < 0.5)
                .max_by(|x, y| (x.0.dot(&c) - x.1).total_cmp(&(y.0.dot(&c) - y.1)));
            if let Some((n, off)) = best
                && n.dot(&c) - off > 0.03
            {
                out.push(WorldHalfSpace { point: BodyPoint::Hand, normal: n, offset: off + 0.02 });
            }
        }
        out.truncate(self.cfg.mpc.max_halfspaces);
        out
    }
}

/// Whether the hand keeps off `o` when working over a support whose top is
/// at `top` (m): it stands on that support, taller than 1 cm (see
/// `Executor::halfspaces_world`, and `free_point`, which keeps the put-down
/// spot's way clear of the same things).
fn keeps_hand_off(o: &Obstacle, top: f64) -> bool {
    o.top() > top + 0.01 && o.bottom() < top + 0.3
}

/// A half-space in the world frame.
#[derive(Debug, Clone, Copy)]
struct WorldHalfSpace {
    point: BodyPoint,
    normal: Vector3<f64>,
    offset: f64,
}

impl WorldHalfSpace {
    /// The half-space in the frame the arm chain works in: the pelvis frame
    /// moved by `base` (the chain's base correction, identity when upright).
    fn to_chain(self, state: &RobotState, base: &Isometry3<f64>) -> HalfSpace {
        let iso = state.pelvis() * base;
        let n = iso.rotation.inverse() * self.normal;
        let d = self.offset - self.normal.dot(&iso.translation.vector);
        HalfSpace { point: self.point, normal: [n.x, n.y, n.z], offset: d }
    }
}

fn validate_world(world: &Workspace) -> Result<()> {
    for (i, o) in world.obstacles.iter().enumerate() {
        o.validate(&format!("workspace.obstacles[{i}]"))?;
    }
    Ok(())
}

/// Farther than this (m, horizontally) a target with no clear stance is
/// approached for a closer look first (and beyond [`CLOSER_LOOK_ALWAYS_M`]
/// any target).
pub const CLOSER_LOOK_BEYOND_M: f64 = 1.5;
/// A PLACE whose lowering stalls within this distance (m) of its contact
/// point releases from there (the drop is that short).
const LOWER_STALL_RELEASE_M: f64 = 0.09;
/// A put-down spot that moves farther than this (m, horizontally) between
/// the hand going over it and the lowering sends the hand over the new spot
/// first.
const LOWER_SPOT_SHIFT_M: f64 = 0.03;

/// A walk whose base has not moved this far (m) or turned this much (rad) …
const BLOCKED_PROGRESS_M: f64 = 0.01;
const BLOCKED_TURN_RAD: f64 = 0.02;
/// … for this long (s) while within this distance of its goal (m) has
/// arrived: the base is blocked there. (A turn in place moves no closer
/// and is not blocked.)
const BLOCKED_AFTER_S: f64 = 1.0;
const BLOCKED_SHORT_M: f64 = 0.3;

/// Farther than this (m) every target is approached for a closer look first.
pub const CLOSER_LOOK_ALWAYS_M: f64 = 2.5;
/// The closer look stops this far (m) from the target, facing it.
pub const CLOSER_LOOK_AT_M: f64 = 1.0;

/// A pose [`CLOSER_LOOK_AT_M`] short of a far target on the line from the
/// robot, facing it and clear of the obstacles; `None` when the target is
/// near or the point is blocked.
fn closer_look(
    t: &TargetHandle,
    state: &RobotState,
    obstacles: &[&Obstacle],
    nav: &NavConfig,
) -> Option<crate::types::Pose2> {
    let r = state.pose2();
    let (dx, dy) = (t.centroid[0] - r.x, t.centroid[1] - r.y);
    let d = dx.hypot(dy);
    if d <= CLOSER_LOOK_BEYOND_M {
        return None;
    }
    let f = (d - CLOSER_LOOK_AT_M) / d;
    let (x, y) = (r.x + dx * f, r.y + dy * f);
    (crate::nav::footprint_clearance(obstacles, [x, y]) >= nav.robot_radius + nav.clearance)
        .then(|| crate::types::Pose2 { x, y, yaw: dy.atan2(dx) })
}

/// A walk that only turns where the base stands, to heading `yaw`, then
/// manipulates.
fn turn_in_place(state: &RobotState, yaw: f64, cfg: &crate::nav::FollowerConfig) -> Mode {
    let here = state.pose2();
    let path = crate::nav::Path { points: vec![[here.x, here.y], [here.x, here.y]] };
    Mode::Walk {
        follower: PathFollower::new(path, yaw, cfg.clone(), None),
        then_manipulate: true,
        restance: false,
        progress: (state.pose2(), state.stamp),
    }
}

/// Bottom height below which a box stands on the floor, m: only those block
/// the base (a basket on a desk does not; the desk does).
pub const FLOOR_OBSTACLE_MAX_BOTTOM: f64 = 0.3;

/// What the base must keep clear of: boxes standing on the floor, less `ignore`.
fn obstacle_refs<'a>(world: &'a Workspace, ignore: &[&str]) -> Vec<&'a Obstacle> {
    world
        .obstacles
        .iter()
        .filter(|o| o.bottom() < FLOOR_OBSTACLE_MAX_BOTTOM && !ignore.contains(&o.id.as_str()))
        .collect()
}

/// Grid points per side searched for a free spot in a container.
const FREE_SPOT_GRID: usize = 7;
/// Gap (m) kept between an object put into a container and the walls of
/// its perceived box: that box is a centimetre or two larger than the
/// container each side, and the wall is a centimetre thick (an orange put
/// 6 mm inside the perceived box of a basket landed on its rim). Tried on
/// 24 December, not kept: adding the sideways swing of the carried
/// object's bottom, tilted 15° in the hand (half its height times sin 15°;
/// tabletop-sorting seed 10's can, tilted 16° while lowered 1.5 cm from the
/// tray's wall, caught it and shoved the tray, and the bottle in it fell off
/// the table). Sorting came out 20/20, but tidy-desk fell from 19/20 to
/// 14/20 with two premature `done`s: three things in the tray, each kept
/// 1–3 cm further from the walls, crowded one another.
const FREE_SPOT_WALL_M: f64 = 0.03;
/// Gap (m) kept between an object put into a container and the objects
/// already in it: their tracks are a centimetre or two off, the carried one
/// hangs tilted in the hand, and the lowering wanders by as much (a can
/// lowered 2 cm from a bottle knocked it off the table).
const FREE_SPOT_GAP_M: f64 = 0.05;
/// Half width (m) of the hand's way to a put-down spot, from the robot's
/// base, beyond the radius of what stands beside it: the hand keeps 2 cm
/// off their faces, and comes with the carried object.
const FREE_SPOT_ARM_M: f64 = 0.04;
/// The least gap (m) to the others of a spot taken when every spot with
/// [`FREE_SPOT_GAP_M`] is behind one of them.
const FREE_SPOT_TIGHT_GAP_M: f64 = 0.03;

/// Moves the place point inside a low destination (a tray, a basket) off
/// what already stands in it: among points of its floor that keep the
/// carried object inside and clear of the objects in it, the one nearest
/// the planned point (the centre, where a cup already stood, toppled the
/// bottle put onto it), and, where there is one, of those the hand reaches
/// from the base at `base` (world xy) without passing something standing on
/// the container's support (the hand goes around such things, never over
/// them: a can's spot behind a bottle, from the robot, stalled the hand
/// against the cup before it, or swept the bottle off the desk).
/// `OverDestination` and `Lower` move together; nothing moves when the
/// destination is empty or nowhere is freer.
fn free_spot(
    stages: &mut [Stage],
    carried: &TargetHandle,
    dest: &TargetHandle,
    world: &Workspace,
    base: [f64; 2],
    chosen: Option<[f64; 2]>,
) -> Option<[f64; 2]> {
    if dest.extent[2] > crate::primitives::LOW_DESTINATION_M {
        return None;
    }
    let Some(Goal::HandTo { position: over, .. }) =
        stages.iter().find(|s| s.phase == Phase::OverDestination).map(|s| s.goal)
    else {
        return None;
    };
    // The spot chosen before stays while it is still free, and when it is
    // not the nearest free one to it is taken: re-choosing around the
    // planned point let a new view of the others move the spot across the
    // tray between the stages (tidy-desk seed 11: 22 cm, from over the
    // destination to the start of the lowering, and the can lowered on the
    // diagonal swept the bottle out of the tray).
    // A spot just off the floor of a container seen a little smaller or
    // shifted is moved onto the floor, not chosen afresh (tidy-desk seed 15:
    // the tray seen 7 mm narrower dropped the can's spot on the near side,
    // the one chosen afresh was across the tray, and the can carried over
    // there knocked the bottle between them over the rim); a spot the
    // container has moved away from, pushed, is chosen afresh.
    let kept = chosen.and_then(|p| onto_floor(carried, dest, p));
    let from = kept.unwrap_or([over.x, over.y]);
    let best = free_point(carried, dest, world, base, from, kept.is_some()).or(kept)?;
    let (dx, dy) = (best[0] - over.x, best[1] - over.y);
    for st in stages.iter_mut().filter(|s| matches!(s.phase, Phase::OverDestination | Phase::Lower)) {
        if let Goal::HandTo { position, .. } = &mut st.goal {
            position.x += dx;
            position.y += dy;
        }
    }
    Some(best)
}

/// Whether `carried` stood at `p` (world xy) stays inside `dest`'s floor,
/// [`FREE_SPOT_WALL_M`] off its walls (the tests' check of [`onto_floor`]).
#[cfg(test)]
fn within_floor(carried: &TargetHandle, dest: &TargetHandle, p: [f64; 2]) -> bool {
    let l = container_local(dest, p);
    let [hx, hy] = floor_half(carried, dest);
    l[0].abs() <= hx + 1e-9 && l[1].abs() <= hy + 1e-9
}

/// How much (m) less than [`FREE_SPOT_TIGHT_GAP_M`] a spot chosen before
/// may keep to the others and still stay (perceived sides move by a
/// centimetre from view to view).
const FREE_SPOT_KEEP_SLACK_M: f64 = 0.01;

/// How far (m) a chosen spot may lie off a container's floor, as seen
/// again, and still be kept, moved onto it (a container's perceived box
/// moves by a centimetre or so from view to view).
const FREE_SPOT_REMEASURE_M: f64 = 0.03;

/// `p` (world xy) moved onto `dest`'s floor for `carried`
/// ([`floor_half`]), or `None` when it lies more than
/// [`FREE_SPOT_REMEASURE_M`] off it.
fn onto_floor(carried: &TargetHandle, dest: &TargetHandle, p: [f64; 2]) -> Option<[f64; 2]> {
    let l = container_local(dest, p);
    let [hx, hy] = floor_half(carried, dest);
    let on = [l[0].clamp(-hx, hx), l[1].clamp(-hy, hy)];
    if (l[0] - on[0]).hypot(l[1] - on[1]) > FREE_SPOT_REMEASURE_M {
        return None;
    }
    let (s, c) = dest.yaw.sin_cos();
    Some([dest.centroid[0] + c * on[0] - s * on[1], dest.centroid[1] + s * on[0] + c * on[1]])
}

/// `p` (world xy) in `dest`'s frame (centred, along its yaw).
fn container_local(dest: &TargetHandle, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = dest.yaw.sin_cos();
    let (dx, dy) = (p[0] - dest.centroid[0], p[1] - dest.centroid[1]);
    [c * dx + s * dy, -s * dx + c * dy]
}

/// Half extents (m, container frame) of the part of `dest`'s floor where
/// `carried`'s centre may stand, [`FREE_SPOT_WALL_M`] off the walls.
fn floor_half(carried: &TargetHandle, dest: &TargetHandle) -> [f64; 2] {
    let r = 0.5 * carried.extent[0].max(carried.extent[1]);
    [0, 1].map(|i| (0.5 * dest.extent[i] - r - FREE_SPOT_WALL_M).max(0.0))
}

/// The point of `dest`'s floor (world xy) nearest `here` where `carried`
/// stands clear of what already stands in it, preferring those the hand
/// reaches from `base` without passing what stands on the support; `None` when
/// nothing is in the way at `here` (or nothing stands in it).
fn free_point(
    carried: &TargetHandle,
    dest: &TargetHandle,
    world: &Workspace,
    base: [f64; 2],
    here: [f64; 2],
    chosen_before: bool,
) -> Option<[f64; 2]> {
    let (s, c) = dest.yaw.sin_cos();
    let inside = |p: [f64; 2]| {
        let l = container_local(dest, p);
        l[0].abs() <= 0.5 * dest.extent[0] && l[1].abs() <= 0.5 * dest.extent[1]
    };
    let others: Vec<([f64; 2], f64)> = world
        .obstacles
        .iter()
        .filter(|o| o.id != carried.ref_id && o.id != dest.ref_id)
        // standing in it: its bottom between the container's bottom and
        // rim (the table under a basket has its centre under it too), or a
        // box that fits the container, rises above its floor and was
        // extended down to the ground ([`Workspace::settle_on_floor`]):
        // only its top was seen, the rest hidden by the carried object or
        // the walls (tidy-desk seed 1: a bottle in the tray seen as its top
        // 8 cm, and the can was lowered onto it and knocked it out)
        .filter(|o| {
            let floor = dest.centroid[2] - 0.5 * dest.extent[2];
            let fits = o.half_extents[0].max(o.half_extents[1]) <= 0.5 * dest.extent[0].max(dest.extent[1]);
            let column = o.bottom() <= 0.0 && o.top() > floor + 0.02 && fits;
            inside([o.center[0], o.center[1]])
                && o.bottom() < dest.centroid[2] + 0.5 * dest.extent[2]
                && (o.bottom() >= floor - 0.03 || column)
        })
        .map(|o| ([o.center[0], o.center[1]], o.half_extents[0].max(o.half_extents[1])))
        .collect();
    if others.is_empty() {
        return None;
    }
    let clearance =
        |p: [f64; 2]| others.iter().map(|(q, r)| (p[0] - q[0]).hypot(p[1] - q[1]) - r).fold(f64::INFINITY, f64::min);
    let r = 0.5 * carried.extent[0].max(carried.extent[1]);
    let [hx, hy] = floor_half(carried, dest);
    let need = r + FREE_SPOT_GAP_M;
    // What the hand keeps clear of on its way (see `halfspaces_world`: the
    // planes are vertical, so it goes around, never over): what stands on
    // the container's support, the others in it included.
    let floor = dest.centroid[2] - 0.5 * dest.extent[2];
    let in_the_way: Vec<([f64; 2], f64)> = world
        .obstacles
        .iter()
        .filter(|o| o.id != carried.ref_id && o.id != dest.ref_id)
        .filter(|o| keeps_hand_off(o, floor))
        .map(|o| ([o.center[0], o.center[1]], o.half_extents[0].max(o.half_extents[1])))
        .collect();
    // whether the hand, coming to `p` from the base's side, passes one of them
    let behind = |p: [f64; 2]| {
        let (dx, dy) = (base[0] - p[0], base[1] - p[1]);
        let len = dx.hypot(dy);
        if len < 1e-6 {
            return false;
        }
        let (ux, uy) = (dx / len, dy / len);
        in_the_way.iter().any(|(q, rq)| {
            let (qx, qy) = (q[0] - p[0], q[1] - p[1]);
            let t = (qx * ux + qy * uy).clamp(0.0, len);
            (qx - t * ux).hypot(qy - t * uy) < rq + FREE_SPOT_ARM_M
        })
    };
    if clearance(here) >= need && !behind(here) {
        return None;
    }
    // A spot chosen before, as a tight one, stays while it is within
    // [`FREE_SPOT_KEEP_SLACK_M`] of tight: else a centimetre of new view
    // flipped it between the tight spot and a free one behind what stands
    // in the tray (tidy-desk seed 15: 17 cm across the tray and back within
    // a second, and the can carried over swept the bottle over the rim).
    if chosen_before && clearance(here) >= r + FREE_SPOT_TIGHT_GAP_M - FREE_SPOT_KEEP_SLACK_M && !behind(here) {
        return None;
    }
    // the free point nearest the planned one (the far corner of a tray can
    // be out of reach) whose way from the base is clear, else
    // the freest of those at least `FREE_SPOT_TIGHT_GAP_M` clear, else the
    // nearest free one, else the freest
    let n = FREE_SPOT_GRID;
    let grid = (0..n * n).map(|k| {
        let lx = hx * (2.0 * (k / n) as f64 / (n - 1) as f64 - 1.0);
        let ly = hy * (2.0 * (k % n) as f64 / (n - 1) as f64 - 1.0);
        [dest.centroid[0] + c * lx - s * ly, dest.centroid[1] + s * lx + c * ly]
    });
    let dist = |p: &[f64; 2]| (p[0] - here[0]).hypot(p[1] - here[1]);
    let points: Vec<([f64; 2], f64)> = grid.map(|p| (p, clearance(p))).collect();
    type Spot = ([f64; 2], f64);
    let nearest = |ok: &dyn Fn(&Spot) -> bool| {
        points.iter().filter(|q| ok(q)).min_by(|a, b| dist(&a.0).total_cmp(&dist(&b.0))).map(|(p, _)| *p)
    };
    let freest = |ok: &dyn Fn(&Spot) -> bool| {
        points.iter().filter(|q| ok(q)).max_by(|a, b| a.1.total_cmp(&b.1)).map(|(p, _)| *p)
    };
    // the hand is kept on its side of the nearest other object (see
    // `halfspaces_world`), so a spot behind one is out of reach: nearer
    // than the gap to something is better than behind it
    let best = nearest(&|(p, cl)| *cl >= need && !behind(*p))
        .or_else(|| freest(&|(p, cl)| *cl >= r + FREE_SPOT_TIGHT_GAP_M && !behind(*p)))
        .or_else(|| nearest(&|(_, cl)| *cl >= need))
        .or_else(|| freest(&|_| true));
    tracing::debug!(
        from = ?here,
        to = ?best,
        others = ?others,
        carried_radius = r,
        container = ?dest.centroid,
        container_extent = ?dest.extent,
        container_yaw = dest.yaw,
        "free spot in the container"
    );
    best
}

/// Margin (m) by which a carried object's bottom clears what it passes over
/// (7 cm: the perceived top of a bottle is often 1.5–4 cm low, its thin top
/// eroded and noisy, and at 4 cm a cup carried over one swept it off the
/// desk; tidy-desk and tabletop-sorting seeds 1–20 went from 29/40 to
/// 33/40).
const CARRY_CLEARANCE_M: f64 = 0.07;
/// Margin (m) beside a carried object's way within which what stands there
/// counts as under it (perceived sides are a centimetre or two off, and the
/// carried object sways).
const CARRY_SIDE_CLEARANCE_M: f64 = 0.04;
/// The highest a hand is sent to carry something over things, m (world z).
const CARRY_MAX_HAND_Z: f64 = 1.25;

/// Raises the carry from the lift to over the destination (the `Clear` and
/// `OverDestination` stages) so that the carried object's bottom passes
/// `CARRY_CLEARANCE_M` above everything under its way there: the way up was
/// planned against the destination only, and a cup carried to a tray swept
/// a 22 cm bottle standing between them off the desk.
fn clear_the_way(stages: &mut [Stage], at: usize, carried: &TargetHandle, world: &Workspace) {
    let over_at = stages.iter().position(|s| s.phase == Phase::OverDestination);
    let Some(Goal::HandTo { position: over, .. }) = over_at.and_then(|i| stages.get(i)).map(|s| s.goal) else {
        return;
    };
    if !matches!(stages.get(at).map(|s| s.phase), Some(Phase::Clear | Phase::OverDestination)) {
        return;
    }
    let from = [carried.centroid[0], carried.centroid[1]];
    // beside the way counts too: a can carried 1.3 cm past a bottle's
    // perceived side caught its top and tipped it out of the tray
    let half = 0.5 * carried.extent[0].max(carried.extent[1]) + CARRY_SIDE_CLEARANCE_M;
    let skip = [carried.ref_id.as_str()];
    let Some(top) = world.tallest_under(from, [over.x, over.y], half, &skip) else { return };
    let above_bottom = carried.center().z - carried.bottom();
    let need = (top + CARRY_CLEARANCE_M + above_bottom).min(CARRY_MAX_HAND_Z);
    for s in stages.iter_mut().take(over_at.map_or(0, |i| i + 1)).skip(at) {
        match &mut s.goal {
            Goal::RaiseTo { z, .. } => *z = z.max(need),
            Goal::HandTo { position, .. } if s.phase == Phase::OverDestination => position.z = position.z.max(need),
            _ => {}
        }
    }
}

/// How far (m, horizontally) from a lifted object the things standing on
/// its support are lifted over.
const LIFT_CLEAR_RADIUS_M: f64 = 1.0;

/// Raises a `Lift` stage (a relative rise) so that the lifted object's
/// bottom clears, by `CARRY_CLEARANCE_M`, everything standing on its
/// support within [`LIFT_CLEAR_RADIUS_M`] (a bottle in a tray included):
/// the next walk carries it at that height with the hand out over the
/// table, and a can lifted 18 cm swept the bottle out of the tray beside
/// it. The hand goes no higher than `CARRY_MAX_HAND_Z`.
fn lift_over_neighbours(stages: &mut [Stage], at: usize, lifted: &TargetHandle, world: &Workspace) {
    let Some(Stage { phase: Phase::Lift, goal: Goal::Raise { dz, tolerance }, .. }) = stages.get_mut(at) else {
        return;
    };
    let support = support_top(world, lifted);
    let c = [lifted.centroid[0], lifted.centroid[1]];
    let top = world
        .obstacles
        .iter()
        .filter(|o| o.id != lifted.ref_id)
        // (a grounded desk's top is a few centimetres off: 4 cm high once,
        // which left a bottle standing on it out)
        .filter(|o| {
            o.bottom() >= support - crate::types::RESTS_ON_TOLERANCE
                && o.bottom() <= support + 0.12
                && o.top() > support
        })
        .filter(|o| (o.center[0] - c[0]).hypot(o.center[1] - c[1]) <= LIFT_CLEAR_RADIUS_M)
        .map(Obstacle::top)
        .reduce(f64::max);
    let Some(top) = top else { return };
    // The lift ends within its tolerance of the goal: below it, at worst.
    // The rise is measured from the lower of the perceived bottom and the
    // support's top: an object standing on the support has its bottom
    // there, and a partly hidden one is perceived with its bottom too high
    // (tabletop-sorting seed 1: a can's bottom 4.3 cm above the table; the
    // can then cleared the 22 cm bottle in the tray by 0.3 cm and swept it
    // off the table).
    let need = top + CARRY_CLEARANCE_M + *tolerance - lifted.bottom().min(support);
    let room = CARRY_MAX_HAND_Z - lifted.center().z;
    *dz = dz.max(need.min(room));
}

/// Top of the furniture under the target (the highest box top not above
/// its bottom whose footprint holds its centroid), else the target's bottom.
pub fn support_top(world: &Workspace, t: &TargetHandle) -> f64 {
    world
        .obstacles
        .iter()
        .filter(|o| o.id != t.ref_id)
        .filter(|o| o.footprint_distance([t.centroid[0], t.centroid[1]]) <= 0.02 && o.top() <= t.bottom() + 0.05)
        .map(|o| o.top())
        .fold(None, |acc: Option<f64>, v| Some(acc.map_or(v, |a| a.max(v))))
        .unwrap_or(t.bottom())
}

fn setpoints(t0: f64, dt: f64, count: usize, positions: &[Vec<f64>], velocities: &[Vec<f64>]) -> Vec<SetPoint> {
    positions
        .iter()
        .zip(velocities)
        .take(count.max(1))
        .enumerate()
        .map(|(k, (q, dq))| SetPoint { t: t0 + (k + 1) as f64 * dt, q: q.clone(), dq: dq.clone() })
        .collect()
}

/// The 29 joints `q` (zero-padded or cut to 29) with joint `j` set to `v`; on
/// the stack, as the lean search asks for several such postures every tick.
fn with_joint(q: &[f64], j: usize, v: f64) -> [f64; cybo_g1::NUM_MOTORS] {
    let mut out = [0.0; cybo_g1::NUM_MOTORS];
    for (o, x) in out.iter_mut().zip(q) {
        *o = *x;
    }
    if let Some(o) = out.get_mut(j) {
        *o = v;
    }
    out
}

/// `from` moved toward `to` at `speed` for `t` seconds (no overshoot).
fn ramp_toward(from: f64, to: f64, speed: f64, t: f64) -> f64 {
    let step = speed.max(0.0) * t.max(0.0);
    from + (to - from).clamp(-step, step)
}

fn joint_ramp(
    q: &[f64],
    goal: &[f64],
    arm: &dyn ArmKinematics,
    cap: f64,
    dt: f64,
    n: usize,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let mut pos = Vec::new();
    let mut vel = Vec::new();
    let mut cur = q.to_vec();
    for _ in 0..n.max(1) {
        let mut v = vec![0.0; cur.len()];
        for j in 0..cur.len() {
            let lim = arm.bounds().get(j).map(|b| b.velocity.min(cap)).unwrap_or(cap);
            let step = (goal[j] - cur[j]).clamp(-lim * dt, lim * dt);
            v[j] = step / dt;
            cur[j] += step;
        }
        pos.push(cur.clone());
        vel.push(v);
    }
    (pos, vel)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::Action;

    fn handle(id: &str, centroid: [f64; 3], extent: [f64; 3]) -> TargetHandle {
        TargetHandle { ref_id: id.into(), centroid, extent, yaw: 0.0, confidence: 0.9 }
    }

    fn obstacle(id: &str, center: [f64; 3], half_extents: [f64; 3]) -> Obstacle {
        Obstacle { id: id.into(), center, half_extents, yaw: 0.0 }
    }

    /// The stages of a PLACE of `carried`, already held, into `dest` on a
    /// desk whose top is at 0.75 m, from a pelvis in front of it.
    fn carried_place(carried: &TargetHandle, dest: &TargetHandle) -> Vec<Stage> {
        let scene = Scene {
            target: carried,
            destination: Some(dest),
            support_top: 0.75,
            pelvis: Vector3::new(-0.2, -0.2, 0.79),
            holding: true,
        };
        stages(Action::Place, &scene).unwrap_or_default()
    }

    fn carry_heights(world: &Workspace) -> (f64, f64) {
        // a lifted cup, carried to a tray 26 cm along the desk
        let cup = handle("cup_1", [0.36, -0.10, 0.96], [0.08, 0.08, 0.10]);
        let tray = handle("tray_1", [0.32, -0.36, 0.78], [0.36, 0.26, 0.06]);
        let mut st = carried_place(&cup, &tray);
        let at = st.iter().position(|s| s.phase == Phase::Clear).unwrap_or(0);
        clear_the_way(&mut st, at, &cup, world);
        let clear = st.iter().find_map(|s| match s.goal {
            Goal::RaiseTo { z, .. } if s.phase == Phase::Clear => Some(z),
            _ => None,
        });
        let over = st.iter().find_map(|s| match s.goal {
            Goal::HandTo { position, .. } if s.phase == Phase::OverDestination => Some(position.z),
            _ => None,
        });
        (clear.unwrap_or(f64::NAN), over.unwrap_or(f64::NAN))
    }

    #[test]
    fn a_carried_cup_goes_over_the_bottle_between_it_and_the_tray() {
        let desk = obstacle("desk_1", [0.5, 0.0, 0.375], [0.3, 0.7, 0.375]);
        let tray = obstacle("tray_1", [0.32, -0.36, 0.78], [0.18, 0.13, 0.03]);
        let bottle = obstacle("bottle_1", [0.38, -0.22, 0.86], [0.033, 0.033, 0.11]);
        let (clear, over) = carry_heights(&Workspace { obstacles: vec![desk.clone(), tray.clone()] });
        // only the tray's rim to clear: the usual height
        assert!(clear < 0.95 && (clear - over).abs() < 1e-9, "{clear} {over}");
        let (clear, over) = carry_heights(&Workspace { obstacles: vec![desk, tray, bottle] });
        // the bottle's top (0.97) + the margin + the cup's half height
        assert!((clear - (0.97 + CARRY_CLEARANCE_M + 0.05)).abs() < 1e-9, "{clear}");
        assert!((over - clear).abs() < 1e-9, "{over}");
    }

    #[test]
    fn a_carried_cup_clears_the_top_of_a_bottle_just_beside_its_way() {
        let desk = obstacle("desk_1", [0.5, 0.0, 0.375], [0.3, 0.7, 0.375]);
        let tray = obstacle("tray_1", [0.32, -0.36, 0.78], [0.18, 0.13, 0.03]);
        // the way: from the cup (0.36, -0.10) to the point over the tray
        let cup = handle("cup_1", [0.36, -0.10, 0.96], [0.08, 0.08, 0.10]);
        let tray_h = handle("tray_1", [0.32, -0.36, 0.78], [0.36, 0.26, 0.06]);
        let over = carried_place(&cup, &tray_h)
            .iter()
            .find_map(|s| match s.goal {
                Goal::HandTo { position, .. } if s.phase == Phase::OverDestination => Some(position),
                _ => None,
            })
            .unwrap_or_default();
        let (a, b) = (Vector3::new(0.36, -0.10, 0.0), Vector3::new(over.x, over.y, 0.0));
        let side = Vector3::z().cross(&(b - a)).normalize();
        // a bottle whose side is 2 cm beyond the cup's, beside the way's middle
        let at = (a + b) * 0.5 + side * (0.04 + 0.02 + 0.033);
        let bottle = obstacle("bottle_1", [at.x, at.y, 0.86], [0.033, 0.033, 0.11]);
        let (clear, over_z) = carry_heights(&Workspace { obstacles: vec![desk, tray, bottle] });
        assert!((clear - (0.97 + CARRY_CLEARANCE_M + 0.05)).abs() < 1e-9, "{clear}");
        assert!((over_z - clear).abs() < 1e-9, "{over_z}");
    }

    #[test]
    fn a_bottle_goes_into_the_tray_beside_the_cup_already_in_it() {
        let bottle = handle("bottle_1", [0.36, 0.1, 1.0], [0.065, 0.065, 0.22]);
        let tray = handle("tray_1", [0.40, -0.40, 0.78], [0.36, 0.26, 0.06]);
        let goals = |st: &[Stage]| -> Vec<[f64; 2]> {
            st.iter()
                .filter_map(|s| match s.goal {
                    Goal::HandTo { position, .. } => Some([position.x, position.y]),
                    _ => None,
                })
                .collect()
        };
        let fresh = carried_place(&bottle, &tray);
        // an empty tray (on a desk whose centre is under it): its centre
        let mut st = fresh.clone();
        let desk = obstacle("desk_1", [0.45, -0.35, 0.375], [0.3, 0.7, 0.375]);
        assert_eq!(free_spot(&mut st, &bottle, &tray, &Workspace { obstacles: vec![desk] }, BASE, None), None);
        assert_eq!(goals(&st), goals(&fresh));
        // a cup at its centre: the bottle goes beside it, inside the tray
        let cup = obstacle("cup_1", [0.40, -0.40, 0.83], [0.04, 0.04, 0.05]);
        let mut st = fresh.clone();
        let chosen = free_spot(&mut st, &bottle, &tray, &Workspace { obstacles: vec![cup.clone()] }, BASE, None);
        let g = goals(&st);
        assert_eq!(g.len(), 2, "over and lower");
        for p in &g {
            let (dx, dy) = (p[0] - 0.40, p[1] + 0.40);
            assert!(dx.hypot(dy) >= 0.04 + 0.0325 + FREE_SPOT_GAP_M - 1e-9, "{p:?} is off the cup");
            assert!(
                dx.abs() <= 0.18 - 0.0325 - FREE_SPOT_WALL_M + 1e-9
                    && dy.abs() <= 0.13 - 0.0325 - FREE_SPOT_WALL_M + 1e-9,
                "{p:?} in the tray"
            );
        }
        assert!(
            (g[0][0] - g[1][0]).abs() < 1e-12 && (g[0][1] - g[1][1]).abs() < 1e-12,
            "lowered where it was held over"
        );
        assert_eq!(chosen, Some(g[0]));
        // a later refresh that no longer sees the cup (hidden by the bottle
        // held over it) keeps the point chosen
        let mut later = fresh.clone();
        assert_eq!(free_spot(&mut later, &bottle, &tray, &Workspace { obstacles: vec![] }, BASE, chosen), chosen);
        assert_eq!(goals(&later), g);
        // the cup seen 2 cm off where it was: the chosen point is still free
        // and stays (re-choosing around the tray's centre would move it)
        let moved = obstacle("cup_1", [0.42, -0.41, 0.83], [0.04, 0.04, 0.05]);
        let mut later = fresh.clone();
        let again = free_spot(&mut later, &bottle, &tray, &Workspace { obstacles: vec![moved.clone()] }, BASE, chosen);
        assert_eq!(again, chosen);
        let fresh_choice =
            free_spot(&mut fresh.clone(), &bottle, &tray, &Workspace { obstacles: vec![moved] }, BASE, None);
        assert_ne!(fresh_choice, chosen, "the test's cup shift changes the choice made afresh");
        // a cup standing on the chosen point: the nearest free point to it
        let c = chosen.unwrap_or_default();
        let on_it = obstacle("cup_1", [c[0], c[1], 0.83], [0.04, 0.04, 0.05]);
        let mut later = fresh.clone();
        let moved_to = free_spot(&mut later, &bottle, &tray, &Workspace { obstacles: vec![on_it] }, BASE, chosen);
        let m = moved_to.unwrap_or_default();
        assert!((m[0] - c[0]).hypot(m[1] - c[1]) >= 0.04 + 0.0325 + FREE_SPOT_GAP_M - 1e-9, "{m:?} off the cup");
        // the tray pushed 25 cm: the old spot is no longer over its floor,
        // and the spot is chosen afresh inside it
        let pushed = handle("tray_1", [0.40, -0.15, 0.78], [0.36, 0.26, 0.06]);
        let cup = obstacle("cup_1", [0.40, -0.15, 0.83], [0.04, 0.04, 0.05]);
        let p = free_spot(
            &mut carried_place(&bottle, &pushed),
            &bottle,
            &pushed,
            &Workspace { obstacles: vec![cup] },
            BASE,
            chosen,
        )
        .unwrap_or_default();
        assert!(within_floor(&bottle, &pushed, p) && !within_floor(&bottle, &pushed, c), "{p:?} (was {c:?})");
        // the tray seen again 2 cm narrower and 1 cm shorter, the spot now
        // just off its floor: kept, moved onto the floor, not chosen afresh
        let narrower = handle("tray_1", [0.40, -0.40, 0.78], [0.34, 0.25, 0.06]);
        let cup = obstacle("cup_1", [0.40, -0.40, 0.83], [0.04, 0.04, 0.05]);
        let world = Workspace { obstacles: vec![cup] };
        // (the corner on the robot's right; the choice made afresh is the other one)
        let edge = [0.40 - (0.18 - 0.0325 - FREE_SPOT_WALL_M), -0.40 - (0.13 - 0.0325 - FREE_SPOT_WALL_M)];
        assert!(within_floor(&bottle, &tray, edge) && !within_floor(&bottle, &narrower, edge));
        let p = free_spot(&mut carried_place(&bottle, &narrower), &bottle, &narrower, &world, BASE, Some(edge));
        let p = p.unwrap_or_default();
        assert!(within_floor(&bottle, &narrower, p), "{p:?}");
        assert!((p[0] - edge[0]).hypot(p[1] - edge[1]) < 0.02, "{p:?} stays by {edge:?}");
    }

    #[test]
    fn a_bottle_in_the_tray_seen_only_at_its_top_still_stands_there() {
        // the carried can hid the bottle's lower part: its box was only the
        // top, resting on nothing, and the workspace extended it to the floor
        let can = handle("can_1", [0.30, -0.10, 1.0], [0.066, 0.066, 0.12]);
        let tray = handle("tray_1", [0.40, -0.40, 0.78], [0.36, 0.26, 0.06]);
        let mut ws = Workspace {
            obstacles: vec![
                obstacle("desk_1", [0.45, -0.35, 0.375], [0.3, 0.7, 0.375]),
                obstacle("bottle_1", [0.40, -0.40, 0.94], [0.033, 0.033, 0.04]),
            ],
        };
        ws.settle_on_floor();
        assert!(ws.obstacles[1].bottom() <= 0.0, "the bottle's top, extended to the floor");
        let p = free_spot(&mut carried_place(&can, &tray), &can, &tray, &ws, BASE, None);
        let p = p.expect("the spot at the tray's centre is the bottle's: it moves");
        assert!((p[0] - 0.40).hypot(p[1] + 0.40) >= 0.033 + 0.033 + FREE_SPOT_GAP_M - 1e-9, "{p:?} off the bottle");
        // the desk under the tray, extended the same way, is not in it
        let desk_only = Workspace { obstacles: vec![ws.obstacles[0].clone()] };
        assert_eq!(free_spot(&mut carried_place(&can, &tray), &can, &tray, &desk_only, BASE, None), None);
    }

    #[test]
    fn a_tight_spot_chosen_before_stays_through_a_centimetre_of_new_view() {
        let bottle = handle("bottle_1", [0.36, 0.1, 1.0], [0.065, 0.065, 0.22]);
        let tray = handle("tray_1", [0.40, -0.40, 0.78], [0.36, 0.26, 0.06]);
        let chosen = [0.30, -0.45];
        // the cup now seen 5 mm nearer than the tight gap allows
        let at = 0.30 + 0.04 + 0.0325 + FREE_SPOT_TIGHT_GAP_M - 0.005;
        let world = Workspace { obstacles: vec![obstacle("cup_1", [at, -0.45, 0.83], [0.04, 0.04, 0.05])] };
        let p = free_spot(&mut carried_place(&bottle, &tray), &bottle, &tray, &world, BASE, Some(chosen));
        assert_eq!(p, Some(chosen));
        // chosen afresh, the spot keeps the full gap
        let fresh = free_spot(&mut carried_place(&bottle, &tray), &bottle, &tray, &world, BASE, None);
        let f = fresh.unwrap_or_default();
        assert!((f[0] - at).hypot(f[1] + 0.45) >= 0.04 + 0.0325 + FREE_SPOT_GAP_M - 1e-9, "{f:?}");
        // a cup seen 2 cm nearer than that: the spot moves
        let nearer = Workspace { obstacles: vec![obstacle("cup_1", [at - 0.015, -0.45, 0.83], [0.04, 0.04, 0.05])] };
        let moved = free_spot(&mut carried_place(&bottle, &tray), &bottle, &tray, &nearer, BASE, Some(chosen));
        assert_ne!(moved, Some(chosen));
    }

    /// Where the tests' robot stands (world xy): in front of the desk, on
    /// the tray's −x side.
    const BASE: [f64; 2] = [0.0, -0.40];

    #[test]
    fn a_free_spot_is_not_behind_what_stands_in_the_tray() {
        let tray = handle("tray_1", [0.40, -0.40, 0.78], [0.36, 0.26, 0.06]);
        let can = handle("can_1", [0.0, 0.0, 1.0], [0.066, 0.066, 0.12]);
        // a bottle just short of the tray's centre, where the can was to go:
        // the nearest free spot is behind it, seen from the base
        let bottle = obstacle("bottle_1", [0.39, -0.40, 0.88], [0.032, 0.032, 0.10]);
        let world = Workspace { obstacles: vec![bottle.clone()] };
        let way_clear = |p: [f64; 2], base: [f64; 2]| {
            let len = (base[0] - p[0]).hypot(base[1] - p[1]);
            let (ux, uy) = ((base[0] - p[0]) / len, (base[1] - p[1]) / len);
            let (qx, qy) = (bottle.center[0] - p[0], bottle.center[1] - p[1]);
            let (along, across) = (qx * ux + qy * uy, (qx * uy - qy * ux).abs());
            along <= 0.0 || across >= 0.032 + FREE_SPOT_ARM_M
        };
        let off_bottle = |p: [f64; 2]| {
            (p[0] - 0.39).hypot(p[1] + 0.40) >= 0.032 + 0.033 + FREE_SPOT_GAP_M - 1e-9 && within_floor(&can, &tray, p)
        };
        let near = free_spot(&mut carried_place(&can, &tray), &can, &tray, &world, BASE, None).unwrap_or_default();
        assert!(off_bottle(near) && way_clear(near, BASE), "{near:?}");
        assert!(near[0] < 0.39, "{near:?}: on the base's side of the bottle");
        // from the desk's other side, the spot is on that side
        let other = [0.9, -0.40];
        let far = free_spot(&mut carried_place(&can, &tray), &can, &tray, &world, other, None).unwrap_or_default();
        assert!(off_bottle(far) && way_clear(far, other), "{far:?}");
        assert!(far[0] > 0.39, "{far:?}: on the far side of the bottle");
    }

    #[test]
    fn an_orange_carried_over_a_basket_is_supported_by_the_table_under_it() {
        let table = obstacle("table_1", [0.6, 0.0, 0.375], [0.3, 0.7, 0.375]);
        let basket = obstacle("basket_1", [0.45, 0.47, 0.81], [0.13, 0.11, 0.06]);
        let orange = handle("orange_1", [0.48, 0.38, 0.91], [0.075, 0.075, 0.075]);
        let into = handle("basket_1", [0.45, 0.47, 0.81], [0.26, 0.22, 0.12]);
        let ws = Workspace { obstacles: vec![table, basket] };
        // just over the rim, the rim is under it ...
        assert!((support_top(&ws, &orange) - 0.87).abs() < 1e-9);
        // ... but the hand's floor is what the basket stands on
        assert!((support_top(&ws, &into) - 0.75).abs() < 1e-9);
    }

    #[test]
    fn a_lift_clears_the_bottle_standing_in_the_tray_beside_it() {
        let can = handle("can_1", [0.40, 0.16, 0.81], [0.066, 0.066, 0.12]);
        let lift =
            || vec![Stage { phase: Phase::Lift, goal: Goal::Raise { dz: 0.18, tolerance: 0.025 }, closure: 1.0 }];
        let dz = |st: &[Stage]| match st[0].goal {
            Goal::Raise { dz, .. } => dz,
            _ => f64::NAN,
        };
        let table = obstacle("table_1", [0.6, 0.0, 0.375], [0.3, 0.7, 0.375]);
        let tray = obstacle("tray_1", [0.5, -0.54, 0.78], [0.18, 0.13, 0.03]);
        let bottle = obstacle("bottle_1", [0.43, -0.5, 0.87], [0.033, 0.033, 0.11]);
        // only the tray (0.81) on the table: 18 cm is enough
        let mut st = lift();
        lift_over_neighbours(&mut st, 0, &can, &Workspace { obstacles: vec![table.clone(), tray.clone()] });
        assert!((dz(&st) - 0.18).abs() < 1e-12, "{}", dz(&st));
        // a bottle in it, its top at 0.98: the can's bottom (0.75) goes
        // above it by the clearance and the lift's tolerance
        let mut st = lift();
        let ws = Workspace { obstacles: vec![table.clone(), tray.clone(), bottle.clone()] };
        lift_over_neighbours(&mut st, 0, &can, &ws);
        assert!((dz(&st) - (0.98 + CARRY_CLEARANCE_M + 0.025 - 0.75)).abs() < 1e-9, "{}", dz(&st));
        // not a lift stage: untouched
        let mut other =
            vec![Stage { phase: Phase::Retreat, goal: Goal::Raise { dz: 0.08, tolerance: 0.03 }, closure: 0.0 }];
        lift_over_neighbours(&mut other, 0, &can, &ws);
        assert!((dz(&other) - 0.08).abs() < 1e-12);
        // farther than the radius: not lifted over
        let far = obstacle("bottle_2", [0.43, 1.3, 0.87], [0.033, 0.033, 0.11]);
        let mut st = lift();
        lift_over_neighbours(&mut st, 0, &can, &Workspace { obstacles: vec![table, tray, far] });
        assert!((dz(&st) - 0.18).abs() < 1e-12, "{}", dz(&st));
        // a can perceived 4 cm above the table it stands on (its foot
        // hidden): the rise counts from the table's top
        let high = handle("can_1", [0.40, 0.16, 0.85], [0.066, 0.066, 0.12]);
        let mut st = lift();
        lift_over_neighbours(&mut st, 0, &high, &ws);
        assert!((dz(&st) - (0.98 + CARRY_CLEARANCE_M + 0.025 - 0.75)).abs() < 1e-9, "{}", dz(&st));
    }

    #[test]
    fn a_lift_clears_a_bottle_on_a_desk_grounded_4_cm_too_high() {
        // tidy-desk seed 3: the desk's box topped at 0.79 (truly 0.75), the
        // cup's and the bottle's bottoms at 0.75; the cup went up 18 cm and
        // knocked the 22 cm bottle beside it off the desk
        let cup = handle("cup_1", [0.29, 0.07, 0.80], [0.08, 0.08, 0.1]);
        let desk = obstacle("desk_1", [0.5, 0.0, 0.395], [0.3, 0.7, 0.395]);
        let bottle = obstacle("bottle_1", [0.29, -0.17, 0.86], [0.033, 0.033, 0.11]);
        let mut st = vec![Stage { phase: Phase::Lift, goal: Goal::Raise { dz: 0.18, tolerance: 0.025 }, closure: 1.0 }];
        lift_over_neighbours(&mut st, 0, &cup, &Workspace { obstacles: vec![desk, bottle] });
        let Goal::Raise { dz, .. } = st[0].goal else { panic!("not a raise: {:?}", st[0].goal) };
        assert!((dz - (0.97 + CARRY_CLEARANCE_M + 0.025 - 0.75)).abs() < 1e-9, "{dz}");
    }

    #[test]
    fn tallest_under_looks_only_along_the_way() {
        let ws = Workspace {
            obstacles: vec![
                obstacle("near", [0.5, 0.0, 0.9], [0.05, 0.05, 0.1]),
                obstacle("aside", [0.5, 0.5, 1.5], [0.05, 0.05, 0.1]),
            ],
        };
        assert_eq!(ws.tallest_under([0.0, 0.0], [1.0, 0.0], 0.04, &[]), Some(1.0));
        assert_eq!(ws.tallest_under([0.0, 0.0], [1.0, 0.0], 0.04, &["near"]), None);
        assert_eq!(ws.tallest_under([0.0, 0.3], [1.0, 0.3], 0.04, &[]), None);
    }
}
