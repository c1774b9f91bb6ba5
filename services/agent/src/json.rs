//! The JSON shapes of the HTTP API (documented in `docs/api.md` and the
//! OpenAPI document). Enums travel as their short names (`RUNNING`, `DONE`,
//! `VERDICT`); plans in the paper's JSON format.

use crate::task;
use cybo_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// `POST /v1/tasks` body.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubmitBody {
    /// What the person said.
    pub instruction: String,
    /// The robot (default: `agent.default_robot`).
    #[serde(default)]
    pub robot: Option<String>,
    /// Ablations and simulation settings.
    #[serde(default)]
    pub options: Option<OptionsBody>,
}

/// Task options, as JSON.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptionsBody {
    /// The paper's "W/O supervisor" ablation.
    #[serde(default)]
    pub no_supervisor: bool,
    /// Override every predicate's `stable_frames`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stable_frames: Option<u32>,
    /// Never replan.
    #[serde(default)]
    pub no_replan: bool,
    /// Simulation scene.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// Simulation seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Simulation: pick no scene, reset nothing; the bridge's current scene
    /// runs as it is (not together with `scene` or `seed`).
    #[serde(default)]
    pub keep_scene: bool,
}

impl From<OptionsBody> for pb::TaskOptions {
    fn from(o: OptionsBody) -> Self {
        pb::TaskOptions {
            no_supervisor: o.no_supervisor,
            stable_frames: o.stable_frames,
            no_replan: o.no_replan,
            scene: o.scene,
            seed: o.seed,
            keep_scene: o.keep_scene,
        }
    }
}

impl From<&pb::TaskOptions> for OptionsBody {
    fn from(o: &pb::TaskOptions) -> Self {
        OptionsBody {
            no_supervisor: o.no_supervisor,
            stable_frames: o.stable_frames,
            no_replan: o.no_replan,
            scene: o.scene.clone(),
            seed: o.seed,
            keep_scene: o.keep_scene,
        }
    }
}

/// `GET /v1/tasks` query.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    /// Tasks per page (1..=100).
    #[serde(default)]
    pub page_size: Option<u32>,
    /// `next_page_token` of the previous page.
    #[serde(default)]
    pub page_token: Option<String>,
}

/// `GET /v1/tasks/{id}/events` query.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventsQuery {
    /// Start after this seq (also read from `Last-Event-ID`).
    #[serde(default)]
    pub after_seq: Option<u64>,
}

fn stamp_sec(s: Option<&pb::Stamp>) -> Option<f64> {
    s.map(|s| s.nanos as f64 * 1e-9)
}

/// A plan as the paper's JSON (or `null` if it does not convert).
pub fn plan(p: &pb::Plan) -> Value {
    cybo_model::Plan::try_from(p.clone()).ok().and_then(|p| serde_json::to_value(&p).ok()).unwrap_or(Value::Null)
}

/// A plan revision.
pub fn revision(r: &pb::PlanRevision) -> Value {
    json!({
        "revision": r.revision,
        "reason": r.reason,
        "plan": r.plan.as_ref().map(plan).unwrap_or(Value::Null),
    })
}

/// A subtask's progress.
pub fn subtask(s: &pb::SubtaskProgress) -> Value {
    json!({
        "subtask_id": s.subtask_id,
        "name": s.name,
        "status": task::subtask_status_name(s.status),
        "retries": s.retries,
        "revision": s.revision,
    })
}

fn predicate_key(p: Option<&pb::Predicate>) -> (String, u32) {
    p.map(|p| (p.key.clone(), p.stable_frames)).unwrap_or_default()
}

