//! The `cybo` command as a library, so tests drive the same code:
//! - [`cli`]: the clap command tree (`up`, `serve`, `validate`, `schema`;
//!   later issues add `run`, `plan`, `bench`, `sim`);
//! - [`up`]: the in-process starter of all six services;
//! - [`services`]: the six services behind one enum;
//! - [`validate`]: plan validation with error paths and exit codes.

pub mod bench;
pub mod cli;
pub mod run;
pub mod scene_tools;
pub mod services;
pub mod up;
pub mod validate;
