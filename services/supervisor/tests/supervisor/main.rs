//! The supervisor's tests: one binary.
//! - `keys`: every predicate key true, false and at its threshold;
//! - `core`: stable frames (property tests), status transitions, timeout in
//!   observation time, uncertainty, invariants, feedback;
//! - `service`: the gRPC server on 127.0.0.1:0 with VLM verification
//!   against a fake planner;
//! - `contract`: the contract module written for `tests/contract`
//!   (`tests/contract/tests/contract/supervisor_eval.rs`), run here against
//!   the same server through a small stand-in for that crate's `support`;
//! - `docs`: `docs/supervisor.md` matches the registry.

// The contract module imports `cybo_cli::services::ServiceKind`; here that
// path names the stand-in below.
extern crate self as cybo_cli;

mod common;
mod core;
mod docs;
mod keys;
mod service;

#[path = "../../../../tests/contract/tests/contract/supervisor_eval.rs"]
mod contract;

pub mod services {
    /// Stand-in for `cybo_cli::services::ServiceKind`.
    #[derive(Debug, Clone, Copy)]
    pub enum ServiceKind {
        Supervisor,
    }
}

mod support {
    use crate::services::ServiceKind;
    use cybo_runtime::shutdown::{self, ShutdownTrigger};
    use tokio::net::TcpListener;
    use tokio::task::JoinHandle;
    use tonic::transport::Channel;

    pub(crate) struct Server {
        pub(crate) channel: Channel,
        trigger: ShutdownTrigger,
        task: JoinHandle<Result<(), cybo_runtime::ServeError>>,
    }

    impl Server {
        pub(crate) async fn stop(self) -> anyhow::Result<()> {
            self.trigger.fire();
            drop(self.channel);
            self.task.await??;
            Ok(())
        }
    }

    pub(crate) async fn start_with(settings: cybo_supervisor::SupervisorSettings) -> anyhow::Result<Server> {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (trigger, signal) = shutdown::channel();
        let mut config = cybo_runtime::Config::default();
        config.server.drain_timeout_ms = 500;
        let task = tokio::spawn(cybo_supervisor::run_with(config, settings, listener, signal.wait()));
        let channel = Channel::from_shared(format!("http://{addr}"))?.connect().await?;
        Ok(Server { channel, trigger, task })
    }

    pub(crate) async fn start(_kind: ServiceKind) -> anyhow::Result<Server> {
        start_with(cybo_supervisor::SupervisorSettings::default()).await
    }

    pub(crate) fn assert_invalid<T: std::fmt::Debug>(result: Result<T, tonic::Status>, needles: &[&str]) {
        let status = match result {
            Ok(v) => panic!("the request must be rejected, got {v:?}"),
            Err(s) => s,
        };
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
        for n in needles {
            assert!(status.message().contains(n), "message {:?} lacks {n:?}", status.message());
        }
    }

    pub(crate) fn appendix_subtask() -> anyhow::Result<cybo_proto::v1::Subtask> {
        let json = include_str!("../../../../crates/cybo-model/tests/fixtures/appendix.json");
        let plan = cybo_model::parse_plan_json(json).map_err(|e| anyhow::anyhow!("appendix: {e}"))?;
        let plan = cybo_proto::v1::Plan::from(&plan);
        plan.subtasks.into_iter().next().ok_or_else(|| anyhow::anyhow!("a subtask"))
    }
}
