//! The task program: `P = <task_id, I, {τ_i}>` with the paper's subtask tuple
//! `τ_i = <subtask_id, type, target, destination, manipulation, locomotion,
//! preconditions, success_conditions, failure_handlers, timeout_sec, max_retry>`.
//!
//! The JSON form is exactly the paper's (appendix example): field names, the
//! upper-case enum spellings, empty blocks written as `{}`, integral numbers
//! written without a fraction.

use std::fmt;

use indexmap::IndexMap;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::predicate::{Predicate, PredicateKey};

/// A task plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub task_id: String,
    /// The instruction `I`, as the person said it.
    pub command: String,
    pub subtasks: Vec<Subtask>,
}

impl Plan {
    /// The subtask with this id.
    pub fn subtask(&self, id: u32) -> Option<&Subtask> {
        self.subtasks.iter().find(|s| s.subtask_id == id)
    }

    /// The plan as pretty JSON.
    pub fn to_json_pretty(&self) -> String {
        // Serializing these types cannot fail: every map key is a string.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// The subtask family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum SubtaskType {
    Manipulation,
    Locomotion,
    /// Look for an entity (head or body turns) until it is grounded.
    Perception,
}

impl fmt::Display for SubtaskType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SubtaskType::Manipulation => "MANIPULATION",
            SubtaskType::Locomotion => "LOCOMOTION",
            SubtaskType::Perception => "PERCEPTION",
        })
    }
}

/// One subtask `τ_i`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Subtask {
    pub subtask_id: u32,
    #[serde(rename = "type")]
    pub kind: SubtaskType,
    #[serde(default)]
    pub name: String,
    pub target: Target,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub destination: Option<Destination>,
    #[serde(default)]
    pub manipulation: Manipulation,
    #[serde(default)]
    pub locomotion: Locomotion,
    #[serde(default)]
    pub preconditions: Vec<Predicate>,
    #[serde(default)]
    pub success_conditions: Vec<Predicate>,
    #[serde(default)]
    pub failure_handlers: Vec<FailureHandler>,
    /// Observation-time budget, seconds.
    #[serde(serialize_with = "serialize_f64")]
    pub timeout_sec: f64,
    pub max_retry: u32,
}

impl Subtask {
    /// Every predicate of the subtask with its path inside the subtask
    /// (`preconditions[0]`, `success_conditions[1]`).
    pub fn predicates(&self) -> impl Iterator<Item = (String, &Predicate)> {
        let pre = self.preconditions.iter().enumerate().map(|(i, p)| (format!("preconditions[{i}]"), p));
        let post = self.success_conditions.iter().enumerate().map(|(i, p)| (format!("success_conditions[{i}]"), p));
        pre.chain(post)
    }

    /// Every entity reference the subtask mentions: target, destination,
    /// relation references and predicate arguments (the set E_i of §III-B),
    /// without duplicates, in first-mention order. Hands are excluded.
    pub fn entity_refs(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        let mut push = |r: &str| {
            if !r.is_empty() && !crate::predicate::HAND_REFS.contains(&r) && !out.iter().any(|o| o == r) {
                out.push(r.to_owned());
            }
        };
        if let Some(r) = &self.target.r#ref {
            push(r);
        }
        if let Some(r) = self.destination.as_ref().and_then(|d| d.r#ref.as_ref()) {
            push(r);
        }
        for rel in &self.target.relations {
            if let Some(r) = &rel.r#ref {
                push(r);
            }
        }
        for (_, p) in self.predicates() {
            for r in p.args.values() {
                push(r);
            }
        }
        out
    }
}

/// The object to ground: a symbolic handle and a language descriptor.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Target {
    #[serde(rename = "ref", default, skip_serializing_if = "Option::is_none")]
    pub r#ref: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub category: Option<String>,
    #[serde(default)]
    pub attributes: Vec<String>,
    #[serde(default)]
    pub relations: Vec<Relation>,
    pub phrase: String,
}

/// A spatial relation that disambiguates a target ("the cup on the table").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum RelationKind {
    On,
    In,
    Near,
    LeftOf,
    RightOf,
    InFrontOf,
    Behind,
    /// "closest to me": takes no reference entity.
    ClosestToRobot,
}

/// `relation` with its reference entity (a ref, a phrase, or both).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Relation {
    pub relation: RelationKind,
    #[serde(rename = "ref", default, skip_serializing_if = "Option::is_none")]
    pub r#ref: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phrase: Option<String>,
}

/// The goal region or reference object.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Destination {
    pub phrase: String,
    #[serde(rename = "ref", default, skip_serializing_if = "Option::is_none")]
    pub r#ref: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub category: Option<String>,
}

