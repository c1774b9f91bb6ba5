//! Plain input and output types of the execution core.
//!
//! These are the core's own types; the gRPC layer converts the proto
//! messages into them (and reports a bad field as INVALID_ARGUMENT using the
//! paths that [`crate::ExecError`] carries). All positions are metres in the
//! world frame (z up) unless a field says otherwise; time is observation
//! time in seconds, never the wall clock.

use crate::error::{ExecError, Result, all_finite, finite};
use crate::gait::{BaseVelocity, ClipSelection, GaitId};
use crate::kinematics::Side;
use crate::mpc::MpcStatus;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Number of G1 joints in the wire order.
pub const G1_JOINTS: usize = 29;

/// A planar pose (x, y, heading).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    /// m.
    pub x: f64,
    /// m.
    pub y: f64,
    /// Heading, rad (counter-clockwise from world x).
    pub yaw: f64,
}

impl Pose2 {
    /// Distance to a point.
    pub fn dist(&self, p: [f64; 2]) -> f64 {
        (self.x - p[0]).hypot(self.y - p[1])
    }
    /// A world point expressed in this pose's frame.
    pub fn to_local(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        [c * dx + s * dy, -s * dx + c * dy]
    }
}

/// Wraps an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a.rem_euclid(std::f64::consts::TAU);
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    }
    a
}

/// The subtask type of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum SubtaskKind {
    /// Move the base (to the target's stance, or to an explicit goal).
    Locomotion,
    /// Arm motion at (or after walking to) the target.
    Manipulation,
}

/// `manipulation.arm` of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum ArmRequest {
    /// The left arm.
    Left,
    /// The right arm.
    Right,
    /// Both arms (bimanual: each hand on one side of the object).
    Both,
    /// Left open by the plan: chosen by reachability.
    #[default]
    Auto,
}

/// `manipulation.action` of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Action {
    /// Bring the hand to the target.
    Reach,
    /// Pre-grasp, approach, close.
    Grasp,
    /// GRASP, then LIFT (the plan's PICK).
    Pick,
    /// Raise the held object.
    Lift,
    /// Over the destination, lower to contact height, open (grasping first if not holding).
    Place,
    /// Open the hand and back off.
    Release,
    /// Present the object to the person's hand (the target), wait for the take, open.
    Handover,
    /// Back to the rest posture.
    Retract,
}

/// `manipulation` of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManipulationSpec {
    /// Which arm.
    pub arm: ArmRequest,
    /// What to do.
    pub action: Action,
    /// Upper-body MPC (true) or the differential-IK fallback (false).
    pub use_upper_body_mpc: bool,
}

/// `locomotion` of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LocomotionSpec {
    /// A raw gait id from the plan, validated by [`Subtask::validate`].
    pub gait_id: Option<i64>,
    /// Canonical clip or seeded sampling within the primitive's group.
    pub clip: ClipSelection,
    /// An explicit goal pose; without one, the stance in front of the target.
    pub goal: Option<Pose2>,
}

/// One subtask as the executor needs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Subtask {
    /// The plan's id.
    pub subtask_id: u32,
    /// `type`.
    pub kind: SubtaskKind,
    /// Required for [`SubtaskKind::Manipulation`].
    pub manipulation: Option<ManipulationSpec>,
    /// Locomotion options.
    pub locomotion: LocomotionSpec,
    /// Observation-time budget, s.
    pub timeout_sec: f64,
}

impl Subtask {
    /// Checks the fields the executor relies on; returns the validated gait id.
    pub fn validate(&self) -> Result<Option<GaitId>> {
        if !(self.timeout_sec.is_finite() && self.timeout_sec > 0.0) {
            return Err(ExecError::invalid("subtask.timeout_sec", "must be positive"));
        }
        if self.kind == SubtaskKind::Manipulation && self.manipulation.is_none() {
            return Err(ExecError::invalid(
                "subtask.manipulation",
                "a MANIPULATION subtask needs its manipulation fields",
            ));
        }
        if let Some(g) = self.locomotion.goal {
            all_finite("subtask.locomotion.goal", &[g.x, g.y, g.yaw])?;
        }
        Ok(self.locomotion.gait_id.map(|g| GaitId::parse("subtask.locomotion.gait_id", g)).transpose()?)
    }
}

