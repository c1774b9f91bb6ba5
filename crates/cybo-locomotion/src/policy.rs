//! The pretrained G1 walking policy of unitree_rl_gym, run natively.
//!
//! The TorchScript zip (`motion.pt`) stores its tensors as raw little-endian
//! f32 zip entries `<archive>/data/N` (facts in `reference/g1-protocol.md`):
//! 0 hidden state h, 1 cell state c, 2 `actor.0.weight` `[32, 64]`, 3 its bias,
//! 4 `actor.2.weight` `[12, 32]`, 5 its bias, 6 `weight_ih` `[256, 47]`,
//! 7 `weight_hh` `[256, 64]`, 8 `bias_ih`, 9 `bias_hh`. The network is
//! LSTM(47 → 64) → Linear(64 → 32) → ELU(α = 1) → Linear(32 → 12), the LSTM
//! gate order is i, f, g, o. It runs at 50 Hz with 12 leg actions; the
//! targets are `action × 0.25 + default` tracked by PD gains on the body.
//!
//! We never unpickle anything: the tensor order and shapes are fixed facts of
//! this file, and every entry's byte size is checked before use.

use crate::error::{LocoError, Result, all_finite};
use crate::gait::{BaseVelocity, GaitId};
use std::io::Read;

/// Observation length.
pub const OBS_DIM: usize = 47;
/// LSTM hidden size.
pub const HIDDEN: usize = 64;
/// Width of the MLP's hidden layer.
pub const MLP_HIDDEN: usize = 32;
/// Number of leg actions (6 per leg, G1 joint order 0–11).
pub const ACTIONS: usize = 12;
/// LSTM input width of the fused gate matrix `[W_ih | W_hh]`.
pub const FUSED_IN: usize = OBS_DIM + HIDDEN;
/// Rows of the gate matrices (4 gates × hidden).
pub const GATES: usize = 4 * HIDDEN;

/// Policy rate, Hz (physics 2 ms × decimation 10).
pub const POLICY_HZ: f64 = 50.0;
/// Gait phase period, s.
pub const PHASE_PERIOD: f64 = 0.8;
/// Action scale.
pub const ACTION_SCALE: f64 = 0.25;
/// Angular velocity scale.
pub const ANG_VEL_SCALE: f64 = 0.25;
/// Joint velocity scale.
pub const DOF_VEL_SCALE: f64 = 0.05;
/// Command scale (vx, vy, yaw rate).
pub const CMD_SCALE: [f64; 3] = [2.0, 2.0, 0.25];
/// Default leg joint angles (left leg then right leg), rad.
pub const DEFAULT_ANGLES: [f64; ACTIONS] = [-0.1, 0.0, 0.0, 0.3, -0.2, 0.0, -0.1, 0.0, 0.0, 0.3, -0.2, 0.0];
/// PD stiffness per leg joint, N·m/rad.
pub const KP: [f64; ACTIONS] = [100.0, 100.0, 100.0, 150.0, 40.0, 40.0, 100.0, 100.0, 100.0, 150.0, 40.0, 40.0];
/// PD damping per leg joint, N·m·s/rad.
pub const KD: [f64; ACTIONS] = [2.0, 2.0, 2.0, 4.0, 2.0, 2.0, 2.0, 2.0, 2.0, 4.0, 2.0, 2.0];

/// The raw weights of the policy, row-major as stored.
#[derive(Clone, PartialEq)]
pub struct PolicyWeights {
    /// Initial hidden state stored in the file, `[64]`.
    pub h0: Vec<f32>,
    /// Initial cell state stored in the file, `[64]`.
    pub c0: Vec<f32>,
    /// `weight_ih`, `[256, 47]`.
    pub w_ih: Vec<f32>,
    /// `weight_hh`, `[256, 64]`.
    pub w_hh: Vec<f32>,
    /// `bias_ih`, `[256]`.
    pub b_ih: Vec<f32>,
    /// `bias_hh`, `[256]`.
    pub b_hh: Vec<f32>,
    /// `actor.0.weight`, `[32, 64]`.
    pub w1: Vec<f32>,
    /// `actor.0.bias`, `[32]`.
    pub b1: Vec<f32>,
    /// `actor.2.weight`, `[12, 32]`.
    pub w2: Vec<f32>,
    /// `actor.2.bias`, `[12]`.
    pub b2: Vec<f32>,
}

