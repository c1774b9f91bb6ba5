//! Upper-body MPC with Clarabel (issue 7 item 4, `reference/control.md`).
//!
//! Sparse formulation over a horizon of `N` stages of `dt` seconds, for the
//! `n` joints of one arm chain (7, or 8 with the waist yaw):
//!
//! * variables `x = [q_1 … q_N]` (joint positions, stage-major); the joint
//!   velocities are eliminated through the dynamics `q_{k+1} = q_k + dt·u_k`,
//!   i.e. `u_k = (q_{k+1} − q_k)/dt` with `q_0` the measured state. This is the
//!   same QP as with `u` and `q` both as variables and the dynamics as
//!   equalities (every term and row below is the same function of the
//!   trajectory), but the KKT system shrinks from 1060 to 780 rows at 7 DoF,
//!   N = 20, its LDLᵀ factor from 5523 to 3201 nonzeros: at the tolerance
//!   that keeps the solution as accurate as before (see
//!   [`MpcConfig::tolerance`]) the closed-loop bench needs 41 % fewer
//!   instructions per tick (callgrind, 100 ticks; 6 interior-point
//!   iterations median either way). Variable ordering alone
//!   changes nothing here: Clarabel's QDLDL applies AMD (interleaving
//!   `[u_k | q_{k+1}]` per stage gave 5514 factor nonzeros instead of 5523);
//! * cost `Σ_k ½ w_k ‖J (q_k − q_0) − e‖²_W` (grasp-frame position, optionally
//!   orientation, tracking through the arm Jacobian linearised at `q_0`; `w_N`
//!   is the terminal weight), `½ w_post ‖N (q_k − q_rest)‖²` (posture in the
//!   task's null space, `N = I − J⁺J`), `½ w_trust ‖q_k − q_0‖²` (keeps the
//!   linearisation honest), `½ w_vel ‖u_k‖²` and `½ w_smooth ‖u_k − u_{k−1}‖²`
//!   (on every stage unless [`MpcConfig::smooth_stages`] says fewer)
//!   with `u_{−1}` the previously commanded velocity (in `q`: constant
//!   banded terms of `P`, and linear terms in `q_0`, `u_{−1}`);
//! * constraints: joint position limits (with a margin) on every `q_k`,
//!   velocity limits `|u_k| ≤ min(v_joint, v_cap)` (rows `±(q_{k+1} − q_k)/dt`,
//!   so their residuals stay in rad/s), optional acceleration limits, and up
//!   to `max_halfspaces` half-spaces `nᵀ p(q_k) ≥ d + margin` on the hand or
//!   the elbow, linearised with their Jacobians.
//!
//! The sparsity pattern of the full QP is fixed when the controller is
//! built: `P` and `A` are assembled once, and every tick only overwrites
//! their values and `q`, `b`. Unused half-space slots stay in the pattern as
//! rows `0 ≤ 1`.
//!
//! Row screening: Clarabel gets only the rows that can matter this tick, and
//! the solution is checked against all the others.
//!
//! * A position-limit row a joint cannot reach within its stage at full
//!   speed is implied by the velocity rows, and left out (rounded to groups
//!   of stages, so that the subsets repeat).
//! * A joint's velocity rows are left out while last tick's solution,
//!   shifted by one stage, keeps that joint under half its speed limit.
//! * Unused half-space slots are left out. The half-spaces in use are always
//!   kept: leaving out the inactive ones made the interior-point method
//!   slower on the bench's QPs (7 iterations median and 18 at most, instead
//!   of 5 and 8, with the table's half-space active).
//!
//! If the solution breaks a row that was left out (beyond the tolerance),
//! the tick is solved again with that row's group, until none is broken.
//! The solution is then the full QP's: it is optimal for a relaxation of it
//! and feasible for it.
//!
//! A few recently used Clarabel solvers are kept, one per row subset, each
//! with a fixed pattern; a tick uses the smallest one whose rows include the
//! wanted ones (within a few stages' worth of extra rows), else builds one.
//! The values go in through `update_P/q/A/b` (presolve and zero-dropping
//! off), which reuses the symbolic factorisation. On the closed-loop bench
//! (`benches/mpc.rs`) the KKT system shrinks from 780 to about 225 rows, the
//! solve takes 0.6× as long, no tick is solved twice and 8 solvers are
//! built in 1000 ticks. In the paper bench's episodes the arm moves much
//! more: 1.9 % of the solves were re-solves and 28 % built a solver (a build
//! costs about 1.1–1.3 solves). [`UpperBodyMpc::stats`] counts them.
//!
//! A `time_limit` bounds each solve; on `MaxTime` (or any non-solved status)
//! the previous trajectory, shifted by one stage, is kept.
//!
//! Simplifications: one Jacobian (at `q_0`) for all stages, re-linearised
//! every tick in closed loop; half-spaces are linear in the hand or elbow
//! position only (the margin absorbs the linearisation error); the output is
//! finally projected onto the joint and velocity boxes so tiny solver
//! tolerance violations never reach the body.

use crate::error::{ExecError, Result, all_finite};
use crate::kinematics::ArmKinematics;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, DVector, Matrix6xX, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// MPC parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcConfig {
    /// Horizon length N.
    pub horizon: usize,
    /// Stage duration, s.
    pub dt: f64,
    /// Position tracking weight per stage (1/m²).
    pub w_pos: f64,
    /// Position tracking weight of the last stage.
    pub w_terminal: f64,
    /// Orientation weight relative to position, applied when the target has
    /// an orientation (the coordinator gives one while a hand carries
    /// something: the grasp's, heading following the pelvis). Measured at
    /// 0.4 on 24 December: a bottle lifted tilted 5° in the grasp instead
    /// of 12° (tidy-desk seed 6, where the 12° knocked the can beside it
    /// off the desk), and the paper bench's full system came out 159/160
    /// instead of 158/160, but 3.4 % more ticks, and tidy-desk with
    /// tabletop-sorting on seeds 21–40 38/40 against 39/40; within the noise
    /// of one run, so the default stays. Tried again the same night at 0.4 in
    /// the Lift and Lower phases only (where tabletop-sorting seed 10's can,
    /// tilted 16° while lowered, caught the tray's wall and shoved the tray,
    /// and the bottle in it fell off the table): tidy-desk seed 6 and
    /// tabletop-sorting seed 10 succeeded, but tidy-desk seeds 2 and 3 failed
    /// instead (158/160 again), the no-supervisor variant 116/160, with
    /// 3.0 % more ticks. Not taken either.
    pub w_rot: f64,
    /// Null-space posture weight.
    pub w_posture: f64,
    /// Trust-region weight towards the current posture.
    pub w_trust: f64,
    /// Velocity weight.
    pub w_vel: f64,
    /// Smoothness (velocity change) weight.
    pub w_smooth: f64,
    /// Stages whose velocity change `u_k − u_{k−1}` is penalised with
    /// `w_smooth`: `k < smooth_stages`, or every stage when none (the
    /// default). Fewer stages is a trade of plan smoothness for speed: the
    /// velocity change couples three consecutive stages, and beyond
    /// `smooth_stages` the factor fills a band of one stage instead of two.
    /// Measured at 4 (the velocities the coordinator sends, its
    /// `setpoints_ahead`, and the change from the last command), same run:
    /// the closed-loop bench's factor has 2409 nonzeros instead of 3201, the
    /// solve median is 657 µs instead of 800 µs (0.82×) at the same
    /// iteration counts; but on the bench's tidy-desk and tabletop-sorting
    /// seeds 1–40 the full system succeeded in 71 of 80 episodes against
    /// 76 of 80 with every stage smoothed (the hand knocked more things
    /// over), so the default keeps every stage.
    pub smooth_stages: Option<usize>,
    /// Cap on every joint speed, rad/s, on top of the joint's own limit.
    pub max_joint_speed: f64,
    /// Acceleration limit, rad/s², or none.
    pub max_joint_accel: Option<f64>,
    /// Margin kept from joint position limits, rad.
    pub joint_margin: f64,
    /// Number of half-space slots in the fixed structure.
    pub max_halfspaces: usize,
    /// Extra clearance added to every half-space, m.
    pub halfspace_margin: f64,
    /// Solver tolerance (gap and feasibility). The default 3e-7 is chosen for
    /// accuracy, not speed: in the positions-only formulation (module docs) it
    /// gives the first-step velocities at least as accurately as 1e-5 did
    /// with velocities and positions as variables. Measured on the
    /// closed-loop bench against OSQP at 1e-10, every 10th of 1000 ticks,
    /// |u₀ − u₀*|: median 1.0e-7 rad/s (was 1.3e-7), p90 5.2e-5 (1.1e-4),
    /// max 7.7e-4 (8.8e-4); at 1e-5 it would be median 4.7e-6, p90 1.8e-3.
    pub tolerance: f64,
    /// Wall-clock limit of one solve, s: a guard against a solve that
    /// hangs, not a budget (`max_iter` bounds the work). 50 ms, half a
    /// tick: at 10 ms a loaded machine (two bench workers and a build)
    /// preempted solves past the limit, the previous trajectory was kept,
    /// and the same simulated episode came out differently from run to run
    /// (tidy-desk seed 12: 1183 ticks alone, 1111 beside three busy loops).
    pub time_limit: f64,
    /// Iteration limit of one solve.
    pub max_iter: u32,
    /// Clarabel's Ruiz equilibration. Off by default: it is computed once,
    /// from the first tick's data, and stays frozen while `update_*` change
    /// the values, so later ticks would be scaled for the wrong problem; the
    /// problem is well scaled by construction (rad, rad/s, m). Measured on
    /// the closed-loop bench (with velocities and positions as variables,
    /// tolerance 1e-5): 7 → 6 interior-point iterations and about 15 %
    /// faster with it off.
    pub equilibrate: bool,
}