/// A grounded entity: the target handle h_i of the paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetHandle {
    /// The plan ref it grounds (`obj_1`).
    pub ref_id: String,
    /// Centroid, world frame, m.
    pub centroid: [f64; 3],
    /// Full extent of its oriented box, m.
    pub extent: [f64; 3],
    /// Yaw of its box, rad.
    pub yaw: f64,
    /// Grounding confidence in `[0, 1]`.
    pub confidence: f64,
}

impl TargetHandle {
    /// Rejects non-finite geometry and a confidence outside `[0, 1]`, naming `field`.
    pub fn validate(&self, field: &str) -> Result<()> {
        all_finite(&format!("{field}.centroid"), &self.centroid)?;
        all_finite(&format!("{field}.extent"), &self.extent)?;
        finite(&format!("{field}.yaw"), self.yaw)?;
        if self.extent.iter().any(|e| *e < 0.0) {
            return Err(ExecError::invalid(format!("{field}.extent"), "must be non-negative"));
        }
        if !(0.0..=1.0).contains(&self.confidence) {
            return Err(ExecError::invalid(format!("{field}.confidence"), "must be in [0, 1]"));
        }
        Ok(())
    }
    /// Centroid as a vector.
    pub fn center(&self) -> Vector3<f64> {
        Vector3::from(self.centroid)
    }
    /// Height of the bottom face.
    pub fn bottom(&self) -> f64 {
        self.centroid[2] - 0.5 * self.extent[2]
    }
}

/// An obstacle: an oriented box (yaw only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    /// Workspace id (`table_1`).
    pub id: String,
    /// Centre, world frame, m.
    pub center: [f64; 3],
    /// Half extents, m.
    pub half_extents: [f64; 3],
    /// Yaw, rad.
    pub yaw: f64,
}

impl Obstacle {
    /// Top face height.
    pub fn top(&self) -> f64 {
        self.center[2] + self.half_extents[2]
    }
    /// Bottom face height.
    pub fn bottom(&self) -> f64 {
        self.center[2] - self.half_extents[2]
    }
    /// Signed distance from a point to the box's footprint (negative inside).
    pub fn footprint_distance(&self, p: [f64; 2]) -> f64 {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (p[0] - self.center[0], p[1] - self.center[1]);
        let lx = (c * dx + s * dy).abs() - self.half_extents[0];
        let ly = (-s * dx + c * dy).abs() - self.half_extents[1];
        let out = lx.max(0.0).hypot(ly.max(0.0));
        if out > 0.0 { out } else { lx.max(ly) }
    }
    /// The face planes `(outward normal, offset)` with `n·p ≤ offset` inside.
    pub fn faces(&self) -> [(Vector3<f64>, f64); 6] {
        let (s, c) = self.yaw.sin_cos();
        let ax = Vector3::new(c, s, 0.0);
        let ay = Vector3::new(-s, c, 0.0);
        let az = Vector3::z();
        let ctr = Vector3::from(self.center);
        let h = self.half_extents;
        let f = |n: Vector3<f64>, e: f64| (n, n.dot(&ctr) + e);
        [f(ax, h[0]), f(-ax, h[0]), f(ay, h[1]), f(-ay, h[1]), f(az, h[2]), f(-az, h[2])]
    }
    /// Rejects non-finite geometry, naming `field`.
    pub fn validate(&self, field: &str) -> Result<()> {
        all_finite(&format!("{field}.center"), &self.center)?;
        all_finite(&format!("{field}.half_extents"), &self.half_extents)?;
        finite(&format!("{field}.yaw"), self.yaw)?;
        if self.half_extents.iter().any(|e| *e < 0.0) {
            return Err(ExecError::invalid(format!("{field}.half_extents"), "must be non-negative"));
        }
        Ok(())
    }
}

/// The workspace as execution sees it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Workspace {
    /// Furniture, objects and people, as boxes. The target itself may be in
    /// the list (matched by id) and is then ignored for collision.
    pub obstacles: Vec<Obstacle>,
}

