//! The integration tests of cybo-execution (one binary).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod coordinator;
mod policy;
mod props;
mod sim;
