//! Deterministic recovery of the rule planner: `Replan(plan, F_t)`.
//!
//! The subtasks before the failing one (completed or not) and the ones after
//! it are kept unchanged, ids and refs included; corrective subtasks are
//! inserted before the failing subtask (new ids after the largest one), and
//! the failing subtask is retried, adapted, under its own id. The recovery
//! is chosen from the failing predicate keys and the status:
//!
//! | feedback | recovery |
//! |---|---|
//! | `HOLDING` fails in a PLACE, HANDOVER or carrying walk (object lost) | re-ground the object, approach, pick it again, then retry |
//! | `REACHABLE` fails with the object farther above or below the shoulder than the arm reaches (`reach_height_gap` > threshold: on the floor) | none: an error, since no stance reaches it |
//! | `REACHABLE` fails in a walk, uncertain and unmeasured (the target not seen from where it arrived) | re-ground: a PERCEPTION subtask with the bare phrase, then retry |
//! | `REACHABLE` / `PERSON_NEAR` fails | reposition: a new approach 0.1 m closer (at least 0.25 m), then retry |
//! | `VISIBLE` fails, or the record is uncertain | re-ground: a PERCEPTION subtask with the bare phrase (attributes and relations dropped), then retry |
//! | PLACE failed (`INSIDE` / `SUPPORTED_BY` / `UPRIGHT`) | re-ground, re-pick, and place again; once the retry budget is spent, into an alternative container or onto an alternative support from the scene |
//! | PICK / GRASP failed (`HOLDING`) | re-ground the object, then retry with a 1.5× timeout |
//! | HANDOVER failed (`HANDED_OVER`) | reposition at the person, then retry with a 1.5× timeout |
//! | the cleared check failed (`CLEARED`) | pick-and-place for every object the scene still shows on the support, then check again |
//! | anything else | re-observe (PERCEPTION), then retry with a 1.5× timeout |

use cybo_model::{Action, Plan, PredicateKey, Subtask, SubtaskType, validate_plan};
use cybo_proto::v1 as pb;

use super::RulesError;
use super::templates::{self, Hand, Obj, Place};
use crate::scene::{Entity, Scene, usable_ref};

