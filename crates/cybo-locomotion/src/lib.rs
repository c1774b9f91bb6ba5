//! The G1's walking, shared by the execution service (gait selection and
//! the base command of every tick) and the bridge (whose `g1` backend runs
//! the policy at 50 Hz in `low` mode, next to the body):
//!
//! - [`gait`]: the 12-clip / 7-primitive gait table of the paper, with each
//!   primitive's command profile;
//! - [`policy`]: unitree_rl_gym's G1 walking policy read from its
//!   TorchScript zip and run natively, its 47-value observation, and the
//!   50 Hz [`policy::WalkingController`] that turns actions into PD targets;
//! - [`onnx`]: the same policy as an ONNX graph we write, run with
//!   tract-onnx.
//!
//! Errors are [`error::LocoError`]; bad input names the field.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]
// The numeric kernels index several arrays in step, as the maths is written.
#![allow(clippy::needless_range_loop)]

pub mod error;
pub mod gait;
pub mod onnx;
pub mod policy;
