//! PlannerService with its logic (issue 6), through the wire contract: the
//! real server (`cybo_planner::run`, rules backend) on `127.0.0.1:0`.
//!
//! Self-contained (needs `cybo-planner`, `cybo-proto`, `cybo-model`,
//! `cybo-runtime`, `tonic`, `tokio`, `anyhow`), so both `tests/contract`
//! and the planner's own test binary include it.

use cybo_proto::v1 as pb;
use cybo_proto::v1::planner_service_client::PlannerServiceClient;
use cybo_runtime::shutdown;
use tonic::Code;
use tonic::transport::Channel;

async fn planner_server() -> anyhow::Result<(PlannerServiceClient<Channel>, shutdown::ShutdownTrigger)> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let mut config = cybo_runtime::Config::default();
    config.server.drain_timeout_ms = 200;
    let (trigger, signal) = shutdown::channel();
    tokio::spawn(cybo_planner::run(config, listener, signal.wait()));
    let channel = Channel::from_shared(format!("http://{addr}"))?.connect().await?;
    Ok((PlannerServiceClient::new(channel), trigger))
}

fn entity(r: &str, category: &str, support: Option<&str>, container: bool) -> pb::SceneEntity {
    pb::SceneEntity {
        r#ref: r.to_owned(),
        category: category.to_owned(),
        phrases: vec![category.to_owned()],
        support: support.map(str::to_owned),
        container,
        size: None,
    }
}

fn desk_scene() -> pb::SceneSummary {
    pb::SceneSummary {
        entities: vec![
            entity("desk_1", "desk", None, false),
            entity("cup_1", "cup", Some("desk_1"), false),
            entity("pen_1", "pen", Some("desk_1"), false),
            entity("basket_1", "basket", Some("desk_1"), true),
        ],
    }
}

#[tokio::test]
async fn plan_answers_a_validated_rules_plan() -> anyhow::Result<()> {
    let (mut client, stop) = planner_server().await?;
    let request = pb::PlanRequest {
        instruction: "Help me tidy up the desk.".to_owned(),
        scene: Some(desk_scene()),
        task_id: "t-1".to_owned(),
        image: None,
    };
    let response = client.plan(request).await?.into_inner();
    assert_eq!(response.backend, "rules");
    assert_eq!(response.attempts, 1);
    let plan = cybo_model::Plan::try_from(response.plan.ok_or_else(|| anyhow::anyhow!("no plan"))?)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    assert_eq!(plan.task_id, "t-1");
    assert_eq!(plan.command, "Help me tidy up the desk.");
    let placed: Vec<_> =
        plan.subtasks.iter().filter(|s| s.manipulation.action == Some(cybo_model::Action::Place)).collect();
    assert_eq!(placed.len(), 2, "one PLACE per clutter object");
    stop.fire();
    Ok(())
}

#[tokio::test]
async fn plan_rejects_what_the_rules_cannot_compile() -> anyhow::Result<()> {
    let (mut client, stop) = planner_server().await?;
    let bad = pb::PlanRequest { instruction: "dance the tango".to_owned(), ..Default::default() };
    let status = client.plan(bad).await.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("It supports"), "{}", status.message());
    let empty = pb::PlanRequest { instruction: "tidy up the desk".to_owned(), ..Default::default() };
    let status = client.plan(empty).await.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert_eq!(status.code(), Code::FailedPrecondition);
    let missing = pb::PlanRequest::default();
    let status = client.plan(missing).await.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert_eq!(status.code(), Code::InvalidArgument);
    let mut scene = desk_scene();
    scene.entities[3].size = Some(pb::Vec3 { x: 0.26, y: f64::NAN, z: 0.12 });
    let bad_size =
        pb::PlanRequest { instruction: "tidy up the desk".to_owned(), scene: Some(scene), ..Default::default() };
    let status = client.plan(bad_size).await.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("scene.entities[3].size.y"), "{}", status.message());
    stop.fire();
    Ok(())
}

#[tokio::test]
async fn replan_keeps_completed_subtasks_and_verify_needs_a_vlm() -> anyhow::Result<()> {
    let (mut client, stop) = planner_server().await?;
    let request =
        pb::PlanRequest { instruction: "tidy up the desk".to_owned(), scene: Some(desk_scene()), ..Default::default() };
    let plan = client.plan(request).await?.into_inner().plan.ok_or_else(|| anyhow::anyhow!("no plan"))?;
    // Subtask 1 (approach) done; subtask 2 (pick the cup) blocked out of reach.
    let failing = plan.subtasks[1].clone();
    let reachable = failing.preconditions.iter().find(|p| p.key == "REACHABLE").cloned();
    let feedback = pb::Feedback {
        subtask: Some(failing.clone()),
        status: pb::SubtaskStatus::Blocked as i32,
        failing: vec![pb::FailingPredicate {
            path: "preconditions[1]".to_owned(),
            predicate: reachable,
            args: vec![],
            measure: Some(0.8),
            margin: Some(-0.25),
        }],
        ..Default::default()
    };
    let replan = pb::ReplanRequest {
        plan: Some(plan.clone()),
        feedback: Some(feedback),
        completed_subtask_ids: vec![plan.subtasks[0].subtask_id],
        scene: Some(desk_scene()),
        image: None,
    };
    let r = client.replan(replan).await?.into_inner();
    let new = r.plan.ok_or_else(|| anyhow::anyhow!("no plan"))?;
    assert_eq!(new.subtasks[0], plan.subtasks[0], "completed subtask unchanged");
    assert_eq!(new.subtasks[1].r#type, pb::SubtaskType::Locomotion as i32, "reposition inserted");
    assert_eq!(new.subtasks[2].subtask_id, failing.subtask_id, "the blocked subtask is retried under its id");
    assert!(r.rationale.contains("reach"), "{}", r.rationale);
    cybo_model::Plan::try_from(new).map_err(|e| anyhow::anyhow!("{e}"))?;

    let verify = pb::VerifyRequest { subtask: Some(failing), image: None, diagnostics: vec![] };
    let status = client.verify(verify).await.err().ok_or_else(|| anyhow::anyhow!("expected an error"))?;
    assert_eq!(status.code(), Code::Unavailable);
    assert!(status.message().contains("VLM"), "{}", status.message());
    stop.fire();
    Ok(())
}