/// A verdict with its predicate results and diagnostics.
pub fn verdict(v: &pb::Verdict) -> Value {
    let predicates: Vec<Value> = v
        .predicates
        .iter()
        .map(|p| {
            let (key, stable_frames) = predicate_key(p.predicate.as_ref());
            let kind = pb::ConditionKind::try_from(p.kind).unwrap_or(pb::ConditionKind::Unspecified);
            json!({
                "path": p.path,
                "kind": kind.as_str_name().trim_start_matches("CONDITION_KIND_"),
                "key": key,
                "measure": p.measure,
                "unit": p.unit,
                "holds": p.holds,
                "satisfied": p.satisfied,
                "stable_count": p.stable_count,
                "stable_frames": stable_frames,
                "margin": p.margin,
                "uncertain": p.uncertain,
                "detail": p.detail,
            })
        })
        .collect();
    let diagnostics: Vec<Value> =
        v.diagnostics.iter().map(|d| json!({"name": d.name, "value": d.value, "unit": d.unit})).collect();
    json!({
        "subtask_id": v.subtask_id,
        "status": task::subtask_status_name(v.status),
        "uncertain": v.uncertain,
        "reobserve": v.reobserve,
        "reason": v.reason,
        "elapsed_sec": v.elapsed_sec,
        "stamp_sec": stamp_sec(v.stamp.as_ref()),
        "predicates": predicates,
        "diagnostics": diagnostics,
    })
}

/// A task: state, outcome, options, every plan revision, per-subtask
/// progress and the last verdict.
pub fn task(t: &pb::Task) -> Value {
    json!({
        "task_id": t.task_id,
        "instruction": t.instruction,
        "robot": t.robot,
        "state": task::state_name(task::state_of(t)),
        "outcome": t.outcome,
        "created_unix_ms": t.created_unix_ms,
        "updated_unix_ms": t.updated_unix_ms,
        "options": OptionsBody::from(&t.options.clone().unwrap_or_default()),
        "plans": t.plans.iter().map(revision).collect::<Vec<_>>(),
        "subtasks": t.subtasks.iter().map(subtask).collect::<Vec<_>>(),
        "last_verdict": t.last_verdict.as_ref().map(verdict),
    })
}

/// One task event.
pub fn event(e: &pb::TaskEvent) -> Value {
    let state = pb::TaskState::try_from(e.state).unwrap_or(pb::TaskState::Unspecified);
    json!({
        "task_id": e.task_id,
        "seq": e.seq,
        "kind": task::kind_name(e.kind),
        "stamp_sec": stamp_sec(e.stamp.as_ref()),
        "message": e.message,
        "state": if state == pb::TaskState::Unspecified { Value::Null } else { Value::from(task::state_name(state)) },
        "plan": e.plan.as_ref().map(revision),
        "subtask": e.subtask.as_ref().map(subtask),
        "verdict": e.verdict.as_ref().map(verdict),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_json_uses_short_enum_names() {
        let t = pb::Task {
            task_id: "t1".into(),
            state: pb::TaskState::Running as i32,
            subtasks: vec![pb::SubtaskProgress {
                subtask_id: 1,
                status: pb::SubtaskStatus::Done as i32,
                ..Default::default()
            }],
            ..Default::default()
        };
        let v = task(&t);
        assert_eq!(v["state"], "RUNNING");
        assert_eq!(v["subtasks"][0]["status"], "DONE");
        assert_eq!(v["last_verdict"], Value::Null);
        assert_eq!(v["options"]["no_supervisor"], false);
        assert_eq!(v["options"]["keep_scene"], false);
    }

    #[test]
    fn keep_scene_travels_both_ways() -> Result<(), serde_json::Error> {
        let body: SubmitBody = serde_json::from_str(r#"{"instruction":"x","options":{"keep_scene":true}}"#)?;
        let options = pb::TaskOptions::from(body.options.unwrap_or_default());
        assert!(options.keep_scene);
        assert_eq!(options.scene, None);
        let t = pb::Task { options: Some(options), ..Default::default() };
        assert_eq!(task(&t)["options"]["keep_scene"], true);
        // Left out, it is false.
        let body: SubmitBody = serde_json::from_str(r#"{"instruction":"x","options":{}}"#)?;
        assert!(!pb::TaskOptions::from(body.options.unwrap_or_default()).keep_scene);
        Ok(())
    }

    #[test]
    fn submit_body_rejects_unknown_fields() {
        let err = serde_json::from_str::<SubmitBody>(r#"{"instruction":"x","robott":"g1"}"#).err();
        assert!(err.is_some_and(|e| e.to_string().contains("robott")));
    }
}
