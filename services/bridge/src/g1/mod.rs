//! The `g1` backend: a Unitree G1 over DDS (rustdds, interoperating with the
//! robot's CycloneDDS).
//!
//! - subscribes `rt/lowstate` (joints in the 29-DoF order, the pelvis IMU,
//!   `mode_machine`) and `rt/dex3/{left,right}/state`;
//! - a 500 Hz thread turns the latest accepted command into the next 2 ms
//!   command through [`control::Controller`] (all safety rules are there)
//!   and publishes it: `rt/lowcmd` in `low` mode, `rt/arm_sdk` (waist and
//!   arms, with the blend weight) in `loco` mode; `rt/dex3/*/cmd` at 50 Hz;
//!   every `LowCmd_` echoes `mode_machine` and carries the checksum over the
//!   C layout ([`msg::LowCmd::seal`]);
//! - `loco` mode walks with Unitree's controller through the `sport` RPC
//!   (velocity `{"velocity":[vx,vy,omega],"duration":s}`, FSM ids); `low`
//!   mode first releases the built-in controller through `motion_switcher`
//!   (CheckMode, then ReleaseMode until the mode name is empty) and publishes
//!   nothing on `rt/lowcmd` before that; its legs follow the pretrained
//!   walking policy at 50 Hz ([`walk`]), on the latest base command.
//!
//! gRPC mapping: `Observe` = the latest state (and a camera frame when a
//! [`CameraSource`] is configured); `Step` = replace the command (`dt` is
//! ignored: real time); `EStop` = damping latched until `Reset` (in `loco`
//! also FSM Damp); `Reset` (empty `scene`) = clear the e-stop and re-arm
//! with the startup ramp from the measured pose.
//!
//! Simplified, said here and in `docs/real-robot.md`: no odometry (the base
//! pose is the IMU's orientation at the standing height over the origin,
//! the base velocity is the last commanded one), hand closure is read from
//! the hand joints only (`has_object` is always false), one target-speed
//! limit for every joint.

pub mod control;
pub mod dds;
pub mod msg;
pub mod walk;

use std::collections::VecDeque;
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use cybo_locomotion::gait::GaitId;
use cybo_proto::v1 as pb;
use cybo_runtime::config::{BridgeConfig, G1Mode};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use crate::camera::CameraSource;
use control::{Command, ControlSettings, Controller, LegDrive, Measured, Phase};
use dds::{BodyLink, DdsError, Participant, RpcClient};
use msg::{HAND_MOTORS, HandCmd, HandState, LowState, MotorCmd};

/// Control period (500 Hz).
pub const PERIOD: Duration = Duration::from_millis(2);
/// Hand commands go out every this many control ticks (50 Hz).
pub const HAND_EVERY: u64 = 10;
/// Largest |vx| sent to Unitree's walking (`loco`) or the walking policy
/// (`low`), m/s (conservative).
pub const LOCO_MAX_VX: f64 = 1.0;
/// Largest |vy| sent to either walking, m/s.
pub const LOCO_MAX_VY: f64 = 0.5;
/// Largest |wz| sent to either walking, rad/s.
pub const LOCO_MAX_WZ: f64 = 1.0;
/// How long an RPC that must be confirmed waits for its answer.
pub const RPC_TIMEOUT: Duration = Duration::from_millis(1000);
/// Publish instants kept for the jitter measurement.
pub const PUBLISH_LOG: usize = 20_000;

/// `sport` API ids (Unitree's G1 `LocoClient`).
pub mod sport {
    /// GET the FSM id.
    pub const GET_FSM_ID: i64 = 7001;
    /// SET the FSM id, `{"data": id}`.
    pub const SET_FSM_ID: i64 = 7101;
    /// SET the velocity, `{"velocity": [vx, vy, omega], "duration": s}`.
    pub const SET_VELOCITY: i64 = 7105;
    /// FSM id: damping.
    pub const FSM_DAMP: i64 = 1;
}

/// `motion_switcher` API ids.
pub mod switcher {
    /// CheckMode: `{"form": .., "name": ..}`.
    pub const CHECK_MODE: i64 = 1001;
    /// ReleaseMode.
    pub const RELEASE_MODE: i64 = 1003;
    /// ReleaseMode attempts before giving up.
    pub const MAX_RELEASES: usize = 10;
}

