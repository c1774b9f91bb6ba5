//! Conversions between the domain plan and its wire form (`cybo_proto::v1`).
//!
//! Proto → domain is where bad input becomes a clear error: every
//! `TryFrom` returns [`ValidationErrors`] with the field path, and the plan
//! and subtask conversions also run validation, so a converted value is
//! always valid.

use cybo_proto::v1 as pb;
use indexmap::IndexMap;

use crate::plan::{
    Action, Arm, Destination, FailureHandler, Gait, Locomotion, Manipulation, Plan, RecoveryAction, Relation,
    RelationKind, Subtask, SubtaskType, Target, Trigger,
};
use crate::predicate::{Op, Predicate, PredicateKey, PredicateValue};
use crate::validate::{ValidationErrors, validate_plan, validate_subtask};

type Res<T> = Result<T, ValidationErrors>;

/// A proto enum field read as its Rust enum; `0` (UNSPECIFIED) and unknown
/// numbers are errors naming the field.
fn enum_field<P: TryFrom<i32>, T>(raw: i32, path: &str, map: impl Fn(P) -> Option<T>) -> Res<T> {
    match P::try_from(raw).ok().and_then(map) {
        Some(v) => Ok(v),
        None if raw == 0 => Err(ValidationErrors::single(path, "must be set")),
        None => Err(ValidationErrors::single(path, format!("unknown enum value {raw}"))),
    }
}

fn opt_enum_field<P: TryFrom<i32>, T>(raw: Option<i32>, path: &str, map: impl Fn(P) -> Option<T>) -> Res<Option<T>> {
    raw.map(|r| enum_field(r, path, map)).transpose()
}

fn subtask_type(p: pb::SubtaskType) -> Option<SubtaskType> {
    match p {
        pb::SubtaskType::Unspecified => None,
        pb::SubtaskType::Manipulation => Some(SubtaskType::Manipulation),
        pb::SubtaskType::Locomotion => Some(SubtaskType::Locomotion),
        pb::SubtaskType::Perception => Some(SubtaskType::Perception),
    }
}

fn subtask_type_pb(t: SubtaskType) -> pb::SubtaskType {
    match t {
        SubtaskType::Manipulation => pb::SubtaskType::Manipulation,
        SubtaskType::Locomotion => pb::SubtaskType::Locomotion,
        SubtaskType::Perception => pb::SubtaskType::Perception,
    }
}

fn relation_kind(p: pb::RelationKind) -> Option<RelationKind> {
    use pb::RelationKind as R;
    Some(match p {
        R::Unspecified => return None,
        R::On => RelationKind::On,
        R::In => RelationKind::In,
        R::Near => RelationKind::Near,
        R::LeftOf => RelationKind::LeftOf,
        R::RightOf => RelationKind::RightOf,
        R::InFrontOf => RelationKind::InFrontOf,
        R::Behind => RelationKind::Behind,
        R::ClosestToRobot => RelationKind::ClosestToRobot,
    })
}

fn relation_kind_pb(k: RelationKind) -> pb::RelationKind {
    use pb::RelationKind as R;
    match k {
        RelationKind::On => R::On,
        RelationKind::In => R::In,
        RelationKind::Near => R::Near,
        RelationKind::LeftOf => R::LeftOf,
        RelationKind::RightOf => R::RightOf,
        RelationKind::InFrontOf => R::InFrontOf,
        RelationKind::Behind => R::Behind,
        RelationKind::ClosestToRobot => R::ClosestToRobot,
    }
}

fn arm(p: pb::Arm) -> Option<Arm> {
    match p {
        pb::Arm::Unspecified => None,
        pb::Arm::Left => Some(Arm::Left),
        pb::Arm::Right => Some(Arm::Right),
        pb::Arm::Both => Some(Arm::Both),
    }
}

fn arm_pb(a: Arm) -> pb::Arm {
    match a {
        Arm::Left => pb::Arm::Left,
        Arm::Right => pb::Arm::Right,
        Arm::Both => pb::Arm::Both,
    }
}

fn action(p: pb::Action) -> Option<Action> {
    use pb::Action as A;
    Some(match p {
        A::Unspecified => return None,
        A::Reach => Action::Reach,
        A::Grasp => Action::Grasp,
        A::Lift => Action::Lift,
        A::Place => Action::Place,
        A::Release => Action::Release,
        A::Handover => Action::Handover,
        A::Retract => Action::Retract,
        A::Pick => Action::Pick,
    })
}

