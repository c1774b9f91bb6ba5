//! Prometheus metrics: a small process-wide registry and its `/metrics`
//! endpoint (text exposition format 0.0.4).
//!
//! The metrics, all process-wide (under `cybo up` one endpoint covers the
//! six services; RPC metrics tell them apart by `method`):
//!
//! | metric | type | labels | what |
//! |---|---|---|---|
//! | `cybo_rpc_requests_total` | counter | `method`, `code` | gRPC requests served (the shared tower stack) |
//! | `cybo_rpc_duration_seconds` | histogram | `method`, `code` | time to the response headers |
//! | `cybo_agent_ticks_total` | counter | | agent loop ticks (body steps); `rate()` is the tick rate |
//! | `cybo_execution_mpc_solve_seconds` | histogram | | one upper-body MPC QP solve |
//! | `cybo_grounding_seconds` | histogram | | one `Ground` request, frame to workspace state |
//! | `cybo_supervisor_verdicts_total` | counter | `status` | verdicts, by subtask status |
//!
//! `code` is the gRPC status name (`OK`, `INVALID_ARGUMENT`, ...) as the
//! response headers carry it: an error a stream sends after its first
//! message counts as `OK`. A metric keeps at most [`MAX_SERIES`] label sets;
//! further ones are counted under the value `other`.
//!
//! Recording costs a mutex and a short scan; nothing allocates once a
//! series exists.

use std::fmt::Write as _;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;

/// Label sets kept per metric.
pub const MAX_SERIES: usize = 512;

/// The exposition format's content type.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The series of a metric whose labels are `labels`, made on first use.
fn series<'a, V>(all: &'a mut Vec<(Box<[String]>, V)>, labels: &[&str], new: impl FnOnce() -> V) -> &'a mut V {
    let found = all.iter().position(|(l, _)| l.len() == labels.len() && l.iter().zip(labels).all(|(a, b)| a == b));
    let index = match found {
        Some(i) => i,
        None => {
            let key: Box<[String]> = if all.len() >= MAX_SERIES {
                labels.iter().map(|_| "other".to_owned()).collect()
            } else {
                labels.iter().map(|l| (*l).to_owned()).collect()
            };
            match all.iter().position(|(l, _)| *l == key) {
                Some(i) => i,
                None => {
                    all.push((key, new()));
                    all.len() - 1
                }
            }
        }
    };
    &mut all[index].1
}

fn escape(value: &str) -> String {
    value.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// `{a="x",b="y"}` with `extra` appended (e.g. `le`), or "" without labels.
fn label_text(names: &[&str], values: &[String], extra: Option<(&str, &str)>) -> String {
    let mut parts: Vec<String> = names.iter().zip(values).map(|(n, v)| format!("{n}=\"{}\"", escape(v))).collect();
    if let Some((n, v)) = extra {
        parts.push(format!("{n}=\"{v}\""));
    }
    if parts.is_empty() { String::new() } else { format!("{{{}}}", parts.join(",")) }
}

/// A counter with a fixed set of label names.
#[derive(Debug)]
pub struct Counter {
    name: &'static str,
    help: &'static str,
    labels: &'static [&'static str],
    series: Mutex<Vec<(Box<[String]>, u64)>>,
}

impl Counter {
    /// A counter; `labels` are the label names, in the order values are given.
    pub const fn new(name: &'static str, help: &'static str, labels: &'static [&'static str]) -> Self {
        Self { name, help, labels, series: Mutex::new(Vec::new()) }
    }

    /// Adds `n` to the series of `labels` (values, one per label name).
    pub fn add(&self, labels: &[&str], n: u64) {
        let mut all = lock(&self.series);
        *series(&mut all, labels, || 0) += n;
    }

    /// Adds one.
    pub fn inc(&self, labels: &[&str]) {
        self.add(labels, 1);
    }

    /// The value of the series of `labels` (0 when absent).
    pub fn get(&self, labels: &[&str]) -> u64 {
        let all = lock(&self.series);
        all.iter().find(|(l, _)| l.iter().map(String::as_str).eq(labels.iter().copied())).map_or(0, |(_, v)| *v)
    }

    fn render(&self, out: &mut String) {
        let _ = writeln!(out, "# HELP {} {}\n# TYPE {} counter", self.name, self.help, self.name);
        for (values, v) in lock(&self.series).iter() {
            let _ = writeln!(out, "{}{} {v}", self.name, label_text(self.labels, values, None));
        }
    }
}

