//! The prompts of the VLM backends: a system prompt with the schema, the
//! predicate catalogue and a worked example; user messages with the
//! instruction, the scene summary, the plan and the feedback record.

use cybo_model::Plan;
use cybo_proto::v1 as pb;

use crate::rules;
use crate::scene::{Entity, Scene};

/// The scene of the worked example.
pub fn example_scene() -> Scene {
    let e = |r: &str, c: &str, p: &str, s: Option<&str>, container: bool| Entity {
        r#ref: r.into(),
        category: c.into(),
        phrases: vec![p.into()],
        support: s.map(str::to_owned),
        container,
        size: None,
    };
    Scene {
        entities: vec![
            e("desk_1", "desk", "desk", None, false),
            e("cup_1", "cup", "cup", Some("desk_1"), false),
            e("basket_1", "basket", "basket", Some("desk_1"), true),
        ],
    }
}

/// The instruction of the worked example.
pub const EXAMPLE_INSTRUCTION: &str = "Help me tidy up the desk.";

/// The worked example, compact JSON (built by the rule planner, so it
/// always validates).
pub fn example_plan() -> String {
    rules::compile(EXAMPLE_INSTRUCTION, &example_scene(), "6e0d3831")
        .ok()
        .and_then(|p| serde_json::to_string(&p).ok())
        .unwrap_or_default()
}

/// The system prompt for planning and replanning.
pub fn system_plan(schema: &serde_json::Value) -> String {
    format!(
        "You are the task planner of a humanoid robot (Unitree G1, two 7-DoF arms, a head RGB-D camera). \
Compile the person's instruction into a task program: one JSON object with task_id, command and subtasks. \
Answer with that JSON object only.\n\n\
Rules:\n\
- Subtask types: MANIPULATION (manipulation.action one of REACH, GRASP, LIFT, PLACE, RELEASE, HANDOVER, RETRACT, PICK; PLACE needs a destination), \
LOCOMOTION (locomotion.gait one of FORWARD, BACKWARD, CARRY, RUN, SIDE, TURN_LEFT, TURN_RIGHT; CARRY while holding; approach_distance in metres), \
PERCEPTION (look for an entity until it is grounded).\n\
- Put a LOCOMOTION subtask before any manipulation of something out of the arm's reach.\n\
- References: a plan-local handle obj_N must be introduced as a target.ref or destination.ref before a predicate uses it; \
a groundable name <category>_<index> (table_1, desk_1, person_1) or a ref from the scene list may be used directly; hands are left_hand and right_hand.\n\
- Every subtask has preconditions and success_conditions: predicates {{key, args{{role: ref}}, op, value, stable_frames}} with keys from the catalogue below; \
booleans only with == or !=; stable_frames is how many consecutive frames must hold (3 for preconditions, 5 to 10 for success).\n\
- failure_handlers: {{on: ANY|BLOCKED|FAILED|UNCERTAIN, predicate: key or null, action: REOBSERVE|REGROUND|REPOSITION|ADAPT|RETRY|REPLAN}}; timeout_sec in (0, 3600]; max_retry at most 10.\n\
- Subtask ids are unique integers; subtasks run in the order listed.\n\n\
Predicate catalogue (key(roles) value; phi = measure [unit]; default threshold):\n{}\n\
JSON Schema of the answer:\n{}\n\n\
Worked example. Instruction: {EXAMPLE_INSTRUCTION:?} with the scene desk_1 (desk), cup_1 (cup) on desk_1, basket_1 (basket, container) on desk_1. Plan:\n{}\n",
        cybo_model::predicate::catalogue(),
        schema,
        example_plan()
    )
}

