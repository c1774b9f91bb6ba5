//! The wire contracts of Cybo-Waiter, generated from `proto/cybo/v1`.
//!
//! Services never run code generation themselves: they depend on this crate.
//! Domain types live in `cybo-model` and convert from these at the boundary.

#![allow(missing_docs, unreachable_pub, missing_debug_implementations)]
#![allow(clippy::all, clippy::pedantic, clippy::unwrap_used)]

pub mod codec;

/// Package `cybo.v1`.
pub mod v1 {
    tonic::include_proto!("cybo.v1");
}

/// The encoded `FileDescriptorSet` of every proto file, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cybo_descriptor");

/// Fully qualified names of the six services and the segmenter port.
pub mod names {
    pub const AGENT: &str = "cybo.v1.AgentService";
    pub const PLANNER: &str = "cybo.v1.PlannerService";
    pub const GROUNDING: &str = "cybo.v1.GroundingService";
    pub const SEGMENTER: &str = "cybo.v1.SegmenterService";
    pub const SUPERVISOR: &str = "cybo.v1.SupervisorService";
    pub const EXECUTION: &str = "cybo.v1.ExecutionService";
    pub const BRIDGE: &str = "cybo.v1.BridgeService";
}