#[derive(Debug, Clone)]
struct HistogramData {
    /// Per bucket (not cumulative), plus the overflow.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

/// A histogram with fixed buckets and a fixed set of label names.
#[derive(Debug)]
pub struct Histogram {
    name: &'static str,
    help: &'static str,
    labels: &'static [&'static str],
    buckets: &'static [f64],
    series: Mutex<Vec<(Box<[String]>, HistogramData)>>,
}

impl Histogram {
    /// A histogram over increasing upper bounds `buckets` (`+Inf` is implied).
    pub const fn new(
        name: &'static str,
        help: &'static str,
        labels: &'static [&'static str],
        buckets: &'static [f64],
    ) -> Self {
        Self { name, help, labels, buckets, series: Mutex::new(Vec::new()) }
    }

    /// Records `value` in the series of `labels`.
    pub fn observe(&self, labels: &[&str], value: f64) {
        let bucket = self.buckets.iter().position(|b| value <= *b).unwrap_or(self.buckets.len());
        let mut all = lock(&self.series);
        let n = self.buckets.len() + 1;
        let data = series(&mut all, labels, || HistogramData { counts: vec![0; n], sum: 0.0, count: 0 });
        data.counts[bucket] += 1;
        data.sum += value;
        data.count += 1;
    }

    /// Records a duration in seconds.
    pub fn observe_duration(&self, labels: &[&str], elapsed: Duration) {
        self.observe(labels, elapsed.as_secs_f64());
    }

    /// Records the time until the returned guard drops (unlabelled histograms).
    pub fn start_timer(&'static self) -> Timer {
        Timer { histogram: self, started: Instant::now() }
    }

    /// How many values the series of `labels` holds.
    pub fn count(&self, labels: &[&str]) -> u64 {
        let all = lock(&self.series);
        all.iter().find(|(l, _)| l.iter().map(String::as_str).eq(labels.iter().copied())).map_or(0, |(_, d)| d.count)
    }

    fn render(&self, out: &mut String) {
        let _ = writeln!(out, "# HELP {} {}\n# TYPE {} histogram", self.name, self.help, self.name);
        for (values, d) in lock(&self.series).iter() {
            let mut cumulative = 0;
            for (i, count) in d.counts.iter().enumerate() {
                cumulative += count;
                let le = self.buckets.get(i).map_or_else(|| "+Inf".to_owned(), |b| b.to_string());
                let labels = label_text(self.labels, values, Some(("le", &le)));
                let _ = writeln!(out, "{}_bucket{labels} {cumulative}", self.name);
            }
            let labels = label_text(self.labels, values, None);
            let _ = writeln!(out, "{}_sum{labels} {}", self.name, d.sum);
            let _ = writeln!(out, "{}_count{labels} {}", self.name, d.count);
        }
    }
}

/// Records into an unlabelled histogram when dropped.
#[derive(Debug)]
#[must_use = "the time is recorded when the timer drops"]
pub struct Timer {
    histogram: &'static Histogram,
    started: Instant,
}

impl Drop for Timer {
    fn drop(&mut self) {
        self.histogram.observe_duration(&[], self.started.elapsed());
    }
}

const RPC_BUCKETS: &[f64] =
    &[0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];
const MPC_BUCKETS: &[f64] = &[0.0001, 0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.0025, 0.005, 0.01, 0.025];
const GROUNDING_BUCKETS: &[f64] = &[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5];

/// gRPC requests served, by method and status code.
pub static RPC_REQUESTS: Counter =
    Counter::new("cybo_rpc_requests_total", "gRPC requests served, by method and status code.", &["method", "code"]);
