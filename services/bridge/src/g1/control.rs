//! The `g1` backend's pure core: from the latest measured state, the latest
//! accepted command and the clock, the next 2 ms command — with every safety
//! rule applied here, where no caller can reach around it.
//!
//! Rules, in the order [`Controller::tick`] applies them:
//! 1. no `rt/lowstate` yet, or none for `lowstate_timeout`: publish nothing
//!    (no motion from a body we cannot see); when the state comes back the
//!    controller re-arms from the measured pose;
//! 2. e-stop latched (until `Reset`): damping;
//! 3. watchdog: no fresh command within `watchdog` of the command's last
//!    trajectory point (a single-point command: of its arrival): damping;
//! 4. otherwise track the command: positions interpolated between the
//!    trajectory's points, clamped to the URDF limits, then rate limited
//!    ([`MAX_TARGET_SPEED`], never faster than the joint's velocity limit)
//!    starting from the measured pose whenever the controller (re)arms, the
//!    stiffness ramped in over `ramp` (the startup ramp), velocities clamped
//!    to the URDF velocity limits, and the position error bounded so that
//!    `kp·(q* − q) + kd·|dq* − dq|` stays within the joint's effort limit
//!    (the torque clamp; the feed-forward torque is zero). In `low` mode the
//!    legs (joints 0–11) follow the walking policy's targets
//!    ([`LegDrive`], see `walk`) instead of the command: limit clamp, ramp
//!    and torque clamp as above, but no target rate limit, since the policy
//!    was trained to move its PD targets a step at a time at 50 Hz.
//!
//! Damping: every motor enabled with `kp = 0`, `kd = DAMPING_KD`, zero
//! torque — the body sags slowly instead of holding or falling limp.

use std::time::{Duration, Instant};

use super::msg::{HAND_MOTORS, LowCmd, LowState, MOTOR_SLOTS, MotorCmd};
use cybo_g1::{JointLimit, NUM_MOTORS};

/// Fastest a position target may move, rad/s (target jumps are spread out
/// at this speed). Simplification: one number for every joint.
pub const MAX_TARGET_SPEED: f64 = 3.0;
/// Damping gain, N·m·s/rad.
pub const DAMPING_KD: f32 = 2.0;
/// Largest accepted `kp`, N·m/rad.
pub const MAX_KP: f64 = 300.0;
/// Largest accepted `kd`, N·m·s/rad.
pub const MAX_KD: f64 = 10.0;
/// `rt/arm_sdk`: the slot whose `q` is the blend weight.
pub const ARM_SDK_WEIGHT_SLOT: usize = 29;
/// `rt/arm_sdk`: how fast the blend weight moves, 1/s.
pub const ARM_SDK_WEIGHT_RATE: f64 = 2.0;

/// Unitree's example gains (kp, kd) per joint of the 29-DoF order.
pub fn default_gains(joint: usize) -> (f64, f64) {
    const LEG_KP: [f64; 6] = [60.0, 60.0, 60.0, 100.0, 40.0, 40.0];
    match joint {
        0..=11 => (LEG_KP[joint % 6], if joint % 6 == 3 { 2.0 } else { 1.0 }),
        12 => (60.0, 1.0),
        13 | 14 => (40.0, 1.0),
        _ => (40.0, 1.0),
    }
}

/// Leg joints a walking policy drives (G1 order 0–11: those before the waist).
pub const LEG_JOINTS: usize = cybo_g1::WAIST_YAW;

/// A walking policy's PD targets for the legs (joints 0–11), held between
/// its 50 Hz steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegDrive {
    /// Position targets, rad.
    pub q: [f64; LEG_JOINTS],
    /// Stiffness, N·m/rad (clamped to [`MAX_KP`]).
    pub kp: [f64; LEG_JOINTS],
    /// Damping, N·m·s/rad (clamped to [`MAX_KD`]).
    pub kd: [f64; LEG_JOINTS],
}

