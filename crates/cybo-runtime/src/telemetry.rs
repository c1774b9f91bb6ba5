//! Tracing and OpenTelemetry.
//!
//! **Logs**: `CYBO_LOG` (an `EnvFilter` directive) and
//! `CYBO_LOG_FORMAT=json|plain`, both read through [`crate::config::LogConfig`].
//! Events go to stderr, so stdout stays free for command output (`cybo
//! schema`, the `cybo up` port table). While traces are exported, every JSON
//! line inside a span also carries `trace_id` and `span_id`.
//!
//! **Traces** (opt-in, the standard OpenTelemetry variables): when
//! `OTEL_EXPORTER_OTLP_ENDPOINT` or `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT` is
//! set (or `OTEL_TRACES_EXPORTER=otlp`), spans are exported over OTLP/gRPC
//! (batched) to that endpoint (default `http://localhost:4317`);
//! `OTEL_SERVICE_NAME` names the process (default: the binary's name),
//! `OTEL_RESOURCE_ATTRIBUTES`, `OTEL_TRACES_SAMPLER(_ARG)`,
//! `OTEL_EXPORTER_OTLP_HEADERS` and `OTEL_EXPORTER_OTLP_TIMEOUT` work as the
//! specification says; `OTEL_SDK_DISABLED=true` or `OTEL_TRACES_EXPORTER=none`
//! turn export off whatever else is set.
//!
//! What a trace holds: one trace per task — the [`task_span`] root (made by
//! the agent's runner), a [`subtask_span`] per subtask attempt, a
//! `grpc.client` span per outgoing RPC ([`TracedChannel`]) and the server's
//! `grpc` span per incoming RPC ([`crate::serve`]), joined by W3C trace
//! context (`traceparent`) in the gRPC metadata.
//!
//! Cost when export is off: the task and subtask spans (a few per task) are
//! ordinary tracing spans; the per-RPC client spans and the context
//! injection/extraction are skipped behind one relaxed atomic load, and
//! nothing here runs on the execution's control loop.

use crate::config::{LogConfig, LogFormat};
use opentelemetry::propagation::{Extractor, Injector, TextMapPropagator};
use opentelemetry::trace::{TraceContextExt, TracerProvider as _};
use opentelemetry_sdk::propagation::TraceContextPropagator;
use opentelemetry_sdk::trace::SdkTracerProvider;
use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::task::{Context, Poll};
use tracing::Span;
use tracing::instrument::{Instrument, Instrumented};
use tracing_opentelemetry::OpenTelemetrySpanExt;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer, Registry};

/// `OTEL_EXPORTER_OTLP_ENDPOINT`: the collector (all signals).
pub const ENV_OTLP_ENDPOINT: &str = "OTEL_EXPORTER_OTLP_ENDPOINT";
/// `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`: the collector, traces only.
pub const ENV_OTLP_TRACES_ENDPOINT: &str = "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT";
/// `OTEL_TRACES_EXPORTER`: `otlp` or `none`.
pub const ENV_TRACES_EXPORTER: &str = "OTEL_TRACES_EXPORTER";
/// `OTEL_SDK_DISABLED`: `true` turns all export off.
pub const ENV_SDK_DISABLED: &str = "OTEL_SDK_DISABLED";
/// `OTEL_SERVICE_NAME`: the `service.name` resource attribute.
pub const ENV_SERVICE_NAME: &str = "OTEL_SERVICE_NAME";

/// Why tracing could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The filter directive does not parse.
    #[error("invalid log filter {filter:?}: {reason}")]
    Filter {
        /// The directive.
        filter: String,
        /// The parser's complaint.
        reason: String,
    },
    /// Trace export was asked for and the OTLP exporter cannot be built.
    #[error("cannot set up OTLP trace export: {0}")]
    Otlp(String),
}

/// Whether spans are exported (so context is worth propagating).
static EXPORTING: AtomicBool = AtomicBool::new(false);
/// The installed provider, flushed by [`shutdown`].
static PROVIDER: Mutex<Option<SdkTracerProvider>> = Mutex::new(None);

/// Whether an OpenTelemetry layer is installed: RPC client spans are made
/// and W3C trace context is injected and extracted only then.
pub fn exporting() -> bool {
    EXPORTING.load(Ordering::Relaxed)
}