/// gRPC request latency until the response headers.
pub static RPC_DURATION: Histogram = Histogram::new(
    "cybo_rpc_duration_seconds",
    "gRPC request latency until the response headers, by method and status code.",
    &["method", "code"],
    RPC_BUCKETS,
);
/// Ticks of the agent's loop.
pub static AGENT_TICKS: Counter = Counter::new(
    "cybo_agent_ticks_total",
    "Ticks of the agent's closed loop (body steps); rate() is the tick rate.",
    &[],
);
/// Upper-body MPC solve time.
pub static MPC_SOLVE: Histogram = Histogram::new(
    "cybo_execution_mpc_solve_seconds",
    "Time of one upper-body MPC QP solve (clarabel).",
    &[],
    MPC_BUCKETS,
);
/// Grounding latency.
pub static GROUNDING: Histogram = Histogram::new(
    "cybo_grounding_seconds",
    "Time of one Ground request: observation to workspace state.",
    &[],
    GROUNDING_BUCKETS,
);
/// Supervisor verdicts by status.
pub static SUPERVISOR_VERDICTS: Counter =
    Counter::new("cybo_supervisor_verdicts_total", "Supervisor verdicts, by subtask status.", &["status"]);

/// Records one gRPC request.
pub fn record_rpc(method: &str, code: tonic::Code, elapsed: Duration) {
    let code = code_name(code);
    RPC_REQUESTS.inc(&[method, code]);
    RPC_DURATION.observe_duration(&[method, code], elapsed);
}

/// Counts one tick of the agent's loop.
pub fn agent_tick() {
    AGENT_TICKS.inc(&[]);
}

/// Records one MPC solve, in seconds.
pub fn mpc_solve(seconds: f64) {
    MPC_SOLVE.observe(&[], seconds);
}

/// Counts one supervisor verdict with `status` (e.g. `in_progress`, `done`).
pub fn supervisor_verdict(status: &str) {
    SUPERVISOR_VERDICTS.inc(&[status]);
}

/// The canonical name of a gRPC status code (`OK`, `NOT_FOUND`, ...).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code as C;
    match code {
        C::Ok => "OK",
        C::Cancelled => "CANCELLED",
        C::Unknown => "UNKNOWN",
        C::InvalidArgument => "INVALID_ARGUMENT",
        C::DeadlineExceeded => "DEADLINE_EXCEEDED",
        C::NotFound => "NOT_FOUND",
        C::AlreadyExists => "ALREADY_EXISTS",
        C::PermissionDenied => "PERMISSION_DENIED",
        C::ResourceExhausted => "RESOURCE_EXHAUSTED",
        C::FailedPrecondition => "FAILED_PRECONDITION",
        C::Aborted => "ABORTED",
        C::OutOfRange => "OUT_OF_RANGE",
        C::Unimplemented => "UNIMPLEMENTED",
        C::Internal => "INTERNAL",
        C::Unavailable => "UNAVAILABLE",
        C::DataLoss => "DATA_LOSS",
        C::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Every metric in the exposition format.
pub fn render() -> String {
    let mut out = String::new();
    RPC_REQUESTS.render(&mut out);
    RPC_DURATION.render(&mut out);
    AGENT_TICKS.render(&mut out);
    MPC_SOLVE.render(&mut out);
    GROUNDING.render(&mut out);
    SUPERVISOR_VERDICTS.render(&mut out);
    out
}

/// The `/metrics` router (axum), for a server of its own or to merge into
/// another router.
pub fn router() -> axum::Router {
    axum::Router::new()
        .route("/metrics", axum::routing::get(|| async { ([(http::header::CONTENT_TYPE, CONTENT_TYPE)], render()) }))
}

/// Serves `GET /metrics` on `listener` until `shutdown` resolves.
pub async fn serve<F>(listener: TcpListener, shutdown: F) -> std::io::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    axum::serve(listener, router()).with_graceful_shutdown(shutdown).await
}