/// What the body is asked to do, as accepted by the bridge (already
/// validated: finite numbers, known joints, increasing times).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Command {
    /// Joint indices (29-DoF order) the trajectory drives.
    pub joints: Vec<usize>,
    /// `(time_from_start, positions, velocities)` per point; velocities empty
    /// or one per joint.
    pub points: Vec<(f64, Vec<f64>, Vec<f64>)>,
    /// PD gains per driven joint (empty: the defaults).
    pub kp: Vec<f64>,
    /// Damping gains per driven joint (empty: the defaults).
    pub kd: Vec<f64>,
    /// Base velocity (vx, vy, wz): `loco` sends it to Unitree's walking,
    /// `low` gives it to the walking policy.
    pub base: Option<[f64; 3]>,
    /// Gait id (0..=11) of the base command (0 without one).
    pub gait: u8,
    /// Hand closure 0..1 (left, right).
    pub hands: [Option<f64>; 2],
}

impl Command {
    /// How long after its arrival this command stays fresh before the
    /// watchdog's own margin starts: its last point's time.
    pub fn horizon(&self) -> Duration {
        let t = self.points.last().map_or(0.0, |p| p.0);
        Duration::from_secs_f64(t.max(0.0))
    }

    /// Position and velocity targets of the driven joints at `t` seconds
    /// after arrival (linear between points, the last point held).
    fn sample(&self, t: f64) -> Option<(Vec<f64>, Vec<f64>)> {
        let first = self.points.first()?;
        let n = self.joints.len();
        let vel = |p: &(f64, Vec<f64>, Vec<f64>)| if p.2.len() == n { p.2.clone() } else { vec![0.0; n] };
        if t <= first.0 || self.points.len() == 1 {
            return Some((first.1.clone(), vel(first)));
        }
        for w in self.points.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            if t <= b.0 {
                let s = ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0);
                let q = a.1.iter().zip(&b.1).map(|(x, y)| x + s * (y - x)).collect();
                let va = vel(a);
                let vb = vel(b);
                let v = va.iter().zip(&vb).map(|(x, y)| x + s * (y - x)).collect();
                return Some((q, v));
            }
        }
        let last = self.points.last()?;
        Some((last.1.clone(), vel(last)))
    }
}

/// Settings of the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlSettings {
    /// No fresh command for this long past the command's horizon: damping.
    pub watchdog: Duration,
    /// No `rt/lowstate` for this long: stop publishing.
    pub lowstate_timeout: Duration,
    /// Stiffness ramp after (re)arming.
    pub ramp: Duration,
    /// Control period.
    pub period: Duration,
}

impl Default for ControlSettings {
    fn default() -> Self {
        ControlSettings {
            watchdog: Duration::from_millis(100),
            lowstate_timeout: Duration::from_millis(100),
            ramp: Duration::from_secs(2),
            period: Duration::from_millis(2),
        }
    }
}

/// Why a tick published what it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Nothing published: no (fresh) `rt/lowstate`.
    Blind,
    /// Damping: no command yet.
    Waiting,
    /// Damping: the watchdog tripped.
    Watchdog,
    /// Damping: e-stop latched.
    EStop,
    /// Tracking the command.
    Tracking,
}

impl Phase {
    /// Whether this phase damps the body.
    pub fn damps(self) -> bool {
        matches!(self, Phase::Waiting | Phase::Watchdog | Phase::EStop)
    }
}

/// The measured state the controller needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measured {
    /// Joint positions, rad.
    pub q: [f64; NUM_MOTORS],
    /// Joint velocities, rad/s.
    pub dq: [f64; NUM_MOTORS],
    /// `mode_machine` to echo.
    pub mode_machine: u8,
    /// When it arrived.
    pub at: Instant,
}

impl Measured {
    /// From a `LowState_`.
    pub fn from_lowstate(s: &LowState, at: Instant) -> Self {
        let mut q = [0.0; NUM_MOTORS];
        let mut dq = [0.0; NUM_MOTORS];
        for i in 0..NUM_MOTORS {
            q[i] = f64::from(s.motor_state[i].q);
            dq[i] = f64::from(s.motor_state[i].dq);
        }
        Measured { q, dq, mode_machine: s.mode_machine, at }
    }
}

