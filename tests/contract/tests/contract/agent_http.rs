//! The HTTP/JSON Agent API: submit (202), get, list, SSE events, cancel;
//! problem details for malformed JSON, unknown fields, too large bodies,
//! unknown ids and routes, the 409 of a busy robot; bearer tokens (401,
//! 403); an open API refusing to listen beyond loopback; the built-in scene
//! a task submitted without one gets on the simulated body, and
//! `options.keep_scene`, which keeps the bridge's current scene instead.

use crate::agent::{AgentServer, start_agent, with_fakes};
use crate::agent_fakes::Mode;
use crate::support::test_config;
use cybo_runtime::config::{ApiToken, BridgeBackend, TokenScope};
use serde_json::{Value, json};
use std::time::Duration;

fn http() -> anyhow::Result<reqwest::Client> {
    Ok(reqwest::Client::builder().timeout(Duration::from_secs(20)).build()?)
}

/// Status, content type and JSON body of a response.
async fn read(r: reqwest::Response) -> anyhow::Result<(u16, String, Value)> {
    let status = r.status().as_u16();
    let ctype = r.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_owned();
    let bytes = r.bytes().await?;
    let body = if bytes.is_empty() { Value::Null } else { serde_json::from_slice(&bytes)? };
    Ok((status, ctype, body))
}

/// Asserts a problem-details answer.
fn assert_problem(got: &(u16, String, Value), status: u16, slug: &str, needle: &str) {
    let (s, ctype, body) = got;
    assert_eq!(*s, status, "{body}");
    assert_eq!(ctype, "application/problem+json", "{body}");
    assert_eq!(body["status"], status, "{body}");
    assert_eq!(body["type"], format!("urn:cybo:problem:{slug}"), "{body}");
    assert!(body["title"].is_string(), "{body}");
    assert!(body["detail"].as_str().is_some_and(|d| d.contains(needle)), "detail lacks {needle:?}: {body}");
}

/// One SSE event.
#[derive(Debug)]
pub(crate) struct Sse {
    pub(crate) id: u64,
    pub(crate) event: String,
    pub(crate) data: Value,
}

/// Reads an SSE stream until it ends (or `stop` says so).
pub(crate) async fn read_sse(r: reqwest::Response, stop: impl Fn(&Sse) -> bool) -> anyhow::Result<Vec<Sse>> {
    let mut r = r;
    let mut buf = String::new();
    let mut out = Vec::new();
    while let Some(chunk) = tokio::time::timeout(Duration::from_secs(20), r.chunk()).await?? {
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let (mut id, mut event, mut data) = (None, String::new(), String::new());
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("id:") {
                    id = v.trim().parse().ok();
                } else if let Some(v) = line.strip_prefix("event:") {
                    event = v.trim().to_owned();
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                }
            }
            if let Some(id) = id {
                let ev = Sse { id, event, data: serde_json::from_str(&data)? };
                let done = stop(&ev);
                out.push(ev);
                if done {
                    return Ok(out);
                }
            }
        }
    }
    Ok(out)
}

