//! SupervisorService with its logic (issue 5): Evaluate over a stream of
//! workspace states on the paper's appendix subtask, per-session history,
//! Reset, feedback, and INVALID_ARGUMENT naming the field.
//!
//! Declared from `main.rs` as `mod supervisor_eval;`; it needs only
//! `support::{start, assert_invalid, appendix_subtask}` and the proto crates.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::v1 as pb;
use cybo_proto::v1::supervisor_service_client::SupervisorServiceClient;
use tonic::transport::Channel;

fn v3(x: f64, y: f64, z: f64) -> Option<pb::Vec3> {
    Some(pb::Vec3 { x, y, z })
}

fn object(r: &str, min: [f64; 3], max: [f64; 3]) -> pb::ObjectState {
    pb::ObjectState {
        r#ref: r.to_owned(),
        phrase: r.to_owned(),
        category: r.split('_').next().unwrap_or_default().to_owned(),
        centroid: v3((min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0, (min[2] + max[2]) / 2.0),
        extent: v3(max[0] - min[0], max[1] - min[1], max[2] - min[2]),
        aabb: Some(pb::Aabb { min: v3(min[0], min[1], min[2]), max: v3(max[0], max[1], max[2]) }),
        confidence: 0.9,
        visible: true,
        track_id: 1,
        position_sigma: 0.002,
        support_points: 400,
        ..Default::default()
    }
}

/// W_t at `t` seconds: the table (top at 0.75 m) and, when `cup` is set, the
/// cup with its bottom `cup` metres above the table top.
fn workspace(t: f64, cup: Option<f64>) -> pb::WorkspaceState {
    let mut objects = vec![object("table_1", [0.0, -0.6, 0.0], [0.8, 0.6, 0.75])];
    if let Some(dz) = cup {
        objects.push(object("obj_1", [0.3, -0.04, 0.75 + dz], [0.38, 0.04, 0.85 + dz]));
    }
    pb::WorkspaceState { stamp: Some(pb::Stamp { nanos: (t * 1e9) as i64 }), objects, ..Default::default() }
}

fn request(session: &str, subtask: &pb::Subtask, w: pb::WorkspaceState) -> pb::EvaluateRequest {
    pb::EvaluateRequest {
        session_id: session.to_owned(),
        subtask: Some(subtask.clone()),
        workspace: Some(w),
        robot: None,
    }
}

async fn eval(
    client: &mut SupervisorServiceClient<Channel>,
    req: pb::EvaluateRequest,
) -> anyhow::Result<pb::EvaluateResponse> {
    Ok(client.evaluate(req).await?.into_inner())
}

fn status(r: &pb::EvaluateResponse) -> pb::SubtaskStatus {
    r.verdict.as_ref().map(|v| v.status()).unwrap_or_default()
}

#[tokio::test]
async fn appendix_subtask_is_done_after_its_stable_frames() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    // VISIBLE(obj_1) for 3 frames, then SUPPORTED_BY(obj_1, table_1) for 10.
    let subtask = appendix_subtask()?;
    let mut seen = vec![];
    for i in 0..12 {
        let r = eval(&mut client, request("s1", &subtask, workspace(i as f64 * 0.1, Some(0.0)))).await?;
        seen.push(status(&r));
        let v = r.verdict.as_ref().ok_or_else(|| anyhow::anyhow!("verdict"))?;
        assert_eq!(v.subtask_id, 1);
        assert_eq!(v.predicates.len(), 2);
        assert_eq!(v.predicates[0].path, "preconditions[0]");
        assert_eq!(v.predicates[0].kind(), pb::ConditionKind::Precondition);
        assert_eq!(v.predicates[1].path, "success_conditions[0]");
        assert_eq!(v.predicates[1].kind(), pb::ConditionKind::Success);
        assert_eq!(v.predicates[1].unit, "m");
        assert_eq!(v.predicates[1].stable_count, i + 1);
        assert!(v.diagnostics.iter().any(|d| d.name == "success_conditions[0].height_gap"));
        assert!(r.feedback.is_none(), "no feedback while in progress or done");
        assert!(!v.uncertain);
    }
    let done_from = seen.iter().position(|s| *s == pb::SubtaskStatus::Done);
    assert_eq!(done_from, Some(9), "{seen:?}");
    assert!(seen[..9].iter().all(|s| *s == pb::SubtaskStatus::InProgress), "{seen:?}");
    server.stop().await
}

#[tokio::test]
async fn blocked_with_feedback_naming_the_grounded_arguments() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let subtask = appendix_subtask()?;
    let r = eval(&mut client, request("s1", &subtask, workspace(0.0, None))).await?;
    assert_eq!(status(&r), pb::SubtaskStatus::Blocked);
    let f = r.feedback.ok_or_else(|| anyhow::anyhow!("feedback when blocked"))?;
    assert_eq!(f.status(), pb::SubtaskStatus::Blocked);
    assert_eq!(f.subtask.as_ref().map(|s| s.subtask_id), Some(1));
    assert_eq!(f.failing.len(), 1);
    assert_eq!(f.failing[0].path, "preconditions[0]");
    assert_eq!(f.failing[0].args[0].r#ref, "obj_1");
    assert!(f.failing[0].args[0].object.is_none(), "obj_1 is not grounded");
    server.stop().await
}

