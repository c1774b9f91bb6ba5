//! The simulated G1 body: commands, gaits, joint tracking and hands.
//!
//! Simplifications (stated): the base is kinematic — a pelvis pose on the
//! floor at standing height driven by body-frame velocities through a
//! first-order lag, with per-gait speed limits; it cannot fall, and balance
//! is not simulated. Leg joints are held at the policy's default standing
//! pose (their `q` is reported, `dq` is 0); joint targets for legs are
//! accepted and ignored. Furniture, walls and people stop the base (its
//! footprint is a circle of [`ROBOT_RADIUS`]); the arms pass through things
//! (only a held object collides, kinematically). Hands are one closure value
//! each (0 open, 1 closed).

use cybo_g1::{ArmChain, JointLimit, NUM_MOTORS, Side};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::error::{SimError, bad_command};
pub use crate::scene::ROBOT_RADIUS;

/// Time constant of the base velocity lag, s.
pub const BASE_LAG_TAU: f64 = 0.25;
/// Arm joint tracking speed cap, rad/s (the URDF's own limit applies when lower).
pub const ARM_TRACKING_SPEED: f64 = 3.0;
/// Waist joint tracking speed cap, rad/s.
pub const WAIST_TRACKING_SPEED: f64 = 1.5;
/// Hand closure rate, closure units per second (0 → 1 in 0.4 s).
pub const HAND_CLOSURE_RATE: f64 = 2.5;
/// A closing hand tries to grasp when its closure rises past this.
pub const GRASP_CLOSURE: f64 = 0.6;
/// A holding hand lets go when its closure falls below this.
pub const RELEASE_CLOSURE: f64 = 0.3;

/// Base velocity command in the body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseCommand {
    /// Forward speed, m/s.
    pub vx: f64,
    /// Leftward speed, m/s.
    pub vy: f64,
    /// Yaw rate, rad/s (counter-clockwise seen from above).
    pub wz: f64,
    /// Gait clip id 0..=11 (see [`gait_limits`]).
    pub gait_id: u8,
}

/// A position target for one joint of the 29-DoF order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointTarget {
    /// Index in the 29-DoF order.
    pub index: usize,
    /// Target angle, rad (clamped to the URDF limits).
    pub position: f64,
}

/// One command to the body; held until the next one.
///
/// `base: None` means stand (zero velocity). Joint targets, hand closure
/// targets and the camera pitch persist until changed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BodyCommand {
    /// Base velocity and gait; `None` stands still.
    pub base: Option<BaseCommand>,
    /// Joint position targets (waist and arms; legs are ignored).
    pub joint_targets: Vec<JointTarget>,
    /// Hand closure targets [left, right], 0 open .. 1 closed.
    pub hand_closure: [Option<f64>; 2],
    /// Camera pitch target, rad (positive looks down).
    pub camera_pitch: Option<f64>,
}

impl BodyCommand {
    /// A command that only stands still.
    pub fn stand() -> Self {
        Self::default()
    }

    /// Check every number; errors name the field.
    pub fn validate(&self) -> Result<(), SimError> {
        if let Some(b) = &self.base {
            for (name, v) in [("base.vx", b.vx), ("base.vy", b.vy), ("base.wz", b.wz)] {
                if !v.is_finite() {
                    return Err(bad_command(name, format!("not a finite number ({v})")));
                }
            }
            if gait_limits(b.gait_id).is_none() {
                return Err(bad_command("base.gait_id", format!("{} is not a gait id (0..=11)", b.gait_id)));
            }
        }
        for (i, t) in self.joint_targets.iter().enumerate() {
            if t.index >= NUM_MOTORS {
                return Err(bad_command(
                    format!("joint_targets[{i}].index"),
                    format!("{} is not a joint (0..29)", t.index),
                ));
            }
            if !t.position.is_finite() {
                return Err(bad_command(format!("joint_targets[{i}].position"), "not a finite number"));
            }
        }
        for (i, c) in self.hand_closure.iter().enumerate() {
            if let Some(c) = c
                && !(c.is_finite() && (0.0..=1.0).contains(c))
            {
                return Err(bad_command(format!("hand_closure[{i}]"), format!("must be within 0..1, got {c}")));
            }
        }
        if let Some(p) = self.camera_pitch
            && !(p.is_finite() && p.abs() <= crate::camera::MAX_CAMERA_PITCH)
        {
            return Err(bad_command(
                "camera_pitch",
                format!("must be within ±{} rad, got {p}", crate::camera::MAX_CAMERA_PITCH),
            ));
        }
        Ok(())
    }
}

/// Speed limits of one gait (body frame), from the paper's 12 clips → 7 primitives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaitLimits {
    /// Primitive name.
    pub name: &'static str,
    /// vx range, m/s.
    pub vx: (f64, f64),
    /// vy range, m/s.
    pub vy: (f64, f64),
    /// wz range, rad/s.
    pub wz: (f64, f64),
}

/// Limits for a gait id: forward walk {0,1}, backward walk {2,3},
/// carry-and-walk {4,5}, run {6,7}, side-walk {8,9}, turn-left 10,
/// turn-right 11. Commands are clamped into these ranges. The numbers are
/// ours (plausible for a G1), not measured.
pub fn gait_limits(gait_id: u8) -> Option<GaitLimits> {
    let g = |name, vx, vy, wz| GaitLimits { name, vx, vy, wz };
    Some(match gait_id {
        0 | 1 => g("forward_walk", (0.0, 0.6), (-0.15, 0.15), (-0.8, 0.8)),
        2 | 3 => g("backward_walk", (-0.4, 0.0), (-0.1, 0.1), (-0.5, 0.5)),
        4 | 5 => g("carry_and_walk", (-0.1, 0.35), (-0.1, 0.1), (-0.5, 0.5)),
        6 | 7 => g("run", (0.0, 1.5), (-0.1, 0.1), (-0.5, 0.5)),
        8 | 9 => g("side_walk", (-0.1, 0.1), (-0.35, 0.35), (-0.3, 0.3)),
        10 => g("turn_left", (-0.05, 0.05), (-0.05, 0.05), (0.0, 1.0)),
        11 => g("turn_right", (-0.05, 0.05), (-0.05, 0.05), (-1.0, 0.0)),
        _ => return None,
    })
}

