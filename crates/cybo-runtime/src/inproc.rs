//! The in-process transport: gRPC between services of one process without
//! sockets.
//!
//! `cybo up`, `cybo run` and `cybo bench` run all six services in one
//! process, each a real gRPC server on its own loopback port. Over loopback
//! TCP, every call still pays for HTTP/2 framing, flow control, socket
//! syscalls and kernel copies — for the 640×480 RGB-D frames the closed loop
//! moves from the bridge to the agent and on to grounding ten times a second,
//! that was about half of an episode's CPU time.
//!
//! So [`crate::serve`] also registers its server's complete tower stack
//! (request id, trace, metrics, timeout, concurrency limit, the routes with
//! health and reflection) here, under the address it is bound to, and a
//! client made by [`crate::TracedChannel::in_process`] for that address calls
//! the stack directly. What crosses stays the wire contract: the client's
//! codec encodes each message into the request body and the server's decodes
//! it again, with the same message-size limits and validation; only the
//! HTTP/2 connection is gone (the same idea as grpc-java's in-process
//! channel). A client in another process (the Python client, `grpcurl`, a
//! service started with `cybo serve`) reaches the same server over TCP as
//! before, and `server.in_process = false` turns the registration off.
//!
//! **Moved messages.** The RGB-D frame crosses twice per tick (the bridge's
//! `Observe` to the agent, the agent's `Ground` to grounding), ~2.2 MB each
//! time; encoding it into the request body and decoding it again (with the
//! copies and the cache they cost) was a large share of an episode's CPU
//! time: on 32 episodes run alternately in one hour, 67–78 s of episode wall
//! with the frames moved against 98–101 s encoded, every episode the same.
//! So a server may also answer
//! some methods with the message *moved* — the bridge its `Observe` and
//! `Step`, grounding its `Ground`, the supervisor its `Evaluate`, execution
//! its `Step`: every call of the closed loop's tick: its [`LocalMethods`]
//! names them, and
//! [`crate::TracedChannel::call_local`] sends the request in an extension of the
//! HTTP request (body empty) through the same tower stack — request id,
//! trace, metrics, timeout, concurrency limit — to the handler, which takes
//! the typed request, runs the service's own method (its validation
//! included) and sends the typed response back the same way. What is skipped
//! is the codec: the encode, the decode and the message-size limits (a moved
//! message has no size on the wire). A method the handler does not name, and
//! every call from another process, goes through the codec as before.
//!
//! When the server's shutdown begins, its registration closes: new calls
//! through in-process channels answer `UNAVAILABLE` (as a TCP client's new
//! streams are refused after GOAWAY), calls in flight finish. Each call's
//! handler runs as its own task, as the tonic server runs each request; one
//! difference: a caller that gives up on a call (drops its future) does not
//! cut the handler short, which runs to its end. Another: a `grpc-timeout`
//! header the caller sends is not enforced in process (the server's own
//! request timeout is; the agent's channels send none).

use crate::serve::BoxError;
use std::any::Any;
use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, LazyLock, Mutex, PoisonError};
use std::task::{Context, Poll};
use tonic::body::Body;
use tower::util::BoxCloneSyncService;

/// A server's tower stack as in-process clients call it.
pub type InProcService = BoxCloneSyncService<http::Request<Body>, http::Response<Body>, BoxError>;

struct Entry {
    service: InProcService,
    open: Arc<AtomicBool>,
    /// The methods its [`LocalMethods`] answers with moved messages.
    local_methods: Arc<[&'static str]>,
}

static SERVERS: LazyLock<Mutex<HashMap<SocketAddr, Entry>>> = LazyLock::new(|| Mutex::new(HashMap::new()));

/// Counts registrations, so a starter can wait for its servers.
static REGISTERED: LazyLock<tokio::sync::watch::Sender<u64>> = LazyLock::new(|| tokio::sync::watch::Sender::new(0));

fn servers() -> std::sync::MutexGuard<'static, HashMap<SocketAddr, Entry>> {
    // the map holds no invariant a panicking holder could break
    SERVERS.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A server's entry in the registry; dropping it removes the entry.
#[derive(Debug)]
pub struct Registration {
    addr: SocketAddr,
    open: Arc<AtomicBool>,
}

impl Registration {
    /// A handle that closes the registration (see [`Closer::close`]).
    pub fn closer(&self) -> Closer {
        Closer { open: self.open.clone() }
    }