/// One tick's output: the joint targets (29 joints, already safe) and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// Why.
    pub phase: Phase,
    /// Per joint `(q, dq, kp, kd)`; empty when `phase` is `Blind`.
    pub joints: Vec<(f64, f64, f64, f64)>,
    /// `mode_machine` to echo.
    pub mode_machine: u8,
    /// How far into the stiffness ramp, 0..1.
    pub ramp: f64,
    /// Whether a target was clamped this tick (limit, rate or torque).
    pub clamped: bool,
}

impl Output {
    /// The `rt/lowcmd` message, sealed (crc set). `None` when blind.
    pub fn low_cmd(&self) -> Option<LowCmd> {
        if self.phase == Phase::Blind {
            return None;
        }
        let mut c = LowCmd { mode_pr: 0, mode_machine: self.mode_machine, ..Default::default() };
        for (slot, &(q, dq, kp, kd)) in c.motor_cmd.iter_mut().zip(&self.joints) {
            *slot =
                MotorCmd { mode: 1, q: q as f32, dq: dq as f32, tau: 0.0, kp: kp as f32, kd: kd as f32, reserve: 0 };
        }
        c.seal();
        Some(c)
    }

    /// The `rt/arm_sdk` overlay: waist and arms (joints 12..29) with the
    /// blend weight in slot 29; legs untouched (mode 0). `None` when blind.
    pub fn arm_sdk(&self, weight: f64) -> Option<LowCmd> {
        if self.phase == Phase::Blind {
            return None;
        }
        let mut c = LowCmd { mode_pr: 0, mode_machine: self.mode_machine, ..Default::default() };
        for (i, &(q, dq, kp, kd)) in self.joints.iter().enumerate().skip(cybo_g1::WAIST_YAW) {
            c.motor_cmd[i] =
                MotorCmd { mode: 1, q: q as f32, dq: dq as f32, tau: 0.0, kp: kp as f32, kd: kd as f32, reserve: 0 };
        }
        c.motor_cmd[ARM_SDK_WEIGHT_SLOT].q = weight.clamp(0.0, 1.0) as f32;
        const { assert!(ARM_SDK_WEIGHT_SLOT < MOTOR_SLOTS) };
        c.seal();
        Some(c)
    }
}

/// The controller's memory between ticks.
#[derive(Debug, Clone)]
pub struct Controller {
    settings: ControlSettings,
    limits: [JointLimit; NUM_MOTORS],
    /// The last published (rate-limited) position targets; `None` until armed.
    cmd_q: Option<[f64; NUM_MOTORS]>,
    /// Held targets of joints the latest command does not drive.
    hold_q: [f64; NUM_MOTORS],
    armed_at: Option<Instant>,
    estop: bool,
}

impl Controller {
    /// A controller over the G1's URDF limits.
    pub fn new(settings: ControlSettings, limits: [JointLimit; NUM_MOTORS]) -> Self {
        Controller { settings, limits, cmd_q: None, hold_q: [0.0; NUM_MOTORS], armed_at: None, estop: false }
    }

    /// Latches the e-stop (damping until [`Controller::reset`]).
    pub fn estop(&mut self) {
        self.estop = true;
        self.disarm();
    }