/// Whether `env` (OpenTelemetry's variables) asks for OTLP trace export.
pub fn otlp_requested(env: &BTreeMap<String, String>) -> bool {
    let get = |k: &str| env.get(k).map(|v| v.trim().to_ascii_lowercase()).filter(|v| !v.is_empty());
    if get(ENV_SDK_DISABLED).as_deref() == Some("true") {
        return false;
    }
    match get(ENV_TRACES_EXPORTER).as_deref() {
        Some("none") => false,
        Some("otlp") => true,
        _ => get(ENV_OTLP_ENDPOINT).is_some() || get(ENV_OTLP_TRACES_ENDPOINT).is_some(),
    }
}

/// The `OTEL_*` variables of this process.
fn otel_env() -> BTreeMap<String, String> {
    std::env::vars().filter(|(k, _)| k.starts_with("OTEL_")).collect()
}

/// Installs the global tracing subscriber described by `log`, exporting
/// spans when the environment asks for it, as service `cybo`.
///
/// Returns `Ok(false)` when a global subscriber was already installed (for
/// example by a test harness); the existing one is kept.
pub fn init_tracing(log: &LogConfig) -> Result<bool, TelemetryError> {
    init(log, "cybo")
}

/// Like [`init_tracing`], naming the process `service` in exported traces
/// unless `OTEL_SERVICE_NAME` says otherwise.
pub fn init(log: &LogConfig, service: &str) -> Result<bool, TelemetryError> {
    let filter = EnvFilter::try_new(&log.filter)
        .map_err(|e| TelemetryError::Filter { filter: log.filter.clone(), reason: e.to_string() })?;
    let env = otel_env();
    let provider = if otlp_requested(&env) { Some(otlp_provider(service, &env)?) } else { None };
    let mut layers: Vec<Box<dyn Layer<Registry> + Send + Sync>> = Vec::new();
    if let Some(p) = &provider {
        layers.push(otel_layer(p).boxed());
    }
    layers.push(fmt_layer(log.format, std::io::stderr).with_filter(filter).boxed());
    let installed = tracing_subscriber::registry().with(layers).try_init().is_ok();
    match provider {
        Some(p) if installed => {
            *PROVIDER.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(p);
            tracing::info!(service, "exporting traces over otlp");
        }
        Some(p) => {
            // Someone else's subscriber: nothing will feed this provider.
            let _ = p.shutdown();
            EXPORTING.store(false, Ordering::Relaxed);
        }
        None => {}
    }
    Ok(installed)
}

/// The OTLP/gRPC exporter behind a batch processor. Needs a tokio runtime
/// (the exporter's channel lives on it).
fn otlp_provider(service: &str, env: &BTreeMap<String, String>) -> Result<SdkTracerProvider, TelemetryError> {
    if tokio::runtime::Handle::try_current().is_err() {
        return Err(TelemetryError::Otlp("the OTLP exporter needs a tokio runtime".to_owned()));
    }
    let exporter = opentelemetry_otlp::SpanExporter::builder()
        .with_tonic()
        .build()
        .map_err(|e| TelemetryError::Otlp(e.to_string()))?;
    let mut resource = opentelemetry_sdk::Resource::builder();
    if env.get(ENV_SERVICE_NAME).is_none_or(|v| v.trim().is_empty()) {
        resource = resource.with_service_name(service.to_owned());
    }
    Ok(SdkTracerProvider::builder().with_batch_exporter(exporter).with_resource(resource.build()).build())
}

/// The OpenTelemetry layer over `provider` (spans at `info` and above);
/// installing it turns context propagation on. Binaries get it from
/// [`init`]; tests pass a provider with an in-memory exporter.
pub fn otel_layer<S>(provider: &SdkTracerProvider) -> impl Layer<S> + Send + Sync + 'static
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a> + Send + Sync + 'static,
{
    EXPORTING.store(true, Ordering::Relaxed);
    tracing_opentelemetry::layer()
        .with_tracer(provider.tracer("cybo"))
        .with_filter(tracing_subscriber::filter::LevelFilter::INFO)
}

