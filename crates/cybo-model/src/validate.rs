//! Plan validation. Every error names the field by its path in the plan's
//! JSON, e.g. `subtasks[2].success_conditions[0].args.support`. A plan that
//! fails validation is never executed.
//!
//! Rules (DESIGN.md, "The plan"), with the limits chosen here:
//! - `task_id`, `command`, every `target.phrase` non-empty; at least one subtask;
//! - subtask ids unique;
//! - `timeout_sec` finite and in (0, 3600]; `max_retry` ≤ 10;
//! - MANIPULATION needs `manipulation.action`; PLACE needs a destination;
//! - `locomotion.gait_id` in 0..=11 and inside the group of `locomotion.gait`;
//!   `approach_distance` and `max_speed` finite and positive;
//! - predicates: every required role present, no unknown role, each argument
//!   a ref introduced by a target/destination of this or an earlier subtask, a
//!   groundable name (`<category>_<index>`, e.g. `table_1`), or a hand
//!   (`left_hand`, `right_hand`) for hand roles; `stable_frames` in 1..=1000;
//!   the value's type fits the key (booleans only with `==`/`!=`, numbers
//!   finite); `categories` only on CLEARED;
//! - relations: a reference (ref or phrase) except for CLOSEST_TO_ROBOT, which
//!   takes none.

use std::fmt;

use crate::plan::{Action, Plan, Relation, RelationKind, Subtask, SubtaskType};
use crate::predicate::{HAND_REFS, Op, Predicate, PredicateKey, PredicateValue, RoleKind, ValueKind};

/// Largest accepted `timeout_sec`.
pub const MAX_TIMEOUT_SEC: f64 = 3600.0;
/// Largest accepted `max_retry`.
pub const MAX_RETRY: u32 = 10;
/// Largest accepted `stable_frames`.
pub const MAX_STABLE_FRAMES: u32 = 1000;
/// Prefix of plan-local handles, which must be introduced before use.
pub const LOCAL_REF_PREFIX: &str = "obj_";

/// One validation error: where, and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    pub path: String,
    pub message: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() { f.write_str(&self.message) } else { write!(f, "{}: {}", self.path, self.message) }
    }
}

/// Every error found, in document order.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ValidationErrors {
    pub errors: Vec<FieldError>,
}

impl ValidationErrors {
    pub fn single(path: impl Into<String>, message: impl Into<String>) -> Self {
        ValidationErrors { errors: vec![FieldError { path: path.into(), message: message.into() }] }
    }

    pub fn push(&mut self, path: impl Into<String>, message: impl Into<String>) {
        self.errors.push(FieldError { path: path.into(), message: message.into() });
    }

    pub fn is_empty(&self) -> bool {
        self.errors.is_empty()
    }

    /// The path of the first error.
    pub fn first_path(&self) -> Option<&str> {
        self.errors.first().map(|e| e.path.as_str())
    }

    /// Every error path, in order.
    pub fn paths(&self) -> Vec<&str> {
        self.errors.iter().map(|e| e.path.as_str()).collect()
    }

    /// Prefixes every path (`subtasks[0]` + `.target.phrase`).
    pub fn prefixed(mut self, prefix: &str) -> Self {
        for e in &mut self.errors {
            e.path = if e.path.is_empty() {
                prefix.to_owned()
            } else if e.path.starts_with('[') {
                format!("{prefix}{}", e.path)
            } else {
                format!("{prefix}.{}", e.path)
            };
        }
        self
    }

    fn into_result(self) -> Result<(), ValidationErrors> {
        if self.errors.is_empty() { Ok(()) } else { Err(self) }
    }
}

impl fmt::Display for ValidationErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.errors.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ValidationErrors {}

/// Whether `r` is a groundable name: `<category>_<index>` such as `table_1`
/// or `paper_cup_2`, where the category is lower-case words and is not the
/// plan-local `obj` prefix.
pub fn is_groundable_name(r: &str) -> bool {
    let Some((category, index)) = r.rsplit_once('_') else {
        return false;
    };
    !category.is_empty()
        && category != "obj"
        && category.starts_with(|c: char| c.is_ascii_lowercase())
        && category.chars().all(|c| c.is_ascii_lowercase() || c == '_')
        && !category.ends_with('_')
        && !index.is_empty()
        && index.chars().all(|c| c.is_ascii_digit())
}

/// The category part of a groundable name (`table_1` → `table`).
pub fn groundable_category(r: &str) -> Option<&str> {
    if is_groundable_name(r) { r.rsplit_once('_').map(|(c, _)| c) } else { None }
}