#[tokio::test]
async fn timeout_is_observation_time_and_fails_with_feedback() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let subtask = appendix_subtask()?; // timeout_sec 30
    let r = eval(&mut client, request("s1", &subtask, workspace(0.0, Some(0.2)))).await?;
    assert_eq!(status(&r), pb::SubtaskStatus::InProgress);
    let r = eval(&mut client, request("s1", &subtask, workspace(30.0, Some(0.2)))).await?;
    assert_eq!(status(&r), pb::SubtaskStatus::InProgress, "at 30 s, not past it");
    let r = eval(&mut client, request("s1", &subtask, workspace(30.1, Some(0.2)))).await?;
    assert_eq!(status(&r), pb::SubtaskStatus::Failed);
    let f = r.feedback.ok_or_else(|| anyhow::anyhow!("feedback when failed"))?;
    assert_eq!(f.failing[0].path, "success_conditions[0]");
    assert_eq!(f.failing[0].args.iter().filter(|a| a.object.is_some()).count(), 2);
    server.stop().await
}

#[tokio::test]
async fn history_is_per_session_and_reset_clears_it() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let subtask = appendix_subtask()?;
    let count = |r: &pb::EvaluateResponse| r.verdict.as_ref().map(|v| v.predicates[1].stable_count).unwrap_or(0);
    for i in 0..4 {
        eval(&mut client, request("a", &subtask, workspace(i as f64 * 0.1, Some(0.0)))).await?;
    }
    let r = eval(&mut client, request("b", &subtask, workspace(0.4, Some(0.0)))).await?;
    assert_eq!(count(&r), 1, "another session starts afresh");
    let r = eval(&mut client, request("a", &subtask, workspace(0.4, Some(0.0)))).await?;
    assert_eq!(count(&r), 5);
    client.reset(pb::ResetSupervisorRequest { session_id: "a".into(), subtask_id: Some(1) }).await?;
    let r = eval(&mut client, request("a", &subtask, workspace(0.5, Some(0.0)))).await?;
    assert_eq!(count(&r), 1, "subtask history reset");
    assert_eq!(r.verdict.as_ref().map(|v| v.elapsed_sec), Some(0.0));
    client.reset(pb::ResetSupervisorRequest { session_id: "a".into(), subtask_id: None }).await?;
    let r = eval(&mut client, request("a", &subtask, workspace(0.2, Some(0.0)))).await?;
    assert_eq!(count(&r), 1, "session reset: earlier stamps are fine again");
    // Resetting what does not exist is fine.
    client.reset(pb::ResetSupervisorRequest { session_id: "nobody".into(), subtask_id: None }).await?;
    assert_invalid(client.reset(pb::ResetSupervisorRequest::default()).await, &["session_id"]);
    server.stop().await
}

#[tokio::test]
async fn bad_input_is_invalid_argument_naming_the_field() -> anyhow::Result<()> {
    let server = start(ServiceKind::Supervisor).await?;
    let mut client = SupervisorServiceClient::new(server.channel.clone());
    let good = appendix_subtask()?;
    let w = || workspace(0.0, Some(0.0));
    type Edit = Box<dyn Fn(&mut pb::EvaluateRequest)>;
    let cases: Vec<(Edit, &str)> = vec![
        (
            Box::new(|r| r.subtask.as_mut().into_iter().for_each(|s| s.preconditions[0].key = "FLYING".into())),
            "preconditions[0].key",
        ),
        (
            Box::new(|r| {
                r.subtask
                    .as_mut()
                    .into_iter()
                    .for_each(|s| s.success_conditions[0].args.retain(|a| a.role != "support"))
            }),
            "success_conditions[0].args.support",
        ),
        (
            Box::new(|r| {
                r.subtask.as_mut().into_iter().for_each(|s| {
                    s.preconditions[0].value =
                        Some(pb::PredicateValue { kind: Some(pb::predicate_value::Kind::StringValue("yes".into())) })
                })
            }),
            "preconditions[0].value",
        ),
        (Box::new(|r| r.session_id.clear()), "session_id"),
        (Box::new(|r| r.workspace = None), "workspace"),
        (
            Box::new(|r| r.workspace.as_mut().into_iter().for_each(|w| w.objects[1].centroid = v3(f64::NAN, 0.0, 0.0))),
            "workspace.objects[1].centroid.x",
        ),
        (
            Box::new(|r| r.workspace.as_mut().into_iter().for_each(|w| w.objects[0].confidence = 1.2)),
            "workspace.objects[0].confidence",
        ),
        (
            Box::new(|r| r.workspace.as_mut().into_iter().for_each(|w| w.objects[1].r#ref = "table_1".into())),
            "workspace.objects[1].ref",
        ),
        (
            Box::new(|r| {
                r.robot = Some(pb::RobotState {
                    hands: vec![pb::HandState {
                        side: 2,
                        closure: -1.0,
                        pose: Some(pb::Pose { position: v3(0.0, 0.0, 0.0), orientation: None }),
                        has_object: false,
                    }],
                    ..Default::default()
                })
            }),
            "robot.hands[0].closure",
        ),
    ];
    for (edit, needle) in cases {
        let mut req = request("s1", &good, w());
        edit(&mut req);
        assert_invalid(client.evaluate(req).await, &[needle]);
    }
    // Observation time never goes back within a subtask.
    eval(&mut client, request("s1", &good, workspace(1.0, Some(0.0)))).await?;
    assert_invalid(client.evaluate(request("s1", &good, workspace(0.5, Some(0.0)))).await, &["workspace.stamp"]);
    server.stop().await
}