/// A running `/metrics` endpoint; stops when dropped.
#[derive(Debug)]
pub struct MetricsServer {
    addr: SocketAddr,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl MetricsServer {
    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Why the `/metrics` endpoint could not start.
#[derive(Debug, thiserror::Error)]
#[error("cannot serve /metrics on {addr} (telemetry.metrics_listen): {source}")]
pub struct MetricsError {
    /// The address.
    pub addr: SocketAddr,
    /// The OS error.
    pub source: std::io::Error,
}

/// Binds `addr` and serves `/metrics` there until the returned server is dropped.
pub async fn bind(addr: SocketAddr) -> Result<MetricsServer, MetricsError> {
    let listener = TcpListener::bind(addr).await.map_err(|source| MetricsError { addr, source })?;
    let addr = listener.local_addr().map_err(|source| MetricsError { addr, source })?;
    let task = tokio::spawn(serve(listener, std::future::pending()));
    tracing::info!(%addr, "serving /metrics");
    Ok(MetricsServer { addr, task })
}

/// What binaries call: serves `/metrics` on `telemetry.metrics_listen`
/// until the returned server is dropped; `None` when the setting is empty,
/// or when the address cannot be bound — metrics never stop a service, so
/// that is a logged warning (two processes on one host with the default
/// address, say).
pub async fn start(config: &crate::config::TelemetryConfig) -> Option<MetricsServer> {
    let addr = config.metrics_listen?;
    match bind(addr).await {
        Ok(server) => Some(server),
        Err(error) => {
            tracing::warn!(%error, "running without /metrics");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    static TEST_COUNTER: Counter = Counter::new("t_total", "A test counter.", &["k"]);
    static TEST_HISTOGRAM: Histogram = Histogram::new("t_seconds", "A test histogram.", &[], &[0.1, 1.0]);

    #[test]
    fn counters_and_histograms_render_in_the_exposition_format() {
        TEST_COUNTER.inc(&["a\"b"]);
        TEST_COUNTER.add(&["x"], 2);
        TEST_HISTOGRAM.observe(&[], 0.05);
        TEST_HISTOGRAM.observe(&[], 0.5);
        TEST_HISTOGRAM.observe(&[], 5.0);
        let mut out = String::new();
        TEST_COUNTER.render(&mut out);
        TEST_HISTOGRAM.render(&mut out);
        for line in [
            "# TYPE t_total counter",
            "t_total{k=\"a\\\"b\"} 1",
            "t_total{k=\"x\"} 2",
            "# TYPE t_seconds histogram",
            "t_seconds_bucket{le=\"0.1\"} 1",
            "t_seconds_bucket{le=\"1\"} 2",
            "t_seconds_bucket{le=\"+Inf\"} 3",
            "t_seconds_sum 5.55",
            "t_seconds_count 3",
        ] {
            assert!(out.lines().any(|l| l == line), "{line:?} in\n{out}");
        }
        assert_eq!(TEST_COUNTER.get(&["x"]), 2);
    }

    #[test]
    fn label_sets_are_capped() {
        static MANY: Counter = Counter::new("many_total", "", &["k"]);
        for i in 0..MAX_SERIES + 10 {
            MANY.inc(&[&i.to_string()]);
        }
        assert_eq!(MANY.get(&["other"]), 10);
        assert_eq!(lock(&MANY.series).len(), MAX_SERIES + 1);
    }

    #[tokio::test]
    async fn the_endpoint_serves_the_text_format_and_a_taken_address_is_no_error() -> std::io::Result<()> {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let off = crate::config::TelemetryConfig { metrics_listen: None };
        assert!(start(&off).await.is_none());
        let server = bind(crate::config::loopback(0)).await.map_err(|e| e.source)?;
        let taken = crate::config::TelemetryConfig { metrics_listen: Some(server.addr()) };
        assert!(start(&taken).await.is_none(), "a busy address leaves the process without /metrics");
        agent_tick();
        let mut stream = tokio::net::TcpStream::connect(server.addr()).await?;
        stream.write_all(b"GET /metrics HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").await?;
        let mut response = String::new();
        stream.read_to_string(&mut response).await?;
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        assert!(response.contains(CONTENT_TYPE), "{response}");
        assert!(response.contains("# TYPE cybo_agent_ticks_total counter\ncybo_agent_ticks_total "), "{response}");
        Ok(())
    }

    #[test]
    fn codes_have_canonical_names() {
        assert_eq!(code_name(tonic::Code::Ok), "OK");
        assert_eq!(code_name(tonic::Code::DeadlineExceeded), "DEADLINE_EXCEEDED");
    }
}
