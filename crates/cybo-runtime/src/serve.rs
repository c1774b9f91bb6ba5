//! The gRPC serve helper and the one tower stack every server shares.
//!
//! [`serve`] takes a pre-bound listener (tests bind `127.0.0.1:0`), the
//! service's [`Routes`], the fully qualified names it serves and a shutdown
//! future. It mounts, next to the service:
//! - `grpc.health.v1.Health`, SERVING for each name and for `""` from the
//!   first accepted connection on;
//! - reflection (`grpc.reflection.v1` and, for older tools, `v1alpha`) over
//!   `cybo_proto::FILE_DESCRIPTOR_SET`, listing the service's names and health;
//! - the stack of [`layer`], outermost first:
//!   1. **request id**: keeps an incoming `x-request-id` or makes one, and
//!      echoes it on the response;
//!   2. **trace**: one `grpc` span per request with `method` and `request_id`
//!      fields; gRPC error statuses count as failures; while traces are
//!      exported ([`crate::telemetry`]) the caller's W3C `traceparent` makes
//!      it a child of the caller's span;
//!   3. **metrics**: request count and latency by method and status code
//!      ([`crate::metrics`]);
//!   4. **timeout**: `request_timeout` until the response headers, answered
//!      as `DEADLINE_EXCEEDED` (streams, once started, are not cut);
//!   5. **concurrency limit**: at most `concurrency_limit` requests in
//!      flight per server; the rest wait (inside the timeout);
//!   6. the handler.
//!
//! On shutdown: every health status turns NOT_SERVING, the listener closes,
//! in-flight requests drain for at most `drain_timeout`, then [`serve`]
//! returns. Connections still open at that point are abandoned to the
//! runtime (they end with the process).

use crate::config::ServerConfig;
use http::{HeaderValue, Request};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;
use tower::ServiceBuilder;
use tower::layer::util::{Identity, Stack};
use tower::limit::ConcurrencyLimitLayer;
use tower::timeout::TimeoutLayer;
use tower::util::MapErrLayer;
use tower_http::classify::{GrpcErrorsAsFailures, SharedClassifier};
use tower_http::request_id::{MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer};
use tower_http::trace::{MakeSpan, TraceLayer};

/// Boxed error of the tower stack.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// The request-id header.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// Fully qualified name of the health service.
pub const HEALTH_SERVICE: &str = "grpc.health.v1.Health";
/// Fully qualified name of the reflection service (v1).
pub const REFLECTION_SERVICE: &str = "grpc.reflection.v1.ServerReflection";

/// Settings of one server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServeOptions {
    /// After the shutdown future resolves, how long in-flight requests may finish.
    pub drain_timeout: Duration,
    /// Per-request timeout, until the response headers.
    pub request_timeout: Duration,
    /// In-flight requests per server.
    pub concurrency_limit: usize,
    /// Register the server for in-process callers ([`crate::inproc`]).
    pub in_process: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self::from(&ServerConfig::default())
    }
}

impl From<&ServerConfig> for ServeOptions {
    fn from(c: &ServerConfig) -> Self {
        Self {
            drain_timeout: c.drain_timeout(),
            request_timeout: c.request_timeout(),
            concurrency_limit: c.concurrency_limit.max(1),
            in_process: c.in_process,
        }
    }
}