impl Default for MpcConfig {
    fn default() -> Self {
        Self {
            horizon: 20,
            dt: 0.05,
            w_pos: 20.0,
            w_terminal: 200.0,
            w_rot: 0.1,
            w_posture: 0.05,
            w_trust: 0.02,
            w_vel: 0.01,
            w_smooth: 0.2,
            smooth_stages: None,
            max_joint_speed: 1.5,
            max_joint_accel: None,
            joint_margin: 0.02,
            max_halfspaces: 4,
            halfspace_margin: 0.01,
            tolerance: 3e-7,
            time_limit: 0.05,
            max_iter: 50,
            equilibrate: false,
        }
    }
}

/// Which point of the arm a half-space applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum BodyPoint {
    /// The grasp frame origin.
    Hand,
    /// The elbow.
    Elbow,
}

/// `normal · p ≥ offset` for a point of the arm, pelvis frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HalfSpace {
    /// Which point.
    pub point: BodyPoint,
    /// Outward normal (need not be unit; it is normalised).
    pub normal: [f64; 3],
    /// Offset, m.
    pub offset: f64,
}

impl HalfSpace {
    /// Signed clearance of `p` (positive = inside the allowed side).
    pub fn clearance(&self, p: &Vector3<f64>) -> f64 {
        let n = Vector3::from(self.normal);
        let norm = n.norm();
        if norm < 1e-12 {
            return f64::INFINITY;
        }
        n.dot(p) / norm - self.offset / norm
    }
}

/// The tracking target of one tick, pelvis frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcTarget {
    /// Grasp-frame position, m.
    pub position: Vector3<f64>,
    /// Grasp-frame orientation, if it matters.
    pub orientation: Option<UnitQuaternion<f64>>,
}

/// Outcome class of a solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MpcStatus {
    /// Solved to tolerance.
    Solved,
    /// Solved to reduced accuracy.
    AlmostSolved,
    /// Time limit hit: previous trajectory kept.
    KeptPreviousMaxTime,
    /// Any other failure: previous trajectory kept (or hold when none).
    KeptPrevious,
}

/// The plan of one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSolution {
    /// Joint positions `q_1 … q_N`.
    pub positions: Vec<Vec<f64>>,
    /// Joint velocities `u_0 … u_{N−1}`.
    pub velocities: Vec<Vec<f64>>,
    /// What happened.
    pub status: MpcStatus,
    /// Wall time of the solver call (update + solve), s.
    pub solve_time: f64,
    /// Interior-point iterations.
    pub iterations: u32,
    /// Current grasp-frame position error, m.
    pub position_error: f64,
}

/// One QP of the sequence, as handed to Clarabel (for the OSQP peer).
#[derive(Debug, Clone, PartialEq)]
pub struct QpValues {
    /// Values of P (upper triangle), in the fixed pattern's order.
    pub p: Vec<f64>,
    /// Linear cost.
    pub q: Vec<f64>,
    /// Values of A in the fixed pattern's order.
    pub a: Vec<f64>,
    /// Right-hand side.
    pub b: Vec<f64>,
}

/// A CSC pattern under construction with stable slots.
#[derive(Debug, Default)]
struct Pattern {
    entries: Vec<(usize, usize)>, // (row, col)
}

impl Pattern {
    fn push(&mut self, row: usize, col: usize) -> usize {
        self.entries.push((row, col));
        self.entries.len() - 1
    }
    /// CSC arrays and, per entry, its index into `nzval`.
    fn build(&self, m: usize, n: usize) -> (CscMatrix<f64>, Vec<usize>) {
        let mut order: Vec<usize> = (0..self.entries.len()).collect();
        order.sort_by_key(|&e| (self.entries[e].1, self.entries[e].0));
        let mut colptr = vec![0usize; n + 1];
        let mut rowval = Vec::with_capacity(order.len());
        let mut slot = vec![0usize; self.entries.len()];
        for (k, &e) in order.iter().enumerate() {
            let (r, c) = self.entries[e];
            colptr[c + 1] += 1;
            rowval.push(r);
            slot[e] = k;
        }
        for c in 0..n {
            colptr[c + 1] += colptr[c];
        }
        let nz = vec![0.0; order.len()];
        (CscMatrix::new(m, n, colptr, rowval, nz), slot)
    }
}

/// Positions and velocities of a planned trajectory.
type Plan = (Vec<Vec<f64>>, Vec<Vec<f64>>);

/// An affine expression `Σ cᵢ xᵢ + c_q·q0[j] + c_u·u_prev[j]` of one joint `j`.
#[derive(Debug, Clone, Default)]
struct Affine {
    terms: Vec<(usize, f64)>,
    cq: f64,
    cu: f64,
}

impl Affine {
    /// `self + s·other`, merging equal variables.
    fn add(mut self, s: f64, other: &Affine) -> Affine {
        for &(i, c) in &other.terms {
            match self.terms.iter_mut().find(|t| t.0 == i) {
                Some(t) => t.1 += s * c,
                None => self.terms.push((i, s * c)),
            }
        }
        self.cq += s * other.cq;
        self.cu += s * other.cu;
        self
    }
}

/// A constraint row `s·(expression) ≤ limit` of one joint: `b = limit − s·(c_q q0 + c_u u_prev)`.
#[derive(Debug, Clone, Copy)]
struct AffineRow {
    joint: usize,
    limit: f64,
    cq: f64,
    cu: f64,
}

/// The upper-body MPC of one arm chain; build once, call [`UpperBodyMpc::solve`] every tick.
pub struct UpperBodyMpc {
    cfg: MpcConfig,
    n: usize,
    vmax: Vec<f64>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    p_csc: CscMatrix<f64>,
    p_qblk: Vec<usize>, // per stage, per (i ≤ j) in row-major upper order
    p_base: Vec<f64>,   // the velocity and smoothness terms (constant)
    q_cq: Vec<f64>,     // linear cost: coefficient of q0[joint] per variable
    q_cu: Vec<f64>,     // linear cost: coefficient of u_prev[joint] per variable
    a_csc: CscMatrix<f64>,
    a_hs: Vec<usize>, // per slot, per stage, per joint
    pos_row0: usize,
    affine_rows: Vec<AffineRow>, // velocity (and acceleration) rows, from `affine_row0`
    affine_row0: usize,
    hs_row0: usize,
    m: usize,
    p_vals: Vec<f64>,
    a_vals: Vec<f64>,
    q_vec: Vec<f64>,
    b_vec: Vec<f64>,
    solvers: Vec<RowSubsetSolver>, // at most `SOLVER_CACHE`
    current: Option<usize>,        // the entry of `solvers` that solved last
    stamp: u64,                    // use counter for the least-recently-used eviction
    stats: MpcStats,
    last_x: Option<Vec<f64>>, // the last solved QP's primal solution, for the next tick's screening
    previous: Option<Plan>,
}

/// How many Clarabel solvers, one per row subset, are kept (least recently
/// used evicted).
const SOLVER_CACHE: usize = 8;

/// The position-limit rows of one joint side are kept from a stage that is
/// a multiple of this plus one, at or before the first stage where the limit
/// is reachable: fewer distinct row subsets for a few more rows (closed-loop
/// bench, computed from its QPs with 8 solvers kept: with groups of 5, about
/// 10 of the 280 rows and 8 solver builds in 1000 ticks; with single stages
/// 4 rows but 139 builds).
const ROW_GROUP: usize = 5;