/// The scene summary as lines for a prompt.
pub fn scene_lines(scene: &Scene) -> String {
    if scene.entities.is_empty() {
        return "(no entities known yet)\n".to_owned();
    }
    let mut out = String::new();
    for e in &scene.entities {
        out.push_str(&format!("- {}: {}", e.r#ref, e.category));
        if !e.phrases.is_empty() {
            out.push_str(&format!(" ({})", e.phrases.join(", ")));
        }
        if let Some(s) = &e.support {
            out.push_str(&format!(" on {s}"));
        }
        if e.container {
            out.push_str(" [container]");
        }
        out.push('\n');
    }
    out
}

/// The user message for Plan.
pub fn user_plan(instruction: &str, scene: &Scene, task_id: &str) -> String {
    format!("Instruction: {instruction:?}\ntask_id: {task_id:?}\nEntities known so far:\n{}", scene_lines(scene))
}

/// The feedback record F_t in words.
pub fn feedback_text(f: &pb::Feedback) -> String {
    let status = pb::SubtaskStatus::try_from(f.status).map(|s| s.as_str_name()).unwrap_or("SUBTASK_STATUS_UNSPECIFIED");
    let mut out = String::new();
    if let Some(st) = &f.subtask {
        out.push_str(&format!("subtask: {} ({})\n", st.subtask_id, st.name));
    }
    out.push_str(&format!(
        "status: {}\nuncertain: {}\nretries spent: {}\n",
        status.trim_start_matches("SUBTASK_STATUS_"),
        f.uncertain,
        f.retries
    ));
    out.push_str("failing predicates:\n");
    if f.failing.is_empty() {
        out.push_str("- none\n");
    }
    for p in &f.failing {
        let key = p.predicate.as_ref().map(|p| p.key.as_str()).unwrap_or("?");
        let args: Vec<String> = p.args.iter().map(|a| format!("{}={}", a.role, a.r#ref)).collect();
        out.push_str(&format!("- {} {}({})", p.path, key, args.join(", ")));
        if let Some(m) = p.measure {
            out.push_str(&format!(" measure={m}"));
        }
        if let Some(m) = p.margin {
            out.push_str(&format!(" margin={m}"));
        }
        out.push('\n');
    }
    out.push_str("diagnostics:\n");
    if f.diagnostics.is_empty() {
        out.push_str("- none\n");
    }
    for d in &f.diagnostics {
        out.push_str(&format!("- {} = {} {}\n", d.name, d.value, d.unit));
    }
    out
}

/// The user message for Replan.
pub fn user_replan(plan: &Plan, feedback: &pb::Feedback, completed: &[u32], scene: &Scene) -> String {
    format!(
        "Revise this plan after a failure. Keep the completed subtasks ({completed:?}) exactly as they are, \
keep every existing ref meaning the same entity, and fix or replace the remaining subtasks.\n\
Current plan:\n{}\n\nFeedback record:\n{}\nEntities known so far:\n{}",
        serde_json::to_string(plan).unwrap_or_default(),
        feedback_text(feedback),
        scene_lines(scene)
    )
}

/// The system prompt for Verify.
pub const SYSTEM_VERIFY: &str = "You check whether a humanoid robot has completed one subtask. \
Look at the image and the geometric diagnostics, and answer with one JSON object \
{\"completed\": true|false, \"rationale\": \"one sentence\"}.";

/// The user message for Verify.
pub fn user_verify(subtask: &cybo_model::Subtask, diagnostics: &[pb::Diagnostic]) -> String {
    let mut d = String::new();
    for x in diagnostics {
        d.push_str(&format!("- {} = {} {}\n", x.name, x.value, x.unit));
    }
    if d.is_empty() {
        d.push_str("- none\n");
    }
    format!("Subtask:\n{}\nDiagnostics:\n{d}", serde_json::to_string(subtask).unwrap_or_default())
}

/// The schema of a Verify answer (strict form).
pub fn verify_schema() -> serde_json::Value {
    serde_json::json!({
        "type": "object",
        "properties": {
            "completed": {"type": "boolean"},
            "rationale": {"type": "string"}
        },
        "required": ["completed", "rationale"],
        "additionalProperties": false
    })
}
