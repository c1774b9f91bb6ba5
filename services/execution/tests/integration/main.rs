//! The integration tests of cybo-execution (one binary).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::needless_range_loop)]

mod coordinator;
mod policy;
mod props;
mod sim;