    /// The address it is registered under.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for Registration {
    fn drop(&mut self) {
        self.open.store(false, Ordering::Release);
        let mut map = servers();
        // a later server on the same address owns its own entry
        if map.get(&self.addr).is_some_and(|e| Arc::ptr_eq(&e.open, &self.open)) {
            map.remove(&self.addr);
        }
    }
}

/// Closes a [`Registration`] from elsewhere (the shutdown signal).
#[derive(Debug, Clone)]
pub struct Closer {
    open: Arc<AtomicBool>,
}

impl Closer {
    /// New calls through in-process channels answer `UNAVAILABLE` from now on.
    pub fn close(&self) {
        self.open.store(false, Ordering::Release);
    }
}

/// Registers `service` as the server bound to `addr`.
pub fn register(addr: SocketAddr, service: InProcService) -> Registration {
    register_local(addr, service, Vec::new())
}

/// Registers `service` as the server bound to `addr`, whose stack answers
/// `local_methods` with moved messages (see [`LocalMethods`]).
pub fn register_local(addr: SocketAddr, service: InProcService, local_methods: Vec<&'static str>) -> Registration {
    let open = Arc::new(AtomicBool::new(true));
    servers().insert(addr, Entry { service, open: open.clone(), local_methods: local_methods.into() });
    REGISTERED.send_modify(|n| *n = n.wrapping_add(1));
    Registration { addr, open }
}

/// Whether an open server is registered at `addr`.
pub fn is_registered(addr: SocketAddr) -> bool {
    servers().get(&addr).is_some_and(|e| e.open.load(Ordering::Acquire))
}

/// Waits until a server is registered at `addr` or `gave_up` resolves
/// (say, the server's task ended, or a timeout); returns whether it is.
/// A server registers when its serve future first runs, so a starter that
/// spawns servers and hands out their addresses waits for this first.
pub async fn registered(addr: SocketAddr, gave_up: impl Future<Output = ()>) -> bool {
    let mut changes = REGISTERED.subscribe();
    let wait = async {
        loop {
            if is_registered(addr) {
                return;
            }
            if changes.changed().await.is_err() {
                // the sender is a static: it is never dropped
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        () = wait => true,
        () = gave_up => is_registered(addr),
    }
}

/// The address an endpoint names, when it is a literal socket address
/// (`127.0.0.1:50052`, `http://[::1]:50052`); host names are not resolved.
pub fn endpoint_addr(endpoint: &str) -> Option<SocketAddr> {
    let rest = endpoint.strip_prefix("http://").unwrap_or(endpoint);
    rest.trim_end_matches('/').parse().ok()
}

/// A channel to the server registered at `endpoint`'s address, if one is
/// open in this process.
pub fn connect(endpoint: &str) -> Option<InProcChannel> {
    let addr = endpoint_addr(endpoint)?;
    let map = servers();
    let e = map.get(&addr)?;
    e.open.load(Ordering::Acquire).then(|| InProcChannel {
        addr,
        service: e.service.clone(),
        open: e.open.clone(),
        local_methods: e.local_methods.clone(),
    })
}

/// A client's end of the in-process transport.
#[derive(Clone)]
pub struct InProcChannel {
    addr: SocketAddr,
    service: InProcService,
    open: Arc<AtomicBool>,
    local_methods: Arc<[&'static str]>,
}

impl std::fmt::Debug for InProcChannel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InProcChannel").field("addr", &self.addr).finish_non_exhaustive()
    }
}

impl InProcChannel {
    /// The server's address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Whether the server answers `method` (`/package.Service/Method`) with
    /// moved messages ([`crate::TracedChannel::call_local`]).
    pub fn takes_local(&self, method: &str) -> bool {
        self.local_methods.contains(&method)
    }
}

/// The HTTP request of a call of `method` with `message` moved (see
/// [`crate::TracedChannel::call_local`]).
pub fn local_request<Req: Send + 'static>(method: &str, message: Req) -> Result<http::Request<Body>, tonic::Status> {
    let mut request = http::Request::new(Body::default());
    *request.method_mut() = http::Method::POST;
    *request.uri_mut() =
        method.parse().map_err(|e| tonic::Status::internal(format!("bad method path {method:?}: {e}")))?;
    let headers = request.headers_mut();
    headers.insert(http::header::CONTENT_TYPE, http::HeaderValue::from_static("application/grpc"));
    headers.insert(http::header::TE, http::HeaderValue::from_static("trailers"));
    request.extensions_mut().insert(LocalSlot::new(LocalMessage::new(message)));
    Ok(request)
}

/// The moved response of a call of `method` (see [`local_request`]), or
/// the status the stack or handler answered.
pub fn local_response<Resp: 'static>(response: http::Response<Body>, method: &str) -> Result<Resp, tonic::Status> {
    if let Some(status) = tonic::Status::from_header_map(response.headers()).filter(|s| s.code() != tonic::Code::Ok) {
        return Err(status);
    }
    match response.extensions().get::<LocalSlot>().and_then(LocalSlot::take) {
        Some(message) => message.take::<Resp>(),
        None => Err(tonic::Status::unimplemented(format!("{method} was not answered with a moved message"))),
    }
}

