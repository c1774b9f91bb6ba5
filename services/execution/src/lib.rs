//! Execution core of Cybo-Waiter (paper §III-E): turns one subtask, its
//! grounded target handle, the workspace obstacles and the robot state into
//! body commands, tick by tick.
//!
//! Pure and synchronous, no I/O and no wall clock in the logic (time is the
//! observation stamp; only solve-time telemetry reads a clock). The gRPC
//! `ExecutionService` is a thin layer over [`coordinator::Executor`]:
//!
//! * `Begin`  → [`coordinator::Executor::begin`]`(&Subtask, Option<&TargetHandle>, Option<&TargetHandle>, &Workspace, &RobotState) -> Result<BeginInfo>`
//! * `Step`   → [`coordinator::Executor::step`]`(StepInput) -> Result<TickOutput>`
//! * `Halt`   → [`coordinator::Executor::halt`]`(&RobotState) -> Result<TickOutput>`
//!
//! Errors are [`ExecError`]; [`ExecError::kind`] gives the status class and
//! [`ExecError::field`] the offending field path for INVALID_ARGUMENT. The
//! input types live in [`types`] (plain Rust, converted from proto at the
//! boundary). Joint-level bodies run [`policy::WalkingController`] at 50 Hz
//! on the tick's base command (velocity and gait id): the bridge's `g1`
//! backend does so in its `low` mode, next to the body, since `Step` comes
//! at the agent's tick (10 Hz); velocity-level bodies (the simulator, the
//! G1 in `loco` mode) walk by themselves.
//!
//! Modules: [`gait`] (the 12-clip / 7-primitive table), [`policy`] and
//! [`onnx`] (unitree's G1 walking policy, native and tract-onnx; these three
//! live in `cybo-locomotion`, which the bridge shares, and are re-exported),
//! [`kinematics`] and [`g1`] (arm models), [`mpc`] (upper-body MPC with
//! Clarabel, DLS fallback), [`nav`] (stance, A*, path follower),
//! [`primitives`] (manipulation phase machines), [`coordinator`].
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]
// The numeric kernels index several arrays in step, as the maths is written.
#![allow(clippy::needless_range_loop)]

pub mod coordinator;
pub mod error;
pub mod g1;
pub mod kinematics;
pub mod mpc;
pub mod nav;
pub use cybo_locomotion::{gait, onnx, policy};
pub mod primitives;
pub mod server;
pub mod types;

pub use error::{ErrorKind, ExecError, Result};