fn action_pb(a: Action) -> pb::Action {
    use pb::Action as A;
    match a {
        Action::Reach => A::Reach,
        Action::Grasp => A::Grasp,
        Action::Lift => A::Lift,
        Action::Place => A::Place,
        Action::Release => A::Release,
        Action::Handover => A::Handover,
        Action::Retract => A::Retract,
        Action::Pick => A::Pick,
    }
}

fn gait(p: pb::Gait) -> Option<Gait> {
    use pb::Gait as G;
    Some(match p {
        G::Unspecified => return None,
        G::Forward => Gait::Forward,
        G::Backward => Gait::Backward,
        G::Carry => Gait::Carry,
        G::Run => Gait::Run,
        G::Side => Gait::Side,
        G::TurnLeft => Gait::TurnLeft,
        G::TurnRight => Gait::TurnRight,
    })
}

fn gait_pb(g: Gait) -> pb::Gait {
    use pb::Gait as G;
    match g {
        Gait::Forward => G::Forward,
        Gait::Backward => G::Backward,
        Gait::Carry => G::Carry,
        Gait::Run => G::Run,
        Gait::Side => G::Side,
        Gait::TurnLeft => G::TurnLeft,
        Gait::TurnRight => G::TurnRight,
    }
}

fn op(p: pb::Op) -> Option<Op> {
    Some(match p {
        pb::Op::Unspecified => return None,
        pb::Op::Eq => Op::Eq,
        pb::Op::Ne => Op::Ne,
        pb::Op::Lt => Op::Lt,
        pb::Op::Le => Op::Le,
        pb::Op::Gt => Op::Gt,
        pb::Op::Ge => Op::Ge,
    })
}

/// The wire enum of an op.
pub fn op_pb(o: Op) -> pb::Op {
    match o {
        Op::Eq => pb::Op::Eq,
        Op::Ne => pb::Op::Ne,
        Op::Lt => pb::Op::Lt,
        Op::Le => pb::Op::Le,
        Op::Gt => pb::Op::Gt,
        Op::Ge => pb::Op::Ge,
    }
}

fn trigger(p: pb::Trigger) -> Option<Trigger> {
    Some(match p {
        pb::Trigger::Unspecified => return None,
        pb::Trigger::Any => Trigger::Any,
        pb::Trigger::Blocked => Trigger::Blocked,
        pb::Trigger::Failed => Trigger::Failed,
        pb::Trigger::Uncertain => Trigger::Uncertain,
    })
}

fn trigger_pb(t: Trigger) -> pb::Trigger {
    match t {
        Trigger::Any => pb::Trigger::Any,
        Trigger::Blocked => pb::Trigger::Blocked,
        Trigger::Failed => pb::Trigger::Failed,
        Trigger::Uncertain => pb::Trigger::Uncertain,
    }
}

fn recovery(p: pb::RecoveryAction) -> Option<RecoveryAction> {
    use pb::RecoveryAction as R;
    Some(match p {
        R::Unspecified => return None,
        R::Reobserve => RecoveryAction::Reobserve,
        R::Reground => RecoveryAction::Reground,
        R::Reposition => RecoveryAction::Reposition,
        R::Adapt => RecoveryAction::Adapt,
        R::Retry => RecoveryAction::Retry,
        R::Replan => RecoveryAction::Replan,
    })
}

fn recovery_pb(r: RecoveryAction) -> pb::RecoveryAction {
    use pb::RecoveryAction as R;
    match r {
        RecoveryAction::Reobserve => R::Reobserve,
        RecoveryAction::Reground => R::Reground,
        RecoveryAction::Reposition => R::Reposition,
        RecoveryAction::Adapt => R::Adapt,
        RecoveryAction::Retry => R::Retry,
        RecoveryAction::Replan => R::Replan,
    }
}

/// Collects errors of independent fields so one conversion reports them all.
struct Collect(ValidationErrors);

impl Collect {
    fn take<T>(&mut self, r: Res<T>) -> Option<T> {
        match r {
            Ok(v) => Some(v),
            Err(e) => {
                self.0.errors.extend(e.errors);
                None
            }
        }
    }
}

fn key_from_pb(raw: &str, path: &str) -> Res<PredicateKey> {
    PredicateKey::parse(raw).ok_or_else(|| {
        let known: Vec<&str> = PredicateKey::all().map(PredicateKey::as_str).collect();
        ValidationErrors::single(path, format!("unknown predicate key `{raw}` (known: {})", known.join(", ")))
    })
}