/// Arm selection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Arm {
    Left,
    Right,
    Both,
}

/// Manipulation action primitives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Action {
    Reach,
    Grasp,
    Lift,
    Place,
    Release,
    Handover,
    Retract,
    /// GRASP then LIFT as one subtask.
    Pick,
}

/// The manipulation block; `{}` when the subtask does not manipulate.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Manipulation {
    /// Absent: chosen by reachability.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<Arm>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<Action>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_upper_body_mpc: Option<bool>,
}

impl Manipulation {
    pub fn is_empty(&self) -> bool {
        self.arm.is_none() && self.action.is_none() && self.use_upper_body_mpc.is_none()
    }
}

/// The seven locomotion primitives of §III-E.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Gait {
    Forward,
    Backward,
    Carry,
    Run,
    Side,
    TurnLeft,
    TurnRight,
}

impl Gait {
    /// The gait clips (ids) of the primitive, canonical clip first:
    /// forward {0,1}, backward {2,3}, carry-and-walk {4,5}, run {6,7},
    /// side-walk {8,9}, turn-left {10}, turn-right {11}.
    pub fn clips(self) -> &'static [u32] {
        match self {
            Gait::Forward => &[0, 1],
            Gait::Backward => &[2, 3],
            Gait::Carry => &[4, 5],
            Gait::Run => &[6, 7],
            Gait::Side => &[8, 9],
            Gait::TurnLeft => &[10],
            Gait::TurnRight => &[11],
        }
    }

    /// The primitive a gait clip belongs to.
    pub fn of_clip(gait_id: u32) -> Option<Gait> {
        [Gait::Forward, Gait::Backward, Gait::Carry, Gait::Run, Gait::Side, Gait::TurnLeft, Gait::TurnRight]
            .into_iter()
            .find(|g| g.clips().contains(&gait_id))
    }
}

/// The locomotion block; `{}` when the subtask does not walk.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Locomotion {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gait: Option<Gait>,
    /// A clip of the primitive's group; absent: the canonical clip.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gait_id: Option<u32>,
    /// Stance distance from the target, metres.
    #[serde(default, skip_serializing_if = "Option::is_none", serialize_with = "serialize_opt_f64")]
    pub approach_distance: Option<f64>,
    /// Speed cap, m/s.
    #[serde(default, skip_serializing_if = "Option::is_none", serialize_with = "serialize_opt_f64")]
    pub max_speed: Option<f64>,
}

impl Locomotion {
    pub fn is_empty(&self) -> bool {
        self.gait.is_none() && self.gait_id.is_none() && self.approach_distance.is_none() && self.max_speed.is_none()
    }
}

/// When a failure handler fires.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Trigger {
    Any,
    Blocked,
    Failed,
    Uncertain,
}

/// The recovery operators of §III-D.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum RecoveryAction {
    /// Hold or move the head and wait for a more reliable frame.
    Reobserve,
    /// Reset the entity's track and widen the prompt.
    Reground,
    /// Insert a locomotion subtask to change the stance.
    Reposition,
    /// Adapt primitive parameters from the diagnostics.
    Adapt,
    /// Re-execute the subtask.
    Retry,
    /// Ask the planner for a revised plan.
    Replan,
}

/// A recovery operator bound to a failure type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FailureHandler {
    pub on: Trigger,
    /// Only when this key is among the failing predicates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicate: Option<PredicateKey>,
    pub action: RecoveryAction,
}

/// Writes integral values as integers (`30`, not `30.0`), as the paper does.
pub(crate) fn serialize_number<S: serde::Serializer>(v: f64, s: S) -> Result<S::Ok, S::Error> {
    if v.is_finite() && v.fract() == 0.0 && v.abs() < 9.0e15 { s.serialize_i64(v as i64) } else { s.serialize_f64(v) }
}

fn serialize_f64<S: serde::Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    serialize_number(*v, s)
}

fn serialize_opt_f64<S: serde::Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    match v {
        Some(v) => serialize_number(*v, s),
        None => s.serialize_none(),
    }
}

/// Predicate arguments: a map of role → reference; `null` values are dropped
/// (strict structured output lists every role, unused ones as null).
pub(crate) fn deserialize_args<'de, D: serde::Deserializer<'de>>(d: D) -> Result<IndexMap<String, String>, D::Error> {
    let raw: IndexMap<String, Option<String>> = Deserialize::deserialize(d)?;
    Ok(raw.into_iter().filter_map(|(k, v)| v.map(|v| (k, v))).collect())
}