/// A box whose bottom is within this of another's top, over its footprint,
/// rests on it, m (grounded boxes of a support are a few cm off).
pub const RESTS_ON_TOLERANCE: f64 = 0.08;
/// Largest half extent (m) of something a hand carries.
pub const CARRIED_MAX_HALF: f64 = 0.2;
/// Farthest (m, horizontally) from the base a carried thing is.
pub const CARRIED_REACH: f64 = 0.9;

impl Workspace {
    /// Extends every box that rests on nothing in the workspace down to the
    /// floor (z = 0). A camera close to a desk sees only its top, and the
    /// grounded box is then a slab in mid-air; but furniture stands on the
    /// floor, and a slab the base would walk under is what it collides with.
    /// A box rests on another when its bottom is within
    /// [`RESTS_ON_TOLERANCE`] of that one's top and its centre is over that
    /// one's footprint; a box already touching the floor is left alone.
    /// Simplification: a box held in mid-air (by a person, say) is taken for
    /// one standing on the floor.
    pub fn settle_on_floor(&mut self) {
        let rests = self.rests_on_something();
        for (o, supported) in self.obstacles.iter_mut().zip(rests) {
            let (bottom, top) = (o.bottom(), o.top());
            if supported || bottom <= 0.0 || top <= 0.0 {
                continue;
            }
            o.center[2] = top * 0.5;
            o.half_extents[2] = top * 0.5;
        }
    }

    /// Removes what a hand carries: boxes no larger than [`CARRIED_MAX_HALF`]
    /// resting on nothing, above the floor, within [`CARRIED_REACH`] of the
    /// base at `base` (world xy). Call it only while a hand holds something
    /// (else a cup on a shelf the perception missed would vanish).
    pub fn drop_carried(&mut self, base: [f64; 2]) {
        let rests = self.rests_on_something();
        let mut keep = rests.into_iter();
        self.obstacles.retain(|o| {
            let supported = keep.next().unwrap_or(true);
            let small = o.half_extents.iter().all(|h| *h <= CARRIED_MAX_HALF);
            let near = (o.center[0] - base[0]).hypot(o.center[1] - base[1]) <= CARRIED_REACH;
            supported || !small || !near || o.bottom() <= RESTS_ON_TOLERANCE
        });
    }

    /// The highest top (m) of the boxes whose footprint comes within
    /// `half_width` of the straight line from `from` to `to` (world xy),
    /// skipping `skip` (ids); `None` when nothing is under the line.
    pub fn tallest_under(&self, from: [f64; 2], to: [f64; 2], half_width: f64, skip: &[&str]) -> Option<f64> {
        let len = (to[0] - from[0]).hypot(to[1] - from[1]);
        let steps = ((len / 0.02).ceil() as usize).clamp(1, 500);
        self.obstacles
            .iter()
            .filter(|o| !skip.contains(&o.id.as_str()))
            .filter(|o| {
                (0..=steps).any(|k| {
                    let f = k as f64 / steps as f64;
                    let p = [from[0] + (to[0] - from[0]) * f, from[1] + (to[1] - from[1]) * f];
                    o.footprint_distance(p) <= half_width
                })
            })
            .map(Obstacle::top)
            .reduce(f64::max)
    }

    fn rests_on_something(&self) -> Vec<bool> {
        self.obstacles
            .iter()
            .enumerate()
            .map(|(i, o)| {
                self.obstacles.iter().enumerate().any(|(j, u)| {
                    i != j
                        && (o.bottom() - u.top()).abs() <= RESTS_ON_TOLERANCE
                        && u.top() < o.top()
                        && u.footprint_distance([o.center[0], o.center[1]]) <= 0.02
                })
            })
            .collect()
    }
}

/// One hand's state.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct HandState {
    /// 0 open … 1 closed.
    pub closure: f64,
    /// Whether the body reports an object in the hand (`None`: unknown).
    pub holding: Option<bool>,
}

