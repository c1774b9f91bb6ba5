//! The HTTP/JSON Agent API (axum). Routes, shapes and errors are described
//! in `docs/api.md` and served as OpenAPI 3.1 at `/v1/openapi.json`.
//!
//! Every error is an RFC 9457 problem-details document
//! (`application/problem+json`). The stack, outermost first, is the one the
//! gRPC servers use: request id → trace → timeout → concurrency limit →
//! handler; request bodies are limited to `agent.max_body_bytes`. The
//! timeout ends at the response headers, so an SSE stream, once started, is
//! not cut (and holds no concurrency permit).

use crate::auth::Auth;
use crate::error::AgentError;
use crate::json::{self, EventsQuery, ListQuery, SubmitBody};
use crate::runner::Manager;
use crate::task;
use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, Uri, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use cybo_runtime::ServiceError;
use cybo_runtime::config::TokenScope;
use cybo_runtime::serve::NextRequestId;
use serde_json::{Value, json};
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tower::ServiceBuilder;
use tower_http::request_id::{PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

/// The OpenAPI document.
pub const OPENAPI: &str = include_str!("openapi.json");

/// The media type of problem details.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// What the handlers share.
#[derive(Debug, Clone)]
pub struct AppState {
    manager: Arc<Manager>,
    auth: Auth,
    max_body_bytes: usize,
}

/// An error answered as problem details, with the request path as `instance`.
#[derive(Debug)]
pub struct ApiError {
    error: AgentError,
    instance: Option<String>,
}

impl From<AgentError> for ApiError {
    fn from(error: AgentError) -> Self {
        Self { error, instance: None }
    }
}

fn at(uri: &Uri) -> impl FnOnce(AgentError) -> ApiError + '_ {
    move |error| ApiError { error, instance: Some(uri.path().to_owned()) }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        problem_response(&self.error, self.instance)
    }
}

/// The problem-details response of `error`.
pub fn problem_response(error: &AgentError, instance: Option<String>) -> Response {
    let status = error.http_status();
    let problem = error.problem(instance);
    let body = serde_json::to_vec(&problem).unwrap_or_default();
    let mut response = (status, body).into_response();
    response.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    if status == StatusCode::UNAUTHORIZED {
        response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer realm=\"cybo\""));
    }
    response
}

impl AppState {
    fn authorize(&self, headers: &HeaderMap, scope: TokenScope) -> Result<(), AgentError> {
        let value = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
        self.auth.check(value, scope)
    }
}

fn body_error(rejection: &BytesRejection, max: usize) -> AgentError {
    if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
        AgentError::BodyTooLarge { max }
    } else {
        AgentError::InvalidArgument(format!("cannot read the request body: {}", rejection.body_text()))
    }
}

fn query_error(rejection: &QueryRejection) -> AgentError {
    AgentError::InvalidArgument(rejection.body_text())
}

async fn submit(
    State(s): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    s.authorize(&headers, TokenScope::Command).map_err(at(&uri))?;
    let body = body.map_err(|r| body_error(&r, s.max_body_bytes)).map_err(at(&uri))?;
    let req: SubmitBody = serde_json::from_slice(&body)
        .map_err(|e| AgentError::InvalidArgument(format!("invalid JSON body: {e}")))
        .map_err(at(&uri))?;
    let options = req.options.unwrap_or_default().into();
    let submit = s.manager.validate(&req.instruction, req.robot.as_deref().unwrap_or(""), options).map_err(at(&uri))?;
    let t = s.manager.submit(submit).map_err(at(&uri))?;
    let location = format!("/v1/tasks/{}", t.task_id);
    let body = json!({
        "task_id": t.task_id,
        "state": task::state_name(task::state_of(&t)),
        "links": {
            "self": location,
            "events": format!("{location}/events"),
            "cancel": format!("{location}/cancel"),
        },
    });
    let mut response = (StatusCode::ACCEPTED, axum::Json(body)).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    Ok(response)
}

