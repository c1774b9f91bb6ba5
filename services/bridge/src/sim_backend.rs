//! The `sim` backend: the bridge's wrapper around `cybo-sim`.
//!
//! Lockstep by default: time advances only in `Step`, by exactly `dt`, so an
//! episode runs as fast as the CPU allows and replays bit for bit from its
//! seed. In real-time mode a background loop steps the body at
//! `rate_hz` of wall time with the latest command; a command older than
//! `watchdog_ms` is replaced by "stand still" (base stopped, arms held).
//!
//! Safety lives here and cannot be bypassed: every number of a command is
//! checked (NaN, out of range → `INVALID_ARGUMENT` naming the field), joint
//! targets are clamped to the URDF limits and tracked with velocity limits by
//! the body, base velocities are clamped to the gait's limits, and an
//! e-stop latches zero motion until the next `Reset`.

use std::sync::{Arc, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use cybo_proto::v1 as pb;
use cybo_sim::{BaseCommand, BodyCommand, JointTarget, Sim, SimEvent};
use nalgebra::Isometry3;

pub use crate::wire::{MAX_LINEAR_SPEED, MAX_YAW_RATE};
/// Largest `dt` of one lockstep `Step`, s.
pub const MAX_STEP_SEC: f64 = 1.0;

/// Why a sim request was refused.
#[derive(Debug, thiserror::Error)]
pub enum SimBackendError {
    /// No scene loaded yet.
    #[error("no scene is loaded: call Reset(scene, seed) first")]
    NotReset,
    /// A request field is invalid.
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    /// The scene could not be loaded.
    #[error("scene: {0}")]
    Scene(cybo_sim::SimError),
    /// The simulator refused a command.
    #[error("{0}")]
    Sim(cybo_sim::SimError),
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> SimBackendError {
    SimBackendError::Invalid { field: field.into(), message: message.into() }
}

/// Settings of the `sim` backend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSettings {
    /// Step the body in wall-clock time instead of lockstep.
    pub realtime: bool,
    /// Real-time loop rate, Hz.
    pub rate_hz: f64,
    /// Real-time command watchdog.
    pub watchdog: Duration,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings { realtime: false, rate_hz: 50.0, watchdog: Duration::from_millis(200) }
    }
}

#[derive(Debug)]
struct State {
    sim: Option<Sim>,
    scene: String,
    /// Real time: the latest command and when it arrived.
    latest: Option<(BodyCommand, Instant)>,
    /// Where each entity was when last reported moving (debug log only).
    seen_at: Vec<nalgebra::Vector3<f64>>,
}

/// A free entity that moves this far (m) from where it was last reported is
/// logged at debug level: what a carried object or an arm knocks over.
const MOVED_LOG_M: f64 = 0.02;

/// Debug log of entities that moved since they were last reported.
fn log_moved(sim: &Sim, seen_at: &mut Vec<nalgebra::Vector3<f64>>) {
    if !tracing::enabled!(tracing::Level::DEBUG) {
        return;
    }
    let truth = sim.ground_truth();
    if seen_at.len() != truth.len() {
        *seen_at = truth.iter().map(|e| e.pose.translation.vector).collect();
        return;
    }
    for (e, at) in truth.iter().zip(seen_at.iter_mut()) {
        let now = e.pose.translation.vector;
        if (now - *at).norm() < MOVED_LOG_M {
            continue;
        }
        *at = now;
        let up = e.pose.rotation * nalgebra::Vector3::z();
        tracing::debug!(
            entity = %e.id,
            at = ?[now.x, now.y, now.z],
            tilt_deg = up.z.clamp(-1.0, 1.0).acos().to_degrees(),
            held = e.holder.is_some(),
            t = sim.time(),
            "entity moved"
        );
    }
}

/// Image buffers of observations their receiver is done with, for the
/// next render to write into (see [`Pooled`]): the colour buffers, and the
/// depth and id buffers together (both `u16`, one pixel each).
#[derive(Default)]
struct FramePool {
    bytes: Vec<Vec<u8>>,
    words: Vec<Vec<u16>>,
}

impl std::fmt::Debug for FramePool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FramePool").field("bytes", &self.bytes.len()).field("words", &self.words.len()).finish()
    }
}

/// Buffers of each kind the pool keeps: a lockstep episode has one frame
/// in flight; the rest is freed.
const POOL_FRAMES: usize = 2;