impl std::fmt::Debug for PolicyWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyWeights")
            .field("lstm", &format_args!("LSTM({OBS_DIM}->{HIDDEN})"))
            .field("mlp", &format_args!("{HIDDEN}->{MLP_HIDDEN}->ELU->{ACTIONS}"))
            .finish()
    }
}

impl PolicyWeights {
    /// Reads the weights from the bytes of unitree_rl_gym's `motion.pt`.
    pub fn from_torchscript_zip(bytes: &[u8]) -> Result<Self> {
        let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
            .map_err(|e| LocoError::PolicyFormat(format!("not a zip archive: {e}")))?;
        // The archive's top-level folder name is the module name; find the
        // `data/N` entries under it whatever it is called.
        let mut prefix = None;
        for i in 0..zip.len() {
            let entry = zip.by_index(i).map_err(|e| LocoError::PolicyFormat(format!("entry {i}: {e}")))?;
            if let Some(p) = entry.name().strip_suffix("data.pkl") {
                prefix = Some(p.to_owned());
                break;
            }
        }
        let prefix = prefix.ok_or_else(|| LocoError::PolicyFormat("no data.pkl: not a TorchScript file".into()))?;
        let mut tensor = |index: usize, len: usize| -> Result<Vec<f32>> {
            let name = format!("{prefix}data/{index}");
            let mut entry = zip.by_name(&name).map_err(|e| LocoError::PolicyFormat(format!("{name}: {e}")))?;
            let mut raw = Vec::with_capacity(len * 4);
            entry.read_to_end(&mut raw).map_err(|e| LocoError::PolicyFormat(format!("{name}: {e}")))?;
            if raw.len() != len * 4 {
                return Err(LocoError::PolicyFormat(format!(
                    "{name}: {} bytes, expected {} f32 values",
                    raw.len(),
                    len
                )));
            }
            let vals: Vec<f32> = raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            if let Some(i) = vals.iter().position(|v| !v.is_finite()) {
                return Err(LocoError::PolicyFormat(format!("{name}[{i}] is not finite")));
            }
            Ok(vals)
        };
        Ok(Self {
            h0: tensor(0, HIDDEN)?,
            c0: tensor(1, HIDDEN)?,
            w1: tensor(2, MLP_HIDDEN * HIDDEN)?,
            b1: tensor(3, MLP_HIDDEN)?,
            w2: tensor(4, ACTIONS * MLP_HIDDEN)?,
            b2: tensor(5, ACTIONS)?,
            w_ih: tensor(6, GATES * OBS_DIM)?,
            w_hh: tensor(7, GATES * HIDDEN)?,
            b_ih: tensor(8, GATES)?,
            b_hh: tensor(9, GATES)?,
        })
    }

    /// `[W_ih | W_hh]` row-major, `[256, 111]`, the gate matrix acting on `[obs, h]`.
    pub fn fused_gate_matrix(&self) -> Vec<f32> {
        let mut w = Vec::with_capacity(GATES * FUSED_IN);
        for r in 0..GATES {
            w.extend_from_slice(&self.w_ih[r * OBS_DIM..(r + 1) * OBS_DIM]);
            w.extend_from_slice(&self.w_hh[r * HIDDEN..(r + 1) * HIDDEN]);
        }
        w
    }

    /// `b_ih + b_hh`, `[256]`.
    pub fn fused_gate_bias(&self) -> Vec<f32> {
        self.b_ih.iter().zip(&self.b_hh).map(|(a, b)| a + b).collect()
    }
}

/// The recurrent state of the LSTM.
#[derive(Debug, Clone, PartialEq)]
pub struct LstmState {
    /// Hidden state.
    pub h: [f32; HIDDEN],
    /// Cell state.
    pub c: [f32; HIDDEN],
}

impl LstmState {
    /// All zeros (what the exporter's `reset_memory` sets).
    pub fn zeros() -> Self {
        Self { h: [0.0; HIDDEN], c: [0.0; HIDDEN] }
    }
}

/// How a policy is conditioned on the selected gait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Conditioning {
    /// The policy declares a gait input and is fed the gait id.
    GaitInput,
    /// The policy has no gait input; the gait's command profile shapes its
    /// velocity command instead.
    CommandProfile,
}