    /// Whether the e-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.estop
    }

    /// Clears the e-stop; the next tracking tick ramps in from the measured pose.
    pub fn reset(&mut self) {
        self.estop = false;
        self.disarm();
    }

    fn disarm(&mut self) {
        self.cmd_q = None;
        self.armed_at = None;
    }

    fn damping(&mut self, phase: Phase, m: &Measured) -> Output {
        self.disarm();
        Output {
            phase,
            joints: (0..NUM_MOTORS).map(|i| (m.q[i], 0.0, 0.0, f64::from(DAMPING_KD))).collect(),
            mode_machine: m.mode_machine,
            ramp: 0.0,
            clamped: false,
        }
    }

    /// The next command at `now`, from the latest state and command (with
    /// its arrival time).
    pub fn tick(&mut self, now: Instant, state: Option<&Measured>, command: Option<(&Command, Instant)>) -> Output {
        self.tick_with_legs(now, state, command, None)
    }

    /// [`Controller::tick`], with the legs driven by `legs` when given
    /// (every other rule as there; the legs' targets are not rate limited).
    pub fn tick_with_legs(
        &mut self,
        now: Instant,
        state: Option<&Measured>,
        command: Option<(&Command, Instant)>,
        legs: Option<&LegDrive>,
    ) -> Output {
        let Some(m) = state.filter(|m| now.saturating_duration_since(m.at) <= self.settings.lowstate_timeout) else {
            self.disarm();
            return Output { phase: Phase::Blind, joints: vec![], mode_machine: 0, ramp: 0.0, clamped: false };
        };
        if self.estop {
            return self.damping(Phase::EStop, m);
        }
        let Some((cmd, arrived)) = command else {
            return self.damping(Phase::Waiting, m);
        };
        if now.saturating_duration_since(arrived) > cmd.horizon() + self.settings.watchdog {
            return self.damping(Phase::Watchdog, m);
        }
        // (Re)arm from the measured pose.
        let cmd_q = match self.cmd_q {
            Some(q) => q,
            None => {
                self.armed_at = Some(now);
                self.hold_q = m.q;
                m.q
            }
        };
        let ramp_s = self.settings.ramp.as_secs_f64();
        let since = self.armed_at.map_or(0.0, |a| now.saturating_duration_since(a).as_secs_f64());
        let ramp = if ramp_s <= 0.0 { 1.0 } else { (since / ramp_s).clamp(0.0, 1.0) };
        let t = now.saturating_duration_since(arrived).as_secs_f64();
        let mut want_q = self.hold_q;
        let mut want_dq = [0.0; NUM_MOTORS];
        let mut gains: [(f64, f64); NUM_MOTORS] = std::array::from_fn(default_gains);
        if let Some((q, dq)) = cmd.sample(t) {
            for (k, &j) in cmd.joints.iter().enumerate() {
                want_q[j] = q[k];
                want_dq[j] = dq[k];
                if let Some(kp) = cmd.kp.get(k) {
                    gains[j].0 = kp.clamp(0.0, MAX_KP);
                }
                if let Some(kd) = cmd.kd.get(k) {
                    gains[j].1 = kd.clamp(0.0, MAX_KD);
                }
            }
        }
        if let Some(l) = legs {
            for j in 0..LEG_JOINTS {
                want_q[j] = l.q[j];
                want_dq[j] = 0.0;
                gains[j] = (l.kp[j].clamp(0.0, MAX_KP), l.kd[j].clamp(0.0, MAX_KD));
            }
        }
        let dt = self.settings.period.as_secs_f64();
        let mut clamped = false;
        let mut next_q = cmd_q;
        let mut joints = Vec::with_capacity(NUM_MOTORS);
        for j in 0..NUM_MOTORS {
            let lim = &self.limits[j];
            // Position clamp.
            let mut q = lim.clamp(want_q[j]);
            clamped |= q != want_q[j];
            self.hold_q[j] = q;
            // Rate limit from the previous target (not for policy-driven legs).
            if legs.is_none() || j >= LEG_JOINTS {
                let max_step = MAX_TARGET_SPEED.min(lim.velocity) * dt;
                let stepped = q.clamp(cmd_q[j] - max_step, cmd_q[j] + max_step);
                clamped |= stepped != q;
                q = stepped;
            }
            next_q[j] = q;
            // Velocity clamp.
            let dq = want_dq[j].clamp(-lim.velocity, lim.velocity);
            clamped |= dq != want_dq[j];
            let (kp, kd) = gains[j];
            let kp = kp * ramp;
            // Torque clamp: bound the PD torque by the effort limit.
            let q_out = if kp > 0.0 {
                let room = (lim.effort - kd * (dq - m.dq[j]).abs()).max(0.0) / kp;
                let bounded = q.clamp(m.q[j] - room, m.q[j] + room);
                clamped |= bounded != q;
                bounded
            } else {
                q
            };
            joints.push((q_out, dq, kp, kd));
        }
        self.cmd_q = Some(next_q);
        Output { phase: Phase::Tracking, joints, mode_machine: m.mode_machine, ramp, clamped }
    }
}