/// A pixel type a [`FramePool`] stacks.
trait PoolPixel: bytemuck::Pod + Send + Sync {
    /// The pool's stack for this type, and how many buffers it keeps.
    fn stack(pool: &mut FramePool) -> (&mut Vec<Vec<Self>>, usize);
}

impl PoolPixel for u8 {
    fn stack(pool: &mut FramePool) -> (&mut Vec<Vec<u8>>, usize) {
        (&mut pool.bytes, POOL_FRAMES)
    }
}

impl PoolPixel for u16 {
    fn stack(pool: &mut FramePool) -> (&mut Vec<Vec<u16>>, usize) {
        (&mut pool.words, 2 * POOL_FRAMES)
    }
}

/// An image buffer that goes back to its backend's pool when the last
/// holder of its bytes drops them: in process, once grounding has read
/// the frame; over the network, once it is sent. The next render then
/// writes into it instead of allocating and zero-filling 2 MB a frame
/// (`Sim::recycle_frame`).
struct Pooled<T: PoolPixel> {
    buf: Vec<T>,
    pool: Weak<Mutex<FramePool>>,
}

impl<T: PoolPixel> AsRef<[u8]> for Pooled<T> {
    fn as_ref(&self) -> &[u8] {
        bytemuck::cast_slice(&self.buf)
    }
}

impl<T: PoolPixel> Drop for Pooled<T> {
    fn drop(&mut self) {
        let Some(pool) = self.pool.upgrade() else { return };
        let mut pool = pool.lock().unwrap_or_else(|p| p.into_inner());
        let (stack, keep) = T::stack(&mut pool);
        if stack.len() < keep {
            stack.push(std::mem::take(&mut self.buf));
        }
    }
}

/// The simulated body behind the bridge.
#[derive(Debug, Clone)]
pub struct SimBackend {
    state: Arc<Mutex<State>>,
    settings: SimSettings,
    /// Buffers of frames already observed (see [`Pooled`]).
    pool: Arc<Mutex<FramePool>>,
}

