//! The simulated body of Cybo-Waiter: scenes, rigid-body physics, the G1
//! body, a ray-cast head RGB-D camera and ground truth. Pure Rust,
//! deterministic for a seed, no wire types (the bridge's `sim` backend wraps
//! it and converts to proto).
//!
//! ```no_run
//! use cybo_sim::{BaseCommand, BodyCommand, Sim};
//! let mut sim = Sim::builtin("tidy-desk", 7)?;
//! let cmd = BodyCommand { base: Some(BaseCommand { vx: 0.2, vy: 0.0, wz: 0.0, gait_id: 0 }), ..Default::default() };
//! sim.step(&cmd, 0.1)?;
//! let obs = sim.observe();              // RGB, depth (mm), ids, labels, camera, robot state
//! let truth = sim.ground_truth();       // true poses and boxes
//! let goal = sim.goal_status();         // satisfied / unsatisfied goal conditions
//! # let _ = (obs, truth, goal);
//! # Ok::<(), cybo_sim::SimError>(())
//! ```
//!
//! * Scenes: [`scene`] (TOML, documented in `docs/scenes.md`); the paper's
//!   eight tasks are built in ([`builtin_scene`], [`builtin_scene_names`]).
//! * Physics: rapier3d, single-threaded, fixed substeps; same seed and same
//!   command sequence give bit-identical states on one build and machine.
//! * The body: [`robot`] (commands, gaits, joint tracking, hands).
//! * The camera: [`camera`], [`render`] (ray casting, noise).
//! * Ground truth: [`truth`] (predicate keys, the goal).
//! * Pictures: [`image`] (side-by-side PNG for `cybo sim show`).

pub mod camera;
pub mod error;
pub mod image;
pub mod render;
pub mod robot;
pub mod scene;
mod sim;
pub mod truth;

pub use camera::Intrinsics;
pub use error::SimError;
pub use render::{Frame, NoiseParams};
pub use robot::{BaseCommand, BodyCommand, GaitLimits, JointTarget, gait_limits};
pub use scene::{ArgValue, EntityKind, Layout, SceneSpec, Shape, builtin_scene, builtin_scene_names};
pub use sim::{CameraInfo, HandObservation, Holder, Label, Observation, RobotObservation, Sim, SimEvent, TrueEntity};
pub use truth::{ConditionStatus, GoalStatus, TruthValue};
