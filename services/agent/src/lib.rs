//! The agent service: the closed loop of one task at a time per robot
//! ([`episode`]), the public Agent API — gRPC `cybo.v1.AgentService`
//! ([`grpc`]) and HTTP/JSON with an SSE event stream ([`http`]) — and the
//! SQLite task store ([`store`]).
//!
//! - [`runner`]: one active task per robot; every event stored before it is
//!   published; cancel, shutdown (INTERRUPTED) and resume;
//! - [`scene_pick`]: the built-in simulation scene that fits an instruction
//!   (a task without `options.scene` on the simulated body; `cybo run`);
//! - [`task`]: the reducer that folds events into the task record;
//! - [`record`]: the JSONL episode record per task, and its replay;
//! - [`auth`]: bearer tokens with `read` and `command` scopes;
//! - [`error`]: the one error enum, mapped to gRPC codes, HTTP statuses and
//!   RFC 9457 problem details.
//!
//! [`run`] serves both APIs: gRPC on the given listener, HTTP on
//! `agent.http_listen`; [`run_with`] takes both listeners (`cybo up`, tests).

pub mod auth;
pub mod episode;
pub mod error;
pub mod grpc;
pub mod http;
pub mod json;
pub mod record;
pub mod runner;
pub mod scene_pick;
pub mod store;
pub mod task;

pub use error::{AgentError, Problem};

use cybo_proto::v1::agent_service_server::AgentServiceServer;
use cybo_runtime::shutdown;
use cybo_runtime::{Config, ServeError, ServeOptions};
use std::future::Future;
use std::sync::Arc;
use tokio::net::TcpListener;
use tonic::service::Routes;

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::AGENT];

/// Why the agent could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The task store could not be opened or recovered.
    #[error("task store {path}: {source}")]
    Store {
        /// Its path.
        path: String,
        /// What failed.
        source: AgentError,
    },
    /// The API would be open beyond loopback.
    #[error("{0}")]
    Exposed(String),
    /// A listener could not be bound or has no address.
    #[error("http listener {addr}: {source}")]
    Listen {
        /// The address.
        addr: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The gRPC server failed.
    #[error(transparent)]
    Grpc(#[from] ServeError),
    /// The HTTP server failed.
    #[error("http server: {0}")]
    Http(#[source] std::io::Error),
}

/// Opens the store named by `config.agent.store` and builds the manager
/// (marking tasks a previous run left running as INTERRUPTED).
pub fn manager(config: &Config) -> Result<Arc<runner::Manager>, RunError> {
    let path = config.agent.store.clone();
    let store_err = |source| RunError::Store { path: path.clone(), source };
    let store = store::Store::open(&config.agent.store).map_err(store_err)?;
    runner::Manager::new(&config.agent, config.bridge.backend, store).map_err(store_err)
}

/// The agent's gRPC routes over `manager` (health and reflection are added by the serve helper).
pub fn routes(config: &Config, manager: Arc<runner::Manager>) -> Routes {
    let auth = auth::Auth::new(&config.agent.tokens);
    Routes::new(AgentServiceServer::new(grpc::Agent::new(manager, auth)))
}

/// Serves the agent: gRPC on `listener`, HTTP on `config.agent.http_listen`,
/// until `shutdown` resolves.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let addr = config.agent.http_listen;
    let http = TcpListener::bind(addr).await.map_err(ServeError::Listener)?;
    run_with(config, listener, Some(http), shutdown).await.map_err(|e| match e {
        RunError::Grpc(e) => e,
        other => ServeError::Listener(std::io::Error::other(other.to_string())),
    })
}

/// Serves the agent on the given listeners (no HTTP API when `http` is
/// `None`) until `shutdown` resolves. Then: new tasks are refused, running
/// ones stop (body halted, INTERRUPTED), and both servers drain within
/// `server.drain_timeout_ms`.
pub async fn run_with<F>(
    config: Config,
    grpc: TcpListener,
    http: Option<TcpListener>,
    shutdown: F,
) -> Result<(), RunError>
where
    F: Future<Output = ()> + Send,
{
    let auth = auth::Auth::new(&config.agent.tokens);
    let local = |l: &TcpListener| l.local_addr().map_err(|source| RunError::Listen { addr: "?".to_owned(), source });
    let mut addrs = vec![local(&grpc)?];
    if let Some(h) = &http {
        addrs.push(local(h)?);
    }
    auth::check_exposure(&auth, &addrs).map_err(RunError::Exposed)?;
    let manager = manager(&config)?;
    let options = ServeOptions::from(&config.server);

    let (stopped_tx, stopped) = shutdown::channel();
    let http_task = http.map(|listener| {
        let router = http::router(manager.clone(), auth.clone(), config.agent.max_body_bytes);
        let options = options.clone();
        let signal = stopped.clone();
        tokio::spawn(async move { http::serve(listener, router, &options, signal.wait()).await })
    });
    let grpc_server =
        cybo_runtime::serve(grpc, routes(&config, manager.clone()), SERVICE_NAMES, &options, stopped.wait());
    let drain = options.drain_timeout;
    let stop = async move {
        shutdown.await;
        // Tasks first: their streams end, so the servers can drain.
        manager.shutdown(drain).await;
        stopped_tx.fire();
    };
    let (grpc_result, ()) = tokio::join!(grpc_server, stop);
    if let Some(task) = http_task {
        match tokio::time::timeout(drain, task).await {
            Ok(Ok(result)) => result.map_err(RunError::Http)?,
            Ok(Err(join)) => return Err(RunError::Http(std::io::Error::other(join.to_string()))),
            Err(_) => tracing::warn!("http drain timeout elapsed, abandoning open connections"),
        }
    }
    grpc_result?;
    Ok(())
}
