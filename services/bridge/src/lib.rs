//! The bridge service: the only component that touches the body, the
//! embedded simulator (`sim`, the default) or a Unitree G1 (`g1`). Safety
//! limits (joints, velocity, workspace, watchdog, e-stop) live here and no
//! caller can bypass them.
//!
//! This is the skeleton of issue 2: no body is attached yet, so every RPC
//! answers `UNIMPLEMENTED` naming the backend that is missing and the issue
//! that brings it (issue 3 for `sim`, issue 9 for `g1`). `GroundTruth` with
//! the `g1` backend is `FAILED_PRECONDITION`: ground truth exists only in
//! simulation. On shutdown [`run`] first brings the body to a safe state
//! ([`Bridge::safe_stop`]), then stops serving.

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
}

impl ServiceError for BridgeError {
    fn code(&self) -> Code {
        match self {
            Self::SimOnly { .. } => Code::FailedPrecondition,
            Self::NotYet(e) => e.code(),
        }
    }
}

impl From<BridgeError> for Status {
    fn from(e: BridgeError) -> Self {
        cybo_runtime::to_status(&e)
    }
}

/// The bridge's gRPC handler.
#[derive(Debug, Clone, Default)]
pub struct Bridge {
    backend: BridgeBackend,
}

impl Bridge {
    /// A bridge driving the backend of `config.bridge`.
    pub fn new(config: &Config) -> Self {
        Self { backend: config.bridge.backend }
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

    /// Brings the body to a safe state before the server stops. No body is
    /// attached yet (issues 3 and 9 attach them), so there is nothing to stop.
    pub async fn safe_stop(&self) {
        tracing::info!(backend = self.backend.as_str(), "no body attached, nothing to bring to rest");
    }
}

#[tonic::async_trait]
impl BridgeService for Bridge {
    async fn reset(&self, _request: Request<ResetBodyRequest>) -> Result<Response<ResetBodyResponse>, Status> {
        Err(self.missing("BridgeService.Reset").into())
    }

    async fn observe(&self, _request: Request<ObserveRequest>) -> Result<Response<Observation>, Status> {
        Err(self.missing("BridgeService.Observe").into())
    }

    async fn step(&self, _request: Request<StepBodyRequest>) -> Result<Response<StepBodyResponse>, Status> {
        Err(self.missing("BridgeService.Step").into())
    }

    async fn e_stop(&self, _request: Request<EStopRequest>) -> Result<Response<EStopResponse>, Status> {
        Err(self.missing("BridgeService.EStop").into())
    }

    async fn ground_truth(
        &self,
        _request: Request<GroundTruthRequest>,
    ) -> Result<Response<GroundTruthResponse>, Status> {
        match self.backend {
            BridgeBackend::Sim => Err(self.missing("BridgeService.GroundTruth").into()),
            BridgeBackend::G1 => {
                Err(BridgeError::SimOnly { rpc: "BridgeService.GroundTruth", backend: self.backend.as_str() }.into())
            }
        }
    }
}

/// The bridge's tonic service.
pub fn service(config: &Config) -> BridgeServiceServer<Bridge> {
    BridgeServiceServer::new(Bridge::new(config))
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
    let shutdown = async move {
        shutdown.await;
        bridge.safe_stop().await;
    };
    cybo_runtime::serve(listener, routes(&config), SERVICE_NAMES, &options, shutdown).await
}