/// A 50 Hz leg policy: 47 observations in, 12 actions out, with its own recurrent state.
pub trait LegPolicy: std::fmt::Debug + Send {
    /// Whether the policy declares a gait input.
    fn conditioning(&self) -> Conditioning;
    /// One step; `gait` is `Some` only for [`Conditioning::GaitInput`] policies.
    fn step(&mut self, obs: &[f32; OBS_DIM], gait: Option<GaitId>) -> Result<[f32; ACTIONS]>;
    /// Zeroes the recurrent state.
    fn reset(&mut self);
}

/// A boxed policy is a policy (a body choosing its policy file at start).
impl<P: LegPolicy + ?Sized> LegPolicy for Box<P> {
    fn conditioning(&self) -> Conditioning {
        (**self).conditioning()
    }
    fn step(&mut self, obs: &[f32; OBS_DIM], gait: Option<GaitId>) -> Result<[f32; ACTIONS]> {
        (**self).step(obs, gait)
    }
    fn reset(&mut self) {
        (**self).reset();
    }
}

/// `acc + x·y` lane by lane, four lanes: the shape LLVM turns into one SSE
/// multiply and one add (`x`, `y` hold at least four values).
#[inline(always)]
fn madd4(acc: [f32; 4], x: &[f32], y: &[f32]) -> [f32; 4] {
    [acc[0] + x[0] * y[0], acc[1] + x[1] * y[1], acc[2] + x[2] * y[2], acc[3] + x[3] * y[3]]
}

/// The sixteen accumulators of [`dot`] over whole 16-value chunks, as four
/// 4-lane groups (accumulator `k` sums the products at the indices
/// `≡ k (mod 16)`), folded into `acc[k] + acc[k + 8]` for `k = 0..8`.
///
/// Kept out of line on purpose: inlined next to `dot`'s in-order scalar sum,
/// LLVM vectorised the loop only two lanes wide (as it did the plain
/// `[f32; 16]` form); on its own it is four lanes wide, half the instructions.
#[inline(never)]
fn dot_lanes(a: &[f32], b: &[f32]) -> [[f32; 4]; 2] {
    let mut acc = [[0.0f32; 4]; 4];
    for (x, y) in a.chunks_exact(16).zip(b.chunks_exact(16)) {
        acc[0] = madd4(acc[0], &x[0..4], &y[0..4]);
        acc[1] = madd4(acc[1], &x[4..8], &y[4..8]);
        acc[2] = madd4(acc[2], &x[8..12], &y[8..12]);
        acc[3] = madd4(acc[3], &x[12..16], &y[12..16]);
    }
    // acc[k] + acc[k + 8]: k = 0..4 from groups 0 and 2, k = 4..8 from 1 and 3
    [std::array::from_fn(|l| acc[0][l] + acc[2][l]), std::array::from_fn(|l| acc[1][l] + acc[3][l])]
}

/// Dot product with sixteen independent accumulators, so it vectorises even on
/// the baseline x86-64 target (SSE2): the per-lane sums of [`dot_lanes`],
/// `acc[k] + acc[k + 8]` added up for `k = 0..8` in order, then the tail.
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ac, ar) = a.split_at(a.len() - a.len() % 16);
    let (bc, br) = b.split_at(ac.len());
    let [lo, hi] = dot_lanes(ac, bc);
    let mut s = 0.0;
    for v in lo {
        s += v;
    }
    for v in hi {
        s += v;
    }
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

