//! The VLM backends against a local axum server that speaks the OpenAI
//! chat-completions and Ollama `/api/chat` wire formats and replays
//! recorded answers: a good plan, malformed JSON, a schema-violating plan
//! fixed by repair, a refusal, a length cut-off, 500s and a timeout.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::routing::post;
use cybo_planner::settings::{BackendKind, PlannerSettings};
use cybo_planner::{Planner, PlannerError, Scene, VlmError};
use cybo_proto::v1 as pb;
use cybo_runtime::ServiceError;
use serde_json::{Value, json};
use tonic::Code;

const GOOD: &str = include_str!("fixtures/good_plan.json");
const BAD: &str = include_str!("fixtures/bad_plan.json");

/// One recorded answer.
#[derive(Debug, Clone)]
enum Step {
    /// Status and body.
    Reply(u16, Value),
    /// Answer after a delay longer than the client's timeout.
    Slow(Duration, Value),
}

/// (path, Authorization header, body) of one request.
type Seen = (String, Option<String>, Value);

#[derive(Debug, Clone, Default)]
struct Fake {
    script: Arc<Mutex<VecDeque<Step>>>,
    /// (path, Authorization header, body) of every request.
    seen: Arc<Mutex<Vec<Seen>>>,
}

async fn answer(State(f): State<Fake>, path: String, headers: HeaderMap, body: Value) -> (StatusCode, Json<Value>) {
    let auth = headers.get("authorization").and_then(|v| v.to_str().ok()).map(str::to_owned);
    if let Ok(mut seen) = f.seen.lock() {
        seen.push((path, auth, body));
    }
    let step = f.script.lock().ok().and_then(|mut s| s.pop_front());
    match step {
        Some(Step::Reply(status, v)) => {
            (StatusCode::from_u16(status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR), Json(v))
        }
        Some(Step::Slow(d, v)) => {
            tokio::time::sleep(d).await;
            (StatusCode::OK, Json(v))
        }
        None => (StatusCode::INTERNAL_SERVER_ERROR, Json(json!({"error": "script exhausted"}))),
    }
}

async fn serve(script: Vec<Step>) -> anyhow::Result<(String, Fake)> {
    let fake = Fake { script: Arc::new(Mutex::new(script.into())), seen: Arc::default() };
    let app = axum::Router::new()
        .route(
            "/v1/chat/completions",
            post(|s: State<Fake>, h: HeaderMap, Json(b): Json<Value>| answer(s, "/v1/chat/completions".into(), h, b)),
        )
        .route(
            "/api/chat",
            post(|s: State<Fake>, h: HeaderMap, Json(b): Json<Value>| answer(s, "/api/chat".into(), h, b)),
        )
        .with_state(fake.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    tokio::spawn(async move { axum::serve(listener, app).await });
    Ok((format!("http://{addr}"), fake))
}

// --- recorded answers in each wire format -----------------------------------

fn openai(content: &str, finish: &str) -> Value {
    json!({
        "id": "chatcmpl-1", "object": "chat.completion", "created": 1, "model": "test-model",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content, "refusal": null}, "finish_reason": finish}],
        "usage": {"prompt_tokens": 10, "completion_tokens": 10, "total_tokens": 20}
    })
}

fn openai_refusal(text: &str) -> Value {
    json!({
        "id": "chatcmpl-2", "object": "chat.completion", "created": 1, "model": "test-model",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": null, "refusal": text}, "finish_reason": "stop"}]
    })
}

fn ollama(content: &str, done_reason: &str) -> Value {
    json!({
        "model": "test-model", "created_at": "2025-01-01T00:00:00Z",
        "message": {"role": "assistant", "content": content},
        "done": true, "done_reason": done_reason, "total_duration": 1, "eval_count": 10
    })
}

fn reply(kind: BackendKind, content: &str) -> Step {
    Step::Reply(200, if kind == BackendKind::Ollama { ollama(content, "stop") } else { openai(content, "stop") })
}

fn truncated(kind: BackendKind) -> Step {
    let partial = &GOOD[..120];
    Step::Reply(200, if kind == BackendKind::Ollama { ollama(partial, "length") } else { openai(partial, "length") })
}

fn server_error(kind: BackendKind) -> Step {
    Step::Reply(
        500,
        if kind == BackendKind::Ollama {
            json!({"error": "model runner crashed"})
        } else {
            json!({"error": {"message": "upstream overloaded", "type": "server_error"}})
        },
    )
}

// --- the planner under test --------------------------------------------------