/// A joint's velocity rows are given to the solver when last tick's plan,
/// shifted by one stage, comes within this fraction of its speed limit.
const SCREEN_VELOCITY: f64 = 0.5;

/// Counters of the row screening (see the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct MpcStats {
    /// Rows of the QP handed to Clarabel in the last solve.
    pub rows: usize,
    /// Clarabel solves (one per tick, plus the re-solves).
    pub solves: usize,
    /// Solves repeated with more rows because the solution broke a row that was left out.
    pub resolves: usize,
    /// Solvers built (a row subset not in the cache).
    pub builds: usize,
}

/// Which rows of the full QP Clarabel gets.
#[derive(Debug, Clone, PartialEq, Eq)]
struct RowKey {
    /// Per joint side (upper, lower of each joint): the first stage whose
    /// position-limit row is kept (`horizon + 1`: none).
    limit_from: Vec<usize>,
    /// Per joint: its velocity rows (every stage, both signs).
    velocity: Vec<bool>,
    /// Half-space slots in use (their rows are always kept).
    halfspaces: usize,
}

impl RowKey {
    /// Whether every row `other` keeps is kept here too.
    fn covers(&self, other: &RowKey) -> bool {
        self.limit_from.iter().zip(&other.limit_from).all(|(a, b)| a <= b)
            && self.velocity.iter().zip(&other.velocity).all(|(a, b)| *a || !*b)
            && self.halfspaces >= other.halfspaces
    }
}

/// A cached solver with more rows than a tick wants is used for it (the
/// extra rows are kept constraints, which change nothing but the work) when
/// it has at most this many times `horizon` rows more: one joint's speed
/// limits in both directions, or a few groups of limit rows. In the paper
/// bench's episodes the arm moves far more than in the closed-loop bench,
/// and with exact matches only, 42 % of the solves built a new solver.
const REUSE_EXTRA_STAGES: usize = 2;

/// A Clarabel solver for one subset of the QP's rows, with its gather maps.
struct RowSubsetSolver {
    key: RowKey,
    keep: Vec<bool>,      // per row of the full A, whether it is kept (`kept_rows`)
    rows: Vec<usize>,     // kept rows of the full A, ascending
    a_gather: Vec<usize>, // per nonzero of the subset's A, its index in the full A
    a_sub: Vec<f64>,
    b_sub: Vec<f64>,
    solver: DefaultSolver<f64>,
    used: u64,
}

impl std::fmt::Debug for UpperBodyMpc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UpperBodyMpc")
            .field("dof", &self.n)
            .field("horizon", &self.cfg.horizon)
            .field("variables", &(self.n * self.cfg.horizon))
            .field("constraints", &self.m)
            .finish()
    }
}