/// Why a `g1` request was refused.
#[derive(Debug, thiserror::Error)]
pub enum G1Error {
    /// A request or config field is invalid.
    #[error("{field}: {message}")]
    Invalid {
        /// The field path.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The robot cannot be seen or reached (no state, RPC silent).
    #[error("{0}")]
    Unavailable(String),
    /// The request does not fit the backend's state.
    #[error("{0}")]
    NotReady(String),
    /// DDS failed.
    #[error(transparent)]
    Dds(#[from] DdsError),
    /// The camera failed.
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
}

/// How far ahead a trajectory may reach, s.
const MAX_TRAJECTORY_SEC: f64 = 10.0;

fn invalid(field: impl Into<String>, message: impl Into<String>) -> G1Error {
    G1Error::Invalid { field: field.into(), message: message.into() }
}

/// Settings of the `g1` backend.
#[derive(Debug, Clone, PartialEq)]
pub struct G1Settings {
    /// DDS domain.
    pub domain: u16,
    /// Addresses of the interfaces DDS may use (empty: all).
    pub interfaces: Vec<IpAddr>,
    /// `loco` or `low`.
    pub mode: G1Mode,
    /// The controller's timing.
    pub control: ControlSettings,
    /// `low` mode's walking policy.
    pub policy: walk::PolicyFile,
}

impl G1Settings {
    /// From the `[bridge]` section; the interface name is resolved to its
    /// IPv4 addresses.
    pub fn from_config(c: &BridgeConfig) -> Result<Self, G1Error> {
        if c.dds_domain > 232 {
            return Err(invalid("bridge.dds_domain", format!("{} is not a DDS domain id (0..=232)", c.dds_domain)));
        }
        for (field, v) in
            [("bridge.g1_watchdog_ms", c.g1_watchdog_ms), ("bridge.g1_lowstate_timeout_ms", c.g1_lowstate_timeout_ms)]
        {
            if v == 0 || v > 1000 {
                return Err(invalid(field, format!("{v} must be within 1..=1000 ms")));
            }
        }
        if c.g1_ramp_ms > 10_000 {
            return Err(invalid("bridge.g1_ramp_ms", format!("{} must be at most 10000 ms", c.g1_ramp_ms)));
        }
        let policy = match c.g1_policy.as_str() {
            "" => walk::PolicyFile::Pretrained,
            path => walk::PolicyFile::read(std::path::Path::new(path))
                .map_err(|message| invalid("bridge.g1_policy", format!("{path}: {message}")))?,
        };
        Ok(G1Settings {
            domain: c.dds_domain,
            interfaces: resolve_interface(&c.dds_interface)?,
            mode: c.g1_mode,
            control: ControlSettings {
                watchdog: Duration::from_millis(c.g1_watchdog_ms),
                lowstate_timeout: Duration::from_millis(c.g1_lowstate_timeout_ms),
                ramp: Duration::from_millis(c.g1_ramp_ms),
                period: PERIOD,
            },
            policy,
        })
    }
}

/// `bridge.dds_interface` → addresses: empty = all; an IP address as is;
/// otherwise an interface name with its IPv4 addresses.
pub fn resolve_interface(name: &str) -> Result<Vec<IpAddr>, G1Error> {
    let name = name.trim();
    if name.is_empty() {
        return Ok(vec![]);
    }
    if let Ok(ip) = name.parse::<IpAddr>() {
        return Ok(vec![ip]);
    }
    let interfaces = netdev::get_interfaces();
    let Some(iface) = interfaces.iter().find(|i| i.name == name) else {
        let known: Vec<&str> = interfaces.iter().map(|i| i.name.as_str()).collect();
        return Err(invalid(
            "bridge.dds_interface",
            format!("no interface named {name:?} (have: {})", known.join(", ")),
        ));
    };
    let addrs: Vec<IpAddr> = iface.ipv4.iter().map(|n| IpAddr::V4(n.addr())).collect();
    if addrs.is_empty() {
        return Err(invalid("bridge.dds_interface", format!("interface {name:?} has no IPv4 address")));
    }
    Ok(addrs)
}

#[derive(Debug)]
struct Shared {
    state: Option<(LowState, Instant)>,
    hands: [Option<(HandState, Instant)>; 2],
    command: Option<(Command, Instant)>,
    controller: Controller,
    /// `low`: the built-in controller is released; `loco`: always true.
    released: bool,
    phase: Phase,
    /// Body events since the last `Step`.
    events: Vec<pb::BodyEvent>,
    arm_weight: f64,
    /// The base velocity in force, as the state reports it (`loco`: the last
    /// sent; `low`: the latest command's, zero without one).
    base: [f64; 3],
    /// `low`: the walking policy that drives the legs.
    walker: Option<walk::Walker>,
    published: VecDeque<Instant>,
    published_total: u64,
    lowstate_crc_mismatches: u64,
}

#[derive(Debug)]
struct Inner {
    settings: G1Settings,
    shared: Mutex<Shared>,
    sport: Mutex<RpcClient>,
    switcher: Mutex<RpcClient>,
    camera: Mutex<Option<Box<dyn CameraSource>>>,
    stop: AtomicBool,
    started: Instant,
    // Kept alive for the endpoints' sake.
    _participant: Participant,
}

/// The real G1 behind the bridge.
#[derive(Debug, Clone)]
pub struct G1Backend {
    inner: Arc<Inner>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl G1Backend {
    /// Joins the DDS domain, creates every endpoint and starts the 500 Hz
    /// loop (and, in `low` mode, the motion_switcher release).
    pub fn start(settings: G1Settings, camera: Option<Box<dyn CameraSource>>) -> Result<Self, G1Error> {
        let participant = Participant::new(settings.domain, &settings.interfaces)?;
        let link = BodyLink::new(&participant)?;
        let sport = participant.rpc("sport")?;
        let switcher = participant.rpc("motion_switcher")?;
        let walker = match settings.mode {
            G1Mode::Low => Some(
                walk::Walker::from_file(&settings.policy)
                    .map_err(|e| G1Error::Unavailable(format!("cannot load the walking policy for low mode: {e}")))?,
            ),
            G1Mode::Loco => None,
        };
        let shared = Shared {
            state: None,
            hands: [None, None],
            command: None,
            controller: Controller::new(settings.control, *cybo_g1::joint_limits()),
            released: settings.mode == G1Mode::Loco,
            phase: Phase::Blind,
            events: vec![],
            arm_weight: 0.0,
            base: [0.0; 3],
            walker,
            published: VecDeque::with_capacity(PUBLISH_LOG),
            published_total: 0,
            lowstate_crc_mismatches: 0,
        };
        let inner = Arc::new(Inner {
            settings,
            shared: Mutex::new(shared),
            sport: Mutex::new(sport),
            switcher: Mutex::new(switcher),
            camera: Mutex::new(camera),
            stop: AtomicBool::new(false),
            started: Instant::now(),
            _participant: participant,
        });
        let backend = G1Backend { inner };
        let b = backend.clone();
        std::thread::Builder::new()
            .name("g1-control".to_owned())
            .spawn(move || b.control_loop(link))
            .map_err(|e| G1Error::Unavailable(format!("cannot start the control thread: {e}")))?;
        if backend.inner.settings.mode == G1Mode::Low {
            let b = backend.clone();
            std::thread::Builder::new()
                .name("g1-release".to_owned())
                .spawn(move || b.release_loop())
                .map_err(|e| G1Error::Unavailable(format!("cannot start the release thread: {e}")))?;
        }
        tracing::info!(
            domain = backend.inner.settings.domain,
            mode = backend.inner.settings.mode.as_str(),
            interfaces = ?backend.inner.settings.interfaces,
            "g1 backend started"
        );
        Ok(backend)
    }

    /// The mode.
    pub fn mode(&self) -> G1Mode {
        self.inner.settings.mode
    }

    /// Stops the loops (after [`G1Backend::safe_stop`]).
    pub fn shutdown(&self) {
        self.inner.stop.store(true, Ordering::Relaxed);
    }

    /// How many commands the loop has published (`rt/lowcmd` or `rt/arm_sdk`).
    pub fn published(&self) -> u64 {
        lock(&self.inner.shared).published_total
    }

    /// The instants of the latest published commands (at most [`PUBLISH_LOG`]).
    pub fn publish_times(&self) -> Vec<Instant> {
        lock(&self.inner.shared).published.iter().copied().collect()
    }

    /// How many `rt/lowstate` samples carried a wrong crc.
    pub fn lowstate_crc_mismatches(&self) -> u64 {
        lock(&self.inner.shared).lowstate_crc_mismatches
    }

    /// Whether `low` mode's release is done (always true in `loco`).
    pub fn released(&self) -> bool {
        lock(&self.inner.shared).released
    }

    fn stamp(&self, at: Instant) -> pb::Stamp {
        let d = at.saturating_duration_since(self.inner.started);
        pb::Stamp { nanos: i64::try_from(d.as_nanos()).unwrap_or(i64::MAX) }
    }

    fn now_stamp(&self) -> pb::Stamp {
        self.stamp(Instant::now())
    }

    /// `low` mode: CheckMode, ReleaseMode until the mode name is empty;
    /// retried until it works or the backend stops.
    fn release_loop(self) {
        while !self.inner.stop.load(Ordering::Relaxed) {
            match self.release_once() {
                Ok(()) => {
                    lock(&self.inner.shared).released = true;
                    tracing::info!("motion_switcher released the built-in controller");
                    return;
                }
                Err(e) => {
                    tracing::warn!(error = %e, "motion_switcher release failed, retrying");
                    std::thread::sleep(Duration::from_millis(500));
                }
            }
        }
    }

    fn release_once(&self) -> Result<(), G1Error> {
        let mut sw = lock(&self.inner.switcher);
        for _ in 0..switcher::MAX_RELEASES {
            let data = sw.call(switcher::CHECK_MODE, "{}", RPC_TIMEOUT)?;
            let name = serde_json::from_str::<serde_json::Value>(&data)
                .ok()
                .and_then(|v| v.get("name").and_then(|n| n.as_str()).map(str::to_owned))
                .unwrap_or_default();
            if name.is_empty() {
                return Ok(());
            }
            tracing::info!(mode = %name, "releasing the built-in controller");
            sw.call(switcher::RELEASE_MODE, "{}", RPC_TIMEOUT)?;
            std::thread::sleep(Duration::from_millis(100));
        }
        Err(G1Error::Unavailable(format!(
            "motion_switcher still reports a mode after {} ReleaseMode calls",
            switcher::MAX_RELEASES
        )))
    }

    /// The 500 Hz loop: read state, decide, publish.
    fn control_loop(self, mut link: BodyLink) {
        let mut next = Instant::now() + PERIOD;
        let mut tick: u64 = 0;
        let mut was_phase = Phase::Blind;
        while !self.inner.stop.load(Ordering::Relaxed) {
            let now = Instant::now();
            let state = BodyLink::latest(&mut link.low_state);
            let hands = [BodyLink::latest(&mut link.hand_state[0]), BodyLink::latest(&mut link.hand_state[1])];
            let mut sh = lock(&self.inner.shared);
            if let Some(s) = state {
                // The real robot fills the crc; Unitree's simulator leaves it
                // zero. A mismatch is logged (once), the state still used.
                if s.crc != s.compute_crc() {
                    if sh.lowstate_crc_mismatches == 0 {
                        tracing::warn!(
                            tick = s.tick,
                            "rt/lowstate crc mismatch (expected from a simulator, not from a robot)"
                        );
                    }
                    sh.lowstate_crc_mismatches += 1;
                }
                sh.state = Some((s, now));
            }
            for (slot, h) in hands.into_iter().enumerate() {
                if let Some(h) = h {
                    sh.hands[slot] = Some((h, now));
                }
            }
            let measured = sh.state.as_ref().map(|(s, at)| Measured::from_lowstate(s, *at));
            let legs = walk_legs(&mut sh);
            let Shared { controller, command, .. } = &mut *sh;
            let out = controller.tick_with_legs(
                now,
                measured.as_ref(),
                command.as_ref().map(|(c, at)| (c, *at)),
                legs.as_ref(),
            );
            sh.phase = out.phase;
            if out.phase != was_phase {
                match out.phase {
                    Phase::Watchdog => {
                        tracing::warn!("g1 watchdog: no fresh command, damping");
                        sh.events.push(pb::BodyEvent {
                            kind: pb::BodyEventKind::Watchdog as i32,
                            detail: "no fresh command: damping".to_owned(),
                        });
                    }
                    Phase::Blind if was_phase != Phase::Blind => {
                        tracing::error!("rt/lowstate lost: publishing no motion");
                    }
                    _ => {}
                }
            }
            if out.clamped
                && out.phase == Phase::Tracking
                && !sh.events.iter().any(|e| e.kind == pb::BodyEventKind::Clamped as i32)
            {
                sh.events.push(pb::BodyEvent {
                    kind: pb::BodyEventKind::Clamped as i32,
                    detail: "joint targets clamped (limits, rate or torque)".to_owned(),
                });
            }
            let mode = self.inner.settings.mode;
            let mut sent = false;
            match mode {
                G1Mode::Low if sh.released => {
                    if let Some(cmd) = out.low_cmd() {
                        sent = dds::write(&link.low_cmd, dds::topics::LOW_CMD, cmd).is_ok();
                    }
                }
                G1Mode::Low => {}
                G1Mode::Loco => {
                    let rate = control::ARM_SDK_WEIGHT_RATE * PERIOD.as_secs_f64();
                    let target = if out.phase == Phase::Tracking { 1.0 } else { 0.0 };
                    let w = if out.phase == Phase::EStop {
                        0.0
                    } else if sh.arm_weight < target {
                        (sh.arm_weight + rate).min(target)
                    } else {
                        (sh.arm_weight - rate).max(target)
                    };
                    // Publish while the overlay holds any weight (and once at 0).
                    if (w > 0.0 || sh.arm_weight > 0.0)
                        && let Some(cmd) = out.arm_sdk(w)
                    {
                        sent = dds::write(&link.arm_sdk, dds::topics::ARM_SDK, cmd).is_ok();
                    }
                    sh.arm_weight = w;
                    if out.phase == Phase::Watchdog && was_phase == Phase::Tracking {
                        sh.base = [0.0; 3];
                        drop(sh);
                        self.send_velocity([0.0; 3], 0.5);
                        sh = lock(&self.inner.shared);
                    }
                }
            }
            if sent {
                if sh.published.len() == PUBLISH_LOG {
                    sh.published.pop_front();
                }
                sh.published.push_back(now);
                sh.published_total += 1;
            }
            if tick.is_multiple_of(HAND_EVERY) && out.phase != Phase::Blind && sh.released {
                let closures = sh.command.as_ref().map(|(c, _)| c.hands).unwrap_or([None, None]);
                let damp = out.phase.damps();
                drop(sh);
                for (side, closure) in closures.into_iter().enumerate() {
                    if damp || closure.is_some() {
                        let cmd = hand_cmd(side, closure.unwrap_or(0.0), damp);
                        let _ = dds::write(&link.hand_cmd[side], dds::topics::HAND_CMD[side], cmd);
                    }
                }
            } else {
                drop(sh);
            }
            was_phase = out.phase;
            tick += 1;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
                next += PERIOD;
            } else {
                // Overran: start again from now rather than bursting.
                next = now + PERIOD;
            }
        }
    }

    fn send_velocity(&self, v: [f64; 3], duration: f64) {
        let p = serde_json::json!({ "velocity": v, "duration": duration }).to_string();
        if let Err(e) = lock(&self.inner.sport).send(sport::SET_VELOCITY, &p) {
            tracing::error!(error = %e, "sport velocity not sent");
        }
    }

    /// `Reset`: the scene must be empty (a real robot loads no scene);
    /// clears the e-stop and re-arms with the ramp; `loco` checks that
    /// `sport` answers.
    pub fn reset(&self, req: &pb::ResetBodyRequest) -> Result<pb::ResetBodyResponse, G1Error> {
        if !req.scene.trim().is_empty() {
            return Err(invalid("scene", "the g1 backend drives a real robot and loads no scene: send it empty"));
        }
        {
            let mut sh = lock(&self.inner.shared);
            sh.controller.reset();
            sh.command = None;
            sh.events.clear();
        }
        if self.inner.settings.mode == G1Mode::Loco {
            let data = lock(&self.inner.sport)
                .call(sport::GET_FSM_ID, "{}", RPC_TIMEOUT)
                .map_err(|e| G1Error::Unavailable(format!("sport does not answer: {e}")))?;
            tracing::info!(fsm = %data, "g1 reset (loco)");
        } else {
            tracing::info!(released = self.released(), "g1 reset (low)");
        }
        Ok(pb::ResetBodyResponse { scene: String::new(), instruction: String::new(), stamp: Some(self.now_stamp()) })
    }

    /// `Observe`: the latest state and, unless `state_only`, a camera frame.
    pub fn observe(&self, req: &pb::ObserveRequest) -> Result<pb::Observation, G1Error> {
        let (robot, q, base) = {
            let sh = lock(&self.inner.shared);
            let Some((s, at)) = &sh.state else {
                return Err(G1Error::Unavailable(format!(
                    "no rt/lowstate received on DDS domain {} yet: is the robot on this network (bridge.dds_interface)?",
                    self.inner.settings.domain
                )));
            };
            let age = at.elapsed();
            if age > self.inner.settings.control.lowstate_timeout {
                return Err(G1Error::Unavailable(format!(
                    "rt/lowstate lost: the last sample is {} ms old",
                    age.as_millis()
                )));
            }
            let robot = robot_state(s, &sh.hands, sh.base, self.stamp(*at));
            let q: Vec<f64> = s.motor_state.iter().take(cybo_g1::NUM_MOTORS).map(|m| f64::from(m.q)).collect();
            let base = base_pose(s);
            (robot, q, base)
        };
        let stamp = robot.stamp;
        if req.state_only {
            return Ok(pb::Observation { stamp, frame: None, robot: Some(robot) });
        }
        let mut cam = lock(&self.inner.camera);
        let Some(cam) = cam.as_mut() else {
            return Err(G1Error::NotReady(
                "bridge.camera is \"none\": no RGB-D source; ask with state_only or configure a camera".to_owned(),
            ));
        };
        let f = cam.next_frame()?;
        let link = cybo_g1::camera_in_pelvis(&q).map_err(|e| G1Error::NotReady(format!("camera pose: {e}")))?;
        let optical = cybo_sim::camera::optical_pose(&(base * link), cybo_sim::camera::DEFAULT_CAMERA_PITCH);
        let k = f.intrinsics;
        let image = |encoding: pb::ImageEncoding, data: Vec<u8>| pb::Image {
            width: k.width,
            height: k.height,
            encoding: encoding as i32,
            data: data.into(),
        };
        let depth: Vec<u8> = f.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        let frame = pb::RgbdFrame {
            stamp,
            intrinsics: Some(pb::CameraIntrinsics {
                width: k.width,
                height: k.height,
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
            }),
            camera_pose: Some(pose_pb(&optical)),
            rgb: Some(image(pb::ImageEncoding::Rgb8, f.rgb)),
            depth: Some(image(pb::ImageEncoding::DepthU16Mm, depth)),
            instance_ids: None,
            labels: vec![],
        };
        Ok(pb::Observation { stamp, frame: Some(frame), robot: Some(robot) })
    }

    /// `Step`: validates the command and makes it the latest (real time;
    /// `dt` is ignored). Returns the events since the last step.
    pub fn step(&self, req: &pb::StepBodyRequest) -> Result<pb::StepBodyResponse, G1Error> {
        let command = req.command.as_ref().ok_or_else(|| invalid("command", "must be set"))?;
        let mut cmd = command_from_pb(command)?;
        let mode = self.inner.settings.mode;
        let mut events = Vec::new();
        // The same bounds for Unitree's walking (loco) and the policy (low).
        if let Some(b) = cmd.base.as_mut() {
            let clamped = [
                b[0].clamp(-LOCO_MAX_VX, LOCO_MAX_VX),
                b[1].clamp(-LOCO_MAX_VY, LOCO_MAX_VY),
                b[2].clamp(-LOCO_MAX_WZ, LOCO_MAX_WZ),
            ];
            if clamped != *b {
                events.push(pb::BodyEvent {
                    kind: pb::BodyEventKind::Clamped as i32,
                    detail: format!("base velocity clamped to {clamped:?}"),
                });
            }
            *b = clamped;
        }
        if cmd.joints.iter().any(|&j| j < cybo_g1::WAIST_YAW) {
            // A walking controller owns the legs: Unitree's (loco) or the policy (low).
            let keep: Vec<usize> = (0..cmd.joints.len()).filter(|&k| cmd.joints[k] >= cybo_g1::WAIST_YAW).collect();
            cmd.joints = keep.iter().map(|&k| cmd.joints[k]).collect();
            for p in &mut cmd.points {
                p.1 = keep.iter().map(|&k| p.1[k]).collect();
                if !p.2.is_empty() {
                    p.2 = keep.iter().map(|&k| p.2[k]).collect();
                }
            }
            if !cmd.kp.is_empty() {
                cmd.kp = keep.iter().map(|&k| cmd.kp[k]).collect();
            }
            if !cmd.kd.is_empty() {
                cmd.kd = keep.iter().map(|&k| cmd.kd[k]).collect();
            }
            events.push(pb::BodyEvent {
                kind: pb::BodyEventKind::Clamped as i32,
                detail: match mode {
                    G1Mode::Loco => "leg targets ignored in loco mode (Unitree's walking drives the legs)",
                    G1Mode::Low => "leg targets ignored in low mode (the walking policy drives the legs)",
                }
                .to_owned(),
            });
        }
        let velocity = cmd.base;
        let duration = (cmd.horizon() + self.inner.settings.control.watchdog).as_secs_f64();
        let estopped = {
            let mut sh = lock(&self.inner.shared);
            let estopped = sh.controller.is_estopped();
            if !estopped {
                if let Some(v) = velocity {
                    sh.base = v;
                } else if mode == G1Mode::Low {
                    // a command without a base command: the policy stands
                    sh.base = [0.0; 3];
                }
                sh.command = Some((cmd, Instant::now()));
            }
            events.append(&mut sh.events);
            estopped
        };
        if estopped {
            events.push(pb::BodyEvent {
                kind: pb::BodyEventKind::Estop as i32,
                detail: "e-stop latched: motion ignored until Reset".to_owned(),
            });
        } else if let Some(v) = velocity.filter(|_| mode == G1Mode::Loco) {
            self.send_velocity(v, duration);
        }
        Ok(pb::StepBodyResponse { stamp: Some(self.now_stamp()), events })
    }

    /// `EStop`: damping latched until `Reset`; in `loco` also FSM Damp.
    pub fn estop(&self, reason: &str) -> Result<(), G1Error> {
        {
            let mut sh = lock(&self.inner.shared);
            sh.controller.estop();
            sh.command = None;
            sh.base = [0.0; 3];
        }
        tracing::warn!(reason, "e-stop");
        if self.inner.settings.mode == G1Mode::Loco {
            let p = serde_json::json!({ "data": sport::FSM_DAMP }).to_string();
            lock(&self.inner.sport).call(sport::SET_FSM_ID, &p, RPC_TIMEOUT).map_err(|e| {
                G1Error::Unavailable(format!("e-stop latched (arms released), but sport did not confirm Damp: {e}"))
            })?;
        }
        Ok(())
    }

    /// Shutdown: e-stop (damping), give the loop a few ticks to publish it,
    /// then stop the loops.
    pub fn safe_stop(&self) {
        lock(&self.inner.shared).controller.estop();
        if self.inner.settings.mode == G1Mode::Loco {
            self.send_velocity([0.0; 3], 0.5);
        }
        std::thread::sleep(Duration::from_millis(50));
        self.shutdown();
    }
}

/// `low`: the walking policy's tick (tracking when the controller
/// tracked last tick, with the latest state); a reading or action it
/// refuses latches the e-stop.
fn walk_legs(sh: &mut Shared) -> Option<LegDrive> {
    let Shared { walker: Some(walker), state, phase, command, controller, events, .. } = sh else {
        return None;
    };
    let (s, _) = state.as_ref()?;
    let tracking = *phase == Phase::Tracking;
    // the latest command's base velocity and gait (none: stand, gait 0)
    let (base, gait) = command.as_ref().map_or(([0.0; 3], 0), |(c, _)| (c.base.unwrap_or([0.0; 3]), c.gait));
    let step = GaitId::try_from(u32::from(gait)).and_then(|g| walker.tick(tracking, s, base, g).map(|d| d.copied()));
    match step {
        Ok(drive) => drive,
        Err(e) => {
            tracing::error!(error = %e, "walking policy failed: e-stop");
            controller.estop();
            events.push(pb::BodyEvent {
                kind: pb::BodyEventKind::Estop as i32,
                detail: format!("walking policy failed ({e}): e-stop latched until Reset"),
            });
            None
        }
    }
}

fn hand_cmd(side: usize, closure: f64, damp: bool) -> HandCmd {
    let q = control::hand_targets(side, closure);
    HandCmd {
        motor_cmd: (0..HAND_MOTORS)
            .map(|k| MotorCmd {
                mode: control::dex3_mode(k),
                q: q[k] as f32,
                dq: 0.0,
                tau: 0.0,
                kp: if damp { 0.0 } else { control::DEX3_KP },
                kd: control::DEX3_KD,
                reserve: 0,
            })
            .collect(),
        reserve: [0; 4],
    }
}

fn quat(q: &[f32; 4]) -> UnitQuaternion<f64> {
    let (w, x, y, z) = (f64::from(q[0]), f64::from(q[1]), f64::from(q[2]), f64::from(q[3]));
    if (w * w + x * x + y * y + z * z) < 1e-6 || ![w, x, y, z].iter().all(|v| v.is_finite()) {
        return UnitQuaternion::identity();
    }
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
}

/// No odometry: the pelvis at the standing height over the origin, with the
/// IMU's orientation.
fn base_pose(s: &LowState) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(0.0, 0.0, cybo_g1::STAND_PELVIS_HEIGHT), quat(&s.imu_state.quaternion))
}

