//! Subtask templates of the rule planner: one function per subtask kind,
//! each with its preconditions, success conditions (with `stable_frames`),
//! failure handlers, `timeout_sec` and `max_retry`. The table in
//! `docs/planner.md` documents every number here; change both together.
//!
//! | kind | timeout_sec | max_retry | stable_frames (pre / success) |
//! |---|---|---|---|
//! | PERCEPTION find | 20 | 2 | 1 / 3 |
//! | PERCEPTION check cleared | 15 | 1 | 1 / 10 |
//! | LOCOMOTION approach (FORWARD 0.5 m/s, CARRY 0.3 m/s) | 60 | 2 | 1–3 / 5 |
//! | MANIPULATION PICK | 30 | 2 | 3 / 5 |
//! | MANIPULATION GRASP | 25 | 2 | 3 / 5 |
//! | MANIPULATION PLACE | 30 | 2 | 3 / 10 |
//! | MANIPULATION HANDOVER | 45 | 1 | 3 / 10 |

use cybo_model::{
    Action, Arm, Destination, FailureHandler, Gait, Locomotion, Manipulation, Op, Predicate, PredicateKey,
    PredicateValue, RecoveryAction, Relation, RelationKind, Subtask, SubtaskType, Target, Trigger,
};

use crate::scene::{Entity, Scene, usable_ref};

/// Stance distance from an object or a support, metres.
pub const APPROACH_OBJECT_M: f64 = 0.45;
/// Stance distance from a person for a hand-over, metres.
pub const APPROACH_PERSON_M: f64 = 0.8;
/// Walking speed cap with free hands, m/s.
pub const SPEED_FREE: f64 = 0.5;
/// Walking speed cap while carrying, m/s.
pub const SPEED_CARRY: f64 = 0.3;
/// Shoulder-to-centroid distance that counts as standing at a support
/// (a table or desk is far larger than an arm's reach), metres.
pub const AT_SUPPORT_M: f64 = 1.0;
/// Lift height that counts as picked up, metres.
pub const LIFT_M: f64 = 0.05;

/// Categories that must stay upright when placed on a support.
const KEEP_UPRIGHT: &[&str] = &["bottle", "cup", "coffee", "can", "glass", "mug", "vase", "jar", "juice"];

/// A hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hand {
    Right,
    Left,
}

impl Hand {
    pub fn r#ref(self) -> &'static str {
        match self {
            Hand::Right => "right_hand",
            Hand::Left => "left_hand",
        }
    }

    pub fn arm(self) -> Arm {
        match self {
            Hand::Right => Arm::Right,
            Hand::Left => Arm::Left,
        }
    }
}

/// An object the program manipulates.
#[derive(Debug, Clone, PartialEq)]
pub struct Obj {
    pub r#ref: String,
    pub phrase: String,
    pub category: Option<String>,
    pub attributes: Vec<String>,
    pub relations: Vec<Relation>,
    /// The ref of what it rests on.
    pub support: Option<String>,
    /// Known in the scene summary (no search needed).
    pub known: bool,
    /// Where the robot stands to reach it, when not its support (an object
    /// in a tray stands where the tray stands).
    pub stance: Option<String>,
}

