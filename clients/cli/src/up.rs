//! `cybo up`'s in-process starter: all six services in one process, each a
//! real gRPC server on its own loopback port, plus the agent's HTTP/JSON API.
//!
//! [`start`] binds every listener first (so a busy port fails before anything
//! runs, and clients may connect as soon as it returns), points the agent at
//! the five other services' *bound* addresses (listen addresses may be port
//! 0), then spawns the servers and waits until each has registered for
//! in-process callers (`cybo_runtime::inproc`; unless `server.in_process` is
//! off). [`Up::shutdown`] fires one shutdown for all
//! of them; each drains within `server.drain_timeout_ms`, so the whole stop
//! is bounded by it.

use crate::services::ServiceKind;
use cybo_runtime::shutdown::{self, ShutdownTrigger};
use cybo_runtime::{Config, ServeError};
use std::fmt::Write as _;
use std::net::SocketAddr;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// How long [`start`] waits for a spawned server to register for in-process
/// callers.
const REGISTER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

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
    /// The agent failed to start or stopped with an error.
    #[error("agent failed: {source}")]
    Agent {
        /// Its error.
        source: cybo_agent::RunError,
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
    task: JoinHandle<Result<(), UpError>>,
}

/// The six running servers.
#[derive(Debug)]
pub struct Up {
    servers: Vec<RunningServer>,
    http_addr: SocketAddr,
    trigger: ShutdownTrigger,
}

/// Binds all six listeners (and the agent's HTTP listener) from `config`,
/// then starts the servers.
pub async fn start(config: &Config) -> Result<Up, UpError> {
    let mut listeners = Vec::with_capacity(ServiceKind::ALL.len());
    for service in ServiceKind::ALL {
        let addr = service.listen(config);
        let listener = TcpListener::bind(addr).await.map_err(|source| UpError::Bind { service, addr, source })?;
        let addr = listener.local_addr().map_err(|source| UpError::LocalAddr { service, source })?;
        listeners.push((service, addr, listener));
    }
    let http_addr = config.agent.http_listen;
    let http = TcpListener::bind(http_addr).await.map_err(|source| UpError::Bind {
        service: ServiceKind::Agent,
        addr: http_addr,
        source,
    })?;
    let http_addr = http.local_addr().map_err(|source| UpError::LocalAddr { service: ServiceKind::Agent, source })?;

    // The agent drives the other five at the addresses they actually got.
    let mut agent_config = config.clone();
    let bound = |kind: ServiceKind| listeners.iter().find(|(s, _, _)| *s == kind).map(|(_, a, _)| a.to_string());
    let upstream = [
        (ServiceKind::Planner, &mut agent_config.agent.planner),
        (ServiceKind::Grounding, &mut agent_config.agent.grounding),
        (ServiceKind::Supervisor, &mut agent_config.agent.supervisor),
        (ServiceKind::Execution, &mut agent_config.agent.execution),
        (ServiceKind::Bridge, &mut agent_config.agent.bridge),
    ];
    for (kind, endpoint) in upstream {
        if let Some(addr) = bound(kind) {
            *endpoint = addr;
        }
    }

    let (trigger, signal) = shutdown::channel();
    let mut http = Some(http);
    let servers = listeners
        .into_iter()
        .map(|(service, addr, listener)| {
            let task = if service == ServiceKind::Agent {
                let future = cybo_agent::run_with(agent_config.clone(), listener, http.take(), signal.clone().wait());
                tokio::spawn(async move { future.await.map_err(|source| UpError::Agent { source }) })
            } else {
                let future = service.run(config.clone(), listener, signal.clone().wait());
                tokio::spawn(async move { future.await.map_err(|source| UpError::Serve { service, source }) })
            };
            RunningServer { service, addr, task }
        })
        .collect::<Vec<_>>();
    // In-process callers (the agent's loop, `cybo run`, `cybo bench`) find a
    // server once its serve future has registered it: wait for that, so they
    // never fall back to TCP for a server that is merely not polled yet. A
    // server that ended (failed to start) is not waited for.
    if config.server.in_process {
        for s in &servers {
            let ended = async {
                while !s.task.is_finished() {
                    tokio::time::sleep(std::time::Duration::from_millis(5)).await;
                }
            };
            let gave_up = async {
                tokio::select! {
                    () = ended => {}
                    () = tokio::time::sleep(REGISTER_TIMEOUT) => {}
                }
            };
            if !cybo_runtime::inproc::registered(s.addr, gave_up).await {
                tracing::warn!(service = s.service.name(), addr = %s.addr, "not registered in process; callers use TCP");
            }
        }
    }
    Ok(Up { servers, http_addr, trigger })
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

    /// The address of the agent's HTTP/JSON API.
    pub fn http_addr(&self) -> SocketAddr {
        self.http_addr
    }

    /// The table `cybo up` prints at start.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "{:<12} {:<22} grpc services", "service", "address");
        for s in &self.servers {
            let _ = writeln!(out, "{:<12} {:<22} {}", s.service.name(), s.addr, s.service.grpc_names().join(", "));
        }
        let _ = writeln!(
            out,
            "{:<12} {:<22} HTTP/JSON Agent API: http://{}/v1/tasks",
            "agent-http", self.http_addr, self.http_addr
        );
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
                Ok(result) => result,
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
