//! Observability (issue 10): one task through the agent is ONE connected
//! trace across the six real servers (spans caught by OpenTelemetry's
//! in-memory exporter), and `/metrics` speaks the Prometheus text format.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::names;
use cybo_proto::v1 as pb;
use cybo_proto::v1::agent_service_client::AgentServiceClient;
use cybo_proto::v1::supervisor_service_client::SupervisorServiceClient;
use cybo_runtime::config::loopback;
use opentelemetry::trace::{SpanId, SpanKind, TraceId};
use opentelemetry_sdk::trace::{InMemorySpanExporter, SdkTracerProvider, SpanData};
use std::collections::{BTreeSet, HashMap};
use std::time::Duration;
use tracing_subscriber::layer::SubscriberExt;

fn attr(span: &SpanData, key: &str) -> Option<String> {
    span.attributes.iter().find(|kv| kv.key.as_str() == key).map(|kv| kv.value.as_str().into_owned())
}

/// Runs one task on `cybo up`'s six servers: waits until the first subtask
/// is done and the second has begun, then cancels (the manipulation
/// primitives do not finish a task yet, and this is enough to cross every
/// service). Returns the task id and the ids of the subtasks that began.
async fn run_one_task() -> anyhow::Result<(String, BTreeSet<u32>)> {
    let mut config = test_config();
    config.agent.listen = loopback(0);
    config.planner.listen = loopback(0);
    config.grounding.listen = loopback(0);
    config.supervisor.listen = loopback(0);
    config.execution.listen = loopback(0);
    config.bridge.listen = loopback(0);
    let up = cybo_cli::up::start(&config).await?;
    let agent = up.addr(ServiceKind::Agent).ok_or_else(|| anyhow::anyhow!("the agent runs"))?;
    let mut client = AgentServiceClient::new(connect(agent).await?);
    let options = pb::TaskOptions { scene: Some("tidy-desk".to_owned()), seed: Some(1), ..Default::default() };
    let request = pb::SubmitTaskRequest {
        instruction: "Help me tidy up the desk".to_owned(),
        robot: String::new(),
        options: Some(options),
    };
    let task_id = client.submit_task(request).await?.into_inner().task_id;
    let mut stream =
        client.watch_task(pb::WatchTaskRequest { task_id: task_id.clone(), after_seq: 0 }).await?.into_inner();
    let mut begun = BTreeSet::new();
    let mut first_done = false;
    let mut cancelled = false;
    let mut last_state = pb::TaskState::Unspecified;
    while let Some(ev) = tokio::time::timeout(Duration::from_secs(120), stream.message()).await?? {
        if let Ok(state) = pb::TaskState::try_from(ev.state)
            && state != pb::TaskState::Unspecified
        {
            last_state = state;
        }
        let Some(s) = ev.subtask.as_ref() else { continue };
        match s.status() {
            pb::SubtaskStatus::InProgress => {
                begun.insert(s.subtask_id);
            }
            pb::SubtaskStatus::Done if begun.len() == 1 => first_done = true,
            _ => {}
        }
        if first_done && begun.len() >= 2 && !cancelled {
            client.cancel_task(pb::CancelTaskRequest { task_id: task_id.clone() }).await?;
            cancelled = true;
        }
    }
    anyhow::ensure!(cancelled, "the first subtask never finished; the task ended {last_state:?} with {begun:?} begun");
    up.shutdown().await?;
    Ok((task_id, begun))
}