#[tokio::test]
async fn submit_get_list_and_sse_on_the_failure_path() -> anyhow::Result<()> {
    let (config, _fakes) = with_fakes(Mode::PlannerUnimplemented).await?;
    let agent = start_agent(config).await?;
    let c = http()?;
    let r = c.post(agent.url("/v1/tasks")).json(&json!({"instruction": "Help me tidy up the desk."})).send().await?;
    let location = r.headers().get("location").and_then(|v| v.to_str().ok()).unwrap_or("").to_owned();
    let (status, _, body) = read(r).await?;
    assert_eq!(status, 202, "{body}");
    let id = body["task_id"].as_str().unwrap_or("").to_owned();
    assert_eq!(location, format!("/v1/tasks/{id}"));
    assert_eq!(body["state"], "QUEUED");
    assert_eq!(body["links"]["events"], format!("/v1/tasks/{id}/events"));

    let r = c.get(agent.url(&format!("/v1/tasks/{id}/events"))).send().await?;
    assert_eq!(r.status().as_u16(), 200);
    assert!(
        r.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .is_some_and(|t| t.starts_with("text/event-stream"))
    );
    let events = read_sse(r, |_| false).await?;
    let ids: Vec<u64> = events.iter().map(|e| e.id).collect();
    assert_eq!(ids, (1..=events.len() as u64).collect::<Vec<_>>());
    assert_eq!(events[0].event, "state");
    assert_eq!(events[0].data["state"], "QUEUED");
    let last = events.last().ok_or_else(|| anyhow::anyhow!("events"))?;
    assert_eq!(last.data["state"], "FAILED", "{:?}", last.data);
    assert!(last.data["message"].as_str().is_some_and(|m| m.contains("Unimplemented")));

    // Last-Event-ID resumes after that seq.
    let r = c.get(agent.url(&format!("/v1/tasks/{id}/events"))).header("Last-Event-ID", "1").send().await?;
    let tail = read_sse(r, |_| false).await?;
    assert_eq!(tail.first().map(|e| e.id), Some(2));
    assert_eq!(tail.len(), events.len() - 1);

    let (status, ctype, task) = read(c.get(agent.url(&format!("/v1/tasks/{id}"))).send().await?).await?;
    assert_eq!((status, ctype.as_str()), (200, "application/json"));
    assert_eq!(task["state"], "FAILED");
    assert_eq!(task["robot"], "g1");
    assert_eq!(task["outcome"], last.data["message"]);
    assert!(task["plans"].is_array() && task["subtasks"].is_array());

    for _ in 0..2 {
        let r = c.post(agent.url("/v1/tasks")).json(&json!({"instruction": "tidy", "robot": "r2"})).send().await?;
        let (_, _, b) = read(r).await?;
        let id = b["task_id"].as_str().unwrap_or("").to_owned();
        read_sse(c.get(agent.url(&format!("/v1/tasks/{id}/events"))).send().await?, |_| false).await?;
    }
    let (status, _, page) = read(c.get(agent.url("/v1/tasks?page_size=2")).send().await?).await?;
    assert_eq!(status, 200);
    assert_eq!(page["tasks"].as_array().map(Vec::len), Some(2));
    let token = page["next_page_token"].as_str().unwrap_or("").to_owned();
    assert!(!token.is_empty());
    let (_, _, page2) =
        read(c.get(agent.url(&format!("/v1/tasks?page_size=2&page_token={token}"))).send().await?).await?;
    assert_eq!(page2["tasks"][0]["task_id"], id.as_str(), "the oldest task last");
    assert_eq!(page2["next_page_token"], "");

    let (status, _, doc) = read(c.get(agent.url("/v1/openapi.json")).send().await?).await?;
    assert_eq!(status, 200);
    assert!(doc["paths"]["/v1/tasks/{id}/events"].is_object());
    assert_eq!(read(c.get(agent.url("/healthz")).send().await?).await?.0, 200);
    assert_eq!(read(c.get(agent.url("/readyz")).send().await?).await?.0, 200);
    agent.stop().await
}

