//! The gRPC service with VLM verification, against a fake planner on
//! 127.0.0.1:0.

use crate::support::start_with;
use cybo_proto::v1 as pb;
use cybo_proto::v1::planner_service_server::{PlannerService, PlannerServiceServer};
use cybo_proto::v1::supervisor_service_client::SupervisorServiceClient;
use cybo_supervisor::{SupervisorSettings, VlmConfig};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use tokio::net::TcpListener;
use tonic::{Request, Response, Status};

#[derive(Clone)]
struct FakePlanner {
    completed: bool,
    calls: Arc<AtomicU32>,
}

#[tonic::async_trait]
impl PlannerService for FakePlanner {
    async fn plan(&self, _: Request<pb::PlanRequest>) -> Result<Response<pb::PlanResponse>, Status> {
        Err(Status::unimplemented("fake"))
    }
    async fn replan(&self, _: Request<pb::ReplanRequest>) -> Result<Response<pb::ReplanResponse>, Status> {
        Err(Status::unimplemented("fake"))
    }
    async fn verify(&self, r: Request<pb::VerifyRequest>) -> Result<Response<pb::VerifyResponse>, Status> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        let r = r.into_inner();
        assert!(r.subtask.is_some());
        assert!(!r.diagnostics.is_empty());
        Ok(Response::new(pb::VerifyResponse { completed: self.completed, rationale: "looks so".into() }))
    }
}

async fn fake_planner(completed: bool) -> anyhow::Result<(String, Arc<AtomicU32>)> {
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let calls = Arc::new(AtomicU32::new(0));
    let svc = PlannerServiceServer::new(FakePlanner { completed, calls: calls.clone() });
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(svc)
            .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)),
    );
    Ok((format!("http://{addr}"), calls))
}

fn workspace(t: f64, inconsistent: bool) -> pb::WorkspaceState {
    let v3 = |x, y, z| Some(pb::Vec3 { x, y, z });
    let obj = |r: &str, min: [f64; 3], max: [f64; 3]| pb::ObjectState {
        r#ref: r.to_owned(),
        centroid: v3((min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0, (min[2] + max[2]) / 2.0),
        extent: v3(max[0] - min[0], max[1] - min[1], max[2] - min[2]),
        aabb: Some(pb::Aabb { min: v3(min[0], min[1], min[2]), max: v3(max[0], max[1], max[2]) }),
        confidence: 0.9,
        inconsistent,
        visible: true,
        ..Default::default()
    };
    pb::WorkspaceState {
        stamp: Some(pb::Stamp { nanos: (t * 1e9) as i64 }),
        objects: vec![
            obj("table_1", [0.0, -0.6, 0.0], [0.8, 0.6, 0.75]),
            obj("obj_1", [0.3, 0.0, 0.75], [0.38, 0.08, 0.85]),
        ],
        ..Default::default()
    }
}

fn one_frame_subtask() -> anyhow::Result<pb::Subtask> {
    let mut s = crate::support::appendix_subtask()?;
    s.preconditions[0].stable_frames = 1;
    s.success_conditions[0].stable_frames = 1;
    Ok(s)
}

async fn run(completed: bool, inconsistent: bool) -> anyhow::Result<(pb::Verdict, u32)> {
    let (planner, calls) = fake_planner(completed).await?;
    let settings =
        SupervisorSettings { vlm: VlmConfig { enabled: true, planner, timeout_ms: 5_000 }, ..Default::default() };
    let server = start_with(settings).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let req = pb::EvaluateRequest {
        session_id: "v".into(),
        subtask: Some(one_frame_subtask()?),
        workspace: Some(workspace(0.0, inconsistent)),
        robot: None,
    };
    let verdict = client.evaluate(req).await?.into_inner().verdict.ok_or_else(|| anyhow::anyhow!("verdict"))?;
    server.stop().await?;
    Ok((verdict, calls.load(Ordering::SeqCst)))
}

#[tokio::test]
async fn vlm_is_not_asked_when_geometry_is_reliable() -> anyhow::Result<()> {
    let (v, calls) = run(false, false).await?;
    assert_eq!(calls, 0);
    assert_eq!(v.status(), pb::SubtaskStatus::Done, "geometry takes precedence");
    Ok(())
}

#[tokio::test]
async fn vlm_disagreement_asks_for_reobservation() -> anyhow::Result<()> {
    // An inconsistent estimate: uncertain, geometric Done; the VLM says not completed.
    let (v, calls) = run(false, true).await?;
    assert_eq!(calls, 1);
    assert!(v.uncertain && v.reobserve);
    assert_eq!(v.status(), pb::SubtaskStatus::InProgress);
    assert!(v.reason.contains("VLM verification disagrees"), "{}", v.reason);
    assert!(v.diagnostics.iter().any(|d| d.name == "vlm.completed" && d.value == 0.0));
    Ok(())
}

#[tokio::test]
async fn vlm_agreement_never_overrides_uncertainty() -> anyhow::Result<()> {
    let (v, calls) = run(true, true).await?;
    assert_eq!(calls, 1);
    assert_eq!(v.status(), pb::SubtaskStatus::InProgress, "never done while uncertain");
    assert!(!v.reason.contains("disagrees"), "{}", v.reason);
    Ok(())
}

#[tokio::test]
async fn an_unreachable_planner_leaves_the_geometric_verdict() -> anyhow::Result<()> {
    let settings = SupervisorSettings {
        vlm: VlmConfig { enabled: true, planner: "http://127.0.0.1:1".into(), timeout_ms: 500 },
        ..Default::default()
    };
    let server = start_with(settings).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let req = pb::EvaluateRequest {
        session_id: "v".into(),
        subtask: Some(one_frame_subtask()?),
        workspace: Some(workspace(0.0, true)),
        robot: None,
    };
    let v = client.evaluate(req).await?.into_inner().verdict.ok_or_else(|| anyhow::anyhow!("verdict"))?;
    assert!(v.uncertain && v.reobserve);
    assert_eq!(v.status(), pb::SubtaskStatus::InProgress);
    server.stop().await
}