impl UpperBodyMpc {
    /// Builds the fixed QP structure for `arm`.
    pub fn new(arm: &dyn ArmKinematics, cfg: MpcConfig) -> Result<Self> {
        if cfg.horizon == 0 {
            return Err(ExecError::invalid("mpc.horizon", "must be at least 1"));
        }
        for (f, v) in [
            ("mpc.dt", cfg.dt),
            ("mpc.max_joint_speed", cfg.max_joint_speed),
            ("mpc.tolerance", cfg.tolerance),
            ("mpc.time_limit", cfg.time_limit),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ExecError::invalid(f, format!("must be positive, got {v}")));
            }
        }
        let n = arm.dof();
        let nn = cfg.horizon;
        let dt = cfg.dt;
        let bounds = arm.bounds();
        if bounds.len() != n {
            return Err(ExecError::invalid("arm.bounds", "one bound per joint"));
        }
        let vmax: Vec<f64> = bounds.iter().map(|b| b.velocity.min(cfg.max_joint_speed)).collect();
        let lower: Vec<f64> = bounds.iter().map(|b| b.lower + cfg.joint_margin).collect();
        let upper: Vec<f64> = bounds.iter().map(|b| b.upper - cfg.joint_margin).collect();
        let nx = n * nn;
        let qi = |k: usize, j: usize| (k - 1) * n + j; // k = 1..=N
        // u_k[j] = (q_{k+1}[j] − q_k[j]) / dt, q_0 the measured posture
        let u = |k: usize, j: usize| -> Affine {
            let mut a = Affine { terms: vec![(qi(k + 1, j), 1.0 / dt)], cq: 0.0, cu: 0.0 };
            if k == 0 {
                a.cq = -1.0 / dt;
            } else {
                a.terms.push((qi(k, j), -1.0 / dt));
            }
            a
        };
        // u_k − u_{k−1}, with u_{−1} the previously commanded velocity
        let du = |k: usize, j: usize| -> Affine {
            if k == 0 {
                let mut a = u(0, j);
                a.cu = -1.0;
                a
            } else {
                u(k, j).add(-1.0, &u(k - 1, j))
            }
        };

        // ---- P (upper triangle): the velocity and smoothness terms ½ w e², then the q blocks
        let mut p_map: std::collections::BTreeMap<(usize, usize), f64> = std::collections::BTreeMap::new();
        let mut q_cq = vec![0.0; nx];
        let mut q_cu = vec![0.0; nx];
        let mut square = |w: f64, e: &Affine| {
            for &(a, ca) in &e.terms {
                for &(b, cb) in &e.terms {
                    if a <= b {
                        *p_map.entry((a, b)).or_insert(0.0) += w * ca * cb;
                    }
                }
                q_cq[a] += w * ca * e.cq;
                q_cu[a] += w * ca * e.cu;
            }
        };
        for k in 0..nn {
            for j in 0..n {
                square(cfg.w_vel, &u(k, j));
                if cfg.smooth_stages.is_none_or(|s| k < s) {
                    square(cfg.w_smooth, &du(k, j));
                }
            }
        }
        for k in 1..=nn {
            for i in 0..n {
                for j in i..n {
                    p_map.entry((qi(k, i), qi(k, j))).or_insert(0.0);
                }
            }
        }
        let mut pp = Pattern::default();
        let mut p_base_e = Vec::with_capacity(p_map.len());
        let mut p_entry = std::collections::BTreeMap::new();
        for (&(r, c), &v) in &p_map {
            let e = pp.push(r, c);
            p_entry.insert((r, c), e);
            p_base_e.push((e, v));
        }
        let (p_csc, p_slot) = pp.build(nx, nx);
        let mut p_base = vec![0.0; p_csc.nzval.len()];
        for (e, v) in p_base_e {
            p_base[p_slot[e]] = v;
        }
        let mut p_qblk = Vec::with_capacity(nn * n * (n + 1) / 2);
        for k in 1..=nn {
            for i in 0..n {
                for j in i..n {
                    p_qblk.push(p_slot[p_entry[&(qi(k, i), qi(k, j))]]);
                }
            }
        }

        // ---- A
        let mut ap = Pattern::default();
        let mut a_static_entries: Vec<(usize, f64)> = Vec::new();
        let mut row = 0usize;
        // position limits
        let pos_row0 = row;
        for k in 1..=nn {
            for j in 0..n {
                a_static_entries.push((ap.push(row, qi(k, j)), 1.0));
                a_static_entries.push((ap.push(row + 1, qi(k, j)), -1.0));
                row += 2;
            }
        }
        // velocity limits |u_k| ≤ v, and acceleration limits |u_k − u_{k−1}| ≤ a·dt
        let affine_row0 = row;
        let mut affine_rows = Vec::new();
        let mut affine_row = |row: &mut usize, e: &Affine, j: usize, limit: f64| {
            for s in [1.0, -1.0] {
                for &(i, c) in &e.terms {
                    a_static_entries.push((ap.push(*row, i), s * c));
                }
                affine_rows.push(AffineRow { joint: j, limit, cq: s * e.cq, cu: s * e.cu });
                *row += 1;
            }
        };
        for k in 0..nn {
            for j in 0..n {
                affine_row(&mut row, &u(k, j), j, vmax[j]);
            }
        }
        if let Some(acc) = cfg.max_joint_accel {
            for k in 0..nn {
                for j in 0..n {
                    affine_row(&mut row, &du(k, j), j, acc * dt);
                }
            }
        }
        // half-space slots
        let hs_row0 = row;
        let mut a_hs_e = Vec::with_capacity(cfg.max_halfspaces * nn * n);
        for _s in 0..cfg.max_halfspaces {
            for k in 1..=nn {
                for j in 0..n {
                    a_hs_e.push(ap.push(row, qi(k, j)));
                }
                row += 1;
            }
        }
        let m = row;
        let (a_csc, a_slot) = ap.build(m, nx);
        let mut a_vals = vec![0.0; a_csc.nzval.len()];
        for (e, v) in a_static_entries {
            a_vals[a_slot[e]] = v;
        }
        let a_hs = a_hs_e.iter().map(|&e| a_slot[e]).collect();
        Ok(Self {
            n,
            vmax,
            lower,
            upper,
            p_vals: p_base.clone(),
            p_csc,
            p_qblk,
            p_base,
            q_cq,
            q_cu,
            a_vals,
            a_csc,
            a_hs,
            pos_row0,
            affine_rows,
            affine_row0,
            hs_row0,
            m,
            q_vec: vec![0.0; nx],
            b_vec: vec![0.0; m],
            solvers: Vec::new(),
            current: None,
            stamp: 0,
            stats: MpcStats::default(),
            last_x: None,
            previous: None,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &MpcConfig {
        &self.cfg
    }

    /// Changes the per-solve time limit (seconds) of this and later solves.
    pub fn set_time_limit(&mut self, seconds: f64) -> Result<()> {
        if !(seconds.is_finite() && seconds > 0.0) {
            return Err(ExecError::invalid("mpc.time_limit", format!("must be positive, got {seconds}")));
        }
        self.cfg.time_limit = seconds;
        let settings = self.settings()?;
        for entry in &mut self.solvers {
            entry.solver.update_settings(settings.clone()).map_err(|e| ExecError::Solver(e.to_string()))?;
        }
        Ok(())
    }

    /// Forgets the previous trajectory (call when a new primitive starts).
    pub fn reset(&mut self) {
        self.previous = None;
        self.last_x = None;
    }

    /// Number of variables and constraints `(n, m)`, and of equality rows.
    pub fn dimensions(&self) -> (usize, usize, usize) {
        (self.n * self.cfg.horizon, self.m, 0)
    }

    /// The fixed sparsity pattern `(P colptr, P rowval, A colptr, A rowval)`.
    pub fn pattern(&self) -> (&[usize], &[usize], &[usize], &[usize]) {
        (&self.p_csc.colptr, &self.p_csc.rowval, &self.a_csc.colptr, &self.a_csc.rowval)
    }

    /// The values of the QP solved last.
    pub fn last_qp(&self) -> QpValues {
        QpValues { p: self.p_vals.clone(), q: self.q_vec.clone(), a: self.a_vals.clone(), b: self.b_vec.clone() }
    }

    /// Sizes of the KKT system and of its LDLᵀ factor `(nnz KKT, nnz L)`, once set up.
    pub fn kkt_nonzeros(&self) -> Option<(usize, usize)> {
        self.last_solver().map(|s| (s.info.linsolver.nnzA, s.info.linsolver.nnzL))
    }

    /// Counters of the row screening so far, and the rows of the last solve.
    pub fn stats(&self) -> MpcStats {
        self.stats
    }

    /// Rows of the full QP handed to Clarabel in the last solve.
    #[cfg(test)]
    fn last_rows(&self) -> &[usize] {
        self.current.map(|i| self.solvers[i].rows.as_slice()).unwrap_or(&[])
    }

    fn last_solver(&self) -> Option<&DefaultSolver<f64>> {
        self.current.map(|i| &self.solvers[i].solver)
    }

    /// Clarabel's raw primal solution of the last solve (QP variable order: `q_1 … q_N`).
    pub fn last_raw_solution(&self) -> Option<&[f64]> {
        self.last_solver().map(|s| s.solution.x.as_slice())
    }

    /// The rows Clarabel gets first this tick (module docs, "row screening").
    ///
    /// A position-limit row `q_k ≤ hi` (`≥ lo`) is implied by the velocity
    /// rows of the stages before it whenever `k·dt·v_max ≤ hi − q0` (the
    /// joint cannot get there within `k` stages); the first kept stage is
    /// rounded down to a group of [`ROW_GROUP`] stages, which keeps a few
    /// implied rows but makes the subsets repeat from tick to tick. A
    /// joint's velocity rows are kept where last tick's solution, shifted by
    /// one stage, comes near its limit ([`SCREEN_VELOCITY`]); on the first
    /// tick (or after [`Self::reset`]) all of them. The half-spaces in use
    /// are always kept, the unused slots (the rows `0 ≤ 1`) never.
    fn screen(&self, q0: &[f64], used_halfspaces: usize) -> RowKey {
        let n = self.n;
        let nn = self.cfg.horizon;
        let first = |room: f64, step: f64| -> usize {
            // rounding slack: a row within 1e-9 rad of reachable is kept
            let room = room - 1e-9;
            if step.is_nan() || step <= 0.0 || room < step {
                return 1;
            }
            let k = (room / step).floor();
            if k >= nn as f64 {
                return nn + 1;
            }
            let k = k as usize + 1; // the first k with k·step > room
            (k - 1) / ROW_GROUP * ROW_GROUP + 1
        };
        let mut limit_from = Vec::with_capacity(2 * n);
        for j in 0..n {
            let hi = self.upper[j].max(q0[j]);
            let lo = self.lower[j].min(q0[j]);
            for room in [hi - q0[j], q0[j] - lo] {
                limit_from.push(first(room, self.cfg.dt * self.vmax[j]));
            }
        }
        let velocity = match &self.last_x {
            Some(x) => {
                // last tick's q_2 … q_N, q_N as this tick's q_1 … q_N
                let guess: Vec<f64> = (0..nn).flat_map(|k| &x[(k + 1).min(nn - 1) * n..][..n]).copied().collect();
                let slack = self.slack(&guess);
                (0..n)
                    .map(|j| {
                        (0..nn).any(|k| {
                            let r = self.affine_row0 + (k * n + j) * 2;
                            slack[r].min(slack[r + 1]) < SCREEN_VELOCITY * self.vmax[j]
                        })
                    })
                    .collect()
            }
            None => vec![true; n],
        };
        RowKey { limit_from, velocity, halfspaces: used_halfspaces.min(self.cfg.max_halfspaces) }
    }

    /// Which rows of the full QP `key` keeps.
    fn kept_rows(&self, key: &RowKey) -> Vec<bool> {
        let n = self.n;
        let nn = self.cfg.horizon;
        let mut keep = vec![true; self.m]; // acceleration rows, if any, are always kept
        for k in 1..=nn {
            for j in 0..n {
                let r = self.pos_row0 + ((k - 1) * n + j) * 2;
                keep[r] = k >= key.limit_from[2 * j];
                keep[r + 1] = k >= key.limit_from[2 * j + 1];
            }
        }
        for k in 0..nn {
            for j in 0..n {
                let r = self.affine_row0 + (k * n + j) * 2;
                keep[r] = key.velocity[j];
                keep[r + 1] = key.velocity[j];
            }
        }
        keep[self.hs_row0 + key.halfspaces * nn..self.hs_row0 + self.cfg.max_halfspaces * nn].fill(false);
        keep
    }

    /// `b − A x` of the full QP at this tick's values.
    fn slack(&self, x: &[f64]) -> Vec<f64> {
        let a = &self.a_csc;
        let mut s = self.b_vec.clone();
        for (c, &xc) in x.iter().enumerate().take(a.n) {
            for i in a.colptr[c]..a.colptr[c + 1] {
                s[a.rowval[i]] -= self.a_vals[i] * xc;
            }
        }
        s
    }

    /// The row subset of cache slot `slot` widened by every row it leaves
    /// out that its solution breaks (beyond the tolerance), or `None` when
    /// the solution keeps them all.
    fn widened(&self, slot: usize) -> Option<RowKey> {
        let n = self.n;
        let nn = self.cfg.horizon;
        let RowSubsetSolver { key, keep, solver, .. } = &self.solvers[slot];
        let slack = self.slack(&solver.solution.x);
        let tol = self.cfg.tolerance;
        let broken = |r: usize| !keep[r] && slack[r] < -tol * (1.0 + self.b_vec[r].abs());
        let mut wide = key.clone();
        for k in 1..=nn {
            for j in 0..n {
                for side in 0..2 {
                    if broken(self.pos_row0 + ((k - 1) * n + j) * 2 + side) {
                        wide.limit_from[2 * j + side] = 1;
                    }
                }
            }
        }
        for k in 0..nn {
            for j in 0..n {
                let r = self.affine_row0 + (k * n + j) * 2;
                if broken(r) || broken(r + 1) {
                    wide.velocity[j] = true;
                }
            }
        }
        (wide != *key).then_some(wide)
    }

    /// Solves this tick's values on the rows `key` keeps, with a cached
    /// solver or a new one; returns the cache slot.
    fn solve_rows(&mut self, key: RowKey) -> Result<usize> {
        self.stamp += 1;
        self.stats.solves += 1;
        // the smallest cached solver whose rows include the wanted ones,
        // unless it carries more than `REUSE_EXTRA_STAGES` stages' worth of
        // rows beyond them
        let wanted = self.kept_rows(&key).iter().filter(|k| **k).count();
        let reuse = self
            .solvers
            .iter()
            .enumerate()
            .filter(|(_, e)| e.key.covers(&key) && e.rows.len() <= wanted + REUSE_EXTRA_STAGES * self.cfg.horizon)
            .min_by_key(|(_, e)| e.rows.len())
            .map(|(i, _)| i);
        let slot = match reuse {
            Some(i) => {
                let entry = &mut self.solvers[i];
                entry.used = self.stamp;
                for (v, &g) in entry.a_sub.iter_mut().zip(&entry.a_gather) {
                    *v = self.a_vals[g];
                }
                for (v, &r) in entry.b_sub.iter_mut().zip(&entry.rows) {
                    *v = self.b_vec[r];
                }
                let solver = &mut entry.solver;
                let upd = solver
                    .update_P(&self.p_vals)
                    .and_then(|_| solver.update_q(&self.q_vec))
                    .and_then(|_| solver.update_A(&entry.a_sub))
                    .and_then(|_| solver.update_b(&entry.b_sub));
                upd.map_err(|e| ExecError::Solver(e.to_string()))?;
                solver.solve();
                i
            }
            None => {
                let mut entry = self.build_solver(key)?;
                entry.solver.solve();
                self.stats.builds += 1;
                if self.solvers.len() < SOLVER_CACHE {
                    self.solvers.push(entry);
                    self.solvers.len() - 1
                } else {
                    let (i, _) = self
                        .solvers
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, e)| e.used)
                        .ok_or_else(|| ExecError::Solver("empty solver cache".into()))?;
                    self.solvers[i] = entry;
                    i
                }
            }
        };
        self.current = Some(slot);
        self.stats.rows = self.solvers[slot].rows.len();
        Ok(slot)
    }

    /// A solver for the rows `key` keeps, set up with this tick's values.
    fn build_solver(&self, key: RowKey) -> Result<RowSubsetSolver> {
        let keep = self.kept_rows(&key);
        let mut new_row = vec![usize::MAX; self.m];
        let mut rows = Vec::new();
        for (r, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
            new_row[r] = rows.len();
            rows.push(r);
        }
        let full = &self.a_csc;
        let mut colptr = Vec::with_capacity(full.n + 1);
        let mut rowval = Vec::new();
        let mut a_gather = Vec::new();
        colptr.push(0);
        for c in 0..full.n {
            for i in full.colptr[c]..full.colptr[c + 1] {
                let r = new_row[full.rowval[i]];
                if r != usize::MAX {
                    rowval.push(r);
                    a_gather.push(i);
                }
            }
            colptr.push(rowval.len());
        }
        let a_sub: Vec<f64> = a_gather.iter().map(|&g| self.a_vals[g]).collect();
        let b_sub: Vec<f64> = rows.iter().map(|&r| self.b_vec[r]).collect();
        let a = CscMatrix::new(rows.len(), full.n, colptr, rowval, a_sub.clone());
        let mut p = self.p_csc.clone();
        p.nzval.copy_from_slice(&self.p_vals);
        let cones = [SupportedConeT::NonnegativeConeT(rows.len())];
        let solver = DefaultSolver::new(&p, &self.q_vec, &a, &b_sub, &cones, self.settings()?)
            .map_err(|e| ExecError::Solver(e.to_string()))?;
        Ok(RowSubsetSolver { key, keep, rows, a_gather, a_sub, b_sub, solver, used: self.stamp })
    }

    fn settings(&self) -> Result<DefaultSettings<f64>> {
        let tol = self.cfg.tolerance;
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(self.cfg.max_iter)
            .time_limit(self.cfg.time_limit)
            .tol_gap_abs(tol)
            .tol_gap_rel(tol)
            .tol_feas(tol)
            .tol_ktratio(tol.sqrt().clamp(1e-6, 1e-3))
            .iterative_refinement_enable(false)
            .equilibrate_enable(self.cfg.equilibrate)
            // Clarabel's default is 0.99; going closer to the boundary cut
            // the closed-loop bench's instruction count by 6.6 % (callgrind,
            // 100 ticks, u-and-q formulation) at the same tolerance and
            // iteration median; the solution accuracy is set by the tolerance.
            .max_step_fraction(0.999)
            .build()
            .map_err(|e| ExecError::Solver(e.to_string()))
    }

    /// Plans one tick.
    ///
    /// `q0` is the measured arm posture, `u_prev` the velocity commanded last
    /// tick, `target` the grasp-frame target and `halfspaces` at most
    /// `max_halfspaces` constraints (extra ones are an error naming the field).
    pub fn solve(
        &mut self,
        arm: &dyn ArmKinematics,
        q0: &[f64],
        u_prev: &[f64],
        target: &MpcTarget,
        halfspaces: &[HalfSpace],
    ) -> Result<MpcSolution> {
        let n = self.n;
        let nn = self.cfg.horizon;
        let dt = self.cfg.dt;
        if q0.len() != n {
            return Err(ExecError::invalid("arm.q", format!("{} values, expected {n}", q0.len())));
        }
        if u_prev.len() != n {
            return Err(ExecError::invalid("arm.u_prev", format!("{} values, expected {n}", u_prev.len())));
        }
        all_finite("arm.q", q0)?;
        all_finite("arm.u_prev", u_prev)?;
        all_finite("target.position", target.position.as_slice())?;
        if halfspaces.len() > self.cfg.max_halfspaces {
            return Err(ExecError::invalid(
                "halfspaces",
                format!("{} given, at most {}", halfspaces.len(), self.cfg.max_halfspaces),
            ));
        }
        for (i, h) in halfspaces.iter().enumerate() {
            all_finite(&format!("halfspaces[{i}].normal"), &h.normal)?;
            crate::error::finite(&format!("halfspaces[{i}].offset"), h.offset)?;
        }

        // ---- linearisation
        let pose = arm.fk(q0);
        let jac = arm.jacobian(q0);
        let p0 = pose.translation.vector;
        let mut e = [0.0; 6];
        let pe = target.position - p0;
        e[..3].copy_from_slice(pe.as_slice());
        let mut wdiag = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0];
        if let Some(rot) = target.orientation {
            let er = (rot * pose.rotation.inverse()).scaled_axis();
            e[3..].copy_from_slice(er.as_slice());
            wdiag[3..].fill(self.cfg.w_rot);
        }
        let jd = DMatrix::from_fn(6, n, |r, c| jac[(r, c)]);
        let w = DMatrix::from_diagonal(&DVector::from_row_slice(&wdiag));
        let jtw = jd.transpose() * &w; // n×6
        let h_task = &jtw * &jd; // n×n
        let q0v = DVector::from_row_slice(q0);
        let ev = DVector::from_row_slice(&e);
        let g_task = &jtw * (&jd * &q0v + &ev); // n
        // null-space projector of the weighted task rows
        let rows: Vec<usize> = (0..6).filter(|&r| wdiag[r] > 0.0).collect();
        let jt = DMatrix::from_fn(rows.len(), n, |r, c| jd[(rows[r], c)]);
        let lam2 = 1e-4;
        let jjt = &jt * jt.transpose() + DMatrix::identity(rows.len(), rows.len()) * lam2;
        let pinv = match jjt.clone().cholesky() {
            Some(ch) => jt.transpose() * ch.inverse(),
            None => DMatrix::zeros(n, rows.len()),
        };
        let nsp = DMatrix::identity(n, n) - &pinv * &jt;
        let ntn = nsp.transpose() * &nsp;
        let rest = DVector::from_vec(arm.rest_posture());
        let g_post = &ntn * &rest;

        // ---- P values: the constant velocity terms plus the q blocks
        self.p_vals.copy_from_slice(&self.p_base);
        let mut idx = 0;
        for k in 1..=nn {
            let wk = if k == nn { self.cfg.w_terminal } else { self.cfg.w_pos };
            for i in 0..n {
                for j in i..n {
                    let mut v = wk * h_task[(i, j)] + self.cfg.w_posture * ntn[(i, j)];
                    if i == j {
                        v += self.cfg.w_trust;
                    }
                    self.p_vals[self.p_qblk[idx]] += v;
                    idx += 1;
                }
            }
        }
        // ---- q
        for k in 1..=nn {
            let wk = if k == nn { self.cfg.w_terminal } else { self.cfg.w_pos };
            for j in 0..n {
                let i = (k - 1) * n + j;
                self.q_vec[i] = self.q_cq[i] * q0[j] + self.q_cu[i] * u_prev[j]
                    - wk * g_task[j]
                    - self.cfg.w_posture * g_post[j]
                    - self.cfg.w_trust * q0[j];
            }
        }
        // ---- b (and the half-space rows of A)
        let mut r = self.pos_row0;
        for _k in 1..=nn {
            for j in 0..n {
                // never demand more than the current state satisfies
                self.b_vec[r] = self.upper[j].max(q0[j]);
                self.b_vec[r + 1] = -(self.lower[j].min(q0[j]));
                r += 2;
            }
        }
        for (i, ar) in self.affine_rows.iter().enumerate() {
            self.b_vec[self.affine_row0 + i] = ar.limit - ar.cq * q0[ar.joint] - ar.cu * u_prev[ar.joint];
        }
        let hand_j = jac.fixed_rows::<3>(0).into_owned();
        let mut elbow_cache: Option<(Vector3<f64>, nalgebra::Matrix3xX<f64>)> = None;
        for s in 0..self.cfg.max_halfspaces {
            let (coef, rhs): (Vec<f64>, f64) = match halfspaces.get(s) {
                Some(h) => {
                    let nv = Vector3::from(h.normal);
                    let norm = nv.norm();
                    if norm < 1e-12 {
                        (vec![0.0; n], 1.0)
                    } else {
                        let nv = nv / norm;
                        let d = h.offset / norm + self.cfg.halfspace_margin;
                        let (pt, jp) = match h.point {
                            BodyPoint::Hand => (p0, hand_j.clone()),
                            BodyPoint::Elbow => {
                                let c = elbow_cache.get_or_insert_with(|| (arm.elbow(q0), arm.elbow_jacobian(q0)));
                                (c.0, c.1.clone())
                            }
                        };
                        let nj = (nv.transpose() * &jp).transpose(); // n
                        // nᵀ(p0 + J(q − q0)) ≥ d  ⇔  −nᵀJ q ≤ nᵀp0 − nᵀJ q0 − d,
                        // relaxed to the current clearance if already closer.
                        let c0 = nv.dot(&pt);
                        let d = d.min(c0);
                        let rhs = c0 - nj.dot(&q0v) - d;
                        (nj.iter().map(|v| -v).collect(), rhs)
                    }
                }
                None => (vec![0.0; n], 1.0),
            };
            for k in 0..nn {
                for j in 0..n {
                    self.a_vals[self.a_hs[(s * nn + k) * n + j]] = coef[j];
                }
                self.b_vec[self.hs_row0 + s * nn + k] = rhs;
            }
        }
        let position_error = pe.norm();

        // ---- solve (wall time of the solver call only, for telemetry)
        let clock = std::time::Instant::now();
        let status;
        let mut key = self.screen(q0, halfspaces.len());
        let mut iterations = 0;
        let slot = loop {
            let slot = self.solve_rows(key)?;
            let solver = &self.solvers[slot].solver;
            iterations += solver.info.iterations;
            if !matches!(solver.solution.status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
                break slot;
            }
            match self.widened(slot) {
                Some(wider) => {
                    self.stats.resolves += 1;
                    key = wider;
                }
                None => break slot,
            }
        };
        let solver = &self.solvers[slot].solver;
        let solve_time = clock.elapsed().as_secs_f64();
        cybo_runtime::metrics::mpc_solve(solve_time);
        let st = solver.solution.status;
        let x = &solver.solution.x;
        let ok = matches!(st, SolverStatus::Solved | SolverStatus::AlmostSolved) && x.iter().all(|v| v.is_finite());
        self.last_x = ok.then(|| x.clone());
        let (positions, velocities) = if ok {
            status = if st == SolverStatus::Solved { MpcStatus::Solved } else { MpcStatus::AlmostSolved };
            // integrate the clipped velocities and clip positions: exact box feasibility
            let mut pos = Vec::with_capacity(nn);
            let mut vel = Vec::with_capacity(nn);
            let mut q = q0.to_vec();
            for k in 0..nn {
                // u_k = (q_{k+1} − q_k) / dt from the solver's positions
                let mut u: Vec<f64> =
                    (0..n).map(|j| (x[k * n + j] - if k == 0 { q0[j] } else { x[(k - 1) * n + j] }) / dt).collect();
                for j in 0..n {
                    let lo = self.lower[j].min(q0[j]);
                    let hi = self.upper[j].max(q0[j]);
                    u[j] = u[j].clamp(-self.vmax[j], self.vmax[j]);
                    let next = (q[j] + dt * u[j]).clamp(lo, hi);
                    u[j] = (next - q[j]) / dt;
                    q[j] = next;
                }
                pos.push(q.clone());
                vel.push(u);
            }
            (pos, vel)
        } else {
            status = if st == SolverStatus::MaxTime { MpcStatus::KeptPreviousMaxTime } else { MpcStatus::KeptPrevious };
            self.shifted_previous(q0)
        };
        self.previous = Some((positions.clone(), velocities.clone()));
        Ok(MpcSolution { positions, velocities, status, solve_time, iterations, position_error })
    }

    /// The previous plan advanced by one stage (hold at the end), or a hold.
    fn shifted_previous(&self, q0: &[f64]) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let nn = self.cfg.horizon;
        match &self.previous {
            Some((pos, vel)) if pos.len() == nn => {
                let mut p: Vec<Vec<f64>> = pos[1..].to_vec();
                let mut v: Vec<Vec<f64>> = vel[1..].to_vec();
                let last = pos[nn - 1].clone();
                p.push(last);
                v.push(vec![0.0; self.n]);
                (p, v)
            }
            _ => (vec![q0.to_vec(); nn], vec![vec![0.0; self.n]; nn]),
        }
    }

    /// Signed clearance of the hand and elbow from every half-space at `q`.
    pub fn clearances(arm: &dyn ArmKinematics, q: &[f64], halfspaces: &[HalfSpace]) -> Vec<f64> {
        let hand = arm.fk(q).translation.vector;
        let elbow = arm.elbow(q);
        halfspaces
            .iter()
            .map(|h| match h.point {
                BodyPoint::Hand => h.clearance(&hand),
                BodyPoint::Elbow => h.clearance(&elbow),
            })
            .collect()
    }
}