/// The log layer: plain or JSON lines (with trace ids while exporting) to `writer`.
fn fmt_layer<S, W>(format: LogFormat, writer: W) -> Box<dyn Layer<S> + Send + Sync>
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
    W: for<'w> tracing_subscriber::fmt::MakeWriter<'w> + Send + Sync + 'static,
{
    let layer = tracing_subscriber::fmt::layer().with_writer(writer);
    match format {
        LogFormat::Plain => layer.boxed(),
        LogFormat::Json => layer.json().flatten_event(true).map_event_format(WithTraceIds).boxed(),
    }
}

/// Flushes and stops trace export (a no-op when nothing is exported). Call
/// once before the process exits, with the tokio runtime still running;
/// it blocks until the exporter is done.
pub fn shutdown() {
    let provider = PROVIDER.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take();
    if let Some(p) = provider {
        EXPORTING.store(false, Ordering::Relaxed);
        if let Err(error) = p.shutdown() {
            eprintln!("warning: trace export did not shut down cleanly: {error}");
        }
    }
}

/// The trace and span ids of the current OpenTelemetry context (hex), if any.
fn current_ids() -> Option<(String, String)> {
    if !exporting() {
        return None;
    }
    let cx = opentelemetry::Context::current();
    let span = cx.span();
    let sc = span.span_context();
    sc.is_valid().then(|| (sc.trace_id().to_string(), sc.span_id().to_string()))
}

/// A JSON event format that puts `trace_id` and `span_id` first in each
/// line written inside an exported span.
#[derive(Debug, Clone)]
pub struct WithTraceIds<F>(F);

impl<S, N, F> FormatEvent<S, N> for WithTraceIds<F>
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        let Some((trace_id, span_id)) = current_ids() else {
            return self.0.format_event(ctx, writer, event);
        };
        let mut line = String::new();
        self.0.format_event(ctx, Writer::new(&mut line), event)?;
        match line.strip_prefix('{') {
            Some(rest) => write!(writer, "{{\"trace_id\":\"{trace_id}\",\"span_id\":\"{span_id}\",{rest}"),
            None => writer.write_str(&line),
        }
    }
}

/// The root span of one task: a new trace (never a child of the request
/// that submitted it, which ends long before the task), linked to that
/// request's span when there is one.
pub fn task_span(task_id: &str, robot: &str) -> Span {
    let span = tracing::info_span!(parent: None, "task", otel.name = "task", task_id = %task_id, robot = %robot);
    if exporting() {
        let submitted_by = Span::current().context().span().span_context().clone();
        span.add_link(submitted_by);
    }
    span
}

/// The span of one attempt at a subtask (a child of the task's span).
pub fn subtask_span(subtask_id: u32, name: &str) -> Span {
    tracing::info_span!(
        "subtask",
        otel.name = %format_args!("subtask {subtask_id} {name}"),
        subtask_id,
        subtask = %name,
    )
}

/// Splits a gRPC path `/pkg.Service/Method` into service and method.
pub fn rpc_parts(path: &str) -> (&str, &str) {
    let path = path.strip_prefix('/').unwrap_or(path);
    path.split_once('/').unwrap_or((path, ""))
}

/// W3C trace context into HTTP headers.
struct HeaderInjector<'a>(&'a mut http::HeaderMap);

impl Injector for HeaderInjector<'_> {
    fn set(&mut self, key: &str, value: String) {
        if let (Ok(name), Ok(value)) =
            (http::HeaderName::from_bytes(key.as_bytes()), http::HeaderValue::from_str(&value))
        {
            self.0.insert(name, value);
        }
    }
}

/// W3C trace context out of HTTP headers.
struct HeaderExtractor<'a>(&'a http::HeaderMap);

impl Extractor for HeaderExtractor<'_> {
    fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(|v| v.to_str().ok())
    }

    fn keys(&self) -> Vec<&str> {
        self.0.keys().map(http::HeaderName::as_str).collect()
    }
}

/// Writes `span`'s context into `headers` as `traceparent` (and `tracestate`).
pub fn inject(span: &Span, headers: &mut http::HeaderMap) {
    TraceContextPropagator::new().inject_context(&span.context(), &mut HeaderInjector(headers));
}