/// Converts a predicate without validating it against the registry (that is
/// [`validate_subtask`]'s job); `path` is prefixed to every error.
pub fn predicate_from_pb(p: pb::Predicate, path: &str) -> Res<Predicate> {
    let mut c = Collect(ValidationErrors::default());
    let key = c.take(key_from_pb(&p.key, &format!("{path}.key")));
    let op = c.take(enum_field(p.op, &format!("{path}.op"), op));
    let value = c.take(match p.value.and_then(|v| v.kind) {
        Some(pb::predicate_value::Kind::BoolValue(b)) => Ok(PredicateValue::Bool(b)),
        Some(pb::predicate_value::Kind::NumberValue(n)) => Ok(PredicateValue::Number(n)),
        Some(pb::predicate_value::Kind::StringValue(s)) => Ok(PredicateValue::Text(s)),
        None => Err(ValidationErrors::single(format!("{path}.value"), "must be set")),
    });
    let mut args = IndexMap::new();
    for (i, a) in p.args.into_iter().enumerate() {
        if a.role.is_empty() {
            c.0.push(format!("{path}.args[{i}].role"), "must not be empty");
        } else if args.contains_key(&a.role) {
            c.0.push(format!("{path}.args.{}", a.role), "role given twice");
        } else {
            args.insert(a.role, a.r#ref);
        }
    }
    match (key, op, value, c.0.is_empty()) {
        (Some(key), Some(op), Some(value), true) => {
            Ok(Predicate { key, args, op, value, stable_frames: p.stable_frames, categories: p.categories })
        }
        _ => Err(c.0),
    }
}

impl From<&Predicate> for pb::Predicate {
    fn from(p: &Predicate) -> Self {
        pb::Predicate {
            key: p.key.as_str().to_owned(),
            args: p.args.iter().map(|(role, r)| pb::PredicateArg { role: role.clone(), r#ref: r.clone() }).collect(),
            op: op_pb(p.op) as i32,
            value: Some(pb::PredicateValue {
                kind: Some(match &p.value {
                    PredicateValue::Bool(b) => pb::predicate_value::Kind::BoolValue(*b),
                    PredicateValue::Number(n) => pb::predicate_value::Kind::NumberValue(*n),
                    PredicateValue::Text(s) => pb::predicate_value::Kind::StringValue(s.clone()),
                }),
            }),
            stable_frames: p.stable_frames,
            categories: p.categories.clone(),
        }
    }
}

/// Converts a subtask without validating it (the enums and keys must still
/// be known); see the `TryFrom` impls for the validating conversions.
pub fn subtask_from_pb(s: pb::Subtask) -> Res<Subtask> {
    let mut c = Collect(ValidationErrors::default());
    let kind = c.take(enum_field(s.r#type, "type", subtask_type));
    let target = s.target.unwrap_or_default();
    let mut relations = Vec::new();
    for (i, r) in target.relations.into_iter().enumerate() {
        let path = format!("target.relations[{i}].relation");
        if let Some(kind) = c.take(enum_field(r.relation, &path, relation_kind)) {
            relations.push(Relation { relation: kind, r#ref: r.r#ref, phrase: r.phrase });
        }
    }
    let target = Target {
        r#ref: target.r#ref,
        category: target.category,
        attributes: target.attributes,
        relations,
        phrase: target.phrase,
    };
    let destination = s.destination.map(|d| Destination { phrase: d.phrase, r#ref: d.r#ref, category: d.category });
    let m = s.manipulation.unwrap_or_default();
    let manipulation = Manipulation {
        arm: c.take(opt_enum_field(m.arm, "manipulation.arm", arm)).flatten(),
        action: c.take(opt_enum_field(m.action, "manipulation.action", action)).flatten(),
        use_upper_body_mpc: m.use_upper_body_mpc,
    };
    let l = s.locomotion.unwrap_or_default();
    let locomotion = Locomotion {
        gait: c.take(opt_enum_field(l.gait, "locomotion.gait", gait)).flatten(),
        gait_id: l.gait_id,
        approach_distance: l.approach_distance,
        max_speed: l.max_speed,
    };
    let preds = |list: Vec<pb::Predicate>, field: &str, c: &mut Collect| -> Vec<Predicate> {
        list.into_iter()
            .enumerate()
            .filter_map(|(i, p)| c.take(predicate_from_pb(p, &format!("{field}[{i}]"))))
            .collect()
    };
    let preconditions = preds(s.preconditions, "preconditions", &mut c);
    let success_conditions = preds(s.success_conditions, "success_conditions", &mut c);
    let mut failure_handlers = Vec::new();
    for (i, h) in s.failure_handlers.into_iter().enumerate() {
        let base = format!("failure_handlers[{i}]");
        let on = c.take(enum_field(h.on, &format!("{base}.on"), trigger));
        let action = c.take(enum_field(h.action, &format!("{base}.action"), recovery));
        let predicate = match h.predicate {
            None => Some(None),
            Some(k) => c.take(key_from_pb(&k, &format!("{base}.predicate"))).map(Some),
        };
        if let (Some(on), Some(action), Some(predicate)) = (on, action, predicate) {
            failure_handlers.push(FailureHandler { on, predicate, action });
        }
    }
    match kind {
        Some(kind) if c.0.is_empty() => Ok(Subtask {
            subtask_id: s.subtask_id,
            kind,
            name: s.name,
            target,
            destination,
            manipulation,
            locomotion,
            preconditions,
            success_conditions,
            failure_handlers,
            timeout_sec: s.timeout_sec,
            max_retry: s.max_retry,
        }),
        _ => Err(c.0),
    }
}

/// Converts and validates one subtask on its own.
impl TryFrom<pb::Subtask> for Subtask {
    type Error = ValidationErrors;

    fn try_from(s: pb::Subtask) -> Res<Self> {
        let st = subtask_from_pb(s)?;
        validate_subtask(&st)?;
        Ok(st)
    }
}

/// Converts and validates a whole plan.
impl TryFrom<pb::Plan> for Plan {
    type Error = ValidationErrors;

    fn try_from(p: pb::Plan) -> Res<Self> {
        let mut errs = ValidationErrors::default();
        let mut subtasks = Vec::with_capacity(p.subtasks.len());
        for (i, s) in p.subtasks.into_iter().enumerate() {
            match subtask_from_pb(s) {
                Ok(st) => subtasks.push(st),
                Err(e) => errs.errors.extend(e.prefixed(&format!("subtasks[{i}]")).errors),
            }
        }
        if !errs.is_empty() {
            return Err(errs);
        }
        let plan = Plan { task_id: p.task_id, command: p.command, subtasks };
        validate_plan(&plan)?;
        Ok(plan)
    }
}

impl From<&Subtask> for pb::Subtask {
    fn from(s: &Subtask) -> Self {
        pb::Subtask {
            subtask_id: s.subtask_id,
            r#type: subtask_type_pb(s.kind) as i32,
            name: s.name.clone(),
            target: Some(pb::Target {
                r#ref: s.target.r#ref.clone(),
                phrase: s.target.phrase.clone(),
                category: s.target.category.clone(),
                attributes: s.target.attributes.clone(),
                relations: s
                    .target
                    .relations
                    .iter()
                    .map(|r| pb::Relation {
                        relation: relation_kind_pb(r.relation) as i32,
                        r#ref: r.r#ref.clone(),
                        phrase: r.phrase.clone(),
                    })
                    .collect(),
            }),
            destination: s.destination.as_ref().map(|d| pb::Destination {
                phrase: d.phrase.clone(),
                r#ref: d.r#ref.clone(),
                category: d.category.clone(),
            }),
            manipulation: Some(pb::Manipulation {
                arm: s.manipulation.arm.map(|a| arm_pb(a) as i32),
                action: s.manipulation.action.map(|a| action_pb(a) as i32),
                use_upper_body_mpc: s.manipulation.use_upper_body_mpc,
            }),
            locomotion: Some(pb::Locomotion {
                gait: s.locomotion.gait.map(|g| gait_pb(g) as i32),
                gait_id: s.locomotion.gait_id,
                approach_distance: s.locomotion.approach_distance,
                max_speed: s.locomotion.max_speed,
            }),
            preconditions: s.preconditions.iter().map(Into::into).collect(),
            success_conditions: s.success_conditions.iter().map(Into::into).collect(),
            failure_handlers: s
                .failure_handlers
                .iter()
                .map(|h| pb::FailureHandler {
                    on: trigger_pb(h.on) as i32,
                    predicate: h.predicate.map(|k| k.as_str().to_owned()),
                    action: recovery_pb(h.action) as i32,
                })
                .collect(),
            timeout_sec: s.timeout_sec,
            max_retry: s.max_retry,
        }
    }
}

impl From<&Plan> for pb::Plan {
    fn from(p: &Plan) -> Self {
        pb::Plan {
            task_id: p.task_id.clone(),
            command: p.command.clone(),
            subtasks: p.subtasks.iter().map(Into::into).collect(),
        }
    }
}