#[tokio::test]
async fn malformed_requests_get_problem_details() -> anyhow::Result<()> {
    let agent = start_agent(test_config()).await?;
    let c = http()?;
    let post =
        |body: &'static str| c.post(agent.url("/v1/tasks")).header("content-type", "application/json").body(body);
    assert_problem(&read(post("{\"instruction\": ").send().await?).await?, 400, "invalid-argument", "invalid JSON");
    assert_problem(&read(post("[1, 2]").send().await?).await?, 400, "invalid-argument", "invalid JSON");
    assert_problem(
        &read(post("{\"instruction\": \"x\", \"robott\": \"g1\"}").send().await?).await?,
        400,
        "invalid-argument",
        "robott",
    );
    assert_problem(
        &read(post("{\"instruction\": \"  \"}").send().await?).await?,
        400,
        "invalid-argument",
        "instruction",
    );
    let long = json!({"instruction": "x".repeat(2_001)});
    assert_problem(
        &read(c.post(agent.url("/v1/tasks")).json(&long).send().await?).await?,
        400,
        "instruction-too-long",
        "2001",
    );
    let huge = json!({"instruction": "x".repeat(70_000)});
    assert_problem(
        &read(c.post(agent.url("/v1/tasks")).json(&huge).send().await?).await?,
        413,
        "body-too-large",
        "65536",
    );
    assert_problem(&read(c.get(agent.url("/v1/tasks/nope")).send().await?).await?, 404, "task-not-found", "nope");
    let got = read(c.post(agent.url("/v1/tasks/nope/cancel")).send().await?).await?;
    assert_problem(&got, 404, "task-not-found", "nope");
    assert_eq!(got.2["instance"], "/v1/tasks/nope/cancel");
    assert_problem(
        &read(c.get(agent.url("/v1/tasks/nope/events")).send().await?).await?,
        404,
        "task-not-found",
        "nope",
    );
    assert_problem(
        &read(c.get(agent.url("/v2/whatever")).send().await?).await?,
        404,
        "route-not-found",
        "/v2/whatever",
    );
    assert_problem(
        &read(c.get(agent.url("/v1/tasks?page_size=0")).send().await?).await?,
        400,
        "invalid-argument",
        "page_size",
    );
    assert_problem(
        &read(c.get(agent.url("/v1/tasks?page_size=x")).send().await?).await?,
        400,
        "invalid-argument",
        "page_size",
    );
    assert_problem(
        &read(c.get(agent.url("/v1/tasks?page_token=zz")).send().await?).await?,
        400,
        "invalid-argument",
        "page_token",
    );
    let got = read(c.delete(agent.url("/v1/tasks")).send().await?).await?;
    assert_eq!(got.0, 405);
    agent.stop().await
}

#[tokio::test]
async fn busy_robot_409_and_cancel_mid_task_over_http() -> anyhow::Result<()> {
    let (config, fakes) = with_fakes(Mode::Tick).await?;
    let agent = start_agent(config).await?;
    let c = http()?;
    let (_, _, b) =
        read(c.post(agent.url("/v1/tasks")).json(&json!({"instruction": "tidy the desk"})).send().await?).await?;
    let id = b["task_id"].as_str().unwrap_or("").to_owned();
    // Follow the stream until the loop is running (a verdict arrived).
    let r = c.get(agent.url(&format!("/v1/tasks/{id}/events"))).send().await?;
    let seen = read_sse(r, |e| e.event == "verdict").await?;
    assert!(seen.iter().any(|e| e.event == "plan"), "{seen:?}");

    let got = read(c.post(agent.url("/v1/tasks")).json(&json!({"instruction": "bring a cup"})).send().await?).await?;
    assert_problem(&got, 409, "robot-busy", &id);
    assert_eq!(got.2["active_task_id"], id.as_str());
    // Another robot is free.
    let other = read(
        c.post(agent.url("/v1/tasks")).json(&json!({"instruction": "bring a cup", "robot": "g1-b"})).send().await?,
    )
    .await?;
    assert_eq!(other.0, 202, "{}", other.2);

    let (_, _, running) = read(c.get(agent.url(&format!("/v1/tasks/{id}"))).send().await?).await?;
    assert_eq!(running["state"], "RUNNING");
    assert_eq!(running["plans"][0]["plan"]["subtasks"][0]["subtask_id"], 1, "the paper's plan JSON");
    assert_eq!(running["last_verdict"]["status"], "IN_PROGRESS");

    let halts = fakes.seen.halts.load(std::sync::atomic::Ordering::Relaxed);
    let (status, _, cancelled) = read(c.post(agent.url(&format!("/v1/tasks/{id}/cancel"))).send().await?).await?;
    assert_eq!(status, 200, "{cancelled}");
    assert_eq!(cancelled["state"], "CANCELLED", "{cancelled}");
    assert!(fakes.seen.halts.load(std::sync::atomic::Ordering::Relaxed) > halts, "the body was halted");
    let again = read(c.post(agent.url(&format!("/v1/tasks/{id}/cancel"))).send().await?).await?;
    assert_problem(&again, 409, "task-ended", "CANCELLED");
    let other_id = other.2["task_id"].as_str().unwrap_or("").to_owned();
    read(c.post(agent.url(&format!("/v1/tasks/{other_id}/cancel"))).send().await?).await?;
    agent.stop().await
}

