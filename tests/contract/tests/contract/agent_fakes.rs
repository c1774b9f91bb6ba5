//! Minimal fakes of the five services the agent's loop drives, all on one
//! tonic server on `127.0.0.1:0`, for the agent's contract tests only.
//!
//! [`Mode::Tick`]: the planner returns the appendix plan, the supervisor
//! answers IN_PROGRESS forever and the bridge advances its stamp by each
//! step's `dt`, so a task keeps ticking until it is cancelled.
//! [`Mode::PlannerUnimplemented`]: the planner answers UNIMPLEMENTED, as the
//! real one did before its logic landed, so a task ends FAILED.

use cybo_proto::v1 as pb;
use pb::bridge_service_server::{BridgeService, BridgeServiceServer};
use pb::execution_service_server::{ExecutionService, ExecutionServiceServer};
use pb::grounding_service_server::{GroundingService, GroundingServiceServer};
use pb::planner_service_server::{PlannerService, PlannerServiceServer};
use pb::supervisor_service_server::{SupervisorService, SupervisorServiceServer};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;
use tokio::net::TcpListener;
use tonic::{Request, Response, Status};

/// How the fakes behave.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    Tick,
    PlannerUnimplemented,
}

/// What the fakes saw.
#[derive(Debug, Default)]
pub(crate) struct Seen {
    pub(crate) halts: AtomicU64,
    pub(crate) steps: AtomicU64,
    nanos: AtomicI64,
    /// The scene of every bridge `Reset`, in order.
    resets: Mutex<Vec<String>>,
}

