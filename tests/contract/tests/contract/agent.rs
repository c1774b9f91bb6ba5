//! AgentService over gRPC: SubmitTask, GetTask, WatchTask, CancelTask,
//! ListTasks — the failure path (an upstream answering UNIMPLEMENTED),
//! unknown ids, the one-active-task-per-robot rule, cancel mid-task against
//! ticking fakes, and the bearer tokens.

use crate::agent_fakes::{self, Mode};
use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names::AGENT;
use cybo_proto::v1 as pb;
use cybo_proto::v1::agent_service_client::AgentServiceClient;
use cybo_runtime::Config;
use cybo_runtime::config::{ApiToken, TokenScope};
use cybo_runtime::shutdown::{self, ShutdownTrigger};
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::net::TcpListener;
use tonic::transport::Channel;

/// A running agent with both APIs.
pub(crate) struct AgentServer {
    pub(crate) http: SocketAddr,
    pub(crate) channel: Channel,
    trigger: ShutdownTrigger,
    task: tokio::task::JoinHandle<Result<(), cybo_agent::RunError>>,
}

impl AgentServer {
    pub(crate) fn client(&self) -> AgentServiceClient<Channel> {
        AgentServiceClient::new(self.channel.clone())
    }

    pub(crate) fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }

    pub(crate) async fn stop(self) -> anyhow::Result<()> {
        self.trigger.fire();
        drop(self.channel);
        self.task.await??;
        Ok(())
    }
}

/// Starts the agent with `config` on `127.0.0.1:0` (gRPC and HTTP).
pub(crate) async fn start_agent(config: Config) -> anyhow::Result<AgentServer> {
    let grpc = TcpListener::bind("127.0.0.1:0").await?;
    let http = TcpListener::bind("127.0.0.1:0").await?;
    let (grpc_addr, http_addr) = (grpc.local_addr()?, http.local_addr()?);
    let (trigger, signal) = shutdown::channel();
    let task = tokio::spawn(cybo_agent::run_with(config, grpc, Some(http), signal.wait()));
    let channel = connect(grpc_addr).await?;
    Ok(AgentServer { http: http_addr, channel, trigger, task })
}

/// The test config with the upstreams pointed at fakes in `mode`.
pub(crate) async fn with_fakes(mode: Mode) -> anyhow::Result<(Config, agent_fakes::Fakes)> {
    let fakes = agent_fakes::start(mode).await?;
    let mut config = test_config();
    agent_fakes::point_at(&mut config, fakes.addr);
    Ok((config, fakes))
}

pub(crate) fn submit(instruction: &str, robot: &str) -> pb::SubmitTaskRequest {
    pb::SubmitTaskRequest { instruction: instruction.to_owned(), robot: robot.to_owned(), options: None }
}

/// Watches a task to its end; returns every event.
pub(crate) async fn watch_all(
    client: &mut AgentServiceClient<Channel>,
    task_id: &str,
) -> anyhow::Result<Vec<pb::TaskEvent>> {
    let mut stream =
        client.watch_task(pb::WatchTaskRequest { task_id: task_id.to_owned(), after_seq: 0 }).await?.into_inner();
    let mut events = Vec::new();
    while let Some(ev) = tokio::time::timeout(Duration::from_secs(20), stream.message()).await?? {
        events.push(ev);
    }
    Ok(events)
}

/// Waits until a watch of `task_id` shows an event with `pred`.
pub(crate) async fn wait_for_event(
    client: &mut AgentServiceClient<Channel>,
    task_id: &str,
    pred: impl Fn(&pb::TaskEvent) -> bool,
) -> anyhow::Result<pb::TaskEvent> {
    let mut stream =
        client.watch_task(pb::WatchTaskRequest { task_id: task_id.to_owned(), after_seq: 0 }).await?.into_inner();
    loop {
        match tokio::time::timeout(Duration::from_secs(20), stream.message()).await?? {
            Some(ev) if pred(&ev) => return Ok(ev),
            Some(_) => {}
            None => anyhow::bail!("the stream of {task_id} ended before the event"),
        }
    }
}

pub(crate) fn is_verdict(ev: &pb::TaskEvent) -> bool {
    ev.kind == pb::TaskEventKind::Verdict as i32
}

fn state(t: &pb::Task) -> pb::TaskState {
    pb::TaskState::try_from(t.state).unwrap_or(pb::TaskState::Unspecified)
}