/// Whether `r` is well-formed as a ref: lower-case letters, digits and `_`,
/// starting with a letter.
pub fn is_ref_syntax(r: &str) -> bool {
    r.starts_with(|c: char| c.is_ascii_lowercase())
        && r.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

/// Validates a whole plan.
pub fn validate_plan(plan: &Plan) -> Result<(), ValidationErrors> {
    let mut errs = ValidationErrors::default();
    if plan.task_id.trim().is_empty() {
        errs.push("task_id", "must not be empty");
    }
    if plan.command.trim().is_empty() {
        errs.push("command", "must not be empty");
    }
    if plan.subtasks.is_empty() {
        errs.push("subtasks", "a plan needs at least one subtask");
    }
    let mut introduced: Vec<String> = Vec::new();
    for (i, st) in plan.subtasks.iter().enumerate() {
        let path = format!("subtasks[{i}]");
        if let Some(j) = plan.subtasks[..i].iter().position(|o| o.subtask_id == st.subtask_id) {
            errs.push(format!("{path}.subtask_id"), format!("duplicate id {} (also subtasks[{j}])", st.subtask_id));
        }
        introduced.extend(st.introduced_refs());
        check_subtask(st, Some(&introduced), &path, &mut errs);
    }
    errs.into_result()
}

/// Validates one subtask on its own. References to plan-local handles
/// (`obj_N`) introduced by other subtasks cannot be checked here and are
/// accepted.
pub fn validate_subtask(st: &Subtask) -> Result<(), ValidationErrors> {
    let mut errs = ValidationErrors::default();
    check_subtask(st, None, "", &mut errs);
    errs.into_result()
}

impl Subtask {
    /// Refs this subtask introduces (target and destination).
    pub fn introduced_refs(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(r) = &self.target.r#ref {
            out.push(r.clone());
        }
        if let Some(r) = self.destination.as_ref().and_then(|d| d.r#ref.clone()) {
            out.push(r);
        }
        out
    }
}

fn join(base: &str, field: &str) -> String {
    if base.is_empty() { field.to_owned() } else { format!("{base}.{field}") }
}