async fn get_task(
    State(s): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<axum::Json<Value>, ApiError> {
    s.authorize(&headers, TokenScope::Read).map_err(at(&uri))?;
    let t = s.manager.get(&id).map_err(at(&uri))?;
    Ok(axum::Json(json::task(&t)))
}

async fn list_tasks(
    State(s): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    query: Result<Query<ListQuery>, QueryRejection>,
) -> Result<axum::Json<Value>, ApiError> {
    s.authorize(&headers, TokenScope::Read).map_err(at(&uri))?;
    let Query(q) = query.map_err(|r| query_error(&r)).map_err(at(&uri))?;
    let size = q.page_size.unwrap_or(0);
    if size > crate::store::MAX_PAGE_SIZE || q.page_size == Some(0) {
        return Err(at(&uri)(AgentError::InvalidArgument(format!("page_size: 1 to {}", crate::store::MAX_PAGE_SIZE))));
    }
    let (tasks, next) = s.manager.list(size, q.page_token.as_deref().unwrap_or("")).map_err(at(&uri))?;
    Ok(axum::Json(json!({
        "tasks": tasks.iter().map(json::task).collect::<Vec<_>>(),
        "next_page_token": next,
    })))
}

async fn cancel_task(
    State(s): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<axum::Json<Value>, ApiError> {
    s.authorize(&headers, TokenScope::Command).map_err(at(&uri))?;
    let t = s.manager.cancel(&id).await.map_err(at(&uri))?;
    Ok(axum::Json(json::task(&t)))
}

async fn resume_task(
    State(s): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    s.authorize(&headers, TokenScope::Command).map_err(at(&uri))?;
    let (t, point) = s.manager.resume(&id).map_err(at(&uri))?;
    let body = json!({
        "task": json::task(&t),
        "resume_point": {
            "revision": point.revision.as_ref().map(|r| r.revision),
            "completed_subtask_ids": point.completed_subtask_ids,
        },
    });
    Ok((StatusCode::ACCEPTED, axum::Json(body)).into_response())
}

async fn events(
    State(s): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
    query: Result<Query<EventsQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    s.authorize(&headers, TokenScope::Read).map_err(at(&uri))?;
    let Query(q) = query.map_err(|r| query_error(&r)).map_err(at(&uri))?;
    let last_event_id = match headers.get("last-event-id") {
        None => None,
        Some(v) => Some(
            v.to_str()
                .ok()
                .and_then(|t| t.trim().parse::<u64>().ok())
                .ok_or_else(|| AgentError::InvalidArgument("Last-Event-ID: must be an event seq".to_owned()))
                .map_err(at(&uri))?,
        ),
    };
    let after = q.after_seq.or(last_event_id).unwrap_or(0);
    let rx = s.manager.watch(&id, after).map_err(at(&uri))?;
    let stream = ReceiverStream::new(rx).map(|ev| {
        let data = serde_json::to_string(&json::event(&ev)).unwrap_or_else(|_| "{}".to_owned());
        Ok::<_, Infallible>(
            Event::default().id(ev.seq.to_string()).event(task::kind_name(ev.kind).to_ascii_lowercase()).data(data),
        )
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))).into_response())
}

async fn healthz() -> axum::Json<Value> {
    axum::Json(json!({"status": "ok"}))
}