/// Differential IK (damped least squares) for when `use_upper_body_mpc` is false.
///
/// `dq = Jᵀ(JJᵀ + λ²I)⁻¹ · k·e + (I − J⁺J)·k_null·(q_rest − q)`, clipped to
/// the velocity caps, integrated over `dt` and clamped into the joint limits.
/// Half-spaces are enforced only by scaling the step down until the hand and
/// elbow clearances do not get worse (no look-ahead: that is what the MPC is for).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DlsIk {
    /// Damping λ.
    pub damping: f64,
    /// Task gain, 1/s.
    pub gain: f64,
    /// Null-space posture gain, 1/s.
    pub null_gain: f64,
    /// Joint speed cap, rad/s.
    pub max_joint_speed: f64,
    /// Margin from joint limits, rad.
    pub joint_margin: f64,
}

impl Default for DlsIk {
    fn default() -> Self {
        Self { damping: 0.05, gain: 2.0, null_gain: 0.5, max_joint_speed: 1.5, joint_margin: 0.02 }
    }
}

impl DlsIk {
    /// One step of `dt` seconds; returns the next posture and the velocity used.
    pub fn step(
        &self,
        arm: &dyn ArmKinematics,
        q: &[f64],
        target: &MpcTarget,
        halfspaces: &[HalfSpace],
        dt: f64,
    ) -> Result<(Vec<f64>, Vec<f64>)> {
        let n = arm.dof();
        if q.len() != n {
            return Err(ExecError::invalid("arm.q", format!("{} values, expected {n}", q.len())));
        }
        all_finite("arm.q", q)?;
        all_finite("target.position", target.position.as_slice())?;
        let pose = arm.fk(q);
        let jac: Matrix6xX<f64> = arm.jacobian(q);
        let mut rows = vec![0usize, 1, 2];
        let mut err = vec![];
        err.extend_from_slice((target.position - pose.translation.vector).as_slice());
        if let Some(rot) = target.orientation {
            let er = (rot * pose.rotation.inverse()).scaled_axis();
            err.extend_from_slice(er.as_slice());
            rows.extend([3, 4, 5]);
        }
        let j = DMatrix::from_fn(rows.len(), n, |r, c| jac[(rows[r], c)]);
        let e = DVector::from_vec(err) * self.gain;
        let jjt = &j * j.transpose() + DMatrix::identity(rows.len(), rows.len()) * self.damping.powi(2);
        let inv = jjt.cholesky().ok_or_else(|| ExecError::Solver("damped JJᵀ not positive definite".into()))?.inverse();
        let pinv = j.transpose() * inv;
        let qv = DVector::from_row_slice(q);
        let rest = DVector::from_vec(arm.rest_posture());
        let nsp = DMatrix::identity(n, n) - &pinv * &j;
        let mut dq = &pinv * e + nsp * (rest - &qv) * self.null_gain;
        let bounds = arm.bounds();
        let mut scale: f64 = 1.0;
        for (k, b) in bounds.iter().enumerate() {
            let cap = b.velocity.min(self.max_joint_speed);
            if dq[k].abs() > cap {
                scale = scale.min(cap / dq[k].abs());
            }
        }
        dq *= scale;
        let before = UpperBodyMpc::clearances(arm, q, halfspaces);
        let mut alpha = 1.0;
        for _ in 0..8 {
            let next = self.integrate(bounds, q, &dq, alpha * dt);
            let after = UpperBodyMpc::clearances(arm, &next, halfspaces);
            let fine = after.iter().zip(&before).all(|(a, b)| *a >= 0.0 || *a >= *b);
            if fine {
                let vel = next.iter().zip(q).map(|(a, b)| (a - b) / dt).collect();
                return Ok((next, vel));
            }
            alpha *= 0.5;
        }
        Ok((q.to_vec(), vec![0.0; n]))
    }

