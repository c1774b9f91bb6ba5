//! Starting servers and talking to them.

use anyhow::Context;
use cybo_cli::services::ServiceKind;
use cybo_runtime::shutdown::{self, ShutdownTrigger};
use cybo_runtime::{Config, ServeError};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

/// The paper's appendix plan (JSON).
pub(crate) const APPENDIX_JSON: &str = include_str!("../../fixtures/appendix.json");

/// A running server and a channel to it.
pub(crate) struct Server {
    pub(crate) addr: SocketAddr,
    pub(crate) channel: Channel,
    trigger: ShutdownTrigger,
    task: JoinHandle<Result<(), ServeError>>,
}

/// A configuration with a short drain timeout, for tests.
pub(crate) fn test_config() -> Config {
    let mut config = Config::default();
    config.server.drain_timeout_ms = 500;
    // The agent: HTTP on an ephemeral port, a store and no episode records
    // on disk (tests that need them set their own).
    config.agent.http_listen = cybo_runtime::config::loopback(0);
    config.agent.store = ":memory:".to_owned();
    config.agent.episodes_dir = String::new();
    config
}

/// Starts `kind` with [`test_config`].
pub(crate) async fn start(kind: ServiceKind) -> anyhow::Result<Server> {
    start_with(kind, test_config()).await
}

/// Starts `kind` with `config` on `127.0.0.1:0`.
pub(crate) async fn start_with(kind: ServiceKind, config: Config) -> anyhow::Result<Server> {
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (trigger, signal) = shutdown::channel();
    let task = tokio::spawn(kind.run(config, listener, signal.wait()));
    let channel = connect(addr).await?;
    Ok(Server { addr, channel, trigger, task })
}

/// A channel to `addr` (the listener is bound, so this connects at once).
pub(crate) async fn connect(addr: SocketAddr) -> anyhow::Result<Channel> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .connect_timeout(Duration::from_secs(5))
        .timeout(Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    Ok(channel)
}

impl Server {
    /// Fires the shutdown.
    pub(crate) fn trigger(&self) {
        self.trigger.fire();
    }

    /// Fires the shutdown and waits until the server has stopped.
    pub(crate) async fn stop(self) -> anyhow::Result<()> {
        self.trigger.fire();
        drop(self.channel);
        self.task.await??;
        Ok(())
    }

    /// Waits until the server has stopped (after [`Server::trigger`]).
    pub(crate) async fn join(self) -> anyhow::Result<()> {
        self.task.await??;
        Ok(())
    }
}

/// The health status of `service` ("" for the whole server).
pub(crate) async fn health(channel: &Channel, service: &str) -> anyhow::Result<ServingStatus> {
    let response = HealthClient::new(channel.clone())
        .check(HealthCheckRequest { service: service.to_owned() })
        .await?
        .into_inner();
    Ok(response.status())
}

/// Asserts SERVING for the server and for each of `services`.
pub(crate) async fn assert_serving(channel: &Channel, services: &[&str]) -> anyhow::Result<()> {
    assert_eq!(health(channel, "").await?, ServingStatus::Serving, "overall health");
    for s in services {
        assert_eq!(health(channel, s).await?, ServingStatus::Serving, "health of {s}");
    }
    Ok(())
}

async fn reflect(channel: &Channel, request: MessageRequest) -> anyhow::Result<MessageResponse> {
    let request = ServerReflectionRequest { host: String::new(), message_request: Some(request) };
    let mut responses = ServerReflectionClient::new(channel.clone())
        .server_reflection_info(futures::stream::iter([request]))
        .await?
        .into_inner();
    let response = responses.message().await?.context("reflection answered nothing")?;
    response.message_response.context("reflection response without a message")
}