/// Why a server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The reflection service could not be built from the descriptors.
    #[error("cannot build the reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The listener has no local address.
    #[error("listener: {0}")]
    Listener(#[source] std::io::Error),
    /// The gRPC transport failed.
    #[error("grpc server: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Makes request ids `<pid>-<n>`, unique within this process and across
/// processes on one host.
#[derive(Debug, Clone, Copy, Default)]
pub struct NextRequestId;

static REQUEST_COUNTER: AtomicU64 = AtomicU64::new(1);

impl MakeRequestId for NextRequestId {
    fn make_request_id<B>(&mut self, _request: &Request<B>) -> Option<RequestId> {
        let n = REQUEST_COUNTER.fetch_add(1, Ordering::Relaxed);
        HeaderValue::from_str(&format!("{:x}-{n:x}", std::process::id())).ok().map(RequestId::new)
    }
}

/// One `grpc` span per request, with the method path and the request id;
/// while traces are exported, a child of the caller's `traceparent`.
#[derive(Debug, Clone, Copy, Default)]
pub struct GrpcSpan;

impl<B> MakeSpan<B> for GrpcSpan {
    fn make_span(&mut self, request: &Request<B>) -> tracing::Span {
        let request_id = request.headers().get(REQUEST_ID_HEADER).and_then(|v| v.to_str().ok()).unwrap_or("");
        let path = request.uri().path();
        let (service, method) = crate::telemetry::rpc_parts(path);
        let span = tracing::info_span!(
            "grpc",
            method = %path,
            request_id = %request_id,
            otel.name = %format_args!("{service}/{method}"),
            otel.kind = "server",
            rpc.system = "grpc",
            rpc.service = %service,
            rpc.method = %method,
        );
        crate::telemetry::adopt_remote_parent(&span, request.headers());
        span
    }
}

/// Counts requests and their latency by method and status code
/// ([`crate::metrics::record_rpc`]). The code is the `grpc-status` of the
/// response headers (a trailers-only error), else `OK`; an error from the
/// layers below (the timeout) is read from its status.
#[derive(Debug, Clone, Copy, Default)]
pub struct RpcMetricsLayer;

impl<S> tower::Layer<S> for RpcMetricsLayer {
    type Service = RpcMetrics<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RpcMetrics { inner }
    }
}

/// The service of [`RpcMetricsLayer`].
#[derive(Debug, Clone)]
pub struct RpcMetrics<S> {
    inner: S,
}

fn status_of_headers(headers: &http::HeaderMap) -> tonic::Code {
    headers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<i32>().ok())
        .map_or(tonic::Code::Ok, tonic::Code::from_i32)
}

impl<S, B, ResB> tower::Service<Request<B>> for RpcMetrics<S>
where
    S: tower::Service<Request<B>, Response = http::Response<ResB>, Error = BoxError>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = BoxError;
    type Future = Pin<Box<dyn Future<Output = Result<S::Response, BoxError>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: Request<B>) -> Self::Future {
        let method = request.uri().path().to_owned();
        let started = Instant::now();
        let response = self.inner.call(request);
        Box::pin(async move {
            let result = response.await;
            let code = match &result {
                Ok(r) => status_of_headers(r.headers()),
                Err(e) => e.downcast_ref::<tonic::Status>().map_or(tonic::Code::Unknown, tonic::Status::code),
            };
            crate::metrics::record_rpc(&method, code, started.elapsed());
            result
        })
    }
}

/// Turns the timeout layer's error into a `DEADLINE_EXCEEDED` status, which
/// tonic answers as a normal gRPC response.
fn timeout_to_status(error: BoxError) -> BoxError {
    if error.is::<tower::timeout::error::Elapsed>() {
        Box::new(tonic::Status::deadline_exceeded("request exceeded the server's request timeout"))
    } else {
        error
    }
}

/// The stack type of [`layer`] (outermost layer last in this nesting).
pub type CyboStack = Stack<
    ConcurrencyLimitLayer,
    Stack<
        TimeoutLayer,
        Stack<
            MapErrLayer<fn(BoxError) -> BoxError>,
            Stack<
                RpcMetricsLayer,
                Stack<
                    TraceLayer<SharedClassifier<GrpcErrorsAsFailures>, GrpcSpan>,
                    Stack<PropagateRequestIdLayer, Stack<SetRequestIdLayer<NextRequestId>, Identity>>,
                >,
            >,
        >,
    >,
>;

