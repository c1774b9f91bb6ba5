//! `low` mode's legs: unitree_rl_gym's G1 walking policy, run at 50 Hz by
//! the 500 Hz loop on the robot's own proprioception.
//!
//! The policy runtime is the one execution uses ([`cybo_locomotion::policy`]: by default
//! the native LSTM → MLP of unitree's `motion.pt`, its 47-value observation,
//! the gait's command profile; `bridge.g1_policy` picks another `.pt`, or an
//! `.onnx` run with tract-onnx, see [`PolicyFile`]). It runs here, next to the body, and not in the
//! execution service, because execution's `Step` comes at the agent's tick
//! (10 Hz by default) over an RPC, while the policy was trained to see the
//! IMU and the leg joints every 20 ms. Execution's part is the base command
//! (velocity and gait id) each `Step` carries; the last one accepted stays
//! in force until the watchdog.
//!
//! Every [`POLICY_EVERY`]-th tick while the controller tracks, [`Walker::tick`]
//! builds the observation from the latest `rt/lowstate` (pelvis gyro and
//! quaternion, joints 0–11) and takes a policy step; its PD targets are held
//! in between. The gait phase clock starts at 0 when tracking starts. Any
//! tick that does not track (blind, waiting, watchdog, e-stop) drops the
//! targets and resets the policy (recurrent state, previous action, clock),
//! so a re-armed walk starts as the policy was trained to start.
//!
//! Simplified, said here and in `docs/real-robot.md`: not tried on a robot
//! (this repository has no dynamics simulator of the legs; the policy's own
//! tests check the runtime against an independent reference, not a walk).

use std::path::Path;
use std::sync::Arc;

use cybo_locomotion::error::LocoError;
use cybo_locomotion::gait::{BaseVelocity, GaitId};
use cybo_locomotion::onnx::TractPolicy;
use cybo_locomotion::policy::{ACTIONS, LegPolicy, LegProprio, NativePolicy, WalkingController};

use super::control::{LEG_JOINTS, LegDrive};
use super::msg::LowState;

/// 500 Hz ticks per policy step (50 Hz).
pub const POLICY_EVERY: u64 = 10;
/// Seconds per 500 Hz tick.
const TICK_S: f64 = super::PERIOD.as_secs_f64();

const _: () = assert!(ACTIONS == LEG_JOINTS);

/// Which walking policy `low` mode loads (`bridge.g1_policy`).
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyFile {
    /// unitree_rl_gym's pretrained G1 policy, vendored in `cybo-g1`.
    Pretrained,
    /// A TorchScript zip in unitree_rl_gym's format (run natively).
    TorchScript(Arc<[u8]>),
    /// An ONNX file with the policy I/O contract (run with tract-onnx; a
    /// declared `gait_id` input gets the gait id).
    Onnx(Arc<[u8]>),
}

impl PolicyFile {
    /// Reads and checks a policy file (`.pt` or `.onnx`, by its extension):
    /// it must load, so a bad file is refused at start, naming why.
    pub fn read(path: &Path) -> Result<Self, String> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        let make: fn(Arc<[u8]>) -> PolicyFile = match ext.as_deref() {
            Some("pt") => PolicyFile::TorchScript,
            Some("onnx") => PolicyFile::Onnx,
            _ => return Err("not a policy file: the name must end in .pt (TorchScript) or .onnx".to_owned()),
        };
        let bytes: Arc<[u8]> = std::fs::read(path).map_err(|e| format!("cannot read it: {e}"))?.into();
        let file = make(bytes);
        Walker::from_file(&file).map_err(|e| e.to_string())?;
        Ok(file)
    }
}

/// The walking policy and its held targets.
#[derive(Debug)]
pub struct Walker<P: LegPolicy = Box<dyn LegPolicy>> {
    ctl: WalkingController<P>,
    drive: Option<LegDrive>,
    ticks: u64,
}

impl Walker<Box<dyn LegPolicy>> {
    /// The policy of a [`PolicyFile`].
    pub fn from_file(file: &PolicyFile) -> Result<Self, LocoError> {
        let policy: Box<dyn LegPolicy> = match file {
            PolicyFile::Pretrained => Box::new(NativePolicy::from_torchscript_zip(cybo_g1::policy_motion_pt())?),
            PolicyFile::TorchScript(bytes) => Box::new(NativePolicy::from_torchscript_zip(bytes)?),
            PolicyFile::Onnx(bytes) => Box::new(TractPolicy::from_onnx_bytes(bytes)?),
        };
        Ok(Self::new(policy))
    }
}

/// The policy's proprioception from a `LowState_`.
pub fn proprio(s: &LowState) -> LegProprio {
    let imu = &s.imu_state;
    LegProprio {
        gyro: imu.gyroscope.map(f64::from),
        quat_wxyz: imu.quaternion.map(f64::from),
        q: std::array::from_fn(|j| f64::from(s.motor_state[j].q)),
        dq: std::array::from_fn(|j| f64::from(s.motor_state[j].dq)),
    }
}