/// Makes the caller's trace context in `headers` (if any) the parent of
/// `span`, which must not have been entered yet. A no-op while not exporting.
pub fn adopt_remote_parent(span: &Span, headers: &http::HeaderMap) {
    if !exporting() || !headers.contains_key("traceparent") {
        return;
    }
    let cx = TraceContextPropagator::new().extract(&HeaderExtractor(headers));
    if cx.span().span_context().is_valid() {
        let _ = span.set_parent(cx);
    }
}

/// A gRPC channel whose requests carry the current trace: while exporting,
/// each RPC gets a `grpc.client` span (a child of the current span) whose
/// context goes out as `traceparent`. Otherwise it is the bare channel.
///
/// It is either a tonic [`Channel`](tonic::transport::Channel) (HTTP/2 over
/// TCP) or, for a server running in this process, the in-process transport
/// ([`crate::inproc`]).
///
/// ```ignore
/// let client = PlannerServiceClient::new(TracedChannel::new(channel));
/// ```
#[derive(Debug, Clone)]
pub struct TracedChannel {
    inner: Transport,
}

#[derive(Debug, Clone)]
enum Transport {
    Tcp(tonic::transport::Channel),
    InProcess(crate::inproc::InProcChannel),
}

impl TracedChannel {
    /// Wraps `channel`.
    pub fn new(channel: tonic::transport::Channel) -> Self {
        Self { inner: Transport::Tcp(channel) }
    }

    /// A channel to the server at `endpoint` (`host:port` or `http://…`)
    /// through the in-process transport, if that server runs in this
    /// process and is registered ([`crate::inproc`]).
    pub fn in_process(endpoint: &str) -> Option<Self> {
        crate::inproc::connect(endpoint).map(|c| Self { inner: Transport::InProcess(c) })
    }

    /// Whether calls go through the in-process transport.
    pub fn is_in_process(&self) -> bool {
        matches!(self.inner, Transport::InProcess(_))
    }

    /// Whether calls of `method` (`/package.Service/Method`) can move their
    /// messages instead of encoding them ([`Self::call_local`]): the server
    /// runs in this process and takes `method` so.
    pub fn takes_local(&self, method: &str) -> bool {
        matches!(&self.inner, Transport::InProcess(c) if c.takes_local(method))
    }

    /// Calls `method` with `request` moved to the server's handler and the
    /// response moved back (no codec; see [`crate::inproc`]), with this
    /// channel's client span. Over TCP, or where the server does not take
    /// `method` so ([`Self::takes_local`]), it answers `UNIMPLEMENTED`:
    /// callers use the generated client there.
    pub async fn call_local<Req, Resp>(&mut self, method: &str, request: Req) -> Result<Resp, tonic::Status>
    where
        Req: Send + 'static,
        Resp: Send + 'static,
    {
        use tower::ServiceExt as _;
        if !self.takes_local(method) {
            return Err(tonic::Status::unimplemented(format!("{method} cannot move its messages on this channel")));
        }
        let request = crate::inproc::local_request(method, request)?;
        let ready = self.ready().await.map_err(crate::inproc::status_of)?;
        let response = tower::Service::call(ready, request).await.map_err(crate::inproc::status_of)?;
        crate::inproc::local_response(response, method)
    }
}

impl From<tonic::transport::Channel> for TracedChannel {
    fn from(channel: tonic::transport::Channel) -> Self {
        Self::new(channel)
    }
}

/// The future of one call through a [`TracedChannel`].
pub type TracedFuture = Instrumented<crate::inproc::InProcFuture>;

