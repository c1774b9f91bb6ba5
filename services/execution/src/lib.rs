//! Execution core of Cybo-Waiter (paper §III-E): turns one subtask, its
//! grounded target handle, the workspace obstacles and the robot state into
//! body commands, tick by tick.
//!
//! Pure and synchronous; the gRPC `ExecutionService` wraps [`coordinator::Executor`].
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]
// The numeric kernels index several arrays in step, as the maths is written.
#![allow(clippy::needless_range_loop)]

pub mod coordinator;
pub mod error;
pub mod g1;
pub mod gait;
pub mod kinematics;
pub mod mpc;
pub mod nav;
pub mod onnx;
pub mod policy;
pub mod primitives;
pub mod types;

pub use error::{ErrorKind, ExecError, Result};