impl SimBackend {
    pub fn new(settings: SimSettings) -> Self {
        SimBackend {
            state: Arc::new(Mutex::new(State { sim: None, scene: String::new(), latest: None, seen_at: Vec::new() })),
            settings,
            pool: Arc::default(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock leaves a consistent-enough sim;
        // keep serving rather than poisoning every later request.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// `Reset(scene, seed)`: a built-in scene name, or a scene file's TOML.
    pub fn reset(&self, req: &pb::ResetBodyRequest) -> Result<pb::ResetBodyResponse, SimBackendError> {
        let scene = req.scene.trim();
        if scene.is_empty() {
            return Err(invalid("scene", "must name a built-in scene or hold a scene file's TOML"));
        }
        let spec = if scene.contains('\n') || scene.starts_with('[') {
            cybo_sim::SceneSpec::from_toml(scene, "<request>").map_err(SimBackendError::Scene)?
        } else {
            cybo_sim::builtin_scene(scene).map_err(SimBackendError::Scene)?
        };
        let sim = Sim::new(&spec, req.seed).map_err(SimBackendError::Scene)?;
        let resp = pb::ResetBodyResponse {
            scene: spec.scene.name.clone(),
            instruction: sim.instruction().to_owned(),
            stamp: Some(stamp(sim.time())),
        };
        let mut st = self.lock();
        st.scene = spec.scene.name.clone();
        st.sim = Some(sim);
        st.latest = None;
        st.seen_at.clear();
        tracing::info!(scene = %st.scene, seed = req.seed, "sim reset");
        Ok(resp)
    }

    /// `Observe`: the current RGB-D frame (unless `state_only`) and robot state.
    pub fn observe(&self, req: &pb::ObserveRequest) -> Result<pb::Observation, SimBackendError> {
        let mut st = self.lock();
        let sim = st.sim.as_mut().ok_or(SimBackendError::NotReset)?;
        if req.state_only {
            let robot = sim.robot_state();
            let t = sim.time();
            return Ok(pb::Observation { stamp: Some(stamp(t)), frame: None, robot: Some(robot_to_pb(&robot, t)) });
        }
        {
            let mut pool = self.pool.lock().unwrap_or_else(|p| p.into_inner());
            let (rgb, depth, ids) = (pool.bytes.pop(), pool.words.pop(), pool.words.pop());
            drop(pool);
            sim.recycle_frame(cybo_sim::Frame {
                rgb: rgb.unwrap_or_default(),
                depth: depth.unwrap_or_default(),
                ids: ids.unwrap_or_default(),
                ..Default::default()
            });
        }
        let obs = sim.observe();
        Ok(observation_to_pb(obs, &Arc::downgrade(&self.pool)))
    }

    /// `Step(command, dt)`. Lockstep: advance by `dt` following the
    /// command's trajectory points. Real time: store the command for the
    /// background loop.
    pub fn step(&self, req: &pb::StepBodyRequest) -> Result<pb::StepBodyResponse, SimBackendError> {
        let command = req.command.as_ref().ok_or_else(|| invalid("command", "must be set"))?;
        let segments = command_from_pb(command)?;
        let mut st = self.lock();
        if self.settings.realtime {
            let last = segments.into_iter().last().map(|(_, c)| c).unwrap_or_default();
            st.latest = Some((last, Instant::now()));
            let sim = st.sim.as_ref().ok_or(SimBackendError::NotReset)?;
            return Ok(pb::StepBodyResponse { stamp: Some(stamp(sim.time())), events: vec![] });
        }
        if !(req.dt.is_finite() && req.dt > 0.0 && req.dt <= MAX_STEP_SEC) {
            return Err(invalid("dt", format!("must be within (0, {MAX_STEP_SEC}] s, got {}", req.dt)));
        }
        let State { sim, seen_at, .. } = &mut *st;
        let sim = sim.as_mut().ok_or(SimBackendError::NotReset)?;
        let mut events = Vec::new();
        let mut t = 0.0;
        let n = segments.len();
        for (i, (until, cmd)) in segments.into_iter().enumerate() {
            // Each trajectory point holds until the next one's time; the last
            // one holds to the end of the tick.
            let end = if i + 1 == n { req.dt } else { until.clamp(t, req.dt) };
            let h = end - t;
            if h <= 1e-9 {
                continue;
            }
            sim.step(&cmd, h).map_err(SimBackendError::Sim)?;
            events.extend(sim.events().iter().map(event_to_pb));
            t = end;
        }
        if t < req.dt - 1e-9 {
            sim.step(&BodyCommand::stand(), req.dt - t).map_err(SimBackendError::Sim)?;
            events.extend(sim.events().iter().map(event_to_pb));
        }
        log_moved(sim, seen_at);
        if sim.is_estopped() {
            events.push(pb::BodyEvent {
                kind: pb::BodyEventKind::Estop as i32,
                detail: "e-stop latched: motion ignored until Reset".to_owned(),
            });
        }
        Ok(pb::StepBodyResponse { stamp: Some(stamp(sim.time())), events })
    }

    /// `EStop`: zero motion, hold until the next `Reset`.
    pub fn estop(&self, reason: &str) -> Result<(), SimBackendError> {
        let mut st = self.lock();
        let sim = st.sim.as_mut().ok_or(SimBackendError::NotReset)?;
        sim.estop();
        tracing::warn!(reason, "e-stop");
        Ok(())
    }

    /// Brings the body to rest (shutdown): an e-stop when a scene is loaded.
    pub fn safe_stop(&self) {
        let mut st = self.lock();
        if let Some(sim) = st.sim.as_mut() {
            sim.estop();
        }
    }

    /// `GroundTruth`: true state and the scene goal.
    pub fn ground_truth(&self) -> Result<pb::GroundTruthResponse, SimBackendError> {
        let st = self.lock();
        let sim = st.sim.as_ref().ok_or(SimBackendError::NotReset)?;
        let goal = sim.goal_status();
        let objects = sim
            .ground_truth()
            .into_iter()
            .map(|e| pb::TrueObject {
                id: e.id.clone(),
                category: e.category.clone(),
                pose: Some(pose_to_pb(&e.pose)),
                aabb: Some(pb::Aabb { min: Some(vec3(&e.aabb.min)), max: Some(vec3(&e.aabb.max)) }),
                held_by: match e.holder {
                    Some(cybo_sim::Holder::Hand(0)) => "left_hand".to_owned(),
                    Some(cybo_sim::Holder::Hand(_)) => "right_hand".to_owned(),
                    Some(cybo_sim::Holder::Person(_)) => "person".to_owned(),
                    None => String::new(),
                },
            })
            .collect();
        Ok(pb::GroundTruthResponse {
            stamp: Some(stamp(sim.time())),
            objects,
            goal_satisfied: goal.done(),
            goal: goal
                .conditions
                .iter()
                .map(|c| pb::ConditionTruth { condition: condition_text(c), satisfied: c.satisfied })
                .collect(),
        })
    }

    /// The real-time loop: steps the body at `rate_hz` with the latest
    /// command until `stop` is set; a stale command (older than the
    /// watchdog) becomes "stand still".
    pub async fn realtime_loop(self, stop: Arc<std::sync::atomic::AtomicBool>) {
        let period = Duration::from_secs_f64(1.0 / self.settings.rate_hz.max(1.0));
        let mut tick = tokio::time::interval(period);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut tripped = false;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            tick.tick().await;
            let mut st = self.lock();
            let cmd = match &st.latest {
                Some((c, at)) if at.elapsed() <= self.settings.watchdog => {
                    tripped = false;
                    c.clone()
                }
                Some(_) => {
                    if !tripped {
                        tracing::warn!(
                            watchdog_ms = self.settings.watchdog.as_millis() as u64,
                            "command watchdog: standing still"
                        );
                        tripped = true;
                    }
                    BodyCommand::stand()
                }
                None => BodyCommand::stand(),
            };
            if let Some(sim) = st.sim.as_mut()
                && let Err(e) = sim.step(&cmd, period.as_secs_f64())
            {
                tracing::error!(error = %e, "real-time step refused");
            }
        }
    }
}

fn stamp(t: f64) -> pb::Stamp {
    pb::Stamp { nanos: (t * 1e9).round() as i64 }
}

fn vec3(v: &nalgebra::Vector3<f64>) -> pb::Vec3 {
    pb::Vec3 { x: v.x, y: v.y, z: v.z }
}

fn pose_to_pb(p: &Isometry3<f64>) -> pb::Pose {
    let q = p.rotation.quaternion();
    pb::Pose {
        position: Some(vec3(&p.translation.vector)),
        orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
    }
}

fn condition_text(c: &cybo_sim::ConditionStatus) -> String {
    let args: Vec<String> = c.args.iter().map(|(role, ids)| format!("{role}={}", ids.join("|"))).collect();
    format!("{}({})", c.key, args.join(", "))
}

/// `v` as the bytes the wire carries, without a copy, going back to `pool`
/// (while it lives) when dropped.
fn pooled_bytes<T: PoolPixel>(v: Vec<T>, pool: &Weak<Mutex<FramePool>>) -> bytes::Bytes {
    bytes::Bytes::from_owner(Pooled { buf: v, pool: pool.clone() })
}

/// `v` as little-endian bytes: on a little-endian host the pixels
/// themselves, without a copy (a frame's depth and ids are 1.2 MB).
fn u16_bytes(v: Vec<u16>, pool: &Weak<Mutex<FramePool>>) -> bytes::Bytes {
    if cfg!(target_endian = "little") {
        pooled_bytes(v, pool)
    } else {
        v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>().into()
    }
}

fn robot_to_pb(r: &cybo_sim::RobotObservation, t: f64) -> pb::RobotState {
    let joints = cybo_g1::JOINT_NAMES
        .iter()
        .enumerate()
        .map(|(i, name)| pb::JointState { name: (*name).to_owned(), position: r.q[i], velocity: r.dq[i], effort: 0.0 })
        .collect();
    let hands = r
        .hands
        .iter()
        .enumerate()
        .map(|(i, h)| pb::HandState {
            side: if i == 0 { pb::HandSide::Left } else { pb::HandSide::Right } as i32,
            pose: Some(pose_to_pb(&h.pose)),
            closure: h.closure,
            has_object: h.holding.is_some(),
        })
        .collect();
    let q = r.base_pose.rotation.quaternion();
    pb::RobotState {
        stamp: Some(stamp(t)),
        joints,
        base_pose: Some(pose_to_pb(&r.base_pose)),
        base_velocity: Some(pb::Twist2 { vx: r.base_velocity[0], vy: r.base_velocity[1], wz: r.base_velocity[2] }),
        hands,
        imu: Some(pb::ImuState {
            orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
            gyroscope: Some(pb::Vec3 { x: 0.0, y: 0.0, z: r.base_velocity[2] }),
            accelerometer: Some(pb::Vec3 { x: 0.0, y: 0.0, z: 9.81 }),
        }),
        head_pitch: r.camera_pitch,
    }
}

/// The simulator's observation as the wire observation (the image buffers
/// move; depth and ids are little-endian bytes). Each image's buffer goes
/// back to `pool` when its bytes are dropped.
fn observation_to_pb(obs: cybo_sim::Observation, pool: &Weak<Mutex<FramePool>>) -> pb::Observation {
    let f = obs.frame;
    let i = &obs.camera.intrinsics;
    let (width, height) = (f.width, f.height);
    let image =
        |encoding: pb::ImageEncoding, data: bytes::Bytes| pb::Image { width, height, encoding: encoding as i32, data };
    let frame = pb::RgbdFrame {
        stamp: Some(stamp(obs.stamp)),
        intrinsics: Some(pb::CameraIntrinsics {
            width: i.width,
            height: i.height,
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
        }),
        camera_pose: Some(pose_to_pb(&obs.camera.pose)),
        rgb: Some(image(pb::ImageEncoding::Rgb8, pooled_bytes(f.rgb, pool))),
        depth: Some(image(pb::ImageEncoding::DepthU16Mm, u16_bytes(f.depth, pool))),
        instance_ids: Some(image(pb::ImageEncoding::InstanceU16, u16_bytes(f.ids, pool))),
        labels: obs
            .labels
            .iter()
            .map(|l| pb::InstanceLabel {
                id: u32::from(l.instance),
                category: l.category.clone(),
                phrases: l.phrases.clone(),
            })
            .collect(),
    };
    pb::Observation {
        stamp: Some(stamp(obs.stamp)),
        frame: Some(frame),
        robot: Some(robot_to_pb(&obs.robot, obs.stamp)),
    }
}

fn event_to_pb(e: &SimEvent) -> pb::BodyEvent {
    let hand = |h: &usize| if *h == 0 { "left_hand" } else { "right_hand" };
    let (kind, detail) = match e {
        SimEvent::Grasped { hand: h, object } => (pb::BodyEventKind::Grasped, format!("{} grasped {object}", hand(h))),
        SimEvent::GraspFailed { hand: h, object } => (
            pb::BodyEventKind::GraspFailed,
            match object {
                Some(o) => format!("{} failed to grasp {o}", hand(h)),
                None => format!("{} closed on nothing", hand(h)),
            },
        ),
        SimEvent::Released { hand: h, object } => {
            (pb::BodyEventKind::Released, format!("{} released {object}", hand(h)))
        }
        SimEvent::HandedOver { object, person } => (pb::BodyEventKind::HandedOver, format!("{person} took {object}")),
        SimEvent::Collision { with } => (pb::BodyEventKind::Collision, format!("base stopped by {with}")),
    };
    pb::BodyEvent { kind: kind as i32, detail }
}

/// Converts a wire command into the body's commands, one per trajectory
/// point: `(time the point holds until, command)`. Every number is checked
/// ([`crate::wire::check`]); errors name the field (`command.base.velocity.vx`,
/// `command.joints.points[1].positions[3]`, ...).
pub fn command_from_pb(c: &pb::BodyCommand) -> Result<Vec<(f64, BodyCommand)>, SimBackendError> {
    let k = crate::wire::check(c, None).map_err(|e| invalid(e.field, e.message))?;
    let base_cmd = BodyCommand {
        base: k.base.map(|([vx, vy, wz], gait_id)| BaseCommand { vx, vy, wz, gait_id }),
        hand_closure: k.hands,
        camera_pitch: k.head_pitch,
        ..BodyCommand::default()
    };
    if c.joints.is_none() {
        return Ok(vec![(0.0, base_cmd)]);
    }
    // Point k holds from its time until point k+1's time.
    let ends = k.points.iter().skip(1).map(|p| p.0).chain(std::iter::once(f64::INFINITY));
    Ok(k.points
        .iter()
        .zip(ends)
        .map(|((_, q, _), until)| {
            let joint_targets =
                k.joints.iter().zip(q).map(|(&index, &position)| JointTarget { index, position }).collect();
            (until, BodyCommand { joint_targets, ..base_cmd.clone() })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn u16_images_go_out_little_endian() {
        let b = u16_bytes(vec![0x0102, 0xFFFE, 0, 1000], &Weak::new());
        assert_eq!(&b[..], &[0x02, 0x01, 0xFE, 0xFF, 0, 0, 0xE8, 0x03]);
    }

    fn traj(names: &[&str], points: &[(f64, Vec<f64>)]) -> pb::BodyCommand {
        pb::BodyCommand {
            joints: Some(pb::JointTrajectory {
                joint_names: names.iter().map(|s| (*s).to_owned()).collect(),
                points: points
                    .iter()
                    .map(|(t, p)| pb::JointTrajectoryPoint {
                        time_from_start: *t,
                        positions: p.clone(),
                        velocities: vec![],
                    })
                    .collect(),
                kp: vec![],
                kd: vec![],
            }),
            ..Default::default()
        }
    }

    fn field(e: SimBackendError) -> String {
        match e {
            SimBackendError::Invalid { field, .. } => field,
            other => format!("{other}"),
        }
    }

    #[test]
    fn bad_numbers_name_their_field() {
        let mut c = pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: f64::NAN, vy: 0.0, wz: 0.0 }), gait_id: 0 }),
            ..Default::default()
        };
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.base.velocity.vx"));
        c.base = Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: 0.1, vy: 9.0, wz: 0.0 }), gait_id: 0 });
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.base.velocity.vy"));
        c.base = Some(pb::BaseCommand { velocity: None, gait_id: 12 });
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.base.gait_id"));
        let c = traj(&["right_elbow_joint", "nope"], &[(0.0, vec![0.1, 0.2])]);
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.joints.joint_names[1]"));
        let c = traj(&["right_elbow_joint"], &[(0.0, vec![0.1]), (0.05, vec![f64::INFINITY])]);
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.joints.points[1].positions[0]"));
        let c = traj(&["right_elbow_joint"], &[(0.05, vec![0.1]), (0.05, vec![0.2])]);
        assert_eq!(
            command_from_pb(&c).map_err(field).err().as_deref(),
            Some("command.joints.points[1].time_from_start")
        );
        let c = pb::BodyCommand { hands: vec![pb::HandCommand { side: 2, closure: 1.5 }], ..Default::default() };
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.hands[0].closure"));
    }

    #[test]
    fn trajectory_points_hold_until_the_next() {
        let c = traj(&["right_elbow_joint"], &[(0.0, vec![0.1]), (0.05, vec![0.2])]);
        let segs = command_from_pb(&c).map_err(field).unwrap_or_default();
        assert_eq!(segs.len(), 2);
        assert!((segs[0].0 - 0.05).abs() < 1e-12);
        assert!(segs[1].0.is_infinite());
        assert_eq!(segs[1].1.joint_targets[0].position, 0.2);
    }

    /// An observation's image buffers, once dropped, are what the next
    /// frame is rendered into, and that frame is the one a backend that
    /// never reuses a buffer sends.
    #[test]
    fn dropped_frames_are_rendered_into_again_with_the_same_pixels() {
        let reset = pb::ResetBodyRequest { scene: "tidy-desk".into(), seed: 2 };
        let (a, b) = (SimBackend::new(SimSettings::default()), SimBackend::new(SimSettings::default()));
        for backend in [&a, &b] {
            if let Err(e) = backend.reset(&reset) {
                panic!("reset: {e}");
            }
        }
        let images = |o: &pb::Observation| {
            let f = o.frame.clone().unwrap_or_default();
            [f.rgb, f.depth, f.instance_ids].map(|i| i.unwrap_or_default().data)
        };
        let (mut kept, mut sent_by_b) = (Vec::new(), Vec::new());
        for k in 0..4 {
            let (oa, ob) = match (a.observe(&pb::ObserveRequest::default()), b.observe(&pb::ObserveRequest::default()))
            {
                (Ok(oa), Ok(ob)) => (oa, ob),
                (ra, rb) => panic!("observe {k}: {:?} {:?}", ra.err(), rb.err()),
            };
            let (ia, ib) = (images(&oa), images(&ob));
            assert_eq!(ia, ib, "frame {k}");
            let at: Vec<usize> = ia.iter().map(|d| d.as_ptr() as usize).collect();
            if k > 0 {
                // the previous frame's buffers, depth and ids in either order
                let mut was: Vec<usize> = kept.clone();
                let mut now = at.clone();
                was[1..].sort_unstable();
                now[1..].sort_unstable();
                assert_eq!(now, was, "frame {k} went into the buffers of frame {}", k - 1);
            }
            kept = at;
            // `b` keeps every frame it sent, so it always renders afresh
            sent_by_b.push(ob);
            drop((oa, ia));
            for backend in [&a, &b] {
                if let Err(e) =
                    backend.step(&pb::StepBodyRequest { command: Some(pb::BodyCommand::default()), dt: 0.1 })
                {
                    panic!("step: {e}");
                }
            }
        }
    }

    #[test]
    fn lockstep_reset_observe_step_ground_truth() {
        let b = SimBackend::new(SimSettings::default());
        assert!(matches!(b.observe(&pb::ObserveRequest::default()), Err(SimBackendError::NotReset)));
        let r = b.reset(&pb::ResetBodyRequest { scene: "grasp-bottle".into(), seed: 3 }).map_err(|e| e.to_string());
        let r = match r {
            Ok(r) => r,
            Err(e) => panic!("reset: {e}"),
        };
        assert!(!r.instruction.is_empty());
        let obs = b.observe(&pb::ObserveRequest::default()).map_err(|e| e.to_string());
        let obs = match obs {
            Ok(o) => o,
            Err(e) => panic!("observe: {e}"),
        };
        let frame = obs.frame.unwrap_or_default();
        let i = frame.intrinsics.unwrap_or_default();
        let depth = frame.depth.unwrap_or_default();
        assert_eq!(depth.data.len() as u32, i.width * i.height * 2);
        assert_eq!(obs.robot.unwrap_or_default().joints.len(), 29);
        let cmd = pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: 0.2, vy: 0.0, wz: 0.0 }), gait_id: 0 }),
            ..Default::default()
        };
        let s = b.step(&pb::StepBodyRequest { command: Some(cmd), dt: 0.1 }).map_err(|e| e.to_string());
        let s = match s {
            Ok(s) => s,
            Err(e) => panic!("step: {e}"),
        };
        assert_eq!(s.stamp.map(|s| s.nanos), Some(100_000_000));
        let gt = b.ground_truth().map_err(|e| e.to_string());
        let gt = match gt {
            Ok(g) => g,
            Err(e) => panic!("ground truth: {e}"),
        };
        assert!(!gt.goal.is_empty());
        assert!(!gt.goal_satisfied, "the goal holds at the start");
        let bad = b.step(&pb::StepBodyRequest { command: Some(pb::BodyCommand::default()), dt: 0.0 });
        assert_eq!(bad.map_err(field).err().as_deref(), Some("dt"));
    }

    #[tokio::test]
    async fn realtime_watchdog_stops_the_base_without_fresh_commands() {
        let settings = SimSettings { realtime: true, rate_hz: 50.0, watchdog: Duration::from_millis(100) };
        let b = SimBackend::new(settings);
        if let Err(e) = b.reset(&pb::ResetBodyRequest { scene: "fetch-bottle".into(), seed: 2 }) {
            panic!("reset: {e}");
        }
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let task = tokio::spawn(b.clone().realtime_loop(stop.clone()));
        let x = |b: &SimBackend| {
            b.observe(&pb::ObserveRequest { state_only: true })
                .ok()
                .and_then(|o| o.robot)
                .and_then(|r| r.base_pose)
                .and_then(|p| p.position)
                .map(|p| (p.x, p.y))
                .unwrap_or_default()
        };
        let start = x(&b);
        let walk = pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: 0.4, vy: 0.0, wz: 0.0 }), gait_id: 0 }),
            ..Default::default()
        };
        // One command, never refreshed: the body moves, then the watchdog
        // stands it still.
        assert!(b.step(&pb::StepBodyRequest { command: Some(walk), dt: 0.0 }).is_ok());
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let a = x(&b);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let c = x(&b);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = task.await;
        let moved = (a.0 - start.0).hypot(a.1 - start.1);
        let drift = (c.0 - a.0).hypot(c.1 - a.1);
        assert!(moved > 0.005, "the command moved the base: {moved} m");
        assert!(drift < 0.005, "the watchdog stopped it: {drift} m in 0.3 s");
    }
}