fn settings(kind: BackendKind, base: &str) -> PlannerSettings {
    PlannerSettings {
        backend: kind,
        base_url: if kind == BackendKind::Ollama { base.to_owned() } else { format!("{base}/v1") },
        model: "test-model".into(),
        api_key_env: "CYBO_TEST_API_KEY".into(),
        request_timeout_ms: 300,
        connect_timeout_ms: 300,
        max_attempts: 3,
        max_retries: 2,
        backoff_initial_ms: 5,
        backoff_max_ms: 20,
        ..PlannerSettings::default()
    }
}

fn env() -> BTreeMap<String, String> {
    [("CYBO_TEST_API_KEY".to_owned(), "sk-test".to_owned())].into_iter().collect()
}

fn frame() -> pb::Image {
    pb::Image { width: 8, height: 8, encoding: pb::ImageEncoding::Rgb8 as i32, data: vec![128; 8 * 8 * 3].into() }
}

async fn plan_with(
    kind: BackendKind,
    script: Vec<Step>,
) -> anyhow::Result<(Result<cybo_planner::Planned, PlannerError>, Fake)> {
    let (base, fake) = serve(script).await?;
    let planner = Planner::with_settings(&cybo_runtime::Config::default(), &settings(kind, &base), &env())?;
    let scene = Scene::from(&crate::golden::scene("fetch_bottle")?);
    let image = frame();
    let out = planner.plan_instruction("fetch the bottle", &scene, "task-7", Some(&image)).await;
    Ok((out, fake))
}

fn bodies(fake: &Fake) -> Vec<Seen> {
    fake.seen.lock().map(|s| s.clone()).unwrap_or_default()
}

const KINDS: [BackendKind; 2] = [BackendKind::Openai, BackendKind::Ollama];

#[tokio::test]
async fn good_plan_in_one_call_with_the_exact_wire_format() -> anyhow::Result<()> {
    for kind in KINDS {
        let (out, fake) = plan_with(kind, vec![reply(kind, GOOD)]).await?;
        let p = out?;
        assert_eq!(p.attempts, 1);
        assert_eq!(p.backend, kind.as_str());
        assert_eq!(p.plan.task_id, "task-7", "task id from the request");
        assert_eq!(p.plan.command, "fetch the bottle");
        assert_eq!(p.plan.subtasks.len(), 2);
        let seen = bodies(&fake);
        assert_eq!(seen.len(), 1);
        let (path, auth, body) = &seen[0];
        assert_eq!(body["model"], "test-model");
        assert_eq!(body["messages"][0]["role"], "system");
        let system = body["messages"][0]["content"].as_str().unwrap_or_default();
        for needle in ["SUPPORTED_BY", "Worked example", "\"stable_frames\"", "task program"] {
            assert!(system.contains(needle), "system prompt lacks {needle}");
        }
        let schema = cybo_model::plan_json_schema_strict();
        match kind {
            BackendKind::Openai => {
                assert_eq!(path, "/v1/chat/completions");
                assert_eq!(auth.as_deref(), Some("Bearer sk-test"));
                assert_eq!(body["response_format"]["type"], "json_schema");
                assert_eq!(body["response_format"]["json_schema"]["strict"], true);
                assert_eq!(body["response_format"]["json_schema"]["schema"], schema);
                let parts = &body["messages"][1]["content"];
                assert_eq!(parts[0]["type"], "text");
                assert!(parts[0]["text"].as_str().unwrap_or_default().contains("bottle_1: bottle"));
                assert_eq!(parts[1]["type"], "image_url");
                assert!(
                    parts[1]["image_url"]["url"]
                        .as_str()
                        .unwrap_or_default()
                        .starts_with("data:image/jpeg;base64,/9j/")
                );
            }
            _ => {
                assert_eq!(path, "/api/chat");
                assert_eq!(auth, &None, "no key for ollama");
                assert_eq!(body["stream"], false);
                assert_eq!(body["format"], schema);
                assert_eq!(body["options"]["temperature"], 0.0);
                assert!(body["messages"][1]["content"].is_string());
                assert!(body["messages"][1]["images"][0].as_str().unwrap_or_default().starts_with("/9j/"));
            }
        }
    }
    Ok(())
}

#[tokio::test]
async fn malformed_json_is_repaired() -> anyhow::Result<()> {
    for kind in KINDS {
        let (out, fake) =
            plan_with(kind, vec![reply(kind, "{\"task_id\": \"x\", \"subtasks\": ["), reply(kind, GOOD)]).await?;
        assert_eq!(out?.attempts, 2);
        let seen = bodies(&fake);
        let msgs = seen[1].2["messages"].as_array().cloned().unwrap_or_default();
        assert_eq!(msgs.len(), 4, "system, user, the bad answer, the repair request");
        assert_eq!(msgs[2]["role"], "assistant");
        let repair = msgs[3]["content"].as_str().unwrap_or_default();
        assert!(repair.contains("not valid JSON"), "{repair}");
    }
    Ok(())
}