/// The robot state of one observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// Observation time, s.
    pub stamp: f64,
    /// Pelvis position, world, m.
    pub base_position: [f64; 3],
    /// Pelvis orientation (w, x, y, z), world.
    pub base_orientation: [f64; 4],
    /// Pelvis angular velocity, body frame, rad/s.
    pub gyro: [f64; 3],
    /// Joint positions in the G1's 29-joint order, rad.
    pub q: Vec<f64>,
    /// Joint velocities, rad/s.
    pub dq: Vec<f64>,
    /// Left hand.
    pub left_hand: HandState,
    /// Right hand.
    pub right_hand: HandState,
}

impl RobotState {
    /// Rejects NaN states and wrong lengths, naming the field.
    pub fn validate(&self) -> Result<()> {
        finite("robot_state.stamp", self.stamp)?;
        all_finite("robot_state.base_position", &self.base_position)?;
        all_finite("robot_state.base_orientation", &self.base_orientation)?;
        all_finite("robot_state.gyro", &self.gyro)?;
        if self.base_orientation.iter().map(|v| v * v).sum::<f64>() < 1e-9 {
            return Err(ExecError::invalid("robot_state.base_orientation", "zero quaternion"));
        }
        for (name, v) in [("robot_state.q", &self.q), ("robot_state.dq", &self.dq)] {
            if v.len() != G1_JOINTS {
                return Err(ExecError::invalid(name, format!("{} values, expected {G1_JOINTS}", v.len())));
            }
            all_finite(name, v)?;
        }
        for (name, h) in
            [("robot_state.left_hand.closure", &self.left_hand), ("robot_state.right_hand.closure", &self.right_hand)]
        {
            finite(name, h.closure)?;
        }
        Ok(())
    }
    /// Pelvis pose in the world.
    pub fn pelvis(&self) -> Isometry3<f64> {
        let [w, x, y, z] = self.base_orientation;
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.base_position)),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
        )
    }
    /// Planar base pose (heading from the pelvis orientation).
    pub fn pose2(&self) -> Pose2 {
        let (_, _, yaw) = self.pelvis().rotation.euler_angles();
        Pose2 { x: self.base_position[0], y: self.base_position[1], yaw }
    }
    /// The hand of `side`.
    pub fn hand(&self, side: Side) -> &HandState {
        match side {
            Side::Left => &self.left_hand,
            Side::Right => &self.right_hand,
        }
    }
    /// A world point in the pelvis frame.
    pub fn world_to_pelvis(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.pelvis().inverse_transform_point(&Point3::from(*p)).coords
    }
    /// A pelvis-frame point in the world.
    pub fn pelvis_to_world(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.pelvis().transform_point(&Point3::from(*p)).coords
    }
}

/// The supervisor's verdict on the active subtask, as fed back each tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum VerdictStatus {
    /// Still running.
    #[default]
    InProgress,
    /// Success conditions held for their stable frames.
    Done,
    /// Preconditions not met.
    Blocked,
    /// Failed.
    Failed,
}

/// Supervisor feedback of one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Feedback {
    /// Status.
    pub status: VerdictStatus,
    /// `false` while a geometric precondition (e.g. `REACHABLE`) fails: reposition.
    pub preconditions_met: bool,
    /// `false` when a safety predicate (`BALANCED`, `NO_COLLISION`, `WITHIN_WORKSPACE`) fails: pause the arm.
    pub safety_ok: bool,
    /// `HANDED_OVER` holds (the person has taken the object).
    pub handed_over: bool,
}

impl Feedback {
    /// Everything nominal.
    pub fn nominal() -> Self {
        Self { status: VerdictStatus::InProgress, preconditions_met: true, safety_ok: true, handed_over: false }
    }
}

/// Base command for velocity-level bodies (and the leg policy's command).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BaseCommand {
    /// Velocity in the pelvis heading frame.
    pub velocity: BaseVelocity,
    /// Selected gait clip.
    pub gait: GaitId,
}

/// One stamped joint setpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetPoint {
    /// Observation time this setpoint is for, s.
    pub t: f64,
    /// Joint positions, rad (chain order; see [`ArmCommand::joint_indices`]).
    pub q: Vec<f64>,
    /// Joint velocities, rad/s.
    pub dq: Vec<f64>,
}