/// A message moved through the in-process transport instead of encoded:
/// the request or response of a [`LocalMethods`] method.
pub struct LocalMessage(Box<dyn Any + Send>);

impl std::fmt::Debug for LocalMessage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LocalMessage")
    }
}

impl LocalMessage {
    /// Wraps `message`.
    pub fn new<M: Send + 'static>(message: M) -> Self {
        Self(Box::new(message))
    }

    /// The message, if it is an `M`; else `INTERNAL` naming the type (a
    /// client and a handler that disagree on a method's types).
    pub fn take<M: 'static>(self) -> Result<M, tonic::Status> {
        self.0
            .downcast::<M>()
            .map(|b| *b)
            .map_err(|_| tonic::Status::internal(format!("a moved message is not a {}", std::any::type_name::<M>())))
    }
}

/// The HTTP extension that carries a [`LocalMessage`] (extensions must be
/// `Clone + Sync`; the message is taken out once).
#[derive(Clone)]
struct LocalSlot(Arc<Mutex<Option<LocalMessage>>>);

impl LocalSlot {
    fn new(message: LocalMessage) -> Self {
        Self(Arc::new(Mutex::new(Some(message))))
    }

    fn take(&self) -> Option<LocalMessage> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).take()
    }
}

/// The future of one [`LocalMethods`] call.
pub type LocalFuture = Pin<Box<dyn Future<Output = Result<LocalMessage, tonic::Status>> + Send>>;

type LocalCall = Arc<dyn Fn(LocalMessage) -> LocalFuture + Send + Sync>;

/// The methods a server answers with moved messages (see the module doc):
/// each runs the same service method its generated server would, on the
/// typed request.
#[derive(Clone, Default)]
pub struct LocalMethods {
    calls: Vec<(&'static str, LocalCall)>,
}

impl std::fmt::Debug for LocalMethods {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.calls.iter().map(|(m, _)| m)).finish()
    }
}

impl LocalMethods {
    /// No methods.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds unary `method` (`/package.Service/Method`), answered by
    /// `handler` (the service's own method) on the moved request.
    pub fn unary<Req, Resp, F, Fut>(mut self, method: &'static str, handler: F) -> Self
    where
        Req: Send + 'static,
        Resp: Send + 'static,
        F: Fn(tonic::Request<Req>) -> Fut + Send + Sync + 'static,
        Fut: Future<Output = Result<tonic::Response<Resp>, tonic::Status>> + Send + 'static,
    {
        let call: LocalCall = Arc::new(move |message: LocalMessage| -> LocalFuture {
            match message.take::<Req>() {
                Ok(request) => {
                    let response = handler(tonic::Request::new(request));
                    Box::pin(async move { Ok(LocalMessage::new(response.await?.into_inner())) })
                }
                Err(status) => Box::pin(std::future::ready(Err(status))),
            }
        });
        self.calls.push((method, call));
        self
    }

    /// The methods it answers.
    pub fn methods(&self) -> Vec<&'static str> {
        self.calls.iter().map(|(m, _)| *m).collect()
    }

    fn call(&self, method: &str, message: LocalMessage) -> Option<LocalFuture> {
        self.calls.iter().find(|(m, _)| *m == method).map(|(_, call)| call(message))
    }
}

/// The innermost service of an in-process stack: a request that carries a
/// moved message goes to the [`LocalMethods`], every other to the routes.
#[derive(Clone)]
pub(crate) struct LocalOr<S> {
    pub(crate) local: Arc<LocalMethods>,
    pub(crate) inner: S,
}