/// The Dex3-1 hand: closure 0 (all joints at 0) to 1 (a fist within the
/// limits). Simplification: a straight line between two poses; calibrate on
/// the robot. Left hand; the right hand is mirrored (negated).
pub const DEX3_LEFT_CLOSED: [f64; HAND_MOTORS] = [0.0, 0.7, 1.5, -1.4, -1.6, -1.4, -1.6];
/// Dex3-1 left limits (max), rad.
pub const DEX3_LEFT_MAX: [f64; HAND_MOTORS] = [1.05, 1.05, 1.75, 0.0, 0.0, 0.0, 0.0];
/// Dex3-1 left limits (min), rad.
pub const DEX3_LEFT_MIN: [f64; HAND_MOTORS] = [-1.05, -0.724, 0.0, -1.57, -1.75, -1.57, -1.75];
/// Dex3-1 example gains.
pub const DEX3_KP: f32 = 1.5;
/// Dex3-1 example damping.
pub const DEX3_KD: f32 = 0.1;

/// Hand joint targets for a closure in 0..1 (side 0 left, 1 right), within
/// the hand's limits.
pub fn hand_targets(side: usize, closure: f64) -> [f64; HAND_MOTORS] {
    let c = closure.clamp(0.0, 1.0);
    let sign = if side == 0 { 1.0 } else { -1.0 };
    std::array::from_fn(|k| {
        let (lo, hi) =
            if side == 0 { (DEX3_LEFT_MIN[k], DEX3_LEFT_MAX[k]) } else { (-DEX3_LEFT_MAX[k], -DEX3_LEFT_MIN[k]) };
        (sign * DEX3_LEFT_CLOSED[k] * c).clamp(lo, hi)
    })
}

/// The closure a hand's measured joints show (mean over the joints that move).
pub fn hand_closure(side: usize, q: &[f64]) -> f64 {
    let sign = if side == 0 { 1.0 } else { -1.0 };
    let mut sum = 0.0;
    let mut n = 0.0;
    for (k, &qk) in q.iter().enumerate().take(HAND_MOTORS) {
        let full = sign * DEX3_LEFT_CLOSED[k];
        if full.abs() > 1e-6 {
            sum += (qk / full).clamp(0.0, 1.0);
            n += 1.0;
        }
    }
    if n > 0.0 { sum / n } else { 0.0 }
}