/// Submits `body`, reads the stored task's `options.scene`, cancels the task.
async fn stored_scene(c: &reqwest::Client, agent: &AgentServer, body: Value) -> anyhow::Result<Value> {
    let (status, _, b) = read(c.post(agent.url("/v1/tasks")).json(&body).send().await?).await?;
    assert_eq!(status, 202, "{b}");
    let id = b["task_id"].as_str().unwrap_or("").to_owned();
    let (status, _, task) = read(c.get(agent.url(&format!("/v1/tasks/{id}"))).send().await?).await?;
    assert_eq!(status, 200, "{task}");
    read(c.post(agent.url(&format!("/v1/tasks/{id}/cancel"))).send().await?).await?;
    Ok(task["options"]["scene"].clone())
}

#[tokio::test]
async fn a_task_without_a_scene_runs_the_builtin_scene_that_fits_on_the_simulated_body() -> anyhow::Result<()> {
    let c = http()?;
    let (config, _fakes) = with_fakes(Mode::Tick).await?;
    let mut real = config.clone();
    real.bridge.backend = BridgeBackend::G1;

    let agent = start_agent(config).await?;
    let tidy = "Help me tidy up the desk";
    assert_eq!(stored_scene(&c, &agent, json!({"instruction": tidy, "robot": "a"})).await?, "tidy-desk");
    let named = json!({"instruction": tidy, "robot": "b", "options": {"scene": "grasp-bottle"}});
    assert_eq!(stored_scene(&c, &agent, named).await?, "grasp-bottle", "a named scene is kept");
    let unfit = json!({"instruction": "juggle three flaming torches", "robot": "c"});
    assert_eq!(stored_scene(&c, &agent, unfit).await?, Value::Null, "none fits: the bridge's current scene");
    let keep = json!({"instruction": tidy, "robot": "e", "options": {"keep_scene": true}});
    assert_eq!(stored_scene(&c, &agent, keep).await?, Value::Null, "keep_scene: the bridge's current scene");
    for (robot, options) in
        [("f", json!({"keep_scene": true, "scene": "tidy-desk"})), ("g", json!({"keep_scene": true, "seed": 1}))]
    {
        let both = json!({"instruction": tidy, "robot": robot, "options": options});
        assert_problem(
            &read(c.post(agent.url("/v1/tasks")).json(&both).send().await?).await?,
            400,
            "invalid-argument",
            "options.keep_scene",
        );
    }
    // Still a clear error naming the field.
    let empty = json!({"instruction": tidy, "robot": "d", "options": {"scene": ""}});
    assert_problem(
        &read(c.post(agent.url("/v1/tasks")).json(&empty).send().await?).await?,
        400,
        "invalid-argument",
        "options.scene",
    );
    agent.stop().await?;

    let agent = start_agent(real).await?;
    assert_eq!(
        stored_scene(&c, &agent, json!({"instruction": tidy})).await?,
        Value::Null,
        "a real body loads no scene"
    );
    agent.stop().await
}