async fn readyz(State(s): State<AppState>, uri: Uri) -> Result<axum::Json<Value>, ApiError> {
    s.manager
        .ready()
        .map_err(|e| match e {
            AgentError::ShuttingDown => e,
            // The store's error is logged, and reported as not ready.
            other => {
                tracing::error!(error = %other, "task store not ready");
                AgentError::ShuttingDown
            }
        })
        .map_err(at(&uri))?;
    Ok(axum::Json(json!({"status": "ready"})))
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

async fn not_found(method: Method, uri: Uri) -> ApiError {
    at(&uri)(AgentError::RouteNotFound { method: method.to_string(), path: uri.path().to_owned() })
}

async fn method_not_allowed(method: Method, uri: Uri) -> Response {
    let mut r = problem_response(
        &AgentError::InvalidArgument(format!("{method} is not allowed on {}", uri.path())),
        Some(uri.path().to_owned()),
    );
    *r.status_mut() = StatusCode::METHOD_NOT_ALLOWED;
    r
}

/// The API's routes.
pub fn router(manager: Arc<Manager>, auth: Auth, max_body_bytes: usize) -> Router {
    let state = AppState { manager, auth, max_body_bytes };
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/v1/openapi.json", get(openapi))
        .route("/v1/tasks", post(submit).get(list_tasks))
        .route("/v1/tasks/{id}", get(get_task))
        .route("/v1/tasks/{id}/events", get(events))
        .route("/v1/tasks/{id}/cancel", post(cancel_task))
        .route("/v1/tasks/{id}/resume", post(resume_task))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .with_state(state)
}

/// One `http` span per request, with method, path and request id.
#[derive(Debug, Clone, Copy, Default)]
pub struct HttpSpan;

impl<B> tower_http::trace::MakeSpan<B> for HttpSpan {
    fn make_span(&mut self, request: &http::Request<B>) -> tracing::Span {
        let request_id = request.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("");
        tracing::info_span!("http", method = %request.method(), path = %request.uri().path(), request_id = %request_id)
    }
}

async fn stack_error(error: tower::BoxError) -> Response {
    if error.is::<tower::timeout::error::Elapsed>() {
        let mut r = problem_response(
            &AgentError::InvalidArgument("request exceeded the server's request timeout".to_owned()),
            None,
        );
        *r.status_mut() = StatusCode::GATEWAY_TIMEOUT;
        r
    } else {
        problem_response(&AgentError::Internal(error.to_string()), None)
    }
}

/// Serves `router` on `listener` behind the shared stack until `shutdown`.
pub async fn serve<F>(
    listener: tokio::net::TcpListener,
    router: Router,
    options: &cybo_runtime::ServeOptions,
    shutdown: F,
) -> std::io::Result<()>
where
    F: std::future::Future<Output = ()> + Send + 'static,
{
    let app = ServiceBuilder::new()
        .map_response(|r: http::Response<_>| r.map(axum::body::Body::new))
        .layer(SetRequestIdLayer::x_request_id(NextRequestId))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(TraceLayer::new_for_http().make_span_with(HttpSpan))
        .layer(axum::error_handling::HandleErrorLayer::new(stack_error))
        .timeout(options.request_timeout)
        .concurrency_limit(options.concurrency_limit.max(1))
        .service(router);
    let addr = listener.local_addr()?;
    tracing::info!(%addr, "serving http");
    axum::serve(listener, axum::ServiceExt::<http::Request<axum::body::Body>>::into_make_service(app))
        .with_graceful_shutdown(shutdown)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_openapi_document_names_every_route() -> Result<(), serde_json::Error> {
        let doc: Value = serde_json::from_str(OPENAPI)?;
        assert_eq!(doc["openapi"].as_str().map(|v| v.starts_with("3.1")), Some(true));
        for path in [
            "/healthz",
            "/readyz",
            "/v1/tasks",
            "/v1/tasks/{id}",
            "/v1/tasks/{id}/events",
            "/v1/tasks/{id}/cancel",
            "/v1/tasks/{id}/resume",
            "/v1/openapi.json",
        ] {
            assert!(doc["paths"].get(path).is_some(), "{path}");
        }
        Ok(())
    }

    #[test]
    fn the_openapi_task_options_are_the_json_options() -> Result<(), serde_json::Error> {
        let doc: Value = serde_json::from_str(OPENAPI)?;
        let schema = &doc["components"]["schemas"]["TaskOptions"]["properties"];
        let mut documented: Vec<&String> = schema.as_object().map(|o| o.keys().collect()).unwrap_or_default();
        // Every optional field set, so that every field serializes.
        let all = crate::json::OptionsBody {
            stable_frames: Some(1),
            scene: Some("tidy-desk".to_owned()),
            seed: Some(0),
            ..Default::default()
        };
        let json = serde_json::to_value(all)?;
        let mut served: Vec<&String> = json.as_object().map(|o| o.keys().collect()).unwrap_or_default();
        documented.sort();
        served.sort();
        assert_eq!(documented, served);
        assert_eq!(schema["keep_scene"]["type"], "boolean");
        Ok(())
    }
}