/// The tower stack shared by the gRPC servers:
/// request id → trace → metrics → timeout → concurrency limit → handler.
pub fn layer(options: &ServeOptions) -> ServiceBuilder<CyboStack> {
    let to_status: fn(BoxError) -> BoxError = timeout_to_status;
    ServiceBuilder::new()
        .layer(SetRequestIdLayer::x_request_id(NextRequestId))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(TraceLayer::new_for_grpc().make_span_with(GrpcSpan))
        .layer(RpcMetricsLayer)
        .layer(MapErrLayer::new(to_status))
        .layer(TimeoutLayer::new(options.request_timeout))
        .layer(ConcurrencyLimitLayer::new(options.concurrency_limit.max(1)))
}

fn reflection_builder(service_names: &[&str]) -> tonic_reflection::server::Builder<'static> {
    let mut builder = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(cybo_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .with_service_name(HEALTH_SERVICE)
        .with_service_name(REFLECTION_SERVICE);
    for name in service_names {
        builder = builder.with_service_name(*name);
    }
    builder
}

/// `routes` behind the stack of [`layer`], as the in-process transport calls
/// them (a failure of the stack — the timeout's `DEADLINE_EXCEEDED`, say —
/// is turned into a status response by the channel, as the tonic server
/// does).
pub fn in_process_service(routes: Routes, options: &ServeOptions) -> crate::inproc::InProcService {
    in_process_service_with(routes, crate::inproc::LocalMethods::new(), options)
}

/// [`in_process_service`] with the methods that take moved messages.
pub fn in_process_service_with(
    routes: Routes,
    local: crate::inproc::LocalMethods,
    options: &ServeOptions,
) -> crate::inproc::InProcService {
    use tower::ServiceExt as _;
    let stack = layer(options)
        .service(crate::inproc::LocalOr { local: Arc::new(local), inner: routes.prepare() })
        .map_request(|r: Request<tonic::body::Body>| r)
        .map_response(|r| r.map(tonic::body::Body::new));
    crate::inproc::InProcService::new(stack)
}

/// Serves `routes` on `listener` until `shutdown` resolves, then drains.
///
/// `service_names` are the fully qualified gRPC service names in `routes`
/// (e.g. [`cybo_proto::names::PLANNER`]); health and reflection report them.
/// With [`ServeOptions::in_process`], the server also answers in-process
/// callers at its bound address until shutdown begins ([`crate::inproc`]).
pub async fn serve<F>(
    listener: TcpListener,
    routes: Routes,
    service_names: &[&str],
    options: &ServeOptions,
    shutdown: F,
) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    serve_with_local(listener, routes, crate::inproc::LocalMethods::new(), service_names, options, shutdown).await
}