#[tokio::test]
async fn schema_violations_go_back_with_their_paths_and_are_repaired() -> anyhow::Result<()> {
    for kind in KINDS {
        let (out, fake) = plan_with(kind, vec![reply(kind, BAD), reply(kind, GOOD)]).await?;
        let p = out?;
        assert_eq!(p.attempts, 2);
        cybo_model::validate_plan(&p.plan).map_err(|e| anyhow::anyhow!("{e}"))?;
        let seen = bodies(&fake);
        let repair = seen[1].2["messages"][3]["content"].as_str().unwrap_or_default().to_owned();
        assert!(repair.contains("subtasks[0].preconditions[0].stable_frames"), "{repair}");
        assert!(repair.contains("subtasks[0].preconditions[0].args.object"), "{repair}");
    }
    Ok(())
}

#[tokio::test]
async fn repair_is_bounded() -> anyhow::Result<()> {
    for kind in KINDS {
        let (out, fake) =
            plan_with(kind, vec![reply(kind, BAD), reply(kind, BAD), reply(kind, BAD), reply(kind, GOOD)]).await?;
        let err = out.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
        assert!(matches!(err, PlannerError::Vlm(VlmError::Invalid { attempts: 3, .. })), "{err}");
        assert_eq!(err.code(), Code::FailedPrecondition);
        assert!(err.to_string().contains("stable_frames"), "{err}");
        assert_eq!(bodies(&fake).len(), 3, "at most max_attempts calls");
    }
    Ok(())
}

#[tokio::test]
async fn refusal_is_reported_as_such() -> anyhow::Result<()> {
    let (out, fake) =
        plan_with(BackendKind::Openai, vec![Step::Reply(200, openai_refusal("I can't help with that."))]).await?;
    let err = out.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert!(matches!(&err, PlannerError::Vlm(VlmError::Refused(r)) if r == "I can't help with that."), "{err}");
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.to_string().contains("refused"), "{err}");
    assert_eq!(bodies(&fake).len(), 1, "a refusal is not retried");
    Ok(())
}

#[tokio::test]
async fn length_cut_off_is_reported_as_such() -> anyhow::Result<()> {
    for kind in KINDS {
        let (out, fake) = plan_with(kind, vec![truncated(kind), reply(kind, GOOD)]).await?;
        let err = out.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
        assert!(matches!(err, PlannerError::Vlm(VlmError::Truncated { .. })), "{err}");
        assert_eq!(err.code(), Code::ResourceExhausted);
        assert!(err.to_string().contains("cut off"), "{err}");
        assert_eq!(bodies(&fake).len(), 1);
    }
    Ok(())
}

#[tokio::test]
async fn server_errors_are_retried_with_backoff_then_reported() -> anyhow::Result<()> {
    for kind in KINDS {
        // Two 500s, then an answer: retries are not model attempts.
        let (out, fake) = plan_with(kind, vec![server_error(kind), server_error(kind), reply(kind, GOOD)]).await?;
        assert_eq!(out?.attempts, 1);
        assert_eq!(bodies(&fake).len(), 3);
        // Only 500s: unavailable after 1 + max_retries tries.
        let (out, fake) = plan_with(kind, vec![server_error(kind); 5]).await?;
        let err = out.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
        assert!(matches!(err, PlannerError::Vlm(VlmError::Unavailable { tries: 3, .. })), "{err}");
        assert_eq!(err.code(), Code::Unavailable);
        assert!(err.to_string().contains("HTTP 500"), "{err}");
        assert_eq!(bodies(&fake).len(), 3);
    }
    Ok(())
}

#[tokio::test]
async fn client_errors_are_not_retried() -> anyhow::Result<()> {
    let body = json!({"error": {"message": "model `test-model` does not exist", "type": "invalid_request_error"}});
    let (out, fake) = plan_with(BackendKind::Openai, vec![Step::Reply(404, body)]).await?;
    let err = out.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert!(err.to_string().contains("does not exist"), "{err}");
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert_eq!(bodies(&fake).len(), 1);
    Ok(())
}