impl<P: LegPolicy> Walker<P> {
    /// Wraps a policy.
    pub fn new(policy: P) -> Self {
        Walker { ctl: WalkingController::new(policy), drive: None, ticks: 0 }
    }

    /// The wrapped policy.
    pub fn policy(&self) -> &P {
        self.ctl.policy()
    }

    /// One 500 Hz tick. `tracking`: whether the controller tracks a command
    /// (else the walk stops and resets). `base`: the velocity in force (zero:
    /// the policy's targets for standing still), with its gait. Returns
    /// the legs' targets, or an error naming what the policy refused (a
    /// non-finite reading, a non-finite action).
    pub fn tick(
        &mut self,
        tracking: bool,
        state: &LowState,
        base: [f64; 3],
        gait: GaitId,
    ) -> Result<Option<&LegDrive>, LocoError> {
        if !tracking {
            if self.drive.is_some() || self.ticks > 0 {
                self.ctl.reset();
                self.drive = None;
                self.ticks = 0;
            }
            return Ok(None);
        }
        if self.ticks.is_multiple_of(POLICY_EVERY) {
            let t = self.ticks as f64 * TICK_S;
            let cmd = BaseVelocity { vx: base[0], vy: base[1], wz: base[2] };
            let out = self.ctl.step(&proprio(state), gait, cmd, t)?;
            self.drive = Some(LegDrive { q: out.q, kp: out.kp, kd: out.kd });
        }
        self.ticks += 1;
        Ok(self.drive.as_ref())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use cybo_locomotion::policy::{Conditioning, DEFAULT_ANGLES, KD, KP, OBS_DIM};

    /// Records what reaches the policy; acts `0.1 × step count` on joint 0.
    #[derive(Debug, Default)]
    struct Probe {
        obs: Vec<[f32; OBS_DIM]>,
        gaits: Vec<Option<GaitId>>,
        resets: usize,
    }

    impl LegPolicy for Probe {
        fn conditioning(&self) -> Conditioning {
            Conditioning::GaitInput
        }
        fn step(
            &mut self,
            obs: &[f32; OBS_DIM],
            gait: Option<GaitId>,
        ) -> cybo_locomotion::error::Result<[f32; ACTIONS]> {
            self.obs.push(*obs);
            self.gaits.push(gait);
            let mut a = [0.0; ACTIONS];
            a[0] = 0.1 * self.obs.len() as f32;
            Ok(a)
        }
        fn reset(&mut self) {
            self.resets += 1;
        }
    }

    fn standing() -> LowState {
        let mut s = LowState::default();
        s.imu_state.quaternion = [1.0, 0.0, 0.0, 0.0];
        s.imu_state.gyroscope = [0.1, -0.2, 0.3];
        for (j, m) in s.motor_state.iter_mut().take(LEG_JOINTS).enumerate() {
            m.q = DEFAULT_ANGLES[j] as f32 + 0.01 * j as f32;
            m.dq = 0.5;
        }
        s
    }

    fn gait(id: i64) -> GaitId {
        GaitId::parse("gait", id).unwrap()
    }

    #[test]
    fn the_policy_steps_every_tenth_tick_and_its_targets_hold_between() {
        let mut w = Walker::new(Probe::default());
        let s = standing();
        let mut seen = Vec::new();
        for _ in 0..25 {
            seen.push(w.tick(true, &s, [0.3, 0.0, 0.0], gait(0)).unwrap().copied().unwrap());
        }
        assert_eq!(w.policy().obs.len(), 3, "ticks 0, 10 and 20");
        // joint 0's target: action × 0.25 + default, the action counting steps
        let q0 = |n: f64| n * 0.1 * 0.25 + DEFAULT_ANGLES[0];
        for (k, d) in seen.iter().enumerate() {
            let steps = (k / 10 + 1) as f64;
            assert!((d.q[0] - q0(steps)).abs() < 1e-6, "tick {k}: {}", d.q[0]);
            assert_eq!(d.kp, KP);
            assert_eq!(d.kd, KD);
        }
        // the phase clock: 0, 0.02 and 0.04 s into the 0.8 s gait period
        for (n, o) in w.policy().obs.iter().enumerate() {
            let a = 2.0 * std::f64::consts::PI * (n as f64 * 0.02) / 0.8;
            assert!((f64::from(o[45]) - a.sin()).abs() < 1e-6 && (f64::from(o[46]) - a.cos()).abs() < 1e-6);
        }
    }

    #[test]
    fn the_robot_state_base_command_and_gait_reach_the_observation() {
        let mut w = Walker::new(Probe::default());
        let s = standing();
        w.tick(true, &s, [0.5, -0.1, 0.4], gait(4)).unwrap();
        let o = w.policy().obs[0];
        assert_eq!(w.policy().gaits, vec![Some(gait(4))]);
        // gyro × 0.25, gravity of an upright pelvis, command × (2, 2, 0.25)
        let want = [0.025, -0.05, 0.075, 0.0, 0.0, -1.0, 1.0, -0.2, 0.1];
        for (k, v) in want.iter().enumerate() {
            assert!((f64::from(o[k]) - v).abs() < 1e-6, "obs[{k}] = {}", o[k]);
        }
        for j in 0..LEG_JOINTS {
            assert!((f64::from(o[9 + j]) - 0.01 * j as f64).abs() < 1e-6, "q - default, joint {j}");
            assert!((f64::from(o[21 + j]) - 0.025).abs() < 1e-6, "dq × 0.05, joint {j}");
        }
    }

    #[test]
    fn not_tracking_drops_the_targets_and_restarts_the_policy() {
        let mut w = Walker::new(Probe::default());
        let s = standing();
        for _ in 0..12 {
            w.tick(true, &s, [0.3, 0.0, 0.0], gait(0)).unwrap();
        }
        assert!(w.tick(false, &s, [0.3, 0.0, 0.0], gait(0)).unwrap().is_none());
        assert!(w.tick(false, &s, [0.3, 0.0, 0.0], gait(0)).unwrap().is_none());
        assert_eq!(w.policy().resets, 1, "one reset per stop");
        w.tick(true, &s, [0.3, 0.0, 0.0], gait(0)).unwrap();
        let o = w.policy().obs.last().unwrap();
        assert_eq!((o[45], o[46]), (0.0, 1.0), "the phase clock starts again");
        assert!(o[33..45].iter().all(|v| *v == 0.0), "no previous action after a restart");
        assert_eq!(w.policy().obs.len(), 3);
    }

    #[test]
    fn a_reading_the_policy_cannot_take_is_an_error_naming_it() {
        let mut w = Walker::new(Probe::default());
        let mut s = standing();
        s.motor_state[3].dq = f32::NAN;
        let e = w.tick(true, &s, [0.0; 3], gait(0)).unwrap_err();
        assert!(e.to_string().contains("proprio.dq"), "{e}");
    }

    #[test]
    fn the_pretrained_policy_gives_targets_within_reach_of_the_default_pose() {
        let mut w = Walker::from_file(&PolicyFile::Pretrained).unwrap();
        let s = standing();
        for _ in 0..100 {
            let d = *w.tick(true, &s, [0.3, 0.0, 0.0], gait(0)).unwrap().unwrap();
            for (j, (q, default)) in d.q.iter().zip(DEFAULT_ANGLES).enumerate() {
                assert!(q.is_finite() && (q - default).abs() < 0.75, "joint {j}: {q}");
            }
        }
    }

    fn committed_onnx() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../execution/data/g1_motion_policy.onnx")
    }