impl Obj {
    /// A scene entity, by its ref.
    pub fn known(e: &Entity, scene: &Scene) -> Obj {
        let mut relations = Vec::new();
        let support = e.support.clone().filter(|s| usable_ref(s));
        if let Some(s) = &support {
            let phrase = scene.get(s).map_or_else(|| s.clone(), Entity::phrase);
            relations.push(Relation { relation: RelationKind::On, r#ref: Some(s.clone()), phrase: Some(phrase) });
        }
        Obj {
            r#ref: e.r#ref.clone(),
            phrase: e.phrase(),
            category: Some(e.category.clone()),
            attributes: Vec::new(),
            relations,
            support,
            known: true,
            stance: None,
        }
    }

    /// An object not (uniquely) known: a plan-local handle.
    pub fn unknown(r#ref: String, phrase: String, category: Option<String>, attributes: Vec<String>) -> Obj {
        Obj { r#ref, phrase, category, attributes, relations: Vec::new(), support: None, known: false, stance: None }
    }

    /// Where the robot stands to reach it: its support, else itself.
    pub fn location(&self) -> String {
        self.stance.clone().or_else(|| self.support.clone()).unwrap_or_else(|| self.r#ref.clone())
    }

    /// The target block where it still rests (with relations).
    pub fn target(&self) -> Target {
        Target {
            r#ref: Some(self.r#ref.clone()),
            category: self.category.clone(),
            attributes: self.attributes.clone(),
            relations: self.relations.clone(),
            phrase: self.phrase.clone(),
        }
    }

    /// The target block once it is in a hand (relations no longer hold).
    pub fn held_target(&self) -> Target {
        Target { relations: Vec::new(), ..self.target() }
    }

    fn keep_upright(&self) -> bool {
        self.category.as_deref().is_some_and(|c| KEEP_UPRIGHT.contains(&c))
    }
}

/// A destination: a support, a container or a person.
#[derive(Debug, Clone, PartialEq)]
pub struct Place {
    pub r#ref: String,
    pub phrase: String,
    pub category: String,
    pub container: bool,
    /// What the destination itself rests on (a tray on the desk).
    pub support: Option<String>,
}

impl Place {
    pub fn known(e: &Entity) -> Place {
        Place {
            r#ref: e.r#ref.clone(),
            phrase: e.phrase(),
            category: e.category.clone(),
            container: e.container,
            support: e.support.clone().filter(|s| usable_ref(s)),
        }
    }

    /// Where the robot stands to reach it.
    pub fn location(&self) -> String {
        self.support.clone().unwrap_or_else(|| self.r#ref.clone())
    }

    pub fn as_obj(&self) -> Obj {
        Obj {
            r#ref: self.r#ref.clone(),
            phrase: self.phrase.clone(),
            category: Some(self.category.clone()),
            attributes: Vec::new(),
            relations: Vec::new(),
            support: None,
            known: true,
            stance: None,
        }
    }

    fn target(&self) -> Target {
        Target {
            r#ref: Some(self.r#ref.clone()),
            category: Some(self.category.clone()),
            attributes: Vec::new(),
            relations: Vec::new(),
            phrase: self.phrase.clone(),
        }
    }

    fn destination(&self) -> Destination {
        Destination {
            phrase: self.phrase.clone(),
            r#ref: Some(self.r#ref.clone()),
            category: Some(self.category.clone()),
        }
    }
}

/// A relation to a place.
pub fn relation(kind: RelationKind, place: &Place) -> Relation {
    Relation { relation: kind, r#ref: Some(place.r#ref.clone()), phrase: Some(place.phrase.clone()) }
}

fn args(pairs: &[(&str, &str)]) -> indexmap::IndexMap<String, String> {
    pairs.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect()
}

fn is_true(key: PredicateKey, a: &[(&str, &str)], stable_frames: u32) -> Predicate {
    Predicate {
        key,
        args: args(a),
        op: Op::Eq,
        value: PredicateValue::Bool(true),
        stable_frames,
        categories: Vec::new(),
    }
}

fn at_most(key: PredicateKey, a: &[(&str, &str)], v: f64, stable_frames: u32) -> Predicate {
    Predicate {
        key,
        args: args(a),
        op: Op::Le,
        value: PredicateValue::Number(v),
        stable_frames,
        categories: Vec::new(),
    }
}

fn at_least(key: PredicateKey, a: &[(&str, &str)], v: f64, stable_frames: u32) -> Predicate {
    Predicate {
        key,
        args: args(a),
        op: Op::Ge,
        value: PredicateValue::Number(v),
        stable_frames,
        categories: Vec::new(),
    }
}

fn on(trigger: Trigger, predicate: Option<PredicateKey>, action: RecoveryAction) -> FailureHandler {
    FailureHandler { on: trigger, predicate, action }
}

/// `snake_case` of a phrase, for subtask names.
pub fn snake(s: &str) -> String {
    let s: String = s.to_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
    s.split('_').filter(|p| !p.is_empty()).collect::<Vec<_>>().join("_")
}

fn subtask(kind: SubtaskType, name: String, target: Target, timeout_sec: f64, max_retry: u32) -> Subtask {
    Subtask {
        subtask_id: 0,
        kind,
        name,
        target,
        destination: None,
        manipulation: Manipulation::default(),
        locomotion: Locomotion::default(),
        preconditions: Vec::new(),
        success_conditions: Vec::new(),
        failure_handlers: Vec::new(),
        timeout_sec,
        max_retry,
    }
}

fn balanced() -> Predicate {
    is_true(PredicateKey::Balanced, &[], 1)
}

/// PERCEPTION: look (head, then body turns) until the entity is grounded.
pub fn find(obj: &Obj) -> Subtask {
    let mut st = subtask(SubtaskType::Perception, format!("find_{}", snake(&obj.phrase)), obj.target(), 20.0, 2);
    st.preconditions = vec![balanced()];
    st.success_conditions = vec![is_true(PredicateKey::Visible, &[("object", &obj.r#ref)], 3)];
    st.failure_handlers = vec![
        on(Trigger::Uncertain, None, RecoveryAction::Reobserve),
        on(Trigger::Failed, Some(PredicateKey::Visible), RecoveryAction::Reposition),
        on(Trigger::Failed, None, RecoveryAction::Replan),
    ];
    st
}

/// PERCEPTION: confirm a support holds no more of the tidied categories.
pub fn check_cleared(support: &Place, categories: &[String]) -> Subtask {
    let mut st = subtask(
        SubtaskType::Perception,
        format!("check_{}_cleared", snake(&support.phrase)),
        support.target(),
        15.0,
        1,
    );
    st.preconditions = vec![balanced()];
    let mut cleared = is_true(PredicateKey::Cleared, &[("support", &support.r#ref)], 10);
    cleared.categories = categories.to_vec();
    st.success_conditions = vec![cleared];
    st.failure_handlers = vec![
        on(Trigger::Uncertain, None, RecoveryAction::Reobserve),
        on(Trigger::Failed, Some(PredicateKey::Cleared), RecoveryAction::Replan),
    ];
    st
}

fn locomotion(carrying: bool, distance: f64) -> Locomotion {
    Locomotion {
        gait: Some(if carrying { Gait::Carry } else { Gait::Forward }),
        gait_id: None,
        approach_distance: Some(distance),
        max_speed: Some(if carrying { SPEED_CARRY } else { SPEED_FREE }),
    }
}

fn approach_pre(carrying: Option<&(Obj, Hand)>) -> Vec<Predicate> {
    let mut pre = vec![balanced()];
    if let Some((o, h)) = carrying {
        pre.push(is_true(PredicateKey::Holding, &[("object", &o.r#ref), ("hand", h.r#ref())], 3));
    }
    pre
}

fn approach_handlers(carrying: bool) -> Vec<FailureHandler> {
    let mut h = vec![on(Trigger::Uncertain, None, RecoveryAction::Reobserve)];
    if carrying {
        h.push(on(Trigger::Blocked, Some(PredicateKey::Holding), RecoveryAction::Replan));
    }
    h.push(on(Trigger::Failed, None, RecoveryAction::Retry));
    h
}

/// LOCOMOTION: walk until the object is within the arm's reach.
pub fn approach_object(obj: &Obj, carrying: Option<&(Obj, Hand)>) -> Subtask {
    let mut st = subtask(SubtaskType::Locomotion, format!("approach_{}", snake(&obj.phrase)), obj.target(), 60.0, 2);
    st.locomotion = locomotion(carrying.is_some(), APPROACH_OBJECT_M);
    st.preconditions = approach_pre(carrying);
    st.success_conditions = vec![is_true(PredicateKey::Reachable, &[("object", &obj.r#ref)], 5)];
    st.failure_handlers = approach_handlers(carrying.is_some());
    st
}

/// LOCOMOTION: walk up to a support or container.
pub fn approach_place(place: &Place, carrying: Option<&(Obj, Hand)>) -> Subtask {
    let mut st =
        subtask(SubtaskType::Locomotion, format!("approach_{}", snake(&place.phrase)), place.target(), 60.0, 2);
    st.locomotion = locomotion(carrying.is_some(), APPROACH_OBJECT_M);
    st.preconditions = approach_pre(carrying);
    st.success_conditions = vec![if place.container {
        is_true(PredicateKey::Reachable, &[("object", &place.r#ref)], 5)
    } else {
        at_most(PredicateKey::Reachable, &[("object", &place.r#ref)], AT_SUPPORT_M, 5)
    }];
    st.failure_handlers = approach_handlers(carrying.is_some());
    st
}

/// LOCOMOTION: walk up to a person.
pub fn approach_person(person: &Place, carrying: Option<&(Obj, Hand)>) -> Subtask {
    let mut st =
        subtask(SubtaskType::Locomotion, format!("approach_{}", snake(&person.phrase)), person.target(), 60.0, 2);
    st.locomotion = locomotion(carrying.is_some(), APPROACH_PERSON_M);
    st.preconditions = approach_pre(carrying);
    st.success_conditions = vec![is_true(PredicateKey::PersonNear, &[("person", &person.r#ref)], 5)];
    st.failure_handlers = approach_handlers(carrying.is_some());
    st
}

/// MANIPULATION PICK (grasp and lift) or GRASP.
pub fn pick(obj: &Obj, hand: Hand, grasp_only: bool) -> Subtask {
    let (verb, action, timeout) =
        if grasp_only { ("grasp", Action::Grasp, 25.0) } else { ("pick", Action::Pick, 30.0) };
    let mut st = subtask(SubtaskType::Manipulation, format!("{verb}_{}", snake(&obj.phrase)), obj.target(), timeout, 2);
    st.manipulation = Manipulation { arm: Some(hand.arm()), action: Some(action), use_upper_body_mpc: Some(true) };
    let o = obj.r#ref.as_str();
    st.preconditions = vec![
        is_true(PredicateKey::Visible, &[("object", o)], 3),
        is_true(PredicateKey::Reachable, &[("object", o), ("hand", hand.r#ref())], 3),
        is_true(PredicateKey::GripperOpen, &[("hand", hand.r#ref())], 3),
    ];
    st.success_conditions = vec![is_true(PredicateKey::Holding, &[("object", o), ("hand", hand.r#ref())], 5)];
    if !grasp_only && let Some(s) = &obj.support {
        st.success_conditions.push(at_least(PredicateKey::HeightAbove, &[("object", o), ("reference", s)], LIFT_M, 5));
    }
    st.failure_handlers = vec![
        on(Trigger::Blocked, Some(PredicateKey::Visible), RecoveryAction::Reobserve),
        on(Trigger::Blocked, Some(PredicateKey::Reachable), RecoveryAction::Reposition),
        on(Trigger::Uncertain, None, RecoveryAction::Reobserve),
        on(Trigger::Failed, Some(PredicateKey::Holding), RecoveryAction::Adapt),
        on(Trigger::Failed, None, RecoveryAction::Retry),
    ];
    st
}

/// MANIPULATION PLACE into a container or onto a support.
pub fn place(obj: &Obj, place: &Place, hand: Hand) -> Subtask {
    let prep = if place.container { "in" } else { "on" };
    let name = format!("place_{}_{prep}_{}", snake(&obj.phrase), snake(&place.phrase));
    let mut st = subtask(SubtaskType::Manipulation, name, obj.held_target(), 30.0, 2);
    st.destination = Some(place.destination());
    st.manipulation =
        Manipulation { arm: Some(hand.arm()), action: Some(Action::Place), use_upper_body_mpc: Some(true) };
    let o = obj.r#ref.as_str();
    let d = place.r#ref.as_str();
    st.preconditions = vec![is_true(PredicateKey::Holding, &[("object", o), ("hand", hand.r#ref())], 3)];
    if place.container {
        st.preconditions.push(is_true(PredicateKey::Reachable, &[("object", d), ("hand", hand.r#ref())], 3));
        st.success_conditions = vec![is_true(PredicateKey::Inside, &[("object", o), ("container", d)], 10)];
    } else {
        st.success_conditions = vec![is_true(PredicateKey::SupportedBy, &[("object", o), ("support", d)], 10)];
        if obj.keep_upright() {
            st.success_conditions.push(is_true(PredicateKey::Upright, &[("object", o)], 10));
        }
    }
    st.success_conditions.push(is_true(PredicateKey::GripperOpen, &[("hand", hand.r#ref())], 3));
    st.failure_handlers = vec![
        on(Trigger::Blocked, Some(PredicateKey::Holding), RecoveryAction::Replan),
        on(Trigger::Blocked, Some(PredicateKey::Reachable), RecoveryAction::Reposition),
        on(Trigger::Uncertain, None, RecoveryAction::Reobserve),
        on(Trigger::Failed, Some(PredicateKey::GripperOpen), RecoveryAction::Retry),
        on(Trigger::Failed, None, RecoveryAction::Replan),
    ];
    st
}

/// MANIPULATION HANDOVER to a person.
pub fn hand_over(obj: &Obj, person: &Place, hand: Hand) -> Subtask {
    let name = format!("hand_{}_to_{}", snake(&obj.phrase), snake(&person.phrase));
    let mut st = subtask(SubtaskType::Manipulation, name, obj.held_target(), 45.0, 1);
    st.destination = Some(person.destination());
    st.manipulation =
        Manipulation { arm: Some(hand.arm()), action: Some(Action::Handover), use_upper_body_mpc: Some(true) };
    let o = obj.r#ref.as_str();
    let p = person.r#ref.as_str();
    st.preconditions = vec![
        is_true(PredicateKey::Holding, &[("object", o), ("hand", hand.r#ref())], 3),
        is_true(PredicateKey::PersonNear, &[("person", p)], 3),
    ];
    st.success_conditions = vec![
        is_true(PredicateKey::HandedOver, &[("object", o), ("person", p)], 10),
        is_true(PredicateKey::GripperOpen, &[("hand", hand.r#ref())], 3),
    ];
    st.failure_handlers = vec![
        on(Trigger::Blocked, Some(PredicateKey::PersonNear), RecoveryAction::Reposition),
        on(Trigger::Blocked, Some(PredicateKey::Holding), RecoveryAction::Replan),
        on(Trigger::Uncertain, None, RecoveryAction::Reobserve),
        on(Trigger::Failed, None, RecoveryAction::Retry),
    ];
    st
}