/// [`serve`], and in-process callers may call the methods `local` names
/// with moved messages instead of encoded ones ([`crate::inproc`]).
pub async fn serve_with_local<F>(
    listener: TcpListener,
    routes: Routes,
    local: crate::inproc::LocalMethods,
    service_names: &[&str],
    options: &ServeOptions,
    shutdown: F,
) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let addr = listener.local_addr().map_err(ServeError::Listener)?;
    let (health, health_service) = tonic_health::server::health_reporter();
    let mut statuses: Vec<String> = service_names.iter().map(|s| (*s).to_owned()).collect();
    statuses.push(String::new());
    for name in &statuses {
        health.set_service_status(name, ServingStatus::Serving).await;
    }
    let routes = routes
        .add_service(health_service)
        .add_service(reflection_builder(service_names).build_v1()?)
        .add_service(reflection_builder(service_names).build_v1alpha()?);

    let registration = options.in_process.then(|| {
        let methods = local.methods();
        let stack = in_process_service_with(routes.clone(), local, options);
        crate::inproc::register_local(addr, stack, methods)
    });
    let closer = registration.as_ref().map(crate::inproc::Registration::closer);

    let drain_timeout = options.drain_timeout;
    let (draining_tx, draining_rx) = tokio::sync::oneshot::channel::<()>();
    let signal = async move {
        shutdown.await;
        if let Some(closer) = &closer {
            closer.close();
        }
        for name in &statuses {
            health.set_service_status(name, ServingStatus::NotServing).await;
        }
        tracing::info!(%addr, drain_timeout_ms = drain_timeout.as_millis() as u64, "draining");
        let _ = draining_tx.send(());
    };
    let drain_deadline = async move {
        if draining_rx.await.is_ok() {
            tokio::time::sleep(drain_timeout).await;
        } else {
            std::future::pending::<()>().await;
        }
    };

    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    let mut builder = tonic::transport::Server::builder().layer(layer(options));
    let server = builder.add_routes(routes).serve_with_incoming_shutdown(incoming, signal);
    tracing::info!(%addr, services = ?service_names, "serving");
    tokio::select! {
        result = server => {
            result?;
            tracing::info!(%addr, "stopped");
        }
        () = drain_deadline => {
            tracing::warn!(%addr, "drain timeout elapsed, abandoning open connections");
        }
    }
    drop(registration);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::convert::Infallible;
    use tower::{Service, ServiceExt, service_fn};

    fn ok() -> http::Response<String> {
        http::Response::new(String::new())
    }

    #[tokio::test]
    async fn a_slow_handler_answers_deadline_exceeded() {
        let options = ServeOptions { request_timeout: Duration::from_millis(20), ..ServeOptions::default() };
        let svc = layer(&options).service(service_fn(|_req: Request<String>| async {
            tokio::time::sleep(Duration::from_secs(30)).await;
            Ok::<_, Infallible>(ok())
        }));
        let mut request = Request::new(String::new());
        *request.uri_mut() = http::Uri::from_static("/test.Slow/Call");
        let status = svc.oneshot(request).await.err().and_then(|e| e.downcast::<tonic::Status>().ok());
        assert_eq!(status.map(|s| s.code()), Some(tonic::Code::DeadlineExceeded));
        // The metrics layer counted it with its code.
        let labels = ["/test.Slow/Call", "DEADLINE_EXCEEDED"];
        assert_eq!(crate::metrics::RPC_REQUESTS.get(&labels), 1);
        assert_eq!(crate::metrics::RPC_DURATION.count(&labels), 1);
    }

    #[tokio::test]
    async fn error_statuses_in_the_headers_are_counted_by_code() -> Result<(), BoxError> {
        let svc = layer(&ServeOptions::default()).service(service_fn(|_req: Request<String>| async {
            let mut response = ok();
            response.headers_mut().insert("grpc-status", HeaderValue::from_static("5"));
            Ok::<_, Infallible>(response)
        }));
        let mut request = Request::new(String::new());
        *request.uri_mut() = http::Uri::from_static("/test.Missing/Get");
        svc.oneshot(request).await?;
        assert_eq!(crate::metrics::RPC_REQUESTS.get(&["/test.Missing/Get", "NOT_FOUND"]), 1);
        Ok(())
    }

    #[tokio::test]
    async fn requests_get_an_id_and_the_limit_queues_the_rest() -> Result<(), BoxError> {
        let options = ServeOptions { concurrency_limit: 1, ..ServeOptions::default() };
        let (release, held) = tokio::sync::oneshot::channel::<()>();
        let held = std::sync::Arc::new(tokio::sync::Mutex::new(Some(held)));
        let mut svc = layer(&options).service(service_fn(move |_req: Request<String>| {
            let held = held.clone();
            async move {
                if let Some(rx) = held.lock().await.take() {
                    let _ = rx.await;
                }
                Ok::<_, Infallible>(ok())
            }
        }));
        let mut first = svc.clone();
        first.ready().await?;
        let first = tokio::spawn(first.call(Request::new(String::new())));
        // The only permit is taken: a second request waits for it.
        let waiting = tokio::time::timeout(Duration::from_millis(50), svc.ready()).await;
        assert!(waiting.is_err(), "second request must wait for the permit");
        let _ = release.send(());
        let response = first.await??;
        assert!(response.headers().get(REQUEST_ID_HEADER).is_some());
        let response = svc.ready().await?.call(Request::new(String::new())).await?;
        assert!(response.headers().get(REQUEST_ID_HEADER).is_some());
        Ok(())
    }
}