#[tokio::test]
async fn timeouts_are_retried_then_reported() -> anyhow::Result<()> {
    let slow = Duration::from_millis(1_500);
    for kind in KINDS {
        let good = if kind == BackendKind::Ollama { ollama(GOOD, "stop") } else { openai(GOOD, "stop") };
        let (out, _) = plan_with(kind, vec![Step::Slow(slow, good.clone()), reply(kind, GOOD)]).await?;
        assert_eq!(out?.attempts, 1, "the retry after the timeout answered");
        let (out, fake) = plan_with(kind, vec![Step::Slow(slow, good); 3]).await?;
        let err = out.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
        assert!(matches!(err, PlannerError::Vlm(VlmError::Timeout { tries: 3, .. })), "{err}");
        assert_eq!(err.code(), Code::DeadlineExceeded);
        assert_eq!(bodies(&fake).len(), 3);
    }
    Ok(())
}

#[tokio::test]
async fn unreachable_server_is_unavailable() -> anyhow::Result<()> {
    // Bind and drop: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let s = settings(BackendKind::Openai, &format!("http://127.0.0.1:{port}"));
    let planner = Planner::with_settings(&cybo_runtime::Config::default(), &s, &env())?;
    let err = planner.plan_instruction("fetch the bottle", &Scene::default(), "", None).await.err();
    let err = err.ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert_eq!(err.code(), Code::Unavailable, "{err}");
    Ok(())
}

#[tokio::test]
async fn replan_keeps_completed_subtasks_or_is_repaired() -> anyhow::Result<()> {
    let scene = Scene::from(&crate::golden::scene("fetch_bottle")?);
    let old = cybo_planner::rules::compile("fetch the bottle", &scene, "t")?;
    let completed = [old.subtasks[0].subtask_id];
    // First answer drops the completed subtask; the repair request says so.
    let mut changed = old.clone();
    changed.subtasks[0].timeout_sec = 99.0;
    let kind = BackendKind::Openai;
    let (base, fake) =
        serve(vec![reply(kind, &serde_json::to_string(&changed)?), reply(kind, &serde_json::to_string(&old)?)]).await?;
    let planner = Planner::with_settings(&cybo_runtime::Config::default(), &settings(kind, &base), &env())?;
    let fb = pb::Feedback {
        subtask: Some(pb::Subtask::from(&old.subtasks[1])),
        status: pb::SubtaskStatus::Failed as i32,
        ..Default::default()
    };
    let p = planner.replan_plan(&old, &fb, &completed, &scene, None).await?;
    assert_eq!(p.attempts, 2);
    assert_eq!(p.plan.subtasks[0], old.subtasks[0]);
    let seen = bodies(&fake);
    let first = seen[0].2["messages"][1]["content"].as_str().unwrap_or_default().to_owned();
    assert!(first.contains("Feedback record") && first.contains("status: FAILED"), "{first}");
    let repair = seen[1].2["messages"][3]["content"].as_str().unwrap_or_default().to_owned();
    assert!(repair.contains("completed subtask 1 was changed"), "{repair}");
    Ok(())
}

#[tokio::test]
async fn verify_answers_a_judgement() -> anyhow::Result<()> {
    for kind in KINDS {
        let (base, fake) =
            serve(vec![reply(kind, "{\"completed\": true, \"rationale\": \"the cup is in the tray\"}")]).await?;
        let planner = Planner::with_settings(&cybo_runtime::Config::default(), &settings(kind, &base), &env())?;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (trigger, signal) = cybo_runtime::shutdown::channel();
        tokio::spawn(cybo_planner::run_with(cybo_runtime::Config::default(), planner, listener, signal.wait()));
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))?.connect().await?;
        let mut client = pb::planner_service_client::PlannerServiceClient::new(channel);
        let scene = Scene::from(&crate::golden::scene("kitchen")?);
        let plan = cybo_planner::rules::compile("put the red cup in the tray", &scene, "")?;
        let place = plan.subtasks.iter().find(|s| s.manipulation.action == Some(cybo_model::Action::Place));
        let req = pb::VerifyRequest {
            subtask: place.map(pb::Subtask::from),
            image: Some(frame()),
            diagnostics: vec![pb::Diagnostic { name: "inside_ratio".into(), value: 0.9, unit: "ratio".into() }],
        };
        let v = client.verify(req).await?.into_inner();
        assert!(v.completed);
        assert_eq!(v.rationale, "the cup is in the tray");
        let seen = bodies(&fake);
        let body = &seen[0].2;
        let schema_name = if kind == BackendKind::Openai {
            body["response_format"]["json_schema"]["name"].clone()
        } else {
            json!("verdict")
        };
        assert_eq!(schema_name, "verdict");
        trigger.fire();
    }
    Ok(())
}