    #[test]
    fn the_onnx_export_walks_like_the_pretrained_file() {
        let onnx = PolicyFile::read(&committed_onnx()).unwrap();
        assert!(matches!(onnx, PolicyFile::Onnx(_)));
        let mut a = Walker::from_file(&PolicyFile::Pretrained).unwrap();
        let mut b = Walker::from_file(&onnx).unwrap();
        let mut s = standing();
        let mut worst = 0.0f64;
        for k in 0..200 {
            s.imu_state.gyroscope = [0.1 * (k as f32 * 0.1).sin(), 0.0, 0.05];
            let da = *a.tick(true, &s, [0.4, 0.0, 0.1], gait(0)).unwrap().unwrap();
            let db = *b.tick(true, &s, [0.4, 0.0, 0.1], gait(0)).unwrap().unwrap();
            for j in 0..LEG_JOINTS {
                worst = worst.max((da.q[j] - db.q[j]).abs());
            }
            assert_eq!((da.kp, da.kd), (db.kp, db.kd));
        }
        // the two runtimes agree to 1e-5 per action (× 0.25 action scale)
        assert!(worst < 0.25e-5, "native vs tract-onnx leg targets differ by {worst}");
    }

    #[test]
    fn a_policy_file_that_cannot_be_used_is_refused_saying_why() {
        let dir = std::env::temp_dir().join(format!("cybo-walk-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = PolicyFile::read(&dir.join("policy.bin")).unwrap_err();
        assert!(e.contains(".pt") && e.contains(".onnx"), "{e}");
        let e = PolicyFile::read(&dir.join("missing.onnx")).unwrap_err();
        assert!(e.contains("cannot read"), "{e}");
        let junk = dir.join("junk.onnx");
        std::fs::write(&junk, b"not a model").unwrap();
        assert!(PolicyFile::read(&junk).is_err());
        let junk = dir.join("junk.pt");
        std::fs::write(&junk, b"not a zip").unwrap();
        let e = PolicyFile::read(&junk).unwrap_err();
        assert!(e.contains("zip"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
