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

/// gRPC paths (`/package.Service/Method`) of the methods whose in-process
/// calls move their messages instead of encoding them (the closed loop's
/// calls of every tick, two of them carrying the RGB-D frame; see
/// `cybo_runtime::inproc`).
pub mod methods {
    /// `BridgeService.Observe`.
    pub const BRIDGE_OBSERVE: &str = "/cybo.v1.BridgeService/Observe";
    /// `BridgeService.Step`.
    pub const BRIDGE_STEP: &str = "/cybo.v1.BridgeService/Step";
    /// `GroundingService.Ground`.
    pub const GROUNDING_GROUND: &str = "/cybo.v1.GroundingService/Ground";
    /// `SupervisorService.Evaluate`.
    pub const SUPERVISOR_EVALUATE: &str = "/cybo.v1.SupervisorService/Evaluate";
    /// `ExecutionService.Step`.
    pub const EXECUTION_STEP: &str = "/cybo.v1.ExecutionService/Step";

    /// Every path above.
    pub const ALL: [&str; 5] = [BRIDGE_OBSERVE, BRIDGE_STEP, GROUNDING_GROUND, SUPERVISOR_EVALUATE, EXECUTION_STEP];
}

#[cfg(test)]
mod tests {
    use prost::Message as _;

    /// Every path in [`super::methods`] names a method of the compiled protos.
    #[test]
    fn method_paths_name_methods_of_the_descriptor() {
        let set = prost_types::FileDescriptorSet::decode(super::FILE_DESCRIPTOR_SET).expect("descriptor decodes");
        let mut paths = Vec::new();
        for file in &set.file {
            for service in &file.service {
                for method in &service.method {
                    paths.push(format!("/{}.{}/{}", file.package(), service.name(), method.name()));
                }
            }
        }
        for path in super::methods::ALL {
            assert!(paths.iter().any(|p| p == path), "{path} is not a method of the protos");
        }
        assert!(!paths.iter().any(|p| p == "/cybo.v1.BridgeService/Nope"));
    }
}