/// Arm joint setpoints over the next tick or two (the bridge interpolates).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmCommand {
    /// Which arm.
    pub side: Side,
    /// Index of each value in the G1's 29-joint order.
    pub joint_indices: Vec<usize>,
    /// Stamped setpoints, increasing `t`.
    pub points: Vec<SetPoint>,
}

/// Hand closure target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HandCommand {
    /// Which hand.
    pub side: Side,
    /// 0 open … 1 closed.
    pub closure: f64,
}

/// Telemetry back to the agent.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Telemetry {
    /// Grasp-frame distance to the current arm goal, m (worst arm).
    pub tracking_error: f64,
    /// Following error: decayed sum over ticks of commanded minus measured hand position, m.
    pub following_error: f64,
    /// MPC solve time of this tick, s (summed over arms).
    pub solve_time: f64,
    /// MPC status, when the MPC ran.
    pub mpc_status: Option<MpcStatus>,
    /// Path length left, m.
    pub path_remaining: f64,
    /// Arms in use.
    pub arms: Vec<Side>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed(id: &str, center: [f64; 3], half: [f64; 3]) -> Obstacle {
        Obstacle { id: id.into(), center, half_extents: half, yaw: 0.0 }
    }

    #[test]
    fn a_slab_seen_from_close_up_stands_on_the_floor_and_what_rests_on_it_does_not() {
        let mut ws = Workspace {
            obstacles: vec![
                // a desk top seen from close: a slab at 0.68–0.72 m
                boxed("desk_1", [0.4, 0.0, 0.70], [0.2, 0.6, 0.02]),
                // a basket resting on it (its bottom 3 cm above the slab's top)
                boxed("basket_1", [0.35, 0.4, 0.81], [0.13, 0.11, 0.06]),
                // a box already on the floor
                boxed("bin_1", [-1.0, 1.0, 0.2], [0.15, 0.15, 0.2]),
            ],
        };
        ws.settle_on_floor();
        let [desk, basket, bin] = &ws.obstacles[..] else { panic!("three boxes") };
        assert!(desk.bottom().abs() < 1e-12 && (desk.top() - 0.72).abs() < 1e-12, "{desk:?}");
        assert!((basket.bottom() - 0.75).abs() < 1e-12 && (basket.top() - 0.87).abs() < 1e-12, "{basket:?}");
        assert!((bin.bottom() - 0.0).abs() < 1e-12 && (bin.top() - 0.4).abs() < 1e-12, "{bin:?}");
        // alone, the basket would be taken to stand on the floor
        let mut alone = Workspace { obstacles: vec![boxed("basket_1", [0.35, 0.4, 0.81], [0.13, 0.11, 0.06])] };
        alone.settle_on_floor();
        assert!(alone.obstacles[0].bottom().abs() < 1e-12);
    }

    #[test]
    fn a_carried_cup_is_no_obstacle_and_furniture_stays() {
        let mut ws = Workspace {
            obstacles: vec![
                // the cup in the hand, in mid-air beside the base
                boxed("cup_1", [0.35, -0.2, 1.0], [0.04, 0.04, 0.05]),
                // a cup standing on the counter
                boxed("cup_2", [0.5, 0.3, 0.85], [0.04, 0.04, 0.05]),
                boxed("counter_1", [0.6, 0.0, 0.4], [0.3, 0.8, 0.4]),
                // a desk top seen from close (a slab, too large to carry)
                boxed("desk_1", [-0.5, 0.0, 0.70], [0.2, 0.6, 0.02]),
                // a small box in mid-air far off
                boxed("lamp_1", [3.0, 0.0, 1.2], [0.1, 0.1, 0.1]),
            ],
        };
        ws.drop_carried([0.0, 0.0]);
        ws.settle_on_floor();
        let ids: Vec<&str> = ws.obstacles.iter().map(|o| o.id.as_str()).collect();
        assert_eq!(ids, ["cup_2", "counter_1", "desk_1", "lamp_1"]);
    }
}