impl Seen {
    /// The scenes the bridge was reset to so far, in order.
    pub(crate) fn resets(&self) -> Vec<String> {
        self.resets.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

#[derive(Debug, Clone)]
struct Fake {
    mode: Mode,
    seen: Arc<Seen>,
    plan: pb::Plan,
}

fn stamp(seen: &Seen) -> Option<pb::Stamp> {
    Some(pb::Stamp { nanos: seen.nanos.load(Ordering::Relaxed) })
}

type R<T> = Result<Response<T>, Status>;

#[tonic::async_trait]
impl PlannerService for Fake {
    async fn plan(&self, _r: Request<pb::PlanRequest>) -> R<pb::PlanResponse> {
        match self.mode {
            Mode::PlannerUnimplemented => {
                Err(Status::unimplemented("fake planner: PlannerService.Plan is not implemented"))
            }
            Mode::Tick => Ok(Response::new(pb::PlanResponse {
                plan: Some(self.plan.clone()),
                backend: "fake".to_owned(),
                attempts: 1,
            })),
        }
    }
    async fn replan(&self, _r: Request<pb::ReplanRequest>) -> R<pb::ReplanResponse> {
        Err(Status::unimplemented("fake planner: no replans"))
    }
    async fn verify(&self, _r: Request<pb::VerifyRequest>) -> R<pb::VerifyResponse> {
        Err(Status::unimplemented("fake planner: no verification"))
    }
}

#[tonic::async_trait]
impl GroundingService for Fake {
    async fn ground(&self, r: Request<pb::GroundRequest>) -> R<pb::GroundResponse> {
        // Every entity is "found" at a fixed place (the target as a handle,
        // every queried entity in the workspace state, so a PLACE finds its
        // destination), and the loop keeps ticking.
        let queries = r.into_inner().queries;
        let centroid = Some(pb::Vec3 { x: 1.0, y: 0.0, z: 0.8 });
        let extent = Some(pb::Vec3 { x: 0.05, y: 0.05, z: 0.1 });
        let target = queries.first().map(|q| pb::TargetHandle {
            r#ref: q.r#ref.clone(),
            centroid,
            extent,
            confidence: 0.9,
            ..Default::default()
        });
        let objects = queries
            .iter()
            .map(|q| pb::ObjectState {
                r#ref: q.r#ref.clone(),
                phrase: q.phrase.clone(),
                centroid,
                extent,
                confidence: 0.9,
                visible: true,
                ..Default::default()
            })
            .collect();
        let workspace = Some(pb::WorkspaceState { objects, ..Default::default() });
        Ok(Response::new(pb::GroundResponse { target, workspace }))
    }
    async fn reset(&self, _r: Request<pb::ResetGroundingRequest>) -> R<pb::ResetGroundingResponse> {
        Ok(Response::new(pb::ResetGroundingResponse::default()))
    }
}

#[tonic::async_trait]
impl SupervisorService for Fake {
    async fn evaluate(&self, r: Request<pb::EvaluateRequest>) -> R<pb::EvaluateResponse> {
        let subtask_id = r.into_inner().subtask.map(|s| s.subtask_id).unwrap_or(0);
        Ok(Response::new(pb::EvaluateResponse {
            verdict: Some(pb::Verdict {
                stamp: stamp(&self.seen),
                subtask_id,
                status: pb::SubtaskStatus::InProgress as i32,
                ..Default::default()
            }),
            feedback: None,
        }))
    }
    async fn reset(&self, _r: Request<pb::ResetSupervisorRequest>) -> R<pb::ResetSupervisorResponse> {
        Ok(Response::new(pb::ResetSupervisorResponse::default()))
    }
}

#[tonic::async_trait]
impl ExecutionService for Fake {
    async fn begin(&self, _r: Request<pb::BeginRequest>) -> R<pb::BeginResponse> {
        Ok(Response::new(pb::BeginResponse::default()))
    }
    async fn step(&self, _r: Request<pb::StepExecutionRequest>) -> R<pb::StepExecutionResponse> {
        Ok(Response::new(pb::StepExecutionResponse { command: Some(pb::BodyCommand::default()), ..Default::default() }))
    }
    async fn halt(&self, _r: Request<pb::HaltRequest>) -> R<pb::HaltResponse> {
        self.seen.halts.fetch_add(1, Ordering::Relaxed);
        Ok(Response::new(pb::HaltResponse::default()))
    }
}

#[tonic::async_trait]
impl BridgeService for Fake {
    async fn reset(&self, r: Request<pb::ResetBodyRequest>) -> R<pb::ResetBodyResponse> {
        self.seen.resets.lock().unwrap_or_else(PoisonError::into_inner).push(r.into_inner().scene);
        Ok(Response::new(pb::ResetBodyResponse::default()))
    }
    async fn observe(&self, _r: Request<pb::ObserveRequest>) -> R<pb::Observation> {
        Ok(Response::new(pb::Observation { stamp: stamp(&self.seen), ..Default::default() }))
    }
    async fn step(&self, r: Request<pb::StepBodyRequest>) -> R<pb::StepBodyResponse> {
        self.seen.steps.fetch_add(1, Ordering::Relaxed);
        let dt = r.into_inner().dt;
        self.seen.nanos.fetch_add((dt * 1e9) as i64, Ordering::Relaxed);
        // Keep the tick rate humane for a 2-core machine.
        tokio::time::sleep(Duration::from_millis(2)).await;
        Ok(Response::new(pb::StepBodyResponse { stamp: stamp(&self.seen), events: vec![] }))
    }
    async fn e_stop(&self, _r: Request<pb::EStopRequest>) -> R<pb::EStopResponse> {
        Ok(Response::new(pb::EStopResponse::default()))
    }
    async fn ground_truth(&self, _r: Request<pb::GroundTruthRequest>) -> R<pb::GroundTruthResponse> {
        Ok(Response::new(pb::GroundTruthResponse::default()))
    }
}

/// The running fakes.
pub(crate) struct Fakes {
    pub(crate) addr: SocketAddr,
    pub(crate) seen: Arc<Seen>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Fakes {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Starts the five fakes on one loopback port.
pub(crate) async fn start(mode: Mode) -> anyhow::Result<Fakes> {
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let seen = Arc::new(Seen::default());
    let fake = Fake { mode, seen: seen.clone(), plan: crate::support::appendix_plan()? };
    let incoming = tonic::transport::server::TcpIncoming::from(listener);
    let server = tonic::transport::Server::builder()
        .add_service(PlannerServiceServer::new(fake.clone()))
        .add_service(GroundingServiceServer::new(fake.clone()))
        .add_service(SupervisorServiceServer::new(fake.clone()))
        .add_service(ExecutionServiceServer::new(fake.clone()))
        .add_service(BridgeServiceServer::new(fake))
        .serve_with_incoming(incoming);
    let task = tokio::spawn(async move {
        let _ = server.await;
    });
    Ok(Fakes { addr, seen, task })
}

/// Points every upstream endpoint of `config` at `addr`.
pub(crate) fn point_at(config: &mut cybo_runtime::Config, addr: SocketAddr) {
    let a = addr.to_string();
    config.agent.planner = a.clone();
    config.agent.grounding = a.clone();
    config.agent.supervisor = a.clone();
    config.agent.execution = a.clone();
    config.agent.bridge = a;
}
