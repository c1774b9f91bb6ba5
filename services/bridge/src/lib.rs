//! The bridge service: the only component that touches the body, the
//! embedded simulator (`sim`, the default) or a Unitree G1 (`g1`). Safety
//! limits (joints, velocity, workspace, watchdog, e-stop) live here and no
//! caller can bypass them.
//!
//! Backends:
//! - `sim` ([`sim_backend`]): the embedded simulated body of `cybo-sim`,
//!   lockstep by default (time advances only in `Step`), or real time with a
//!   command watchdog;
//! - `g1`: a Unitree G1 over DDS — not built yet (issue 9): its RPCs answer
//!   `UNIMPLEMENTED` saying so. `GroundTruth` with `g1` is
//!   `FAILED_PRECONDITION`: ground truth exists only in simulation.
//!
//! On shutdown [`run`] first brings the body to a safe state
//! ([`Bridge::safe_stop`]), then stops serving.

pub mod sim_backend;

use cybo_proto::v1::bridge_service_server::{BridgeService, BridgeServiceServer};
use cybo_proto::v1::{
    EStopRequest, EStopResponse, GroundTruthRequest, GroundTruthResponse, Observation, ObserveRequest,
    ResetBodyRequest, ResetBodyResponse, StepBodyRequest, StepBodyResponse,
};
use cybo_runtime::config::BridgeBackend;
use cybo_runtime::{Config, NotYet, ServeError, ServeOptions, ServiceError};
use std::future::Future;
use tokio::net::TcpListener;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status};

/// The gRPC services this server hosts.
pub const SERVICE_NAMES: &[&str] = &[cybo_proto::names::BRIDGE];