/// The body's kinematic state.
#[derive(Debug, Clone)]
pub(crate) struct Body {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Actual body-frame velocity (vx, vy, wz).
    pub vel: [f64; 3],
    /// Commanded (clamped) velocity.
    pub cmd: [f64; 3],
    pub gait: Option<u8>,
    pub q: [f64; NUM_MOTORS],
    pub dq: [f64; NUM_MOTORS],
    pub target: [f64; NUM_MOTORS],
    pub closure: [f64; 2],
    pub closure_target: [f64; 2],
    pub camera_pitch: f64,
    pub camera_pitch_target: f64,
    pub chains: [ArmChain; 2],
    limits: [JointLimit; NUM_MOTORS],
}

impl Body {
    pub(crate) fn new(x: f64, y: f64, yaw: f64, camera_pitch: f64) -> Self {
        let q = cybo_g1::default_q();
        Self {
            x,
            y,
            yaw,
            vel: [0.0; 3],
            cmd: [0.0; 3],
            gait: None,
            q,
            dq: [0.0; NUM_MOTORS],
            target: q,
            closure: [0.0; 2],
            closure_target: [0.0; 2],
            camera_pitch,
            camera_pitch_target: camera_pitch,
            chains: [ArmChain::g1(Side::Left, true), ArmChain::g1(Side::Right, true)],
            limits: *cybo_g1::joint_limits(),
        }
    }

    /// Take a validated command.
    pub(crate) fn apply(&mut self, cmd: &BodyCommand) {
        match &cmd.base {
            Some(b) => {
                // validated: the gait exists
                if let Some(l) = gait_limits(b.gait_id) {
                    self.cmd = [b.vx.clamp(l.vx.0, l.vx.1), b.vy.clamp(l.vy.0, l.vy.1), b.wz.clamp(l.wz.0, l.wz.1)];
                    self.gait = Some(b.gait_id);
                }
            }
            None => {
                self.cmd = [0.0; 3];
                self.gait = None;
            }
        }
        for t in &cmd.joint_targets {
            if t.index >= 12 && t.index < NUM_MOTORS {
                self.target[t.index] = self.limits[t.index].clamp(t.position);
            }
        }
        for (i, c) in cmd.hand_closure.iter().enumerate() {
            if let Some(c) = c {
                self.closure_target[i] = c.clamp(0.0, 1.0);
            }
        }
        if let Some(p) = cmd.camera_pitch {
            self.camera_pitch_target = p;
        }
    }

    /// Stop everything where it is (e-stop).
    pub(crate) fn freeze(&mut self) {
        self.cmd = [0.0; 3];
        self.vel = [0.0; 3];
        self.gait = None;
        self.target = self.q;
        self.dq = [0.0; NUM_MOTORS];
        self.closure_target = self.closure;
        self.camera_pitch_target = self.camera_pitch;
    }

    /// The base pose that one substep of length `h` would reach.
    pub(crate) fn propose_base(&mut self, h: f64) -> (f64, f64, f64) {
        let a = 1.0 - (-h / BASE_LAG_TAU).exp();
        for i in 0..3 {
            self.vel[i] += (self.cmd[i] - self.vel[i]) * a;
        }
        let (s, c) = self.yaw.sin_cos();
        let [vx, vy, wz] = self.vel;
        (self.x + (c * vx - s * vy) * h, self.y + (s * vx + c * vy) * h, wrap_angle(self.yaw + wz * h))
    }

    /// Joints, hands and camera toward their targets over `h` seconds.
    pub(crate) fn track(&mut self, h: f64) {
        for i in 12..NUM_MOTORS {
            let cap = if i < 15 { WAIST_TRACKING_SPEED } else { ARM_TRACKING_SPEED };
            let vmax = self.limits[i].velocity.min(cap);
            let step = (self.target[i] - self.q[i]).clamp(-vmax * h, vmax * h);
            self.q[i] = self.limits[i].clamp(self.q[i] + step);
            self.dq[i] = step / h;
        }
        for i in 0..2 {
            let d = (self.closure_target[i] - self.closure[i]).clamp(-HAND_CLOSURE_RATE * h, HAND_CLOSURE_RATE * h);
            self.closure[i] = (self.closure[i] + d).clamp(0.0, 1.0);
        }
        let d = (self.camera_pitch_target - self.camera_pitch)
            .clamp(-crate::camera::CAMERA_PITCH_RATE * h, crate::camera::CAMERA_PITCH_RATE * h);
        self.camera_pitch += d;
    }

    /// Pelvis pose in the world.
    pub(crate) fn pelvis(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, cybo_g1::STAND_PELVIS_HEIGHT),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }

    /// Grasp frame of a hand in the world.
    pub(crate) fn hand_pose(&self, hand: usize) -> Isometry3<f64> {
        let chain = &self.chains[hand];
        self.pelvis() * chain.fk(&chain.select(&self.q))
    }
}

/// Angle wrapped into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}
