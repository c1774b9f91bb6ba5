//! The six services as one enum, so `cybo up` and `cybo serve` treat them alike.

use cybo_runtime::{Config, ServeError};
use futures::future::BoxFuture;
use std::future::Future;
use std::net::SocketAddr;
use tokio::net::TcpListener;

/// The execution service's gRPC server.
pub use cybo_execution::server as execution;

/// One of the six services.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, clap::ValueEnum)]
pub enum ServiceKind {
    /// The closed loop and the Agent API.
    Agent,
    /// Instruction to plan; replanning.
    Planner,
    /// Observation to workspace state; the segmenter port.
    Grounding,
    /// Subtask and workspace states to a verdict.
    Supervisor,
    /// Subtask and robot state to body commands.
    Execution,
    /// The body (sim or G1).
    Bridge,
}

impl ServiceKind {
    /// All six, in `cybo up` order (default ports 50051..=50056).
    pub const ALL: [ServiceKind; 6] = [
        ServiceKind::Agent,
        ServiceKind::Planner,
        ServiceKind::Grounding,
        ServiceKind::Supervisor,
        ServiceKind::Execution,
        ServiceKind::Bridge,
    ];

    /// The short name, as in config sections and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ServiceKind::Agent => "agent",
            ServiceKind::Planner => "planner",
            ServiceKind::Grounding => "grounding",
            ServiceKind::Supervisor => "supervisor",
            ServiceKind::Execution => "execution",
            ServiceKind::Bridge => "bridge",
        }
    }

    /// The fully qualified gRPC services the server hosts.
    pub fn grpc_names(self) -> &'static [&'static str] {
        match self {
            ServiceKind::Agent => cybo_agent::SERVICE_NAMES,
            ServiceKind::Planner => cybo_planner::SERVICE_NAMES,
            ServiceKind::Grounding => cybo_grounding::SERVICE_NAMES,
            ServiceKind::Supervisor => cybo_supervisor::SERVICE_NAMES,
            ServiceKind::Execution => execution::SERVICE_NAMES,
            ServiceKind::Bridge => cybo_bridge::SERVICE_NAMES,
        }
    }

    /// The configured listen address.
    pub fn listen(self, config: &Config) -> SocketAddr {
        match self {
            ServiceKind::Agent => config.agent.listen,
            ServiceKind::Planner => config.planner.listen,
            ServiceKind::Grounding => config.grounding.listen,
            ServiceKind::Supervisor => config.supervisor.listen,
            ServiceKind::Execution => config.execution.listen,
            ServiceKind::Bridge => config.bridge.listen,
        }
    }

    /// Serves this service on `listener` until `shutdown` resolves (then drains).
    pub fn run<F>(
        self,
        config: Config,
        listener: TcpListener,
        shutdown: F,
    ) -> BoxFuture<'static, Result<(), ServeError>>
    where
        F: Future<Output = ()> + Send + 'static,
    {
        match self {
            ServiceKind::Agent => Box::pin(cybo_agent::run(config, listener, shutdown)),
            ServiceKind::Planner => Box::pin(cybo_planner::run(config, listener, shutdown)),
            ServiceKind::Grounding => Box::pin(cybo_grounding::run(config, listener, shutdown)),
            ServiceKind::Supervisor => Box::pin(cybo_supervisor::run(config, listener, shutdown)),
            ServiceKind::Execution => Box::pin(execution::run(config, listener, shutdown)),
            ServiceKind::Bridge => Box::pin(cybo_bridge::run(config, listener, shutdown)),
        }
    }
}

impl std::fmt::Display for ServiceKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
