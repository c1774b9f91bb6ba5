//! The bridge service: the only component that touches the body, the
//! embedded simulator (`sim`, the default) or a Unitree G1 (`g1`). Safety
//! limits (joints, velocity, workspace, watchdog, e-stop) live here and no
//! caller can bypass them.
//!
//! Backends:
//! - `sim` ([`sim_backend`]): the embedded simulated body of `cybo-sim`,
//!   lockstep by default (time advances only in `Step`), or real time with a
//!   command watchdog;
//! - `g1` ([`g1`]): a Unitree G1 over DDS (rustdds): `rt/lowstate` in,
//!   `rt/lowcmd` or `rt/arm_sdk` out at 500 Hz through the safety core
//!   [`g1::control`], Unitree's walking through the `sport` RPC, a
//!   [`camera::CameraSource`] for the head camera. `GroundTruth` with `g1`
//!   is `FAILED_PRECONDITION`: ground truth exists only in simulation. If the
//!   backend cannot start (bad `bridge.dds_interface`, ...), every RPC
//!   answers `UNAVAILABLE` with the reason.
//!
//! On shutdown [`run`] first brings the body to a safe state
//! ([`Bridge::safe_stop`]), then stops serving.

pub mod camera;
pub mod g1;
pub mod sim_backend;
pub mod wire;

use cybo_proto::v1::bridge_service_server::{BridgeService, BridgeServiceServer};
use cybo_proto::v1::{
    EStopRequest, EStopResponse, GroundTruthRequest, GroundTruthResponse, Observation, ObserveRequest,
    ResetBodyRequest, ResetBodyResponse, StepBodyRequest, StepBodyResponse,
};
use cybo_runtime::config::BridgeBackend;
use cybo_runtime::inproc::LocalMethods;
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
    /// The real G1 refused the request.
    #[error(transparent)]
    G1(#[from] g1::G1Error),
    /// The `g1` backend could not start.
    #[error("the g1 backend is not running: {0}")]
    G1Down(String),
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
            Self::G1(e) => match e {
                g1::G1Error::Invalid { .. } => Code::InvalidArgument,
                g1::G1Error::NotReady(_) => Code::FailedPrecondition,
                g1::G1Error::Unavailable(_) | g1::G1Error::Dds(_) | g1::G1Error::Camera(_) => Code::Unavailable,
            },
            Self::G1Down(_) => Code::Unavailable,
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
    /// The `g1` backend, or why it did not start.
    g1: Option<Result<g1::G1Backend, String>>,
}

impl Bridge {
    /// A bridge driving the backend of `config.bridge`.
    pub fn new(config: &Config) -> Self {
        let settings = sim_backend::SimSettings {
            realtime: config.bridge.realtime,
            rate_hz: f64::from(config.bridge.rate_hz),
            watchdog: std::time::Duration::from_millis(config.bridge.watchdog_ms),
        };
        let g1 = (config.bridge.backend == BridgeBackend::G1).then(|| {
            start_g1(&config.bridge).map_err(|e| {
                tracing::error!(error = %e, "the g1 backend did not start");
                e.to_string()
            })
        });
        Self { backend: config.bridge.backend, sim: sim_backend::SimBackend::new(settings), g1 }
    }

    /// The `g1` backend (with the `g1` backend configured and started).
    pub fn g1(&self) -> Option<&g1::G1Backend> {
        self.g1.as_ref().and_then(|r| r.as_ref().ok())
    }

    fn g1_or_down(&self) -> Result<&g1::G1Backend, Status> {
        match &self.g1 {
            Some(Ok(b)) => Ok(b),
            Some(Err(reason)) => Err(BridgeError::G1Down(reason.clone()).into()),
            None => Err(BridgeError::G1Down("the bridge was not configured with backend = \"g1\"".to_owned()).into()),
        }
    }

    /// The simulated body (meaningful with the `sim` backend).
    pub fn sim(&self) -> &sim_backend::SimBackend {
        &self.sim
    }

    /// The configured backend.
    pub fn backend(&self) -> BridgeBackend {
        self.backend
    }

    /// Brings the body to a safe state before the server stops: the
    /// simulated body is e-stopped; the G1 is damped, then its loops stop.
    pub async fn safe_stop(&self) {
        match self.backend {
            BridgeBackend::Sim => {
                self.sim.safe_stop();
                tracing::info!(backend = "sim", "body brought to rest");
            }
            BridgeBackend::G1 => {
                if let Some(b) = self.g1().cloned() {
                    let _ = tokio::task::spawn_blocking(move || b.safe_stop()).await;
                    tracing::info!(backend = "g1", "body damped, control loop stopped");
                }
            }
        }
    }
}