#[test]
fn one_task_is_one_connected_trace_across_the_services() -> anyhow::Result<()> {
    let exporter = InMemorySpanExporter::default();
    let provider = SdkTracerProvider::builder().with_simple_exporter(exporter.clone()).build();
    // This thread's subscriber; a current-thread runtime keeps every server
    // task of the test on it (and other tests' spans out of it). With a
    // single registered dispatcher and no global one, tracing-core asks a
    // callsite first reached on another thread (a parallel test's server)
    // that thread's default, caching "never" for ours; a second registered
    // dispatcher makes it ask every registered one.
    let _second = tracing::Dispatch::new(tracing_subscriber::registry());
    let subscriber = tracing_subscriber::registry().with(cybo_runtime::telemetry::otel_layer(&provider));
    let guard = tracing::subscriber::set_default(subscriber);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (task_id, begun) = runtime.block_on(run_one_task())?;
    runtime.shutdown_timeout(Duration::from_millis(100));
    drop(guard);
    let spans = exporter.get_finished_spans()?;

    // The root: the task's span, a new trace linked to the SubmitTask request.
    let roots: Vec<&SpanData> =
        spans.iter().filter(|s| s.name == "task" && attr(s, "task_id").as_deref() == Some(&task_id)).collect();
    anyhow::ensure!(roots.len() == 1, "one task span, got {}", roots.len());
    let root = roots[0];
    assert_eq!(root.parent_span_id, SpanId::INVALID, "the task span is a root");
    let trace: TraceId = root.span_context.trace_id();
    let submit = spans
        .iter()
        .find(|s| s.span_kind == SpanKind::Server && s.name == "cybo.v1.AgentService/SubmitTask")
        .ok_or_else(|| {
            let names: BTreeSet<String> = spans.iter().map(|s| format!("{} {:?}", s.name, s.span_kind)).collect();
            anyhow::anyhow!("no SubmitTask server span among {} spans: {names:?}", spans.len())
        })?;
    assert!(
        root.links.iter().any(|l| l.span_context.span_id() == submit.span_context.span_id()),
        "the task links to the request that submitted it"
    );

    // Every span of the five services the loop drives is in the task's trace...
    let upstream = [names::PLANNER, names::GROUNDING, names::SUPERVISOR, names::EXECUTION, names::BRIDGE];
    let driven: Vec<&SpanData> =
        spans.iter().filter(|s| attr(s, "rpc.service").is_some_and(|svc| upstream.contains(&svc.as_str()))).collect();
    for s in &driven {
        assert_eq!(s.span_context.trace_id(), trace, "{} ({:?}) is in the task's trace", s.name, s.span_kind);
    }
    // ...and, with the subtask spans, all of the trace is connected: each
    // parent chain reaches the root.
    let in_trace: HashMap<SpanId, &SpanData> =
        spans.iter().filter(|s| s.span_context.trace_id() == trace).map(|s| (s.span_context.span_id(), s)).collect();
    for s in in_trace.values() {
        let mut at = *s;
        let mut hops = 0;
        while at.span_context.span_id() != root.span_context.span_id() {
            at = in_trace
                .get(&at.parent_span_id)
                .copied()
                .ok_or_else(|| anyhow::anyhow!("{} has a parent outside the trace", s.name))?;
            hops += 1;
            anyhow::ensure!(hops < 64, "{} has a parent cycle", s.name);
        }
    }

    // A span per subtask that began, each a child of the root.
    let subtasks: BTreeSet<u32> = in_trace
        .values()
        .filter(|s| s.name.starts_with("subtask ") && s.parent_span_id == root.span_context.span_id())
        .filter_map(|s| attr(s, "subtask_id").and_then(|v| v.parse().ok()))
        .collect();
    assert_eq!(subtasks, begun, "one span per subtask");

    // Server spans in all five services, each the child of the agent's client span.
    for service in upstream {
        let served: Vec<&&SpanData> = driven
            .iter()
            .filter(|s| s.span_kind == SpanKind::Server && attr(s, "rpc.service").as_deref() == Some(service))
            .collect();
        assert!(!served.is_empty(), "{service} served RPCs in the trace");
        for s in served {
            let parent = in_trace.get(&s.parent_span_id).map(|p| p.span_kind.clone());
            assert_eq!(parent, Some(SpanKind::Client), "{} is a child of a client span", s.name);
            assert!(s.parent_span_is_remote, "{} continues a remote (W3C) context", s.name);
        }
    }
    // Per tick: Step of execution, under a subtask span.
    let step = in_trace
        .values()
        .find(|s| s.span_kind == SpanKind::Server && s.name == "cybo.v1.ExecutionService/Step")
        .ok_or_else(|| anyhow::anyhow!("an execution Step"))?;
    let client = in_trace.get(&step.parent_span_id).ok_or_else(|| anyhow::anyhow!("Step's client span"))?;
    let subtask = in_trace.get(&client.parent_span_id).ok_or_else(|| anyhow::anyhow!("the client span's parent"))?;
    assert!(subtask.name.starts_with("subtask "), "Step runs under a subtask span, not {}", subtask.name);

    // The domain metrics moved with the task.
    assert!(cybo_runtime::metrics::AGENT_TICKS.get(&[]) > 0, "agent ticks counted");
    assert!(cybo_runtime::metrics::GROUNDING.count(&[]) > 0, "grounding latency recorded");
    let in_progress = cybo_runtime::metrics::SUPERVISOR_VERDICTS.get(&["in_progress"]);
    assert!(in_progress > 0, "supervisor verdicts counted");
    Ok(())
}