impl tower::Service<http::Request<tonic::body::Body>> for TracedChannel {
    type Response = http::Response<tonic::body::Body>;
    type Error = crate::serve::BoxError;
    type Future = TracedFuture;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        match &mut self.inner {
            Transport::Tcp(c) => tower::Service::poll_ready(c, cx).map_err(Into::into),
            Transport::InProcess(c) => tower::Service::poll_ready(c, cx),
        }
    }

    fn call(&mut self, mut request: http::Request<tonic::body::Body>) -> Self::Future {
        let span = if exporting() {
            let (service, method) = rpc_parts(request.uri().path());
            let span = tracing::info_span!(
                "grpc.client",
                otel.name = %format_args!("{service}/{method}"),
                otel.kind = "client",
                rpc.system = "grpc",
                rpc.service = %service,
                rpc.method = %method,
            );
            inject(&span, request.headers_mut());
            span
        } else {
            Span::none()
        };
        let call: crate::inproc::InProcFuture = match &mut self.inner {
            Transport::Tcp(c) => {
                let call = tower::Service::call(c, request);
                Box::pin(async move { call.await.map_err(Into::into) })
            }
            Transport::InProcess(c) => tower::Service::call(c, request),
        };
        call.instrument(span)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opentelemetry_sdk::trace::InMemorySpanExporter;
    use std::sync::Arc;

    #[test]
    fn a_bad_filter_is_an_error() {
        let log = LogConfig { filter: "info,[=".to_owned(), format: LogFormat::Plain };
        assert!(matches!(init_tracing(&log), Err(TelemetryError::Filter { .. })));
    }

    #[test]
    fn export_is_opt_in_by_the_standard_variables() {
        let env = |pairs: &[(&str, &str)]| -> BTreeMap<String, String> {
            pairs.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect()
        };
        assert!(!otlp_requested(&env(&[])));
        assert!(otlp_requested(&env(&[(ENV_OTLP_ENDPOINT, "http://collector:4317")])));
        assert!(otlp_requested(&env(&[(ENV_OTLP_TRACES_ENDPOINT, "http://collector:4317")])));
        assert!(otlp_requested(&env(&[(ENV_TRACES_EXPORTER, "otlp")])));
        assert!(!otlp_requested(&env(&[(ENV_OTLP_ENDPOINT, "http://c:4317"), (ENV_TRACES_EXPORTER, "none")])));
        assert!(!otlp_requested(&env(&[(ENV_OTLP_ENDPOINT, "http://c:4317"), (ENV_SDK_DISABLED, "true")])));
        assert!(!otlp_requested(&env(&[(ENV_OTLP_ENDPOINT, " ")])));
    }

    #[test]
    fn rpc_paths_split_into_service_and_method() {
        assert_eq!(rpc_parts("/cybo.v1.PlannerService/Plan"), ("cybo.v1.PlannerService", "Plan"));
        assert_eq!(rpc_parts("odd"), ("odd", ""));
    }

    /// Collects what a writer gets.
    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Buffer {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner).extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn json_lines_carry_the_trace_and_span_ids_and_context_round_trips() -> Result<(), Box<dyn std::error::Error>> {
        let exporter = InMemorySpanExporter::default();
        let provider = SdkTracerProvider::builder().with_simple_exporter(exporter.clone()).build();
        let buffer = Buffer::default();
        let writer = buffer.clone();
        let subscriber = tracing_subscriber::registry()
            .with(otel_layer(&provider))
            .with(fmt_layer(LogFormat::Json, move || writer.clone()));
        let mut headers = http::HeaderMap::new();
        let (trace_id, span_id) = tracing::subscriber::with_default(subscriber, || {
            let root = task_span("t-1", "g1");
            let ids = root.in_scope(|| {
                tracing::info!(answer = 42, "inside");
                current_ids()
            });
            inject(&root, &mut headers);
            let server = tracing::info_span!("grpc");
            adopt_remote_parent(&server, &headers);
            server.in_scope(|| tracing::info!("served"));
            drop(server);
            drop(root);
            ids.ok_or("ids inside the span")
        })?;
        let text = String::from_utf8(buffer.0.lock().map_err(|e| e.to_string())?.clone())?;
        let first: serde_json::Value = serde_json::from_str(text.lines().next().ok_or("a log line")?)?;
        assert_eq!(first["trace_id"], trace_id.as_str(), "{text}");
        assert_eq!(first["span_id"], span_id.as_str(), "{text}");
        assert_eq!(first["answer"], 42, "{text}");
        assert!(headers.get("traceparent").is_some_and(|v| v.to_str().is_ok_and(|v| v.contains(&trace_id))));
        let spans = exporter.get_finished_spans()?;
        let served = spans.iter().find(|s| s.name == "grpc").ok_or("the server span")?;
        assert_eq!(served.span_context.trace_id().to_string(), trace_id);
        assert_eq!(served.parent_span_id.to_string(), span_id);
        assert!(served.parent_span_is_remote);
        Ok(())
    }
}