/// The bridge's one error type.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A simulation-only RPC on a real body.
    #[error("{rpc} exists only with the `sim` backend; this bridge runs `{backend}`")]
    SimOnly {
        /// The RPC.
        rpc: &'static str,
        /// The configured backend.
        backend: &'static str,
    },
    /// The backend arrives with a later issue.
    #[error(transparent)]
    NotYet(#[from] NotYet),
    /// The simulated body refused the request.
    #[error(transparent)]
    Sim(#[from] sim_backend::SimBackendError),
}

impl ServiceError for BridgeError {
    fn code(&self) -> Code {
        match self {
            Self::SimOnly { .. } => Code::FailedPrecondition,
            Self::NotYet(e) => e.code(),
            Self::Sim(e) => match e {
                sim_backend::SimBackendError::NotReset => Code::FailedPrecondition,
                sim_backend::SimBackendError::Invalid { .. }
                | sim_backend::SimBackendError::Scene(_)
                | sim_backend::SimBackendError::Sim(_) => Code::InvalidArgument,
            },
        }
    }
}

impl From<BridgeError> for Status {
    fn from(e: BridgeError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// The bridge's gRPC handler.
#[derive(Debug, Clone)]
pub struct Bridge {
    backend: BridgeBackend,
    sim: sim_backend::SimBackend,
}

impl Bridge {
    /// A bridge driving the backend of `config.bridge`.
    pub fn new(config: &Config) -> Self {
        let settings = sim_backend::SimSettings {
            realtime: config.bridge.realtime,
            rate_hz: f64::from(config.bridge.rate_hz),
            watchdog: std::time::Duration::from_millis(config.bridge.watchdog_ms),
        };
        Self { backend: config.bridge.backend, sim: sim_backend::SimBackend::new(settings) }
    }

    /// The simulated body (meaningful with the `sim` backend).
    pub fn sim(&self) -> &sim_backend::SimBackend {
        &self.sim
    }

    /// The configured backend.
    pub fn backend(&self) -> BridgeBackend {
        self.backend
    }

    fn missing(&self, rpc: &'static str) -> BridgeError {
        let (missing, issue) = match self.backend {
            BridgeBackend::Sim => (
                "the `sim` backend (the simulated body of cybo-sim: scenes, physics, RGB-D rendering, ground truth)",
                3,
            ),
            BridgeBackend::G1 => ("the `g1` backend (a Unitree G1 over DDS with its safety limits and watchdog)", 9),
        };
        BridgeError::NotYet(NotYet { rpc, missing, issue })
    }

    /// Brings the body to a safe state before the server stops: the
    /// simulated body is e-stopped (no real body is attached before issue 9).
    pub async fn safe_stop(&self) {
        match self.backend {
            BridgeBackend::Sim => {
                self.sim.safe_stop();
                tracing::info!(backend = "sim", "body brought to rest");
            }
            BridgeBackend::G1 => tracing::info!(backend = "g1", "no body attached, nothing to bring to rest"),
        }
    }

    fn sim_only(&self, rpc: &'static str) -> Result<&sim_backend::SimBackend, Status> {
        match self.backend {
            BridgeBackend::Sim => Ok(&self.sim),
            BridgeBackend::G1 => Err(self.missing(rpc).into()),
        }
    }
}

fn sim_status(e: sim_backend::SimBackendError) -> Status {
    BridgeError::Sim(e).into()
}

#[tonic::async_trait]
impl BridgeService for Bridge {
    async fn reset(&self, request: Request<ResetBodyRequest>) -> Result<Response<ResetBodyResponse>, Status> {
        let sim = self.sim_only("BridgeService.Reset")?;
        sim.reset(request.get_ref()).map(Response::new).map_err(sim_status)
    }

    async fn observe(&self, request: Request<ObserveRequest>) -> Result<Response<Observation>, Status> {
        let sim = self.sim_only("BridgeService.Observe")?;
        sim.observe(request.get_ref()).map(Response::new).map_err(sim_status)
    }

    async fn step(&self, request: Request<StepBodyRequest>) -> Result<Response<StepBodyResponse>, Status> {
        let sim = self.sim_only("BridgeService.Step")?;
        sim.step(request.get_ref()).map(Response::new).map_err(sim_status)
    }

    async fn e_stop(&self, request: Request<EStopRequest>) -> Result<Response<EStopResponse>, Status> {
        let sim = self.sim_only("BridgeService.EStop")?;
        sim.estop(&request.get_ref().reason).map(|()| Response::new(EStopResponse {})).map_err(sim_status)
    }

    async fn ground_truth(
        &self,
        _request: Request<GroundTruthRequest>,
    ) -> Result<Response<GroundTruthResponse>, Status> {
        match self.backend {
            BridgeBackend::Sim => self.sim.ground_truth().map(Response::new).map_err(sim_status),
            BridgeBackend::G1 => {
                Err(BridgeError::SimOnly { rpc: "BridgeService.GroundTruth", backend: self.backend.as_str() }.into())
            }
        }
    }
}

/// Largest message the bridge sends or accepts (RGB-D frames are several MiB).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// The bridge's tonic service around `bridge`.
pub fn service_for(bridge: Bridge) -> BridgeServiceServer<Bridge> {
    BridgeServiceServer::new(bridge)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// The bridge's tonic service.
pub fn service(config: &Config) -> BridgeServiceServer<Bridge> {
    service_for(Bridge::new(config))
}

/// Everything this server routes (health and reflection are added by [`run`]).
pub fn routes(config: &Config) -> Routes {
    Routes::new(service(config))
}

/// Serves the bridge on `listener` until `shutdown` resolves; then brings the
/// body to a safe state and drains within `config.server.drain_timeout_ms`.
pub async fn run<F>(config: Config, listener: TcpListener, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let options = ServeOptions::from(&config.server);
    let bridge = Bridge::new(&config);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    if config.bridge.backend == BridgeBackend::Sim && config.bridge.realtime {
        tokio::spawn(bridge.sim().clone().realtime_loop(stop.clone()));
    }
    let routes = Routes::new(service_for(bridge.clone()));
    let shutdown = async move {
        shutdown.await;
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        bridge.safe_stop().await;
    };
    cybo_runtime::serve(listener, routes, SERVICE_NAMES, &options, shutdown).await
}