/// The services reflection lists.
pub(crate) async fn reflected_services(channel: &Channel) -> anyhow::Result<Vec<String>> {
    match reflect(channel, MessageRequest::ListServices(String::new())).await? {
        MessageResponse::ListServicesResponse(list) => Ok(list.service.into_iter().map(|s| s.name).collect()),
        other => anyhow::bail!("unexpected reflection response {other:?}"),
    }
}

/// Asserts reflection lists each of `services` (and health) and serves their descriptors.
pub(crate) async fn assert_reflected(channel: &Channel, services: &[&str]) -> anyhow::Result<()> {
    let listed = reflected_services(channel).await?;
    for s in services.iter().chain(&["grpc.health.v1.Health"]) {
        assert!(listed.iter().any(|l| l == s), "reflection lists {s}: {listed:?}");
    }
    for s in services {
        match reflect(channel, MessageRequest::FileContainingSymbol((*s).to_owned())).await? {
            MessageResponse::FileDescriptorResponse(files) => {
                assert!(!files.file_descriptor_proto.is_empty(), "descriptor of {s}")
            }
            other => anyhow::bail!("no descriptor for {s}: {other:?}"),
        }
    }
    Ok(())
}

/// Asserts `result` is UNIMPLEMENTED naming `rpc` and `issue N`.
// Unused while every RPC is built (the g1 bridge was the last); kept for the next one that is not.
#[allow(dead_code)]
pub(crate) fn assert_unimplemented<T: std::fmt::Debug>(result: Result<T, tonic::Status>, rpc: &str, issue: u32) {
    let status = result.expect_err("the RPC must not answer yet");
    assert_eq!(status.code(), tonic::Code::Unimplemented, "{rpc}: {status:?}");
    let message = status.message();
    assert!(message.starts_with(&format!("{rpc} is not implemented yet: ")), "{rpc}: {message}");
    assert!(message.ends_with(&format!("(arrives with issue {issue})")), "{rpc}: {message}");
}

/// Asserts `result` is INVALID_ARGUMENT and its message contains each of `needles`.
pub(crate) fn assert_invalid<T: std::fmt::Debug>(result: Result<T, tonic::Status>, needles: &[&str]) {
    let status = result.expect_err("the request must be rejected");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    for n in needles {
        assert!(status.message().contains(n), "message {:?} lacks {n:?}", status.message());
    }
}

/// The appendix plan, as the wire type.
pub(crate) fn appendix_plan() -> anyhow::Result<cybo_proto::v1::Plan> {
    let plan = cybo_model::parse_plan_json(APPENDIX_JSON).map_err(|e| anyhow::anyhow!("appendix plan: {e}"))?;
    Ok(cybo_proto::v1::Plan::from(&plan))
}

/// The appendix plan's only subtask, as the wire type.
pub(crate) fn appendix_subtask() -> anyhow::Result<cybo_proto::v1::Subtask> {
    appendix_plan()?.subtasks.into_iter().next().context("the appendix plan has a subtask")
}

/// The paths [`broken_subtask`] breaks, relative to the subtask.
pub(crate) const BROKEN_PATHS: [&str; 2] =
    ["success_conditions[0].args.support", "success_conditions[0].stable_frames"];

/// The appendix subtask with a success condition whose `support` argument is
/// no ref and whose `stable_frames` is 0.
pub(crate) fn broken_subtask() -> anyhow::Result<cybo_proto::v1::Subtask> {
    let mut subtask = appendix_subtask()?;
    let condition = subtask.success_conditions.first_mut().context("a success condition")?;
    condition.stable_frames = 0;
    let support = condition.args.iter_mut().find(|a| a.role == "support").context("a support argument")?;
    support.r#ref = "nothing here".to_owned();
    Ok(subtask)
}

/// The appendix plan with [`broken_subtask`] in it.
pub(crate) fn broken_plan() -> anyhow::Result<cybo_proto::v1::Plan> {
    let mut plan = appendix_plan()?;
    plan.subtasks = vec![broken_subtask()?];
    Ok(plan)
}