#[tokio::test]
async fn health_and_reflection() -> anyhow::Result<()> {
    let server = start(ServiceKind::Agent).await?;
    assert_serving(&server.channel, &[AGENT]).await?;
    assert_reflected(&server.channel, &[AGENT]).await?;
    server.stop().await
}

#[tokio::test]
async fn an_unimplemented_upstream_ends_the_task_failed_with_its_error() -> anyhow::Result<()> {
    let (config, _fakes) = with_fakes(Mode::PlannerUnimplemented).await?;
    let agent = start_agent(config).await?;
    let mut client = agent.client();
    let id = client.submit_task(submit("Help me tidy up the desk.", "")).await?.into_inner().task_id;
    assert!(!id.is_empty());
    let events = watch_all(&mut client, &id).await?;
    let seqs: Vec<u64> = events.iter().map(|e| e.seq).collect();
    assert_eq!(seqs, (1..=events.len() as u64).collect::<Vec<_>>(), "seq 1, 2, ... without gaps");
    assert_eq!(events.first().map(|e| e.state), Some(pb::TaskState::Queued as i32));
    let last = events.last().ok_or_else(|| anyhow::anyhow!("no events"))?;
    assert_eq!(last.state, pb::TaskState::Failed as i32, "{last:?}");
    assert!(last.message.contains("Unimplemented") && last.message.contains("planner"), "{}", last.message);

    let task = client.get_task(pb::GetTaskRequest { task_id: id.clone() }).await?.into_inner();
    assert_eq!(state(&task), pb::TaskState::Failed);
    assert_eq!(task.outcome, last.message);
    assert_eq!(task.robot, "g1", "the default robot");
    assert_eq!(task.instruction, "Help me tidy up the desk.");

    // Watching an ended task replays its events and ends; after_seq skips.
    let replay = watch_all(&mut client, &id).await?;
    assert_eq!(replay.len(), events.len());
    let mut tail = client.watch_task(pb::WatchTaskRequest { task_id: id.clone(), after_seq: 1 }).await?.into_inner();
    assert_eq!(tail.message().await?.map(|e| e.seq), Some(2));

    let list = client.list_tasks(pb::ListTasksRequest { page_size: 10, page_token: String::new() }).await?.into_inner();
    assert_eq!(list.tasks.iter().map(|t| t.task_id.as_str()).collect::<Vec<_>>(), [id.as_str()]);
    assert!(list.next_page_token.is_empty());

    // Cancelling an ended task is refused.
    let err = client.cancel_task(pb::CancelTaskRequest { task_id: id.clone() }).await.err();
    assert_eq!(err.map(|s| s.code()), Some(tonic::Code::FailedPrecondition));
    agent.stop().await
}

#[tokio::test]
async fn unknown_ids_and_bad_requests() -> anyhow::Result<()> {
    let agent = start_agent(test_config()).await?;
    let mut client = agent.client();
    let nope = || "no-such-task".to_owned();
    let code = |r: Result<_, tonic::Status>| r.err().map(|s: tonic::Status| s.code());
    assert_eq!(
        code(client.get_task(pb::GetTaskRequest { task_id: nope() }).await.map(|_| ())),
        Some(tonic::Code::NotFound)
    );
    assert_eq!(
        code(client.watch_task(pb::WatchTaskRequest { task_id: nope(), after_seq: 0 }).await.map(|_| ())),
        Some(tonic::Code::NotFound)
    );
    assert_eq!(
        code(client.cancel_task(pb::CancelTaskRequest { task_id: nope() }).await.map(|_| ())),
        Some(tonic::Code::NotFound)
    );
    assert_invalid(client.get_task(pb::GetTaskRequest::default()).await, &["task_id"]);
    assert_invalid(client.submit_task(submit("   ", "")).await, &["instruction"]);
    assert_invalid(client.submit_task(submit(&"x".repeat(2_001), "")).await, &["2001", "2000"]);
    assert_invalid(client.submit_task(submit("tidy", "no spaces allowed")).await, &["robot"]);
    let zero_frames = pb::SubmitTaskRequest {
        options: Some(pb::TaskOptions { stable_frames: Some(0), ..Default::default() }),
        ..submit("tidy", "")
    };
    assert_invalid(client.submit_task(zero_frames).await, &["options.stable_frames"]);
    let keep_and_scene = pb::SubmitTaskRequest {
        options: Some(pb::TaskOptions { keep_scene: true, scene: Some("tidy-desk".to_owned()), ..Default::default() }),
        ..submit("tidy", "")
    };
    assert_invalid(client.submit_task(keep_and_scene).await, &["options.keep_scene", "options.scene"]);
    let keep_and_seed = pb::SubmitTaskRequest {
        options: Some(pb::TaskOptions { keep_scene: true, seed: Some(1), ..Default::default() }),
        ..submit("tidy", "")
    };
    assert_invalid(client.submit_task(keep_and_seed).await, &["options.keep_scene", "options.seed"]);
    assert_invalid(
        client.list_tasks(pb::ListTasksRequest { page_size: 10, page_token: "garbage".to_owned() }).await,
        &["page_token"],
    );
    agent.stop().await
}

