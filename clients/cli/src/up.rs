//! `cybo up`'s in-process starter: all six services in one process, each a
//! real gRPC server on its own loopback port.
//!
//! [`start`] binds every listener first (so a busy port fails before anything
//! runs, and clients may connect as soon as it returns), then spawns the six
//! servers. [`Up::shutdown`] fires one shutdown for all of them; each drains
//! within `server.drain_timeout_ms`, so the whole stop is bounded by it.

use crate::services::ServiceKind;
use cybo_runtime::shutdown::{self, ShutdownTrigger};
use cybo_runtime::{Config, ServeError};
use std::fmt::Write as _;
use std::net::SocketAddr;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// Why the services could not start or did not stop cleanly.
#[derive(Debug, thiserror::Error)]
pub enum UpError {
    /// A listen address could not be bound.
    #[error("cannot listen on {addr} for {service}: {source}")]
    Bind {
        /// The service.
        service: ServiceKind,
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// A bound listener has no local address.
    #[error("listener of {service}: {source}")]
    LocalAddr {
        /// The service.
        service: ServiceKind,
        /// The OS error.
        source: std::io::Error,
    },
    /// A server stopped with an error.
    #[error("{service} server failed: {source}")]
    Serve {
        /// The service.
        service: ServiceKind,
        /// Its error.
        source: ServeError,
    },
    /// A server task panicked or was cancelled.
    #[error("{service} server task ended abnormally: {source}")]
    Join {
        /// The service.
        service: ServiceKind,
        /// The join error.
        source: tokio::task::JoinError,
    },
}

/// One running server.
#[derive(Debug)]
pub struct RunningServer {
    /// Which service.
    pub service: ServiceKind,
    /// The address it actually listens on.
    pub addr: SocketAddr,
    task: JoinHandle<Result<(), ServeError>>,
}

/// The six running servers.
#[derive(Debug)]
pub struct Up {
    servers: Vec<RunningServer>,
    trigger: ShutdownTrigger,
}

/// Binds all six listeners from `config`, then starts the servers.
pub async fn start(config: &Config) -> Result<Up, UpError> {
    let mut listeners = Vec::with_capacity(ServiceKind::ALL.len());
    for service in ServiceKind::ALL {
        let addr = service.listen(config);
        let listener = TcpListener::bind(addr).await.map_err(|source| UpError::Bind { service, addr, source })?;
        let addr = listener.local_addr().map_err(|source| UpError::LocalAddr { service, source })?;
        listeners.push((service, addr, listener));
    }
    let (trigger, signal) = shutdown::channel();
    let servers = listeners
        .into_iter()
        .map(|(service, addr, listener)| {
            let future = service.run(config.clone(), listener, signal.clone().wait());
            RunningServer { service, addr, task: tokio::spawn(future) }
        })
        .collect();
    Ok(Up { servers, trigger })
}

impl Up {
    /// The running servers, in [`ServiceKind::ALL`] order.
    pub fn servers(&self) -> &[RunningServer] {
        &self.servers
    }

    /// The address of `service`.
    pub fn addr(&self, service: ServiceKind) -> Option<SocketAddr> {
        self.servers.iter().find(|s| s.service == service).map(|s| s.addr)
    }

    /// The table `cybo up` prints at start.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "{:<12} {:<22} grpc services", "service", "address");
        for s in &self.servers {
            let _ = writeln!(out, "{:<12} {:<22} {}", s.service.name(), s.addr, s.service.grpc_names().join(", "));
        }
        out
    }

    /// Stops every server (health NOT_SERVING, then a drain bounded by the
    /// drain timeout) and waits for all of them; the first failure is returned
    /// after all have stopped.
    pub async fn shutdown(self) -> Result<(), UpError> {
        self.trigger.fire();
        let mut first_error = None;
        for s in self.servers {
            let result = match s.task.await {
                Ok(Ok(())) => Ok(()),
                Ok(Err(source)) => Err(UpError::Serve { service: s.service, source }),
                Err(source) => Err(UpError::Join { service: s.service, source }),
            };
            if let Err(e) = result {
                tracing::error!(service = s.service.name(), error = %e, "server stopped with an error");
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    }
}