fn check_subtask(st: &Subtask, introduced: Option<&[String]>, base: &str, errs: &mut ValidationErrors) {
    if st.target.phrase.trim().is_empty() {
        errs.push(join(base, "target.phrase"), "must not be empty");
    }
    for (field, r) in [
        ("target.ref", st.target.r#ref.as_deref()),
        ("destination.ref", st.destination.as_ref().and_then(|d| d.r#ref.as_deref())),
    ] {
        if let Some(r) = r
            && !is_ref_syntax(r)
        {
            errs.push(
                join(base, field),
                format!("`{r}` is not a valid ref (lower-case letters, digits and _, starting with a letter)"),
            );
        }
    }
    if let Some(d) = &st.destination
        && d.phrase.trim().is_empty()
    {
        errs.push(join(base, "destination.phrase"), "must not be empty");
    }
    for (i, rel) in st.target.relations.iter().enumerate() {
        check_relation(rel, introduced, &join(base, &format!("target.relations[{i}]")), errs);
    }
    if !st.timeout_sec.is_finite() || st.timeout_sec <= 0.0 || st.timeout_sec > MAX_TIMEOUT_SEC {
        errs.push(
            join(base, "timeout_sec"),
            format!("must be a positive number of seconds up to {MAX_TIMEOUT_SEC}, got {}", st.timeout_sec),
        );
    }
    if st.max_retry > MAX_RETRY {
        errs.push(join(base, "max_retry"), format!("at most {MAX_RETRY}, got {}", st.max_retry));
    }
    match st.kind {
        SubtaskType::Manipulation => {
            if st.manipulation.action.is_none() {
                errs.push(join(base, "manipulation.action"), "required for a MANIPULATION subtask");
            }
            if st.manipulation.action == Some(Action::Place) && st.destination.is_none() {
                errs.push(join(base, "destination"), "required for a PLACE action");
            }
        }
        SubtaskType::Locomotion | SubtaskType::Perception => {}
    }
    let loco = &st.locomotion;
    if let Some(id) = loco.gait_id {
        match crate::plan::Gait::of_clip(id) {
            None => errs.push(join(base, "locomotion.gait_id"), format!("unknown gait id {id} (0..=11)")),
            Some(g) => {
                if let Some(want) = loco.gait
                    && want != g
                {
                    errs.push(
                        join(base, "locomotion.gait_id"),
                        format!("gait id {id} belongs to {g:?}, not to the gait {want:?}"),
                    );
                }
            }
        }
    }
    for (field, v) in [("approach_distance", loco.approach_distance), ("max_speed", loco.max_speed)] {
        if let Some(v) = v
            && (!v.is_finite() || v <= 0.0)
        {
            errs.push(join(base, &format!("locomotion.{field}")), format!("must be positive, got {v}"));
        }
    }
    for (path, p) in st.predicates() {
        check_predicate(p, introduced, &join(base, &path), errs);
    }
}

fn check_ref(r: &str, kind: RoleKind, introduced: Option<&[String]>, path: &str, errs: &mut ValidationErrors) {
    match kind {
        RoleKind::Hand => {
            if !HAND_REFS.contains(&r) {
                errs.push(path, format!("`{r}` is not a hand (left_hand, right_hand)"));
            }
        }
        RoleKind::Entity => {
            if HAND_REFS.contains(&r) {
                errs.push(path, format!("`{r}` is a hand, not an entity"));
                return;
            }
            let known = match introduced {
                Some(list) => list.iter().any(|x| x == r),
                // Alone, a subtask may use handles introduced elsewhere.
                None => r.starts_with(LOCAL_REF_PREFIX) && is_ref_syntax(r),
            };
            if !known && !is_groundable_name(r) {
                errs.push(
                    path,
                    format!(
                        "`{r}` is neither a ref introduced by a target or destination nor a groundable reference like `table_1`"
                    ),
                );
            }
        }
    }
}

fn check_relation(rel: &Relation, introduced: Option<&[String]>, path: &str, errs: &mut ValidationErrors) {
    let has_ref = rel.r#ref.is_some() || rel.phrase.as_deref().is_some_and(|p| !p.trim().is_empty());
    if rel.relation == RelationKind::ClosestToRobot {
        if rel.r#ref.is_some() || rel.phrase.is_some() {
            errs.push(path, "CLOSEST_TO_ROBOT takes no reference");
        }
    } else if !has_ref {
        errs.push(path, "needs a reference: a ref, a phrase, or both");
    }
    if let Some(r) = &rel.r#ref {
        check_ref(r, RoleKind::Entity, introduced, &format!("{path}.ref"), errs);
    }
}

fn check_predicate(p: &Predicate, introduced: Option<&[String]>, path: &str, errs: &mut ValidationErrors) {
    let spec = p.key.spec();
    for role in spec.roles {
        if role.required && p.arg(role.name).is_none() {
            errs.push(format!("{path}.args.{}", role.name), format!("{} needs the role `{}`", p.key, role.name));
        }
    }
    for (name, r) in &p.args {
        let arg_path = format!("{path}.args.{name}");
        match spec.roles.iter().find(|s| s.name == name) {
            None => {
                let roles: Vec<&str> = spec.roles.iter().map(|s| s.name).collect();
                let list = if roles.is_empty() { "none".to_owned() } else { roles.join(", ") };
                errs.push(arg_path, format!("{} takes no role `{name}` (roles: {list})", p.key));
            }
            Some(role) => check_ref(r, role.kind, introduced, &arg_path, errs),
        }
    }
    if p.stable_frames < 1 || p.stable_frames > MAX_STABLE_FRAMES {
        errs.push(
            format!("{path}.stable_frames"),
            format!("must be in 1..={MAX_STABLE_FRAMES}, got {}", p.stable_frames),
        );
    }
    let value_path = format!("{path}.value");
    match (&p.value, spec.value) {
        (PredicateValue::Bool(_), ValueKind::Bool | ValueKind::BoolOrNumber) => {
            if !matches!(p.op, Op::Eq | Op::Ne) {
                errs.push(format!("{path}.op"), format!("`{}` does not compare booleans (use == or !=)", p.op));
            }
        }
        (PredicateValue::Number(n), ValueKind::Number | ValueKind::BoolOrNumber) => {
            if !n.is_finite() {
                errs.push(value_path, format!("must be a finite number, got {n}"));
            }
        }
        (v, kind) => {
            errs.push(value_path, format!("a {} does not fit {} (it takes {})", v.type_name(), p.key, kind.describe()))
        }
    }
    if !p.categories.is_empty() && p.key != PredicateKey::Cleared {
        errs.push(format!("{path}.categories"), format!("only CLEARED takes categories, not {}", p.key));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groundable_names() {
        for ok in ["table_1", "paper_cup_2", "person_10", "desk_0"] {
            assert!(is_groundable_name(ok), "{ok}");
        }
        for bad in ["obj_1", "table", "_1", "Table_1", "table_", "table_x", "cup__1", "1_2", ""] {
            assert!(!is_groundable_name(bad), "{bad}");
        }
        assert_eq!(groundable_category("paper_cup_2"), Some("paper_cup"));
    }

    #[test]
    fn prefixing_paths() {
        let e = ValidationErrors::single("args.object", "x").prefixed("subtasks[1].preconditions[0]");
        assert_eq!(e.first_path(), Some("subtasks[1].preconditions[0].args.object"));
    }
}