#[tokio::test]
async fn one_active_task_per_robot_and_cancel_mid_task() -> anyhow::Result<()> {
    let (config, fakes) = with_fakes(Mode::Tick).await?;
    let agent = start_agent(config).await?;
    let mut client = agent.client();
    let first = client.submit_task(submit("Help me tidy up the desk.", "g1")).await?.into_inner().task_id;
    // Running: the supervisor's first verdict has arrived.
    wait_for_event(&mut client, &first, is_verdict).await?;

    let busy = client.submit_task(submit("Bring me a cup.", "g1")).await.err().ok_or_else(|| anyhow::anyhow!("409"))?;
    assert_eq!(busy.code(), tonic::Code::FailedPrecondition);
    assert!(busy.message().contains(&first), "names the active task: {}", busy.message());

    let task = client.get_task(pb::GetTaskRequest { task_id: first.clone() }).await?.into_inner();
    assert_eq!(state(&task), pb::TaskState::Running);
    assert_eq!(task.plans.len(), 1, "the initial plan revision");
    assert!(task.last_verdict.is_some());
    assert!(!task.subtasks.is_empty());

    let halts_before = fakes.seen.halts.load(Ordering::Relaxed);
    let cancelled = client.cancel_task(pb::CancelTaskRequest { task_id: first.clone() }).await?.into_inner();
    let cancelled = cancelled.task.ok_or_else(|| anyhow::anyhow!("the task"))?;
    assert_eq!(state(&cancelled), pb::TaskState::Cancelled, "{}", cancelled.outcome);
    assert!(fakes.seen.halts.load(Ordering::Relaxed) > halts_before, "the body was halted");
    let events = watch_all(&mut client, &first).await?;
    assert_eq!(events.last().map(|e| e.state), Some(pb::TaskState::Cancelled as i32));

    // The robot is free again.
    let second = client.submit_task(submit("Bring me a cup.", "g1")).await?.into_inner().task_id;
    assert_ne!(second, first);
    client.cancel_task(pb::CancelTaskRequest { task_id: second }).await?;
    agent.stop().await
}

#[tokio::test]
async fn tokens_gate_the_grpc_api() -> anyhow::Result<()> {
    let mut config = test_config();
    config.agent.tokens = vec![
        ApiToken { name: "viewer".into(), token: "read-secret".into(), scopes: vec![TokenScope::Read] },
        ApiToken { name: "ops".into(), token: "command-secret".into(), scopes: vec![TokenScope::Command] },
    ];
    let agent = start_agent(config).await?;
    let mut client = agent.client();
    let with = |token: &str, msg: pb::GetTaskRequest| -> anyhow::Result<tonic::Request<pb::GetTaskRequest>> {
        let mut r = tonic::Request::new(msg);
        r.metadata_mut().insert("authorization", format!("Bearer {token}").parse()?);
        Ok(r)
    };
    let err = client.get_task(pb::GetTaskRequest { task_id: "x".into() }).await.err();
    assert_eq!(err.map(|s| s.code()), Some(tonic::Code::Unauthenticated));
    let err = client.get_task(with("wrong", pb::GetTaskRequest { task_id: "x".into() })?).await.err();
    assert_eq!(err.map(|s| s.code()), Some(tonic::Code::Unauthenticated));
    // A valid read token gets through to the lookup.
    let err = client.get_task(with("read-secret", pb::GetTaskRequest { task_id: "x".into() })?).await.err();
    assert_eq!(err.map(|s| s.code()), Some(tonic::Code::NotFound));
    let mut submit_req = tonic::Request::new(submit("tidy", ""));
    submit_req.metadata_mut().insert("authorization", "Bearer read-secret".parse()?);
    let err = client.submit_task(submit_req).await.err();
    assert_eq!(err.map(|s| s.code()), Some(tonic::Code::PermissionDenied));
    agent.stop().await
}