#[tokio::test]
async fn metrics_endpoint_serves_rpc_and_domain_metrics_in_the_text_format() -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let metrics_addr = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let endpoint = tokio::spawn(cybo_runtime::metrics::serve(listener, async {
        let _ = stopped.await;
    }));

    let server = start(ServiceKind::Supervisor).await?;
    health(&server.channel, "").await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let subtask = appendix_subtask()?;
    let workspace = pb::WorkspaceState { stamp: Some(pb::Stamp { nanos: 1 }), ..Default::default() };
    let request = pb::EvaluateRequest {
        session_id: "metrics".to_owned(),
        subtask: Some(subtask),
        workspace: Some(workspace),
        robot: None,
    };
    client.evaluate(request).await?;
    let bad = pb::EvaluateRequest { session_id: String::new(), subtask: None, workspace: None, robot: None };
    assert!(client.evaluate(bad).await.is_err());

    let response = reqwest::get(format!("http://{metrics_addr}/metrics")).await?;
    assert_eq!(response.status().as_u16(), 200);
    let content_type = response.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or_default();
    assert!(content_type.starts_with("text/plain; version=0.0.4"), "{content_type}");
    let text = response.text().await?;
    for metric in [
        "cybo_rpc_requests_total counter",
        "cybo_rpc_duration_seconds histogram",
        "cybo_agent_ticks_total counter",
        "cybo_execution_mpc_solve_seconds histogram",
        "cybo_grounding_seconds histogram",
        "cybo_supervisor_verdicts_total counter",
    ] {
        assert!(text.lines().any(|l| l == format!("# TYPE {metric}")), "# TYPE {metric} in\n{text}");
    }
    let value = |prefix: &str| -> Option<f64> {
        text.lines().find_map(|l| l.strip_prefix(prefix).and_then(|rest| rest.trim().parse().ok()))
    };
    let evaluate = "method=\"/cybo.v1.SupervisorService/Evaluate\"";
    let ok = value(&format!("cybo_rpc_requests_total{{{evaluate},code=\"OK\"}}"));
    assert!(ok.is_some_and(|n| n >= 1.0), "Evaluate OK counted:\n{text}");
    let invalid = value(&format!("cybo_rpc_requests_total{{{evaluate},code=\"INVALID_ARGUMENT\"}}"));
    assert!(invalid.is_some_and(|n| n >= 1.0), "Evaluate INVALID_ARGUMENT counted:\n{text}");
    let health_ok = value("cybo_rpc_requests_total{method=\"/grpc.health.v1.Health/Check\",code=\"OK\"}");
    assert!(health_ok.is_some_and(|n| n >= 1.0), "health checks counted:\n{text}");
    let inf = value(&format!("cybo_rpc_duration_seconds_bucket{{{evaluate},code=\"OK\",le=\"+Inf\"}}"));
    let count = value(&format!("cybo_rpc_duration_seconds_count{{{evaluate},code=\"OK\"}}"));
    assert!(inf.is_some() && inf == count, "the +Inf bucket holds every request:\n{text}");
    assert!(text.contains("cybo_supervisor_verdicts_total{status=\""), "a verdict by status:\n{text}");

    server.stop().await?;
    let _ = stop.send(());
    endpoint.await??;
    Ok(())
}