impl<S> tower::Service<http::Request<Body>> for LocalOr<S>
where
    S: tower::Service<http::Request<Body>, Response = http::Response<Body>>,
    S::Error: Into<BoxError>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = BoxError;
    type Future = Pin<Box<dyn Future<Output = Result<http::Response<Body>, BoxError>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx).map_err(Into::into)
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        let Some(slot) = request.extensions().get::<LocalSlot>().cloned() else {
            let call = self.inner.call(request);
            return Box::pin(async move { call.await.map_err(Into::into) });
        };
        let method = request.uri().path();
        let answer = match slot.take().map(|message| self.local.call(method, message)) {
            Some(Some(answer)) => answer,
            Some(None) => {
                let status = tonic::Status::unimplemented(format!("{method} takes no moved messages"));
                return Box::pin(std::future::ready(Ok(status.into_http())));
            }
            None => {
                let status = tonic::Status::internal("a moved request arrived without its message");
                return Box::pin(std::future::ready(Ok(status.into_http())));
            }
        };
        Box::pin(async move {
            Ok(match answer.await {
                Ok(message) => {
                    let mut response = http::Response::new(Body::default());
                    let headers = response.headers_mut();
                    headers.insert(http::header::CONTENT_TYPE, http::HeaderValue::from_static("application/grpc"));
                    headers.insert("grpc-status", http::HeaderValue::from_static("0"));
                    response.extensions_mut().insert(LocalSlot::new(message));
                    response
                }
                Err(status) => status.into_http(),
            })
        })
    }
}

/// The future of one in-process call.
pub type InProcFuture = Pin<Box<dyn Future<Output = Result<http::Response<Body>, BoxError>> + Send>>;

impl tower::Service<http::Request<Body>> for InProcChannel {
    type Response = http::Response<Body>;
    type Error = BoxError;
    type Future = InProcFuture;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        tower::Service::poll_ready(&mut self.service, cx)
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        if !self.open.load(Ordering::Acquire) {
            let status = tonic::Status::unavailable(format!("the server at {} is shutting down", self.addr));
            return Box::pin(std::future::ready(Ok(status.into_http())));
        }
        // The handler runs as a task of its own, as a tonic server runs each
        // request: the caller's task yields while it runs (a loop of calls
        // that finish at once would otherwise never give the runtime back to
        // the other tasks — on a current-thread runtime, not even to a cancel
        // request). A failure of the stack is answered as tonic answers it.
        let call = tokio::spawn(tower::Service::call(&mut self.service, request));
        Box::pin(async move {
            Ok(match call.await {
                Ok(Ok(response)) => response,
                Ok(Err(error)) => status_of(error).into_http(),
                Err(ended) => {
                    tonic::Status::internal(format!("the in-process call ended abnormally: {ended}")).into_http()
                }
            })
        })
    }
}

/// The status a failed tower stack answers with, as the tonic server would
/// send it.
pub fn status_of(error: BoxError) -> tonic::Status {
    match error.downcast::<tonic::Status>() {
        Ok(status) => *status,
        Err(other) => tonic::Status::from_error(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_name_socket_addresses_with_or_without_a_scheme() {
        let a = SocketAddr::from(([127, 0, 0, 1], 50052));
        assert_eq!(endpoint_addr("127.0.0.1:50052"), Some(a));
        assert_eq!(endpoint_addr("http://127.0.0.1:50052"), Some(a));
        assert_eq!(endpoint_addr("http://127.0.0.1:50052/"), Some(a));
        assert!(endpoint_addr("http://[::1]:7").is_some());
        assert_eq!(endpoint_addr("localhost:50052"), None);
        assert_eq!(endpoint_addr("https://127.0.0.1:50052"), None);
    }

    #[test]
    fn a_dropped_registration_leaves_the_registry() {
        let addr = SocketAddr::from(([127, 0, 0, 1], 9));
        let svc = InProcService::new(tower::service_fn(|_r: http::Request<Body>| async {
            Ok::<_, BoxError>(http::Response::new(Body::default()))
        }));
        let reg = register(addr, svc.clone());
        assert!(connect("127.0.0.1:9").is_some());
        reg.closer().close();
        assert!(connect("127.0.0.1:9").is_none(), "a closed server takes no new channels");
        drop(reg);
        assert!(connect("127.0.0.1:9").is_none());
        // a later server on the same address is not removed by an old registration
        let old = register(addr, svc.clone());
        let new = register(addr, svc);
        drop(old);
        assert!(connect("127.0.0.1:9").is_some());
        drop(new);
    }

    #[tokio::test]
    async fn a_starter_waits_for_a_server_that_registers_later() {
        let addr = SocketAddr::from(([127, 0, 0, 1], 11));
        let svc = InProcService::new(tower::service_fn(|_r: http::Request<Body>| async {
            Ok::<_, BoxError>(http::Response::new(Body::default()))
        }));
        let later = tokio::spawn(async move {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            register(addr, svc)
        });
        let never = std::future::pending::<()>();
        assert!(registered(addr, never).await);
        let reg = later.await.ok();
        assert!(reg.is_some());
        drop(reg);
        let timeout = tokio::time::sleep(std::time::Duration::from_millis(10));
        assert!(!registered(addr, timeout).await, "nothing registered: it gives up");
    }
}
