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
//! When the server's shutdown begins, its registration closes: new calls
//! through in-process channels answer `UNAVAILABLE` (as a TCP client's new
//! streams are refused after GOAWAY), calls in flight finish. Each call's
//! handler runs as its own task, as the tonic server runs each request; one
//! difference: a caller that gives up on a call (drops its future) does not
//! cut the handler short, which runs to its end. Another: a `grpc-timeout`
//! header the caller sends is not enforced in process (the server's own
//! request timeout is; the agent's channels send none).

use crate::serve::BoxError;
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
    let open = Arc::new(AtomicBool::new(true));
    servers().insert(addr, Entry { service, open: open.clone() });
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
    e.open.load(Ordering::Acquire).then(|| InProcChannel { addr, service: e.service.clone(), open: e.open.clone() })
}

/// A client's end of the in-process transport.
#[derive(Clone)]
pub struct InProcChannel {
    addr: SocketAddr,
    service: InProcService,
    open: Arc<AtomicBool>,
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
