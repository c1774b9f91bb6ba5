//! Cybo-Waiter's domain types.
//!
//! - [`plan`]: the task program of the paper (`Plan`, `Subtask`, ...), whose
//!   JSON is exactly the paper's format;
//! - [`predicate`]: predicates and the registry of keys (measure, unit,
//!   threshold, roles, value types);
//! - [`validate`]: plan validation with a field path in every error;
//! - [`schema`]: the JSON Schema for LLM structured output;
//! - [`convert`]: `TryFrom` conversions from the wire types (`cybo-proto`),
//!   which validate, and `From` conversions back.

pub mod convert;
pub mod plan;
pub mod predicate;
pub mod schema;
pub mod validate;
pub mod verdict;
pub mod workspace;

pub use plan::{
    Action, Arm, Destination, FailureHandler, Gait, Locomotion, Manipulation, Plan, RecoveryAction, Relation,
    RelationKind, Subtask, SubtaskType, Target, Trigger,
};
pub use predicate::{KeySpec, Op, Predicate, PredicateKey, PredicateValue, REGISTRY, RoleKind, RoleSpec, ValueKind};
pub use schema::{plan_json_schema, plan_json_schema_strict};
pub use validate::{FieldError, ValidationErrors, validate_plan, validate_subtask};
pub use verdict::{
    ConditionKind, Diagnostic, FailingPredicate, Feedback, GroundedArg, PredicateResult, SubtaskStatus, Verdict,
};
pub use workspace::{
    Aabb, EffectorState, HandSide, MaskRef, Obb, ObjectState, PairRelation, Pose, Quat, Stamp, Vec3, WorkspaceState,
    same_phrase,
};

/// Parses a plan from JSON and validates it. Syntax and type errors name
/// their JSON path (`subtasks[0].preconditions[0].op`); then every
/// validation error is reported.
pub fn parse_plan_json(json: &str) -> Result<Plan, ValidationErrors> {
    let plan = parse_plan_json_unchecked(json)?;
    validate_plan(&plan)?;
    Ok(plan)
}

/// Parses a plan from JSON without validating it.
pub fn parse_plan_json_unchecked(json: &str) -> Result<Plan, ValidationErrors> {
    let de = &mut serde_json::Deserializer::from_str(json);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let path = if path == "." { String::new() } else { path };
        ValidationErrors::single(path, e.into_inner().to_string())
    })
}