/// `e^x` in plain f32 arithmetic, so a loop of it vectorises (no libm call):
/// `x = k·ln 2 + r` with `|r| ≤ ln 2 / 2`, `e^r` by its Taylor series to
/// `r⁶/6!` (relative error below 1.3e-7), `2^k` put into the exponent bits.
/// Valid for `x ∈ [−87, 88]` (callers clamp).
///
/// `k` reaches the exponent as integer arithmetic on the bits of `t`: `t` lies
/// in `[2²³, 2²⁴)`, where the ulp is 1, so its bits are `ROUND`'s plus `k`.
/// That gives the same bits as `(k as i32 + 127) << 23` for every float of the
/// valid range (checked exhaustively once; the unit test samples them), but
/// vectorises, where the saturating float-to-int cast made LLVM convert lane
/// by lane.
#[inline]
fn exp_f32(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds to an integer
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let k = t - ROUND;
    let r = x - k * std::f32::consts::LN_2;
    let p =
        1.0 + r * (1.0 + r * (1.0 / 2.0 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    p * scale
}

/// Logistic function `1 / (1 + e^{−x})` with [`exp_f32`]; exactly 0 below
/// −17 (the true value is under 4.2e-8), as `½(1 + tanh(x/2))` gives in f32,
/// so tiny gate values never drive the state into subnormal floats.
#[inline]
fn sigmoid(x: f32) -> f32 {
    let s = 1.0 / (1.0 + exp_f32(-x.clamp(-17.5, 30.0)));
    if x < -17.0 { 0.0 } else { s }
}

/// ELU with α = 1: `x` above 0, else `e^x − 1` with [`exp_f32`] (absolute
/// error under 2e-7, where `expm1` is a libm call per value), branch-free so
/// a loop of it vectorises; a NaN stays NaN.
#[inline]
fn elu(x: f32) -> f32 {
    let neg = exp_f32(x.clamp(-87.0, 0.0)) - 1.0;
    if x > 0.0 { x } else { neg }
}

/// `tanh x = 2σ(2x) − 1` (exactly ±1 beyond |x| = 8.5).
#[inline]
fn tanh(x: f32) -> f32 {
    2.0 * sigmoid(2.0 * x) - 1.0
}

/// Row stride of the fused gate matrix: `FUSED_IN` padded with zero columns
/// to a multiple of 16, so every row's dot product runs in whole vector chunks.
const FUSED_STRIDE: usize = FUSED_IN.div_ceil(16) * 16;

/// The policy evaluated natively from the raw weights.
#[derive(Debug, Clone)]
pub struct NativePolicy {
    w_gate: Vec<f32>,
    b_gate: Vec<f32>,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    initial: LstmState,
    state: LstmState,
    x: [f32; FUSED_STRIDE],
    gates: [f32; GATES],
}

impl NativePolicy {
    /// Builds the runtime; the recurrent state starts at the file's stored h, c.
    pub fn new(w: &PolicyWeights) -> Self {
        let mut initial = LstmState::zeros();
        initial.h.copy_from_slice(&w.h0);
        initial.c.copy_from_slice(&w.c0);
        let fused = w.fused_gate_matrix();
        let mut w_gate = vec![0.0f32; GATES * FUSED_STRIDE];
        for (dst, src) in w_gate.chunks_exact_mut(FUSED_STRIDE).zip(fused.chunks_exact(FUSED_IN)) {
            dst[..FUSED_IN].copy_from_slice(src);
        }
        Self {
            w_gate,
            b_gate: w.fused_gate_bias(),
            w1: w.w1.clone(),
            b1: w.b1.clone(),
            w2: w.w2.clone(),
            b2: w.b2.clone(),
            state: initial.clone(),
            initial,
            x: [0.0; FUSED_STRIDE],
            gates: [0.0; GATES],
        }
    }

    /// Loads straight from the TorchScript zip bytes.
    pub fn from_torchscript_zip(bytes: &[u8]) -> Result<Self> {
        Ok(Self::new(&PolicyWeights::from_torchscript_zip(bytes)?))
    }

    /// The current recurrent state.
    pub fn state(&self) -> &LstmState {
        &self.state
    }

    /// Overwrites the recurrent state.
    pub fn set_state(&mut self, s: LstmState) {
        self.state = s;
    }

    /// Restores the state stored in the file.
    pub fn reset_to_initial(&mut self) {
        self.state = self.initial.clone();
    }

    /// One step of the network.
    pub fn forward(&mut self, obs: &[f32; OBS_DIM]) -> [f32; ACTIONS] {
        self.x[..OBS_DIM].copy_from_slice(obs);
        self.x[OBS_DIM..FUSED_IN].copy_from_slice(&self.state.h);
        for ((g, row), b) in self.gates.iter_mut().zip(self.w_gate.chunks_exact(FUSED_STRIDE)).zip(&self.b_gate) {
            *g = dot(row, &self.x) + b;
        }
        // activations in place, one branch-free loop per gate so each vectorises
        let (ifg, o) = self.gates.split_at_mut(3 * HIDDEN);
        let (if_, g) = ifg.split_at_mut(2 * HIDDEN);
        for v in if_.iter_mut() {
            *v = sigmoid(*v);
        }
        for v in o.iter_mut() {
            *v = sigmoid(*v);
        }
        for v in g.iter_mut() {
            *v = tanh(*v);
        }
        for j in 0..HIDDEN {
            let c = if_[HIDDEN + j] * self.state.c[j] + if_[j] * g[j];
            self.state.c[j] = c;
        }
        for j in 0..HIDDEN {
            self.state.h[j] = o[j] * tanh(self.state.c[j]);
        }
        let mut z = [0.0f32; MLP_HIDDEN];
        for (r, zr) in z.iter_mut().enumerate() {
            *zr = dot(&self.w1[r * HIDDEN..(r + 1) * HIDDEN], &self.state.h) + self.b1[r];
        }
        for v in &mut z {
            *v = elu(*v);
        }
        let mut out = [0.0f32; ACTIONS];
        for (r, o) in out.iter_mut().enumerate() {
            *o = dot(&self.w2[r * MLP_HIDDEN..(r + 1) * MLP_HIDDEN], &z) + self.b2[r];
        }
        out
    }
}

impl LegPolicy for NativePolicy {
    fn conditioning(&self) -> Conditioning {
        Conditioning::CommandProfile
    }
    fn step(&mut self, obs: &[f32; OBS_DIM], _gait: Option<GaitId>) -> Result<[f32; ACTIONS]> {
        Ok(self.forward(obs))
    }
    fn reset(&mut self) {
        self.state = LstmState::zeros();
    }
}

/// Proprioception the observation is built from.
#[derive(Debug, Clone, PartialEq)]
pub struct LegProprio {
    /// Pelvis angular velocity (IMU gyro), rad/s, body frame.
    pub gyro: [f64; 3],
    /// Pelvis orientation quaternion (w, x, y, z).
    pub quat_wxyz: [f64; 4],
    /// Leg joint positions, G1 order 0–11, rad.
    pub q: [f64; ACTIONS],
    /// Leg joint velocities, rad/s.
    pub dq: [f64; ACTIONS],
}

/// Gravity `(0, 0, -1)` expressed in the body frame of the `(w, x, y, z)` quaternion.
pub fn projected_gravity(quat_wxyz: [f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = quat_wxyz;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let g = q.inverse_transform_vector(&nalgebra::Vector3::new(0.0, 0.0, -1.0));
    [g.x, g.y, g.z]
}

/// Builds the 47-value observation exactly as the policy was trained:
/// `[0:3]` gyro × 0.25, `[3:6]` projected gravity, `[6:9]` command × (2, 2, 0.25),
/// `[9:21]` q − default, `[21:33]` dq × 0.05, `[33:45]` previous action,
/// `[45:47]` sin and cos of 2π·phase with phase = (t mod 0.8) / 0.8.
///
/// Non-finite inputs are rejected naming the field (`proprio.q[3]`, …).
pub fn build_observation(
    proprio: &LegProprio,
    command: BaseVelocity,
    last_action: &[f32; ACTIONS],
    t: f64,
) -> Result<[f32; OBS_DIM]> {
    all_finite("proprio.gyro", &proprio.gyro)?;
    all_finite("proprio.quat_wxyz", &proprio.quat_wxyz)?;
    all_finite("proprio.q", &proprio.q)?;
    all_finite("proprio.dq", &proprio.dq)?;
    all_finite("command", &[command.vx, command.vy, command.wz])?;
    crate::error::finite("t", t)?;
    let norm = proprio.quat_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm < 1e-6 {
        return Err(LocoError::invalid("proprio.quat_wxyz", "zero quaternion"));
    }
    if let Some(i) = last_action.iter().position(|v| !v.is_finite()) {
        return Err(LocoError::invalid(format!("last_action[{i}]"), "must be finite"));
    }
    let mut o = [0.0f32; OBS_DIM];
    for k in 0..3 {
        o[k] = (proprio.gyro[k] * ANG_VEL_SCALE) as f32;
    }
    let g = projected_gravity(proprio.quat_wxyz);
    for k in 0..3 {
        o[3 + k] = g[k] as f32;
    }
    let cmd = [command.vx, command.vy, command.wz];
    for k in 0..3 {
        o[6 + k] = (cmd[k] * CMD_SCALE[k]) as f32;
    }
    for j in 0..ACTIONS {
        o[9 + j] = (proprio.q[j] - DEFAULT_ANGLES[j]) as f32;
        o[21 + j] = (proprio.dq[j] * DOF_VEL_SCALE) as f32;
        o[33 + j] = last_action[j];
    }
    let phase = t.rem_euclid(PHASE_PERIOD) / PHASE_PERIOD;
    let a = 2.0 * std::f64::consts::PI * phase;
    o[45] = a.sin() as f32;
    o[46] = a.cos() as f32;
    Ok(o)
}

/// Leg joint targets for the body's PD loop.
#[derive(Debug, Clone, PartialEq)]
pub struct LegTargets {
    /// Target positions, rad, G1 order 0–11.
    pub q: [f64; ACTIONS],
    /// Stiffness, N·m/rad.
    pub kp: [f64; ACTIONS],
    /// Damping, N·m·s/rad.
    pub kd: [f64; ACTIONS],
    /// The raw policy action (fed back in the next observation).
    pub action: [f32; ACTIONS],
}

/// Runs a [`LegPolicy`] at 50 Hz: builds the observation, conditions the
/// policy on the gait (its id or its command profile), and turns actions
/// into PD targets.
#[derive(Debug)]
pub struct WalkingController<P: LegPolicy> {
    policy: P,
    last_action: [f32; ACTIONS],
}

impl<P: LegPolicy> WalkingController<P> {
    /// Wraps a policy.
    pub fn new(policy: P) -> Self {
        Self { policy, last_action: [0.0; ACTIONS] }
    }

    /// The wrapped policy.
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// Zeroes the recurrent state and the previous action.
    pub fn reset(&mut self) {
        self.policy.reset();
        self.last_action = [0.0; ACTIONS];
    }

    /// One 50 Hz step at observation time `t` (seconds).
    pub fn step(&mut self, proprio: &LegProprio, gait: GaitId, command: BaseVelocity, t: f64) -> Result<LegTargets> {
        let (cmd, gait_in) = match self.policy.conditioning() {
            Conditioning::GaitInput => (command, Some(gait)),
            Conditioning::CommandProfile => (gait.profile().clamp(command), None),
        };
        let obs = build_observation(proprio, cmd, &self.last_action, t)?;
        let action = self.policy.step(&obs, gait_in)?;
        if let Some(i) = action.iter().position(|v| !v.is_finite()) {
            return Err(LocoError::Onnx(format!("policy produced non-finite action[{i}]")));
        }
        self.last_action = action;
        let mut q = [0.0; ACTIONS];
        for j in 0..ACTIONS {
            q[j] = f64::from(action[j]) * ACTION_SCALE + DEFAULT_ANGLES[j];
        }
        Ok(LegTargets { q, kp: KP, kd: KD, action })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projected_gravity_of_identity_and_tilt() {
        assert_eq!(projected_gravity([1.0, 0.0, 0.0, 0.0]), [0.0, 0.0, -1.0]);
        // 90° pitch about y: gravity moves onto body x.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let g = projected_gravity([s, 0.0, s, 0.0]);
        assert!((g[0] - 1.0).abs() < 1e-12 && g[2].abs() < 1e-12, "{g:?}");
        // matches unitree's closed form for an arbitrary quaternion
        let (w, x, y, z) = (0.9, 0.1, -0.3, 0.2);
        let n = f64::sqrt(w * w + x * x + y * y + z * z);
        let (w, x, y, z) = (w / n, x / n, y / n, z / n);
        let g = projected_gravity([w, x, y, z]);
        let closed = [2.0 * (-z * x + w * y), -2.0 * (z * y + w * x), 1.0 - 2.0 * (w * w + z * z)];
        for k in 0..3 {
            assert!((g[k] - closed[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn observation_layout() {
        let p = LegProprio {
            gyro: [0.4, -0.8, 1.2],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            q: DEFAULT_ANGLES,
            dq: [2.0; ACTIONS],
        };
        let cmd = BaseVelocity { vx: 0.5, vy: -0.1, wz: 0.4 };
        let last = [0.5f32; ACTIONS];
        let o = build_observation(&p, cmd, &last, 0.2).unwrap();
        assert_eq!(&o[0..3], &[0.1, -0.2, 0.3]);
        assert_eq!(&o[3..6], &[0.0, 0.0, -1.0]);
        assert_eq!(&o[6..9], &[1.0, -0.2, 0.1]);
        assert!(o[9..21].iter().all(|v| *v == 0.0));
        assert!(o[21..33].iter().all(|v| (*v - 0.1).abs() < 1e-7));
        assert!(o[33..45].iter().all(|v| *v == 0.5));
        // t = 0.2 → phase 0.25 → sin 1, cos 0
        assert!((o[45] - 1.0).abs() < 1e-6 && o[46].abs() < 1e-6);
        let mut bad = p.clone();
        bad.q[3] = f64::NAN;
        let err = build_observation(&bad, cmd, &last, 0.0).unwrap_err();
        assert_eq!(err.field(), Some("proprio.q[3]"));
    }

    /// The exponent trick of `exp_f32` gives the bits the saturating cast gave.
    #[test]
    fn exp_f32_exponent_from_bits_equals_the_cast() {
        fn with_cast(x: f32) -> f32 {
            const ROUND: f32 = 12_582_912.0;
            let t = x * std::f32::consts::LOG2_E + ROUND;
            let k = t - ROUND;
            let r = x - k * std::f32::consts::LN_2;
            let p = 1.0
                + r * (1.0
                    + r * (1.0 / 2.0 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
            p * f32::from_bits(((k as i32 + 127) as u32) << 23)
        }
        // every 4099th float of [-87, 88], both ends included
        let mut checked = 0;
        for bits in (0..=88.0f32.to_bits()).step_by(4099).chain([88.0f32.to_bits()]) {
            for x in [f32::from_bits(bits), -f32::from_bits(bits).min(87.0)] {
                assert_eq!(exp_f32(x).to_bits(), with_cast(x).to_bits(), "{x}");
                checked += 1;
            }
        }
        assert!(checked > 500_000);
    }

    /// `dot` adds the same products in the same order as sixteen accumulators
    /// in one array (what it was before its lanes were grouped by four).
    #[test]
    fn dot_matches_the_sixteen_accumulator_order() {
        fn plain(a: &[f32], b: &[f32]) -> f32 {
            let mut acc = [0.0f32; 16];
            let (ac, ar) = a.split_at(a.len() - a.len() % 16);
            let (bc, br) = b.split_at(ac.len());
            for (x, y) in ac.chunks_exact(16).zip(bc.chunks_exact(16)) {
                for k in 0..16 {
                    acc[k] += x[k] * y[k];
                }
            }
            let mut s = 0.0;
            for k in 0..8 {
                s += acc[k] + acc[k + 8];
            }
            for (x, y) in ar.iter().zip(br) {
                s += x * y;
            }
            s
        }
        let mut seed = 0x9e37_79b9u32;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            (seed as f32 / u32::MAX as f32 - 0.5) * 4.0
        };
        for n in [0, 5, 16, 32, 47, 64, 111, 112] {
            for _ in 0..50 {
                let a: Vec<f32> = (0..n).map(|_| next()).collect();
                let b: Vec<f32> = (0..n).map(|_| next()).collect();
                assert_eq!(dot(&a, &b).to_bits(), plain(&a, &b).to_bits(), "n = {n}");
            }
        }
    }

    /// `elu` against `expm1` over the range the clamp covers, and at its edges.
    #[test]
    fn elu_matches_expm1() {
        let mut worst = 0.0f32;
        for k in 0..=200_000 {
            let x = -90.0 + 100.0 * k as f32 / 200_000.0;
            let want = if x > 0.0 { x } else { x.exp_m1() };
            worst = worst.max((elu(x) - want).abs());
        }
        assert!(worst < 2e-7, "{worst}");
        assert_eq!(elu(3.5), 3.5);
        assert_eq!(elu(0.0), 0.0);
        assert_eq!(elu(f32::NEG_INFINITY), -1.0);
        assert!(elu(f32::NAN).is_nan());
    }

    #[test]
    fn rejects_what_is_not_the_policy_file() {
        assert!(matches!(PolicyWeights::from_torchscript_zip(b"not a zip"), Err(LocoError::PolicyFormat(_))));
    }
}