/// Submits `body`, follows the task until its first verdict (the loop has
/// reset the body or not by then), cancels it and returns the cancelled task.
async fn run_to_first_verdict(c: &reqwest::Client, agent: &AgentServer, body: Value) -> anyhow::Result<Value> {
    let (status, _, b) = read(c.post(agent.url("/v1/tasks")).json(&body).send().await?).await?;
    assert_eq!(status, 202, "{b}");
    let id = b["task_id"].as_str().unwrap_or("").to_owned();
    let r = c.get(agent.url(&format!("/v1/tasks/{id}/events"))).send().await?;
    let seen = read_sse(r, |e| e.event == "verdict").await?;
    assert!(seen.iter().any(|e| e.event == "verdict"), "{seen:?}");
    let (status, _, task) = read(c.post(agent.url(&format!("/v1/tasks/{id}/cancel"))).send().await?).await?;
    assert_eq!(status, 200, "{task}");
    Ok(task)
}

#[tokio::test]
async fn keep_scene_runs_the_bridge_s_current_scene_without_a_reset() -> anyhow::Result<()> {
    let c = http()?;
    let (config, fakes) = with_fakes(Mode::Tick).await?;
    let agent = start_agent(config).await?;
    let tidy = "Help me tidy up the desk";
    // Without keep_scene the body is reset to the scene that fits ...
    let picked = run_to_first_verdict(&c, &agent, json!({"instruction": tidy})).await?;
    assert_eq!(picked["options"]["scene"], "tidy-desk", "{picked}");
    assert_eq!(picked["options"]["keep_scene"], false, "{picked}");
    assert_eq!(fakes.seen.resets(), ["tidy-desk"]);
    // ... with it, the same instruction runs on the scene as the first task left it.
    let kept = run_to_first_verdict(&c, &agent, json!({"instruction": tidy, "options": {"keep_scene": true}})).await?;
    assert_eq!(kept["options"]["scene"], Value::Null, "{kept}");
    assert_eq!(kept["options"]["keep_scene"], true, "GET shows it: {kept}");
    assert_eq!(fakes.seen.resets(), ["tidy-desk"], "keep_scene resets nothing");
    assert_eq!(kept["state"], "CANCELLED", "{kept}");
    agent.stop().await
}

#[tokio::test]
async fn tokens_give_401_and_403_and_an_open_api_stays_on_loopback() -> anyhow::Result<()> {
    let mut config = test_config();
    config.agent.tokens = vec![
        ApiToken { name: "viewer".into(), token: "read-secret".into(), scopes: vec![TokenScope::Read] },
        ApiToken { name: "ops".into(), token: "command-secret".into(), scopes: vec![TokenScope::Command] },
    ];
    let agent = start_agent(config).await?;
    let c = http()?;
    let body = json!({"instruction": "tidy"});
    let got = read(c.post(agent.url("/v1/tasks")).json(&body).send().await?).await?;
    assert_problem(&got, 401, "unauthenticated", "bearer");
    let got = read(c.get(agent.url("/v1/tasks")).bearer_auth("nope").send().await?).await?;
    assert_problem(&got, 401, "unauthenticated", "unknown");
    let got = read(c.post(agent.url("/v1/tasks")).bearer_auth("read-secret").json(&body).send().await?).await?;
    assert_problem(&got, 403, "forbidden", "command");
    let got = read(c.get(agent.url("/v1/tasks")).bearer_auth("read-secret").send().await?).await?;
    assert_eq!(got.0, 200);
    let got = read(c.post(agent.url("/v1/tasks")).bearer_auth("command-secret").json(&body).send().await?).await?;
    assert_eq!(got.0, 202, "{}", got.2);
    // Health and the document stay open.
    assert_eq!(read(c.get(agent.url("/healthz")).send().await?).await?.0, 200);
    assert_eq!(read(c.get(agent.url("/v1/openapi.json")).send().await?).await?.0, 200);
    agent.stop().await?;

    // No tokens and a listener beyond loopback: refuses to start.
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let open = tokio::net::TcpListener::bind("0.0.0.0:0").await?;
    let err = cybo_agent::run_with(test_config(), grpc, Some(open), std::future::pending::<()>()).await.err();
    let text = err.map(|e| e.to_string()).unwrap_or_default();
    assert!(text.contains("beyond loopback") && text.contains("agent.tokens"), "{text}");
    Ok(())
}