/// The Dex3 mode byte: motor id, status 0x01 (enable), no timeout.
pub fn dex3_mode(id: usize) -> u8 {
    ((id as u8) & 0x0F) | (0x01 << 4)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> [JointLimit; NUM_MOTORS] {
        *cybo_g1::joint_limits()
    }

    fn measured(at: Instant, q: f64) -> Measured {
        Measured { q: [q; NUM_MOTORS], dq: [0.0; NUM_MOTORS], mode_machine: 5, at }
    }

    fn hold(joints: &[usize], q: f64) -> Command {
        Command { joints: joints.to_vec(), points: vec![(0.0, vec![q; joints.len()], vec![])], ..Default::default() }
    }

    #[test]
    fn blind_without_state_damping_without_command() {
        let mut c = Controller::new(ControlSettings::default(), limits());
        let t0 = Instant::now();
        assert_eq!(c.tick(t0, None, None).phase, Phase::Blind);
        let m = measured(t0, 0.0);
        let out = c.tick(t0, Some(&m), None);
        assert_eq!(out.phase, Phase::Waiting);
        assert!(out.joints.iter().all(|j| j.2 == 0.0 && j.3 > 0.0));
        // Stale state: blind again.
        assert_eq!(c.tick(t0 + Duration::from_millis(150), Some(&m), None).phase, Phase::Blind);
        let cmd = out.low_cmd().map(|c| (c.mode_machine, c.crc == c.compute_crc()));
        assert_eq!(cmd, Some((5, true)));
    }

    #[test]
    fn watchdog_damps_after_horizon_plus_100ms() {
        let mut c = Controller::new(ControlSettings::default(), limits());
        let t0 = Instant::now();
        let cmd = hold(&[18], 0.3);
        for ms in [0u64, 50, 99] {
            let now = t0 + Duration::from_millis(ms);
            let m = measured(now, 0.0);
            assert_eq!(c.tick(now, Some(&m), Some((&cmd, t0))).phase, Phase::Tracking, "{ms} ms");
        }
        let now = t0 + Duration::from_millis(101);
        let m = measured(now, 0.0);
        assert_eq!(c.tick(now, Some(&m), Some((&cmd, t0))).phase, Phase::Watchdog);
    }

    /// A controller with a 100 ms stiffness ramp, the start time, the left elbow's index.
    fn ramp_100ms() -> (Controller, Instant, usize) {
        let settings = ControlSettings { ramp: Duration::from_millis(100), ..Default::default() };
        (Controller::new(settings, limits()), Instant::now(), cybo_g1::index("left_elbow_joint").unwrap_or(18))
    }

    #[test]
    fn ramp_rate_limit_and_clamps() {
        let (mut c, t0, elbow) = ramp_100ms();
        // A target far past the upper limit.
        let cmd = Command {
            joints: vec![elbow],
            points: vec![(0.0, vec![10.0], vec![]), (10.0, vec![10.0], vec![])],
            ..Default::default()
        };
        let m = measured(t0, 0.0);
        let first = c.tick(t0, Some(&m), Some((&cmd, t0)));
        assert_eq!(first.ramp, 0.0);
        assert_eq!(first.joints[elbow].2, 0.0, "kp starts at zero");
        assert!(first.clamped);
        // Rate limit: 3 rad/s x 2 ms per tick from the measured pose.
        assert!((first.joints[elbow].0 - 0.006).abs() < 1e-9, "{:?}", first.joints[elbow]);
        let mut last = first;
        for k in 1..=2000u32 {
            let now = t0 + Duration::from_millis(2 * u64::from(k));
            let m = Measured { at: now, ..m };
            last = c.tick(now, Some(&m), Some((&cmd, t0)));
        }
        let lim = cybo_g1::joint_limits()[elbow];
        assert_eq!(last.ramp, 1.0);
        let (kp, kd) = default_gains(elbow);
        // The target never exceeds the limit and the PD torque stays in the effort limit.
        assert!(last.joints[elbow].0 <= lim.upper + 1e-9);
        assert!(kp * (last.joints[elbow].0 - 0.0) <= lim.effort + 1e-9);
        assert_eq!((last.joints[elbow].2, last.joints[elbow].3), (kp, kd));
    }

    #[test]
    fn policy_driven_legs_skip_the_rate_limit_but_keep_the_other_rules() {
        let (mut c, t0, elbow) = ramp_100ms();
        // The command also drives a leg (0) and the elbow; the legs come from the drive.
        let cmd = Command {
            joints: vec![0, elbow],
            points: vec![(0.0, vec![0.9, 0.5], vec![])],
            kp: vec![10.0, 40.0],
            ..Default::default()
        };
        let mut drive = LegDrive { q: [0.0; LEG_JOINTS], kp: [100.0; LEG_JOINTS], kd: [2.0; LEG_JOINTS] };
        drive.q[0] = -0.3;
        drive.q[3] = 99.0; // far past the knee's limit
        drive.kp[5] = 1e6; // past MAX_KP
        let m = measured(t0, 0.0);
        let first = c.tick_with_legs(t0, Some(&m), Some((&cmd, t0)), Some(&drive));
        assert_eq!(first.joints[0].0, -0.3, "the leg jumps to the policy's target (no 3 rad/s limit)");
        assert!((first.joints[elbow].0 - 0.006).abs() < 1e-9, "the arm is still rate limited");
        assert_eq!(first.joints[0].2, 0.0, "the stiffness ramp starts at zero for the legs too");
        let later = t0 + Duration::from_millis(200);
        // (the command re-sent: one point is fresh for the watchdog's 100 ms)
        let out = c.tick_with_legs(later, Some(&Measured { at: later, ..m }), Some((&cmd, later)), Some(&drive));
        assert_eq!((out.joints[0].0, out.joints[0].2, out.joints[0].3), (-0.3, 100.0, 2.0), "the drive's gains");
        let knee = cybo_g1::joint_limits()[3];
        assert!(out.joints[3].0 <= knee.upper + 1e-9, "limit clamp");
        assert!(out.joints[3].2 * out.joints[3].0 <= knee.effort + 1e-9, "torque clamp");
        assert_eq!(out.joints[5].2, MAX_KP, "gains clamped");
        assert!(out.clamped);
        // Without a drive the command's leg target is rate limited again from where it was.
        let next = later + Duration::from_millis(2);
        let out = c.tick(next, Some(&Measured { at: next, ..m }), Some((&cmd, later)));
        assert!((out.joints[0].0 - (-0.3 + 0.006)).abs() < 1e-9, "{:?}", out.joints[0]);
    }

    #[test]
    fn estop_latches_until_reset_and_rearms_from_the_pose() {
        let mut c = Controller::new(ControlSettings::default(), limits());
        let t0 = Instant::now();
        let cmd = hold(&[0], -0.2);
        let m = measured(t0, 0.1);
        assert_eq!(c.tick(t0, Some(&m), Some((&cmd, t0))).phase, Phase::Tracking);
        c.estop();
        assert_eq!(c.tick(t0, Some(&m), Some((&cmd, t0))).phase, Phase::EStop);
        c.reset();
        let out = c.tick(t0, Some(&m), Some((&cmd, t0)));
        assert_eq!(out.phase, Phase::Tracking);
        assert!((out.joints[0].0 - (0.1 - 0.006)).abs() < 1e-9, "starts from the measured pose");
        assert_eq!(out.ramp, 0.0);
    }

    #[test]
    fn trajectories_interpolate() {
        let cmd = Command {
            joints: vec![1],
            points: vec![(0.0, vec![0.0], vec![]), (0.1, vec![1.0], vec![2.0])],
            ..Default::default()
        };
        let (q, v) = cmd.sample(0.05).unwrap_or_default();
        assert!((q[0] - 0.5).abs() < 1e-12 && (v[0] - 1.0).abs() < 1e-12);
        assert_eq!(cmd.sample(1.0).map(|s| s.0), Some(vec![1.0]));
        assert_eq!(cmd.horizon(), Duration::from_millis(100));
    }

    #[test]
    fn arm_sdk_carries_the_weight_and_no_legs() {
        let out = Output {
            phase: Phase::Tracking,
            joints: vec![(0.1, 0.0, 40.0, 1.0); NUM_MOTORS],
            mode_machine: 3,
            ramp: 1.0,
            clamped: false,
        };
        let c = out.arm_sdk(0.5).unwrap_or_default();
        assert_eq!(c.motor_cmd[ARM_SDK_WEIGHT_SLOT].q, 0.5);
        assert_eq!(c.motor_cmd[0].mode, 0);
        assert_eq!(c.motor_cmd[15].mode, 1);
        assert_eq!(c.crc, c.compute_crc());
    }

    #[test]
    fn hands_stay_in_their_limits() {
        for side in 0..2 {
            for c in [0.0, 0.5, 1.0, 7.0] {
                let q = hand_targets(side, c);
                for k in 0..HAND_MOTORS {
                    let (lo, hi) = if side == 0 {
                        (DEX3_LEFT_MIN[k], DEX3_LEFT_MAX[k])
                    } else {
                        (-DEX3_LEFT_MAX[k], -DEX3_LEFT_MIN[k])
                    };
                    assert!(q[k] >= lo && q[k] <= hi);
                }
                assert!((hand_closure(side, &q) - c.clamp(0.0, 1.0)).abs() < 1e-9);
            }
        }
        assert_eq!(dex3_mode(3), 0x13);
    }
}
