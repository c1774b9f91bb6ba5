//! The VLM backends: OpenAI-compatible chat completions (`response_format`
//! `json_schema`, strict) and Ollama `/api/chat` (`format`), with transport
//! retries (timeouts, connection errors, 429 and 5xx; exponential backoff)
//! and a bounded repair loop (every answer parsed and validated; the errors,
//! with their paths, go back to the model; at most `max_attempts` answers).

pub mod prompt;

use std::collections::BTreeMap;

use cybo_model::{Plan, validate_plan};
use cybo_proto::v1 as pb;
use serde_json::{Value, json};

use crate::scene::Scene;
use crate::settings::{BackendKind, PlannerSettings};

/// Why a VLM call produced no usable answer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VlmError {
    /// Every try timed out.
    #[error("the {backend} server at {url} did not answer within {timeout_ms} ms ({tries} tries)")]
    Timeout { backend: &'static str, url: String, timeout_ms: u64, tries: u32 },
    /// The server could not be reached, or kept answering 429/5xx.
    #[error("the {backend} server at {url} is unavailable after {tries} tries: {detail}")]
    Unavailable { backend: &'static str, url: String, tries: u32, detail: String },
    /// The server rejected the request (4xx other than 429).
    #[error("the {backend} server rejected the request with HTTP {status}: {detail}")]
    Rejected { backend: &'static str, status: u16, detail: String },
    /// The answer is not in the backend's wire format.
    #[error("the {backend} server answered in an unexpected format: {0}", backend = .1)]
    Protocol(String, &'static str),
    /// The model refused.
    #[error("the model refused: {0}")]
    Refused(String),
    /// The answer was cut off at the token limit.
    #[error("the model's answer was cut off at the token limit (max_tokens = {max_tokens}); raise planner.max_tokens")]
    Truncated { max_tokens: u32 },
    /// No valid answer within the attempt budget.
    #[error("no valid answer after {attempts} attempts; last errors: {errors}")]
    Invalid { attempts: u32, errors: String },
}

/// One chat message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub role: &'static str,
    pub text: String,
    /// JPEG bytes (user messages only).
    pub image: Option<Vec<u8>>,
}

impl Message {
    pub fn system(text: String) -> Self {
        Message { role: "system", text, image: None }
    }

    pub fn user(text: String, image: Option<Vec<u8>>) -> Self {
        Message { role: "user", text, image }
    }

    pub fn assistant(text: String) -> Self {
        Message { role: "assistant", text, image: None }
    }
}

/// What one answered call said.
#[derive(Debug, Clone, PartialEq)]
enum Reply {
    Content(String),
    Refusal(String),
    Truncated,
}

/// A VLM backend client.
#[derive(Debug, Clone)]
pub struct VlmClient {
    kind: BackendKind,
    settings: PlannerSettings,
    api_key: Option<String>,
    http: reqwest::Client,
}

/// A parsed answer and the model calls it took.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer<T> {
    pub value: T,
    pub attempts: u32,
}

impl VlmClient {
    /// A client for `settings.backend` (openai or ollama); the API key is
    /// read from `env[settings.api_key_env]`.
    pub fn new(settings: &PlannerSettings, env: &BTreeMap<String, String>) -> Result<Self, String> {
        if settings.backend == BackendKind::Rules {
            return Err("the rules backend has no VLM client".into());
        }
        let http = reqwest::Client::builder()
            .connect_timeout(settings.connect_timeout())
            .timeout(settings.request_timeout())
            .build()
            .map_err(|e| format!("cannot build the HTTP client: {e}"))?;
        let api_key = if settings.backend == BackendKind::Openai { settings.api_key(env) } else { None };
        Ok(VlmClient { kind: settings.backend, settings: settings.clone(), api_key, http })
    }

    /// The backend's name.
    pub fn backend(&self) -> &'static str {
        self.kind.as_str()
    }

    fn url(&self) -> String {
        match self.kind {
            BackendKind::Ollama => format!("{}/api/chat", self.settings.base_url()),
            _ => format!("{}/chat/completions", self.settings.base_url()),
        }
    }

    /// The request body in the backend's wire format.
    pub fn body(&self, messages: &[Message], schema: &Value, schema_name: &str) -> Value {
        let s = &self.settings;
        match self.kind {
            BackendKind::Ollama => {
                let msgs: Vec<Value> = messages
                    .iter()
                    .map(|m| {
                        let mut v = json!({"role": m.role, "content": m.text});
                        if let Some(img) = &m.image {
                            v["images"] = json!([crate::image::base64(img)]);
                        }
                        v
                    })
                    .collect();
                let mut options = json!({"temperature": s.temperature});
                if s.max_tokens > 0 {
                    options["num_predict"] = json!(s.max_tokens);
                }
                json!({"model": s.model, "messages": msgs, "stream": false, "format": schema, "options": options})
            }
            _ => {
                let msgs: Vec<Value> = messages
                    .iter()
                    .map(|m| match &m.image {
                        Some(img) => json!({"role": m.role, "content": [
                            {"type": "text", "text": m.text},
                            {"type": "image_url", "image_url": {"url": crate::image::data_url(img)}}
                        ]}),
                        None => json!({"role": m.role, "content": m.text}),
                    })
                    .collect();
                let mut body = json!({
                    "model": s.model,
                    "messages": msgs,
                    "response_format": {"type": "json_schema", "json_schema": {"name": schema_name, "strict": true, "schema": schema}},
                    "temperature": s.temperature,
                });
                if s.max_tokens > 0 {
                    body["max_tokens"] = json!(s.max_tokens);
                }
                body
            }
        }
    }

    /// One model call, retried on timeouts, connection errors, 429 and 5xx.
    async fn call(&self, messages: &[Message], schema: &Value, schema_name: &str) -> Result<Reply, VlmError> {
        let url = self.url();
        let body = self.body(messages, schema, schema_name);
        let backend = self.backend();
        let tries = self.settings.max_retries + 1;
        let mut last_timeout = false;
        let mut detail = String::new();
        for n in 0..tries {
            if n > 0 {
                tokio::time::sleep(self.settings.backoff(n - 1)).await;
            }
            let mut req = self.http.post(&url).header("content-type", "application/json").body(body.to_string());
            if let Some(key) = &self.api_key {
                req = req.bearer_auth(key);
            }
            let resp = match req.send().await {
                Ok(r) => r,
                Err(e) => {
                    last_timeout = e.is_timeout();
                    detail = if last_timeout { "timed out".into() } else { error_chain(&e) };
                    tracing::warn!(backend, try_ = n + 1, error = %detail, "model call failed");
                    continue;
                }
            };
            let status = resp.status();
            let text = match resp.text().await {
                Ok(t) => t,
                Err(e) => {
                    last_timeout = e.is_timeout();
                    detail = if last_timeout { "timed out reading the answer".into() } else { error_chain(&e) };
                    tracing::warn!(backend, try_ = n + 1, error = %detail, "model answer unreadable");
                    continue;
                }
            };
            if status.is_server_error() || status.as_u16() == 429 {
                last_timeout = false;
                detail = format!("HTTP {}: {}", status.as_u16(), error_message(&text));
                tracing::warn!(backend, try_ = n + 1, status = status.as_u16(), "model server error");
                continue;
            }
            if !status.is_success() {
                return Err(VlmError::Rejected { backend, status: status.as_u16(), detail: error_message(&text) });
            }
            return self.parse_reply(&text);
        }
        if last_timeout {
            Err(VlmError::Timeout { backend, url, timeout_ms: self.settings.request_timeout_ms, tries })
        } else {
            Err(VlmError::Unavailable { backend, url, tries, detail })
        }
    }

    fn parse_reply(&self, text: &str) -> Result<Reply, VlmError> {
        let backend = self.backend();
        let v: Value = serde_json::from_str(text)
            .map_err(|e| VlmError::Protocol(format!("the HTTP body is not JSON: {e}"), backend))?;
        match self.kind {
            BackendKind::Ollama => {
                if v.get("done_reason").and_then(Value::as_str) == Some("length") {
                    return Ok(Reply::Truncated);
                }
                let content = v
                    .pointer("/message/content")
                    .and_then(Value::as_str)
                    .ok_or_else(|| VlmError::Protocol("no message.content".into(), backend))?;
                Ok(Reply::Content(content.to_owned()))
            }
            _ => {
                let choice =
                    v.pointer("/choices/0").ok_or_else(|| VlmError::Protocol("no choices[0]".into(), backend))?;
                if let Some(r) = choice.pointer("/message/refusal").and_then(Value::as_str)
                    && !r.trim().is_empty()
                {
                    return Ok(Reply::Refusal(r.to_owned()));
                }
                if choice.get("finish_reason").and_then(Value::as_str) == Some("length") {
                    return Ok(Reply::Truncated);
                }
                if choice.get("finish_reason").and_then(Value::as_str) == Some("content_filter") {
                    return Ok(Reply::Refusal("the answer was withheld by the content filter".into()));
                }
                let content = choice
                    .pointer("/message/content")
                    .and_then(Value::as_str)
                    .ok_or_else(|| VlmError::Protocol("no choices[0].message.content".into(), backend))?;
                Ok(Reply::Content(content.to_owned()))
            }
        }
    }

    /// Asks until `check` accepts an answer, feeding its errors back; at
    /// most `max_attempts` answers.
    pub async fn structured<T>(
        &self,
        mut messages: Vec<Message>,
        schema: &Value,
        schema_name: &str,
        check: impl Fn(&str) -> Result<T, String>,
    ) -> Result<Answer<T>, VlmError> {
        let max = self.settings.max_attempts.max(1);
        let mut last = String::new();
        for attempt in 1..=max {
            match self.call(&messages, schema, schema_name).await? {
                Reply::Refusal(r) => return Err(VlmError::Refused(r)),
                Reply::Truncated => return Err(VlmError::Truncated { max_tokens: self.settings.max_tokens }),
                Reply::Content(c) => match check(&c) {
                    Ok(value) => return Ok(Answer { value, attempts: attempt }),
                    Err(errors) => {
                        tracing::info!(backend = self.backend(), attempt, errors = %errors, "model answer rejected");
                        last = errors.clone();
                        messages.push(Message::assistant(c));
                        messages.push(Message::user(
                            format!(
                                "Your answer is invalid:\n{errors}\nAnswer again with the whole corrected JSON object only."
                            ),
                            None,
                        ));
                    }
                },
            }
        }
        Err(VlmError::Invalid { attempts: max, errors: last })
    }

    fn first_user(&self, text: String, image: Option<Vec<u8>>) -> Message {
        Message::user(text, if self.settings.send_image { image } else { None })
    }

    /// Plans `instruction`.
    pub async fn plan(
        &self,
        instruction: &str,
        scene: &Scene,
        task_id: &str,
        image: Option<Vec<u8>>,
    ) -> Result<Answer<Plan>, VlmError> {
        let schema = cybo_model::plan_json_schema_strict();
        let messages = vec![
            Message::system(prompt::system_plan(&schema)),
            self.first_user(prompt::user_plan(instruction, scene, task_id), image),
        ];
        let check = |c: &str| check_plan(c, task_id, instruction, None);
        self.structured(messages, &schema, "plan", check).await
    }

    /// Replans from the feedback record.
    pub async fn replan(
        &self,
        plan: &Plan,
        feedback: &pb::Feedback,
        completed: &[u32],
        scene: &Scene,
        image: Option<Vec<u8>>,
    ) -> Result<Answer<Plan>, VlmError> {
        let schema = cybo_model::plan_json_schema_strict();
        let messages = vec![
            Message::system(prompt::system_plan(&schema)),
            self.first_user(prompt::user_replan(plan, feedback, completed, scene), image),
        ];
        let check = |c: &str| check_plan(c, &plan.task_id, &plan.command, Some((plan, completed)));
        self.structured(messages, &schema, "plan", check).await
    }

    /// Judges whether `subtask` is done.
    pub async fn verify(
        &self,
        subtask: &cybo_model::Subtask,
        image: Option<Vec<u8>>,
        diagnostics: &[pb::Diagnostic],
    ) -> Result<Answer<(bool, String)>, VlmError> {
        let schema = prompt::verify_schema();
        let messages = vec![
            Message::system(prompt::SYSTEM_VERIFY.to_owned()),
            self.first_user(prompt::user_verify(subtask, diagnostics), image),
        ];
        let check = |c: &str| {
            let v = json_object(c)?;
            let completed = v.get("completed").and_then(Value::as_bool).ok_or("completed: must be a boolean")?;
            let rationale = v.get("rationale").and_then(Value::as_str).ok_or("rationale: must be a string")?;
            Ok((completed, rationale.to_owned()))
        };
        self.structured(messages, &schema, "verdict", check).await
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(inner) = src {
        s.push_str(": ");
        s.push_str(&inner.to_string());
        src = inner.source();
    }
    s
}

/// The message of an error body (`{"error": {"message": ...}}`,
/// `{"error": "..."}`), else the body, shortened.
fn error_message(body: &str) -> String {
    let v: Option<Value> = serde_json::from_str(body).ok();
    let m = v.as_ref().and_then(|v| {
        v.pointer("/error/message").and_then(Value::as_str).or_else(|| v.get("error").and_then(Value::as_str))
    });
    let m = m.map_or_else(|| body.trim().to_owned(), str::to_owned);
    m.chars().take(300).collect()
}

/// The JSON object in a model's answer: code fences and text around it are
/// dropped; `null` members are removed (strict output writes every optional
/// field as null).
pub fn json_object(content: &str) -> Result<Value, String> {
    let start = content.find('{');
    let end = content.rfind('}');
    let slice = match (start, end) {
        (Some(s), Some(e)) if e > s => &content[s..=e],
        (Some(s), _) => &content[s..],
        _ => return Err("the answer holds no JSON object".to_owned()),
    };
    let mut v: Value = serde_json::from_str(slice).map_err(|e| format!("the answer is not valid JSON: {e}"))?;
    if !v.is_object() {
        return Err("the answer is not a JSON object".to_owned());
    }
    drop_nulls(&mut v);
    Ok(v)
}

fn drop_nulls(v: &mut Value) {
    match v {
        Value::Object(o) => {
            o.retain(|_, x| !x.is_null());
            o.values_mut().for_each(drop_nulls);
        }
        Value::Array(a) => a.iter_mut().for_each(drop_nulls),
        _ => {}
    }
}

fn bullet(errs: &cybo_model::ValidationErrors) -> String {
    errs.errors.iter().map(|e| format!("- {e}")).collect::<Vec<_>>().join("\n")
}

/// Parses and validates a plan answer. `task_id` and `command` are set from
/// the request; for a replan, completed subtasks must be unchanged and no
/// existing ref may change meaning.
pub fn check_plan(content: &str, task_id: &str, command: &str, old: Option<(&Plan, &[u32])>) -> Result<Plan, String> {
    let mut v = json_object(content).map_err(|e| format!("- {e}"))?;
    if let Some(o) = v.as_object_mut() {
        o.insert("task_id".into(), json!(task_id));
        o.insert("command".into(), json!(command));
    }
    let text = v.to_string();
    let plan = cybo_model::parse_plan_json_unchecked(&text).map_err(|e| bullet(&e))?;
    validate_plan(&plan).map_err(|e| bullet(&e))?;
    if let Some((old, completed)) = old {
        preserved(old, completed, &plan)?;
    }
    Ok(plan)
}

/// Completed subtasks unchanged; refs keep their meaning.
pub fn preserved(old: &Plan, completed: &[u32], new: &Plan) -> Result<(), String> {
    let mut errs = Vec::new();
    for id in completed {
        let Some(before) = old.subtask(*id) else { continue };
        match new.subtasks.iter().position(|s| s.subtask_id == *id) {
            None => errs.push(format!("- subtasks: completed subtask {id} is missing; copy it unchanged")),
            Some(i) if &new.subtasks[i] != before => {
                errs.push(format!("- subtasks[{i}]: completed subtask {id} was changed; copy it unchanged"))
            }
            Some(_) => {}
        }
    }
    let mut meaning: BTreeMap<&str, &str> = BTreeMap::new();
    for s in &old.subtasks {
        if let Some(r) = &s.target.r#ref {
            meaning.entry(r.as_str()).or_insert(s.target.phrase.as_str());
        }
    }
    for (i, s) in new.subtasks.iter().enumerate() {
        if let Some(r) = &s.target.r#ref
            && let Some(phrase) = meaning.get(r.as_str())
            && !same_thing(phrase, &s.target.phrase)
        {
            errs.push(format!(
                "- subtasks[{i}].target.ref: `{r}` already names {phrase:?}; use a new ref for {:?}",
                s.target.phrase
            ));
        }
    }
    if errs.is_empty() { Ok(()) } else { Err(errs.join("\n")) }
}

fn same_thing(a: &str, b: &str) -> bool {
    let norm = |s: &str| crate::scene::singular(&s.trim().to_lowercase());
    let (a, b) = (norm(a), norm(b));
    a == b || a.ends_with(&b) || b.ends_with(&a)
}