/// Why a failing REACHABLE can never hold from any stance: the height
/// between the shoulder and the object's box (the `reach_height_gap`
/// diagnostic of the failing condition: > 0 below the shoulder, < 0
/// above) alone exceeds the condition's threshold. The G1 walks; it does not crouch, so an object on the floor
/// stays out of reach however close it stands.
fn out_of_reach_standing(feedback: &pb::Feedback) -> Option<String> {
    let diag = |name: String| feedback.diagnostics.iter().find(|d| d.name == name).map(|d| d.value);
    feedback.failing.iter().find_map(|f| {
        let p = f.predicate.as_ref()?;
        if PredicateKey::parse(&p.key) != Some(PredicateKey::Reachable) {
            return None;
        }
        let gap = diag(format!("{}.reach_height_gap", f.path))?;
        let reach = diag(format!("{}.threshold", f.path))?;
        let object = p.args.iter().find(|a| a.role == "object").map_or("the object", |a| a.r#ref.as_str());
        (gap.abs() > reach).then(|| {
            let (d, side) = if gap > 0.0 { (gap, "below") } else { (-gap, "above") };
            format!("`{object}` is {d:.2} m {side} the shoulder, beyond the arm's {reach:.2} m reach from any stance")
        })
    })
}

/// Whether every failing `key` condition of `feedback` went unmeasured (its
/// entity missing from the workspace state).
fn unmeasured(feedback: &pb::Feedback, key: PredicateKey) -> bool {
    let mut of_key = feedback
        .failing
        .iter()
        .filter(|f| f.predicate.as_ref().and_then(|p| PredicateKey::parse(&p.key)) == Some(key))
        .peekable();
    of_key.peek().is_some() && of_key.all(|f| f.measure.is_none())
}

/// A revised plan and what changed, in words.
#[derive(Debug, Clone, PartialEq)]
pub struct Replanned {
    pub plan: Plan,
    pub rationale: String,
}

/// The largest accepted timeout, seconds (validation's limit).
const MAX_TIMEOUT: f64 = cybo_model::validate::MAX_TIMEOUT_SEC;

/// The reposition walks (`reposition_*`, to the subtask's destination, or
/// its target) standing right before subtask `i` of `plan`: those earlier
/// replans inserted for it.
fn repositions_before(plan: &Plan, i: usize) -> u32 {
    let st = &plan.subtasks[i];
    let to = st.destination.as_ref().and_then(|d| d.r#ref.as_deref()).or(st.target.r#ref.as_deref());
    let n = plan.subtasks[..i]
        .iter()
        .rev()
        .take_while(|s| {
            s.kind == SubtaskType::Locomotion && s.name.starts_with("reposition_") && s.target.r#ref.as_deref() == to
        })
        .count();
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// Revises `plan` from the feedback record `feedback`.
pub fn replan(plan: &Plan, feedback: &pb::Feedback, completed: &[u32], scene: &Scene) -> Result<Replanned, RulesError> {
    let err = |m: String| RulesError::Replan(m);
    let fb_subtask = feedback.subtask.as_ref().ok_or_else(|| err("feedback.subtask is missing".into()))?;
    let id = fb_subtask.subtask_id;
    let i = plan
        .subtasks
        .iter()
        .position(|s| s.subtask_id == id)
        .ok_or_else(|| err(format!("feedback.subtask.subtask_id {id} is not in the plan")))?;
    if completed.contains(&id) {
        return Err(err(format!("subtask {id} is listed as completed, so there is nothing to recover")));
    }
    let status = pb::SubtaskStatus::try_from(feedback.status).unwrap_or(pb::SubtaskStatus::Unspecified);
    if status == pb::SubtaskStatus::Done {
        return Err(err(format!("feedback reports subtask {id} done; nothing to recover")));
    }
    let failing: Vec<PredicateKey> = feedback
        .failing
        .iter()
        .filter_map(|f| f.predicate.as_ref())
        .filter_map(|p| PredicateKey::parse(&p.key))
        .collect();
    let has = |k: PredicateKey| failing.contains(&k);
    let st = &plan.subtasks[i];
    let mut r = Recovery::new(plan, scene);
    let action = st.manipulation.action;
    let held = held_by(st);
    let failed = status == pb::SubtaskStatus::Failed;

    let rationale = if has(PredicateKey::Holding)
        && (matches!(action, Some(Action::Place | Action::Handover)) || st.kind == SubtaskType::Locomotion)
        && held.is_some()
    {
        let (obj, hand) = held.clone().ok_or_else(|| err("no held object".into()))?;
        r.reacquire(&obj, hand);
        r.retry(st, false);
        format!("{} was lost from the hand: re-ground it, approach, pick it again and retry subtask {id}", obj.r#ref)
    } else if let Some(why) = out_of_reach_standing(feedback) {
        return Err(err(format!("subtask {id} cannot succeed: {why}; no approach or retry changes that")));
    } else if has(PredicateKey::Reachable)
        && st.kind == SubtaskType::Locomotion
        && feedback.uncertain
        && unmeasured(feedback, PredicateKey::Reachable)
    {
        // arrived where it was going, and the place is not seen from there:
        // a new look (reset track, bare phrase), not another step closer
        r.reground(st)?;
        r.retry(st, false);
        format!("arrived but the target is not seen: re-ground it with the bare phrase, then retry subtask {id}")
    } else if (has(PredicateKey::Reachable) || has(PredicateKey::PersonNear)) && st.kind == SubtaskType::Locomotion {
        let mut again = st.clone();
        let d = st.locomotion.approach_distance.unwrap_or(templates::APPROACH_OBJECT_M);
        again.locomotion.approach_distance = Some(((d - 0.1) * 100.0).round().max(25.0) / 100.0);
        again.locomotion.max_speed = st.locomotion.max_speed.map(|v| (v * 80.0).round() / 100.0);
        r.retry(&again, true);
        format!("did not arrive: retry subtask {id} 0.1 m closer, slower and with a longer timeout")
    } else if has(PredicateKey::Reachable) || has(PredicateKey::PersonNear) {
        r.reposition(st, held.as_ref())?;
        r.retry(st, false);
        format!("out of reach: reposition closer, then retry subtask {id}")
    } else if has(PredicateKey::Visible) || (feedback.uncertain && !failed) {
        r.reground(st)?;
        r.retry(st, false);
        format!("target not reliably seen: re-ground it with the bare phrase, then retry subtask {id}")
    } else if failed && action == Some(Action::Place) && has(PredicateKey::GripperOpen) {
        // the hand never opened: the object is still in it, so it is not
        // picked again (a closed hand cannot) but taken to the destination
        // again, or to another one when the retries are spent
        let (obj, hand) = held.clone().ok_or_else(|| err(format!("subtask {id} holds no object")))?;
        // each earlier answer to this failure walked to the destination
        // again without spending a retry (tidy-desk seed 14: three walks
        // to a tray whose every free spot lay behind a bottle, and the
        // task ended with the can in hand, the basket empty)
        let spent = feedback.retries >= st.max_retry || repositions_before(plan, i) >= st.max_retry;
        match if spent { r.alternative(st) } else { None } {
            Some(place) => {
                let mut again = templates::place(&obj, &place, hand);
                again.subtask_id = st.subtask_id;
                r.approach_for(&place, &obj, hand);
                r.retry(&again, true);
                format!(
                    "placing failed with {} still in hand and the retry budget spent: use {} instead",
                    obj.r#ref, place.r#ref
                )
            }
            None => {
                r.reposition(st, held.as_ref())?;
                r.retry(st, true);
                format!(
                    "placing failed with {} still in hand: approach the destination again, then retry subtask {id}",
                    obj.r#ref
                )
            }
        }
    } else if failed && action == Some(Action::Place) {
        let (obj, hand) = held.clone().ok_or_else(|| err(format!("subtask {id} holds no object")))?;
        let spent = feedback.retries >= st.max_retry;
        let alt = if spent { r.alternative(st) } else { None };
        r.reacquire(&obj, hand);
        let mut again = st.clone();
        let why = match &alt {
            Some(place) => {
                again = templates::place(&obj, place, hand);
                again.subtask_id = st.subtask_id;
                r.approach_for(place, &obj, hand);
                format!(
                    "placing failed with the retry budget spent: re-pick {} and use {} instead",
                    obj.r#ref, place.r#ref
                )
            }
            None => format!("placing failed: re-ground and re-pick {}, then place again", obj.r#ref),
        };
        r.retry(&again, true);
        why
    } else if failed && matches!(action, Some(Action::Pick | Action::Grasp)) {
        r.reground(st)?;
        r.retry(st, true);
        format!("grasp failed: re-ground the object, then retry subtask {id} with a longer timeout")
    } else if failed && action == Some(Action::Handover) {
        r.reposition(st, held.as_ref())?;
        r.retry(st, true);
        format!("hand-over failed: reposition at the person, then retry subtask {id} with a longer timeout")
    } else if has(PredicateKey::Cleared) {
        let n = r.clear_again(st)?;
        r.retry(st, false);
        format!("the support is not clear: {n} more pick-and-place subtasks, then check again")
    } else {
        r.reground(st)?;
        r.retry(st, true);
        format!("re-observe, then retry subtask {id} with a longer timeout")
    };

    let mut subtasks: Vec<Subtask> = plan.subtasks[..i].to_vec();
    subtasks.extend(r.inserted);
    subtasks.extend(plan.subtasks[i + 1..].iter().cloned());
    let new = Plan { task_id: plan.task_id.clone(), command: plan.command.clone(), subtasks };
    validate_plan(&new).map_err(|e| RulesError::Bug(e.to_string()))?;
    Ok(Replanned { plan: new, rationale })
}

/// The object (and hand) a subtask holds, from its HOLDING precondition.
fn held_by(st: &Subtask) -> Option<(Obj, Hand)> {
    let p = st.preconditions.iter().find(|p| p.key == PredicateKey::Holding)?;
    let r = p.arg("object")?.to_owned();
    let hand = if p.arg("hand") == Some("left_hand") { Hand::Left } else { Hand::Right };
    let phrase = if st.target.r#ref.as_deref() == Some(r.as_str()) { st.target.phrase.clone() } else { r.clone() };
    let category = if st.target.r#ref.as_deref() == Some(r.as_str()) { st.target.category.clone() } else { None };
    Some((Obj::unknown(r, phrase, category, Vec::new()), hand))
}

fn obj_of_target(st: &Subtask) -> Option<Obj> {
    let r = st.target.r#ref.clone()?;
    let mut o = Obj::unknown(r, st.target.phrase.clone(), st.target.category.clone(), Vec::new());
    o.known = true;
    Some(o)
}

struct Recovery<'a> {
    plan: &'a Plan,
    scene: &'a Scene,
    next_id: u32,
    inserted: Vec<Subtask>,
}

impl<'a> Recovery<'a> {
    fn new(plan: &'a Plan, scene: &'a Scene) -> Self {
        let next_id = plan.subtasks.iter().map(|s| s.subtask_id).max().unwrap_or(0) + 1;
        Recovery { plan, scene, next_id, inserted: Vec::new() }
    }

    fn push(&mut self, mut st: Subtask) {
        st.subtask_id = self.next_id;
        self.next_id += 1;
        self.inserted.push(st);
    }

    /// Re-executes `st` under its own id; `adapt`: 1.5× timeout.
    fn retry(&mut self, st: &Subtask, adapt: bool) {
        let mut again = st.clone();
        if adapt {
            again.timeout_sec = (st.timeout_sec * 1.5).round().min(MAX_TIMEOUT);
        }
        self.inserted.push(again);
    }

    /// PERCEPTION with the bare phrase (attributes and relations dropped).
    fn reground(&mut self, st: &Subtask) -> Result<(), RulesError> {
        let obj = obj_of_target(st)
            .ok_or_else(|| RulesError::Replan(format!("subtask {} has no target ref to re-ground", st.subtask_id)))?;
        let mut find = templates::find(&obj);
        find.name = format!("reground_{}", templates::snake(&obj.phrase));
        self.push(find);
        Ok(())
    }

    /// Re-ground, approach and pick a lost object.
    fn reacquire(&mut self, obj: &Obj, hand: Hand) {
        let mut find = templates::find(obj);
        find.name = format!("reground_{}", templates::snake(&obj.phrase));
        self.push(find);
        self.push(templates::approach_object(obj, None));
        let mut obj = obj.clone();
        obj.support = None;
        self.push(templates::pick(&obj, hand, false));
    }

    /// A new approach 0.1 m closer than the failing subtask's stance.
    fn reposition(&mut self, st: &Subtask, held: Option<&(Obj, Hand)>) -> Result<(), RulesError> {
        let carrying = held.cloned();
        let mut walk = match st.manipulation.action {
            Some(Action::Place) | Some(Action::Handover) => {
                let d = st.destination.as_ref().and_then(|d| d.r#ref.clone().map(|r| (r, d)));
                let (r, d) = d.ok_or_else(|| {
                    RulesError::Replan(format!("subtask {} has no destination ref to approach", st.subtask_id))
                })?;
                let place = Place {
                    r#ref: r.clone(),
                    phrase: d.phrase.clone(),
                    category: d.category.clone().unwrap_or_default(),
                    container: st.success_conditions.iter().any(|p| p.key == PredicateKey::Inside),
                    support: None,
                };
                if st.manipulation.action == Some(Action::Handover) {
                    templates::approach_person(&place, carrying.as_ref())
                } else {
                    templates::approach_place(&place, carrying.as_ref())
                }
            }
            _ => {
                let obj = obj_of_target(st).ok_or_else(|| {
                    RulesError::Replan(format!("subtask {} has no target ref to approach", st.subtask_id))
                })?;
                templates::approach_object(&obj, carrying.as_ref())
            }
        };
        let base = if st.kind == SubtaskType::Locomotion {
            st.locomotion.approach_distance
        } else {
            self.plan
                .subtasks
                .iter()
                .rev()
                .find(|s| s.kind == SubtaskType::Locomotion && s.target.r#ref == walk.target.r#ref)
                .and_then(|s| s.locomotion.approach_distance)
        };
        let base = base.or(walk.locomotion.approach_distance).unwrap_or(templates::APPROACH_OBJECT_M);
        walk.locomotion.approach_distance = Some(((base - 0.1) * 100.0).round().max(25.0) / 100.0);
        walk.name = format!("reposition_{}", walk.name.trim_start_matches("approach_"));
        self.push(walk);
        Ok(())
    }

    /// Walk to a new destination when it is elsewhere.
    fn approach_for(&mut self, place: &Place, obj: &Obj, hand: Hand) {
        self.push(templates::approach_place(place, Some(&(obj.clone(), hand))));
    }

    /// Another container (for INSIDE) or support (for SUPPORTED_BY) than
    /// the failing PLACE's destination.
    fn alternative(&self, st: &Subtask) -> Option<Place> {
        let current = st.destination.as_ref().and_then(|d| d.r#ref.clone());
        let into = st.success_conditions.iter().any(|p| p.key == PredicateKey::Inside);
        let ok = |e: &&Entity| usable_ref(&e.r#ref) && Some(e.r#ref.as_str()) != current.as_deref();
        let e = if into {
            self.scene.containers().into_iter().find(ok)
        } else {
            let current_cat = current.as_deref().and_then(|c| self.scene.get(c)).map(|e| e.category.clone());
            self.scene
                .entities
                .iter()
                .filter(|e| crate::scene::is_furniture(&e.category) && e.category != "floor")
                .filter(|e| current_cat.as_ref().is_none_or(|c| &e.category == c))
                .find(ok)
        }?;
        Some(Place::known(e))
    }

    /// Pick-and-place for each object the scene still shows on the support.
    fn clear_again(&mut self, st: &Subtask) -> Result<usize, RulesError> {
        let support = st
            .success_conditions
            .iter()
            .find(|p| p.key == PredicateKey::Cleared)
            .and_then(|p| p.arg("support"))
            .ok_or_else(|| RulesError::Replan("the failing subtask checks no support".into()))?
            .to_owned();
        // The container the plan tidied into.
        let container = self
            .plan
            .subtasks
            .iter()
            .rev()
            .filter(|s| s.manipulation.action == Some(Action::Place))
            .find_map(|s| s.destination.as_ref().and_then(|d| d.r#ref.clone()))
            .and_then(|r| {
                self.scene.get(&r).map(Place::known).or(Some(Place {
                    r#ref: r.clone(),
                    phrase: r.clone(),
                    category: r.clone(),
                    container: true,
                    support: None,
                }))
            });
        let container = container
            .or_else(|| self.scene.containers().into_iter().find(|c| usable_ref(&c.r#ref)).map(Place::known))
            .ok_or_else(|| RulesError::Replan("no container is known to tidy into".into()))?;
        let left: Vec<Entity> =
            self.scene.clutter_on(&support).into_iter().filter(|e| usable_ref(&e.r#ref)).cloned().collect();
        if left.is_empty() {
            let obj = obj_of_target(st).ok_or_else(|| RulesError::Replan("the check has no target".into()))?;
            let mut look = templates::find(&obj);
            look.name = format!("reobserve_{}", templates::snake(&obj.phrase));
            self.push(look);
            return Ok(0);
        }
        self.push(templates::approach_place(&Place { support: None, ..container.clone() }, None));
        for e in &left {
            let obj = Obj::known(e, self.scene);
            self.push(templates::pick(&obj, Hand::Right, false));
            self.push(templates::place(&obj, &container, Hand::Right));
        }
        Ok(left.len())
    }
}