fn start_g1(c: &cybo_runtime::config::BridgeConfig) -> Result<g1::G1Backend, BridgeError> {
    use cybo_runtime::config::CameraKind;
    let settings = g1::G1Settings::from_config(c)?;
    let camera: Option<Box<dyn camera::CameraSource>> = match c.camera {
        CameraKind::None => None,
        CameraKind::Replay => {
            if c.camera_replay.trim().is_empty() {
                return Err(g1::G1Error::Invalid {
                    field: "bridge.camera_replay".to_owned(),
                    message: "camera = \"replay\" needs the folder of recorded frames".to_owned(),
                }
                .into());
            }
            Some(Box::new(camera::ReplayCamera::open(&c.camera_replay).map_err(g1::G1Error::from)?))
        }
        #[cfg(feature = "realsense")]
        CameraKind::Realsense => Some(Box::new(camera::realsense::RealsenseCamera::open().map_err(g1::G1Error::from)?)),
        #[cfg(not(feature = "realsense"))]
        CameraKind::Realsense => {
            return Err(g1::G1Error::Invalid {
                field: "bridge.camera".to_owned(),
                message: "\"realsense\" needs the bridge built with `--features realsense` (and librealsense2)"
                    .to_owned(),
            }
            .into());
        }
    };
    Ok(g1::G1Backend::start(settings, camera)?)
}

fn sim_status(e: sim_backend::SimBackendError) -> Status {
    BridgeError::Sim(e).into()
}

fn g1_status(e: g1::G1Error) -> Status {
    BridgeError::G1(e).into()
}

/// Runs a blocking `g1` call off the async runtime.
async fn g1_call<T, F>(b: &g1::G1Backend, f: F) -> Result<Response<T>, Status>
where
    T: Send + 'static,
    F: FnOnce(&g1::G1Backend) -> Result<T, g1::G1Error> + Send + 'static,
{
    let b = b.clone();
    match tokio::task::spawn_blocking(move || f(&b)).await {
        Ok(r) => r.map(Response::new).map_err(g1_status),
        Err(e) => Err(Status::internal(format!("g1 call failed: {e}"))),
    }
}

#[tonic::async_trait]
impl BridgeService for Bridge {
    async fn reset(&self, request: Request<ResetBodyRequest>) -> Result<Response<ResetBodyResponse>, Status> {
        match self.backend {
            BridgeBackend::Sim => self.sim.reset(request.get_ref()).map(Response::new).map_err(sim_status),
            BridgeBackend::G1 => {
                let req = request.into_inner();
                g1_call(self.g1_or_down()?, move |b| b.reset(&req)).await
            }
        }
    }

    async fn observe(&self, request: Request<ObserveRequest>) -> Result<Response<Observation>, Status> {
        match self.backend {
            BridgeBackend::Sim => self.sim.observe(request.get_ref()).map(Response::new).map_err(sim_status),
            BridgeBackend::G1 => {
                let req = request.into_inner();
                g1_call(self.g1_or_down()?, move |b| b.observe(&req)).await
            }
        }
    }

    async fn step(&self, request: Request<StepBodyRequest>) -> Result<Response<StepBodyResponse>, Status> {
        match self.backend {
            BridgeBackend::Sim => self.sim.step(request.get_ref()).map(Response::new).map_err(sim_status),
            BridgeBackend::G1 => {
                let req = request.into_inner();
                g1_call(self.g1_or_down()?, move |b| b.step(&req)).await
            }
        }
    }

    async fn e_stop(&self, request: Request<EStopRequest>) -> Result<Response<EStopResponse>, Status> {
        match self.backend {
            BridgeBackend::Sim => {
                self.sim.estop(&request.get_ref().reason).map(|()| Response::new(EStopResponse {})).map_err(sim_status)
            }
            BridgeBackend::G1 => {
                let reason = request.into_inner().reason;
                g1_call(self.g1_or_down()?, move |b| b.estop(&reason).map(|()| EStopResponse {})).await
            }
        }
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
    let local = moved_methods(&bridge);
    let shutdown = async move {
        shutdown.await;
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        bridge.safe_stop().await;
    };
    cybo_runtime::serve_with_local(listener, routes, local, SERVICE_NAMES, &options, shutdown).await
}

/// In-process callers get `Observe`'s RGB-D frame, and `Step`'s command
/// and events, moved, not encoded ([`cybo_runtime::inproc`]); the answers
/// are [`Bridge`]'s own methods.
fn moved_methods(bridge: &Bridge) -> LocalMethods {
    let (observe, step) = (bridge.clone(), bridge.clone());
    LocalMethods::new()
        .unary(cybo_proto::methods::BRIDGE_OBSERVE, move |r: Request<ObserveRequest>| {
            let b = observe.clone();
            async move { b.observe(r).await }
        })
        .unary(cybo_proto::methods::BRIDGE_STEP, move |r: Request<StepBodyRequest>| {
            let b = step.clone();
            async move { b.step(r).await }
        })
}