    fn integrate(&self, bounds: &[crate::kinematics::JointBounds], q: &[f64], dq: &DVector<f64>, dt: f64) -> Vec<f64> {
        q.iter()
            .zip(bounds)
            .enumerate()
            .map(|(k, (qi, b))| {
                let lo = (b.lower + self.joint_margin).min(*qi);
                let hi = (b.upper - self.joint_margin).max(*qi);
                (qi + dq[k] * dt).clamp(lo, hi)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::{SerialChain, Side};

    /// Debug builds of Clarabel are slow: give the solver room.
    fn cfg() -> MpcConfig {
        MpcConfig { time_limit: 1.0, ..MpcConfig::default() }
    }

    fn closed_loop(
        arm: &dyn ArmKinematics,
        mpc: &mut UpperBodyMpc,
        q: &mut Vec<f64>,
        target: &MpcTarget,
        hs: &[HalfSpace],
        ticks: usize,
    ) -> f64 {
        let mut u = vec![0.0; arm.dof()];
        let mut err = f64::INFINITY;
        for _ in 0..ticks {
            let sol = mpc.solve(arm, q, &u, target, hs).unwrap();
            assert!(matches!(sol.status, MpcStatus::Solved | MpcStatus::AlmostSolved), "{:?}", sol.status);
            *q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
            err = (arm.fk(q).translation.vector - target.position).norm();
        }
        err
    }

    #[test]
    fn planar_arm_reaches_a_target() {
        let arm = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.25, 0.1], 2.0);
        let mut mpc = UpperBodyMpc::new(&arm, cfg()).unwrap();
        let mut q = vec![0.3, -0.6, 0.0];
        let target = MpcTarget { position: Vector3::new(0.4, 0.0, 0.85), orientation: None };
        let err = closed_loop(&arm, &mut mpc, &mut q, &target, &[], 60);
        assert!(err < 5e-3, "error {err}");
    }

    #[test]
    fn g1_arm_reaches_with_table_and_elbow_constraints() {
        let arm = SerialChain::g1_like(Side::Right, false);
        let mut mpc = UpperBodyMpc::new(&arm, cfg()).unwrap();
        let mut q = arm.rest_posture();
        let table = -0.05; // table top 5 cm below the pelvis origin
        let hs = [
            HalfSpace { point: BodyPoint::Hand, normal: [0.0, 0.0, 1.0], offset: table + 0.02 },
            HalfSpace { point: BodyPoint::Elbow, normal: [0.0, 0.0, 1.0], offset: table + 0.05 },
        ];
        let target = MpcTarget { position: Vector3::new(0.32, -0.2, table + 0.03), orientation: None };
        for c in UpperBodyMpc::clearances(&arm, &q, &hs) {
            assert!(c > 0.0, "rest posture clears the table: {c}");
        }
        let mut u = vec![0.0; 7];
        for _ in 0..80 {
            let sol = mpc.solve(&arm, &q, &u, &target, &hs).unwrap();
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
            for c in UpperBodyMpc::clearances(&arm, &q, &hs) {
                assert!(c > -2e-3, "clearance {c}");
            }
        }
        let err = (arm.fk(&q).translation.vector - target.position).norm();
        assert!(err < 0.02, "error {err}");
    }

    #[test]
    fn acceleration_limits_hold_along_the_plan() {
        let arm = SerialChain::g1_like(Side::Right, false);
        let acc = 4.0;
        let mut mpc = UpperBodyMpc::new(&arm, MpcConfig { max_joint_accel: Some(acc), ..cfg() }).unwrap();
        let mut q = arm.rest_posture();
        let target = MpcTarget { position: Vector3::new(0.35, -0.25, 0.05), orientation: None };
        let mut u = vec![0.0; 7];
        let dt = mpc.config().dt;
        let mut largest = 0.0f64;
        for _ in 0..20 {
            let sol = mpc.solve(&arm, &q, &u, &target, &[]).unwrap();
            assert!(matches!(sol.status, MpcStatus::Solved | MpcStatus::AlmostSolved), "{:?}", sol.status);
            let mut prev = u.clone();
            for v in &sol.velocities {
                for j in 0..7 {
                    let du = (v[j] - prev[j]).abs();
                    assert!(du <= acc * dt + 1e-4, "accel {du} > {}", acc * dt);
                    largest = largest.max(du);
                }
                prev.clone_from(v);
            }
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
        }
        assert!(largest > 0.9 * acc * dt, "the limit never binds: {largest}");
    }

    #[test]
    fn velocity_changes_are_penalised_on_the_first_smooth_stages_only() {
        let arm = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.25, 0.1], 2.0);
        let n = 3;
        let horizon = cfg().horizon;
        let q = vec![0.3, -0.6, 0.2];
        let u_prev = vec![0.8, -0.5, 0.6];
        let here = MpcTarget { position: arm.fk(&q).translation.vector, orientation: None };
        let mut first_change = Vec::new();
        // none (the default) is every stage
        for stages in [Some(0), Some(4), None] {
            let smooth = stages.unwrap_or(horizon);
            let mut mpc = UpperBodyMpc::new(&arm, MpcConfig { smooth_stages: stages, ..cfg() }).unwrap();
            // u_k − u_{k−1} = (q_{k+1} − 2q_k + q_{k−1})/dt couples q_{k−1} and q_{k+1}
            // (k ≥ 2; q_0 is the measured state): only where it is penalised
            let (colptr, rowval, _, _) = mpc.pattern();
            for k in 2..horizon {
                let col = k * n; // q_{k+1}, joint 0
                let row = (k - 2) * n; // q_{k−1}, joint 0
                let coupled = rowval[colptr[col]..colptr[col + 1]].contains(&row);
                assert_eq!(coupled, k < smooth, "stage {k}, smooth_stages {smooth}");
            }
            let sol = mpc.solve(&arm, &q, &u_prev, &here, &[]).unwrap();
            assert!(matches!(sol.status, MpcStatus::Solved | MpcStatus::AlmostSolved), "{:?}", sol.status);
            let change: f64 = sol.velocities[0].iter().zip(&u_prev).map(|(a, b)| (a - b).powi(2)).sum();
            first_change.push(change.sqrt());
        }
        // the target is where the hand is: without the smoothness term the
        // first velocity owes nothing to the last command; with it, it stays near it
        let last: f64 = u_prev.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(first_change[0] > 0.9 * last, "{first_change:?} against {last}");
        assert!(first_change[1] < 0.8 * first_change[0], "{first_change:?}");
    }

    /// The full QP of `mpc`'s last tick, every row, solved afresh and tightly.
    fn full_solution(mpc: &UpperBodyMpc) -> Vec<f64> {
        let (nx, m, _) = mpc.dimensions();
        let qp = mpc.last_qp();
        let (pc, pr, ac, ar) = mpc.pattern();
        let p = CscMatrix::new(nx, nx, pc.to_vec(), pr.to_vec(), qp.p.clone());
        let a = CscMatrix::new(m, nx, ac.to_vec(), ar.to_vec(), qp.a.clone());
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .tol_gap_abs(1e-10)
            .tol_gap_rel(1e-10)
            .tol_feas(1e-10)
            .build();
        let cones = [SupportedConeT::NonnegativeConeT(m)];
        let mut full = DefaultSolver::new(&p, &qp.q, &a, &qp.b, &cones, settings.unwrap()).unwrap();
        full.solve();
        assert_eq!(full.solution.status, SolverStatus::Solved);
        full.solution.x
    }

    /// Largest difference between `mpc`'s last solution and the full QP's.
    fn off_full(mpc: &UpperBodyMpc) -> f64 {
        let x = mpc.last_raw_solution().unwrap();
        x.iter().zip(&full_solution(mpc)).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn leaving_out_implied_limit_rows_leaves_the_solution_as_it_is() {
        // joint 0 starts 1.48 rad below its limit (2.5 − margin) and the target,
        // far out at 3 rad, pulls it into the limit at full speed
        let arm = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.25, 0.1], 2.0);
        // solved tightly, so that the comparison sees the rows, not the tolerance
        let mut mpc = UpperBodyMpc::new(&arm, MpcConfig { tolerance: 1e-10, ..cfg() }).unwrap();
        let m = mpc.dimensions().1;
        let far =
            MpcTarget { position: Vector3::new(2.0 * 3f64.cos(), 0.0, 1.0 + 2.0 * 3f64.sin()), orientation: None };
        let hs = [HalfSpace { point: BodyPoint::Hand, normal: [0.0, 0.0, 1.0], offset: 0.2 }];
        let upper = 2.5 - cfg().joint_margin;
        let mut binding_with_rows_left_out = 0;
        let mut q = vec![1.0, 0.0, 0.0];
        let mut u = vec![0.0; 3];
        for _ in 0..40 {
            let sol = mpc.solve(&arm, &q, &u, &far, &hs).unwrap();
            assert!(matches!(sol.status, MpcStatus::Solved | MpcStatus::AlmostSolved), "{:?}", sol.status);
            let rows = mpc.stats().rows;
            assert!(rows < m, "unused half-space slots are left out");
            let diff = off_full(&mpc);
            assert!(diff < 1e-5, "subset and full solutions differ by {diff} rad ({rows} of {m} rows)");
            // joint 0's upper limit at stage k is row 2·3·(k − 1): binding at
            // some stage while the row of stage 1 was left out
            let binds = full_solution(&mpc).iter().step_by(3).any(|&v| v > upper - 1e-6);
            if binds && !mpc.last_rows().contains(&0) {
                binding_with_rows_left_out += 1;
            }
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
        }
        // the limit binds from the first stage that can reach it, while the
        // rows of the stages before are left out
        assert!(binding_with_rows_left_out > 5, "{binding_with_rows_left_out} ticks");
        assert_eq!(mpc.stats().solves, 40 + mpc.stats().resolves);
    }

    #[test]
    fn a_solution_that_breaks_a_left_out_row_is_solved_again_with_it() {
        let arm = SerialChain::g1_like(Side::Right, false);
        let mut mpc = UpperBodyMpc::new(&arm, MpcConfig { tolerance: 1e-10, ..cfg() }).unwrap();
        let m = mpc.dimensions().1;
        let mut q = arm.rest_posture();
        let mut u = vec![0.0; 7];
        let hand = arm.fk(&q).translation.vector;
        // a plane 10 cm under the hand, and a target where the hand is
        let hs = [HalfSpace { point: BodyPoint::Hand, normal: [0.0, 0.0, 1.0], offset: hand.z - 0.10 }];
        let here = MpcTarget { position: hand, orientation: None };
        for _ in 0..3 {
            let sol = mpc.solve(&arm, &q, &u, &here, &hs).unwrap();
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
        }
        // holding still, far from every limit and 10 cm over the plane: the
        // plane's rows and a few implied-row groups, no speed limit
        let hs_row0 = 7 * 20 * 4;
        let speed_rows = 7 * 40..hs_row0;
        let given = mpc.last_rows();
        assert!(given.len() < 40, "{} of {m} rows while holding still", given.len());
        assert!(given.contains(&hs_row0) && !given.contains(&(hs_row0 + 20)), "the half-space in use, not the others");
        assert!(!given.iter().any(|r| speed_rows.contains(r)));
        assert_eq!(mpc.stats().resolves, 0);
        // then a target 40 cm out and 40 cm down: the plan now runs into the
        // speed limits, which were left out, and is solved again with them
        let low = MpcTarget { position: hand + Vector3::new(0.4, 0.0, -0.4), orientation: None };
        let sol = mpc.solve(&arm, &q, &u, &low, &hs).unwrap();
        assert!(matches!(sol.status, MpcStatus::Solved | MpcStatus::AlmostSolved), "{:?}", sol.status);
        assert!(mpc.stats().resolves >= 1, "{:?}", mpc.stats());
        assert!(mpc.last_rows().iter().any(|r| speed_rows.contains(r)), "some speed limit is back");
        let diff = off_full(&mpc);
        assert!(diff < 1e-5, "after the re-solve {diff} rad from the full QP");
    }

    #[test]
    fn a_row_subset_covers_the_subsets_it_keeps_every_row_of() {
        let key = |from: [usize; 2], vel: [bool; 2], hs: usize| RowKey {
            limit_from: from.to_vec(),
            velocity: vel.to_vec(),
            halfspaces: hs,
        };
        let small = key([16, 21], [false, true], 1);
        assert!(small.covers(&small));
        assert!(key([11, 21], [false, true], 1).covers(&small), "limit rows from an earlier stage");
        assert!(key([16, 16], [true, true], 2).covers(&small), "more of everything");
        assert!(!key([16, 21], [false, false], 1).covers(&small), "a speed limit missing");
        assert!(!key([21, 21], [false, true], 1).covers(&small), "limit rows missing");
        assert!(!key([16, 21], [false, true], 0).covers(&small), "a half-space missing");
    }

    #[test]
    fn bad_input_names_the_field() {
        let arm = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.25], 2.0);
        let mut mpc = UpperBodyMpc::new(&arm, cfg()).unwrap();
        let t = MpcTarget { position: Vector3::new(0.3, 0.0, 1.0), orientation: None };
        let err = mpc.solve(&arm, &[0.0, f64::NAN], &[0.0, 0.0], &t, &[]).unwrap_err();
        assert_eq!(err.field(), Some("arm.q[1]"));
        let err = mpc.solve(&arm, &[0.0], &[0.0, 0.0], &t, &[]).unwrap_err();
        assert_eq!(err.field(), Some("arm.q"));
        let many = vec![HalfSpace { point: BodyPoint::Hand, normal: [0.0, 0.0, 1.0], offset: 0.0 }; 9];
        let err = mpc.solve(&arm, &[0.0, 0.0], &[0.0, 0.0], &t, &many).unwrap_err();
        assert_eq!(err.field(), Some("halfspaces"));
    }

    #[test]
    fn time_limit_keeps_the_previous_trajectory() {
        let arm = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.25, 0.1], 2.0);
        let mut mpc = UpperBodyMpc::new(&arm, cfg()).unwrap();
        let t = MpcTarget { position: Vector3::new(0.4, 0.0, 0.85), orientation: None };
        let q = vec![0.3, -0.6, 0.0];
        let first = mpc.solve(&arm, &q, &[0.0; 3], &t, &[]).unwrap();
        // the smallest time limit Clarabel accepts: it stops before converging
        mpc.set_time_limit(1e-9).unwrap();
        let second = mpc.solve(&arm, &first.positions[0], &first.velocities[0], &t, &[]).unwrap();
        assert_eq!(second.status, MpcStatus::KeptPreviousMaxTime);
        assert_eq!(second.positions[0], first.positions[1]);
    }

    #[test]
    fn dls_fallback_converges() {
        let arm = SerialChain::g1_like(Side::Left, false);
        let ik = DlsIk::default();
        let mut q = arm.rest_posture();
        let target = MpcTarget { position: Vector3::new(0.3, 0.25, 0.0), orientation: None };
        for _ in 0..200 {
            q = ik.step(&arm, &q, &target, &[], 0.05).unwrap().0;
        }
        let err = (arm.fk(&q).translation.vector - target.position).norm();
        assert!(err < 5e-3, "error {err}");
    }
}