fn pose_pb(p: &Isometry3<f64>) -> pb::Pose {
    let q = p.rotation.quaternion();
    let t = p.translation.vector;
    pb::Pose {
        position: Some(pb::Vec3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
    }
}

fn v3(v: &[f32; 3]) -> pb::Vec3 {
    pb::Vec3 { x: f64::from(v[0]), y: f64::from(v[1]), z: f64::from(v[2]) }
}

fn robot_state(
    s: &LowState,
    hands: &[Option<(HandState, Instant)>; 2],
    base: [f64; 3],
    stamp: pb::Stamp,
) -> pb::RobotState {
    let joints = cybo_g1::JOINT_NAMES
        .iter()
        .zip(&s.motor_state)
        .map(|(name, m)| pb::JointState {
            name: (*name).to_owned(),
            position: f64::from(m.q),
            velocity: f64::from(m.dq),
            effort: f64::from(m.tau_est),
        })
        .collect();
    let pose = base_pose(s);
    let hands = hands
        .iter()
        .enumerate()
        .filter_map(|(side, h)| {
            let (h, _) = h.as_ref()?;
            let q: Vec<f64> = h.motor_state.iter().map(|m| f64::from(m.q)).collect();
            Some(pb::HandState {
                side: if side == 0 { pb::HandSide::Left } else { pb::HandSide::Right } as i32,
                pose: None,
                closure: control::hand_closure(side, &q),
                has_object: false,
            })
        })
        .collect();
    let imu = &s.imu_state;
    pb::RobotState {
        stamp: Some(stamp),
        joints,
        base_pose: Some(pose_pb(&pose)),
        base_velocity: Some(pb::Twist2 { vx: base[0], vy: base[1], wz: base[2] }),
        hands,
        imu: Some(pb::ImuState {
            orientation: Some(pose_pb(&pose).orientation.unwrap_or_default()),
            gyroscope: Some(v3(&imu.gyroscope)),
            accelerometer: Some(v3(&imu.accelerometer)),
        }),
        head_pitch: cybo_sim::camera::DEFAULT_CAMERA_PITCH,
    }
}

/// Converts and checks a wire command ([`crate::wire::check`], trajectories at
/// most 10 s ahead, gains within the g1's limits); errors name the field
/// (`command.joints.points[1].positions[3]`, ...).
pub fn command_from_pb(c: &pb::BodyCommand) -> Result<Command, G1Error> {
    let k = crate::wire::check(c, Some(MAX_TRAJECTORY_SEC)).map_err(|e| invalid(e.field, e.message))?;
    let mut out = Command {
        joints: k.joints,
        points: k.points,
        base: k.base.map(|(v, _gait)| v),
        gait: k.base.map_or(0, |(_, gait)| gait),
        hands: k.hands,
        ..Command::default()
    };
    let Some(traj) = &c.joints else {
        return Ok(out);
    };
    let n = out.joints.len();
    for (field, gains, max) in [("kp", &traj.kp, control::MAX_KP), ("kd", &traj.kd, control::MAX_KD)] {
        if !gains.is_empty() && gains.len() != n {
            return Err(invalid(
                format!("command.joints.{field}"),
                format!("has {} values for {n} joints", gains.len()),
            ));
        }
        for (j, g) in gains.iter().enumerate() {
            let g = crate::wire::finite(&format!("command.joints.{field}[{j}]"), *g)
                .map_err(|e| invalid(e.field, e.message))?;
            if !(0.0..=max).contains(&g) {
                return Err(invalid(
                    format!("command.joints.{field}[{j}]"),
                    format!("must be within 0..={max}, got {g}"),
                ));
            }
        }
    }
    out.kp = traj.kp.clone();
    out.kd = traj.kd.clone();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(e: G1Error) -> String {
        match e {
            G1Error::Invalid { field, .. } => field,
            other => other.to_string(),
        }
    }

    #[test]
    fn bad_commands_name_their_field() {
        let traj = |names: &[&str], pts: Vec<pb::JointTrajectoryPoint>, kp: Vec<f64>| pb::BodyCommand {
            joints: Some(pb::JointTrajectory {
                joint_names: names.iter().map(|s| (*s).to_owned()).collect(),
                points: pts,
                kp,
                kd: vec![],
            }),
            ..Default::default()
        };
        let pt =
            |t: f64, q: Vec<f64>| pb::JointTrajectoryPoint { time_from_start: t, positions: q, velocities: vec![] };
        let cases = [
            (
                traj(&["left_elbow_joint", "bogus"], vec![pt(0.0, vec![0.0, 0.0])], vec![]),
                "command.joints.joint_names[1]",
            ),
            (
                traj(&["left_elbow_joint"], vec![pt(0.0, vec![f64::NAN])], vec![]),
                "command.joints.points[0].positions[0]",
            ),
            (
                traj(&["left_elbow_joint"], vec![pt(0.1, vec![0.0]), pt(0.1, vec![0.0])], vec![]),
                "command.joints.points[1].time_from_start",
            ),
            (traj(&["left_elbow_joint"], vec![pt(0.0, vec![0.0])], vec![900.0]), "command.joints.kp[0]"),
            (traj(&["left_elbow_joint"], vec![], vec![]), "command.joints.points"),
        ];
        for (c, want) in cases {
            assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some(want));
        }
        let c = pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: 0.0, vy: 0.0, wz: 9.0 }), gait_id: 0 }),
            ..Default::default()
        };
        assert_eq!(command_from_pb(&c).map_err(field).err().as_deref(), Some("command.base.velocity.wz"));
    }

    fn low_mode_shared(state: LowState) -> Shared {
        Shared {
            state: Some((state, Instant::now())),
            hands: [None, None],
            command: None,
            controller: Controller::new(ControlSettings::default(), *cybo_g1::joint_limits()),
            released: true,
            phase: Phase::Tracking,
            events: vec![],
            arm_weight: 0.0,
            base: [0.0; 3],
            walker: walk::Walker::from_file(&walk::PolicyFile::Pretrained).ok(),
            published: VecDeque::new(),
            published_total: 0,
            lowstate_crc_mismatches: 0,
        }
    }

    fn upright() -> LowState {
        let mut s = LowState::default();
        s.imu_state.quaternion = [1.0, 0.0, 0.0, 0.0];
        s
    }

    #[test]
    fn low_mode_legs_come_from_the_policy_while_tracking() {
        let mut sh = low_mode_shared(upright());
        assert!(sh.walker.is_some());
        assert!(walk_legs(&mut sh).is_some_and(|d| d.kp == cybo_locomotion::policy::KP));
        // the latest command's base velocity and gait are what the policy walks on
        let mut walking = low_mode_shared(upright());
        let cmd = Command { base: Some([0.5, 0.0, 0.2]), gait: 4, ..Command::default() };
        walking.command = Some((cmd, Instant::now()));
        let mut direct = walk::Walker::from_file(&walk::PolicyFile::Pretrained).ok();
        let gait = GaitId::parse("gait", 4).ok();
        let want = match (direct.as_mut(), gait) {
            (Some(w), Some(g)) => w.tick(true, &upright(), [0.5, 0.0, 0.2], g).ok().flatten().copied(),
            _ => None,
        };
        let standing = walk_legs(&mut low_mode_shared(upright()));
        assert!(want.is_some() && walk_legs(&mut walking) == want && standing != want);
        sh.phase = Phase::Watchdog;
        assert_eq!(walk_legs(&mut sh), None, "no legs while damping");
        sh.walker = None;
        sh.phase = Phase::Tracking;
        assert_eq!(walk_legs(&mut sh), None, "loco mode has no walker");
    }

    #[test]
    fn a_reading_the_walking_policy_refuses_latches_the_estop_naming_it() {
        let mut bad = upright();
        bad.imu_state.gyroscope[1] = f32::NAN;
        let mut sh = low_mode_shared(bad);
        assert_eq!(walk_legs(&mut sh), None);
        assert!(sh.controller.is_estopped());
        let e = sh.events.iter().find(|e| e.kind == pb::BodyEventKind::Estop as i32).map(|e| e.detail.clone());
        assert!(e.as_deref().is_some_and(|d| d.contains("proprio.gyro")), "{e:?}");
    }

    #[test]
    fn config_errors_name_the_field() {
        let mut c = BridgeConfig { dds_interface: "no-such-nic0".to_owned(), ..Default::default() };
        assert_eq!(G1Settings::from_config(&c).map_err(field).err().as_deref(), Some("bridge.dds_interface"));
        c.dds_interface = "127.0.0.1".to_owned();
        assert!(G1Settings::from_config(&c).is_ok());
        c.g1_watchdog_ms = 0;
        assert_eq!(G1Settings::from_config(&c).map_err(field).err().as_deref(), Some("bridge.g1_watchdog_ms"));
        c.g1_watchdog_ms = 100;
        c.dds_domain = 300;
        assert_eq!(G1Settings::from_config(&c).map_err(field).err().as_deref(), Some("bridge.dds_domain"));
        let mut c = BridgeConfig { dds_interface: "127.0.0.1".to_owned(), ..BridgeConfig::default() };
        c.g1_policy = "no/such/policy.onnx".to_owned();
        assert_eq!(G1Settings::from_config(&c).map_err(field).err().as_deref(), Some("bridge.g1_policy"));
        c.g1_policy = concat!(env!("CARGO_MANIFEST_DIR"), "/../execution/data/g1_motion_policy.onnx").to_owned();
        assert!(matches!(G1Settings::from_config(&c).map(|s| s.policy), Ok(walk::PolicyFile::Onnx(_))));
    }
}
