//! Rule-based recovery: corrective subtasks before the failing one,
//! completed subtasks and refs unchanged, deterministic.

use cybo_model::{Action, Plan, PredicateKey, SubtaskType};
use cybo_planner::{Scene, rules};
use cybo_proto::v1 as pb;

use crate::golden::scene;

fn failing(key: PredicateKey, path: &str) -> pb::FailingPredicate {
    pb::FailingPredicate {
        path: path.to_owned(),
        predicate: Some(pb::Predicate { key: key.as_str().to_owned(), ..Default::default() }),
        args: vec![],
        measure: None,
        margin: None,
    }
}

fn feedback(plan: &Plan, id: u32, status: pb::SubtaskStatus, keys: &[PredicateKey], retries: u32) -> pb::Feedback {
    pb::Feedback {
        subtask: plan.subtask(id).map(pb::Subtask::from),
        status: status as i32,
        failing: keys.iter().map(|k| failing(*k, "success_conditions[0]")).collect(),
        diagnostics: vec![],
        uncertain: false,
        stamp: None,
        retries,
    }
}

fn id_of(plan: &Plan, action: Action, nth: usize) -> anyhow::Result<u32> {
    plan.subtasks
        .iter()
        .filter(|s| s.manipulation.action == Some(action))
        .nth(nth)
        .map(|s| s.subtask_id)
        .ok_or_else(|| anyhow::anyhow!("no {action:?} #{nth}"))
}

fn assert_kept(old: &Plan, new: &Plan, completed: &[u32]) {
    for id in completed {
        assert_eq!(old.subtask(*id), new.subtask(*id), "completed subtask {id} unchanged");
    }
    let pos_old: Vec<u32> = old.subtasks.iter().map(|s| s.subtask_id).collect();
    let pos_new: Vec<u32> = new.subtasks.iter().map(|s| s.subtask_id).collect();
    for id in &pos_old {
        assert!(pos_new.contains(id), "subtask {id} kept");
    }
    cybo_model::validate_plan(new).unwrap_or_else(|e| panic!("replanned plan invalid: {e}"));
}

/// The sorting scene, its plan, its first PLACE, that PLACE's destination
/// and the subtasks completed before it.
struct FirstPlace(Scene, Plan, u32, Option<String>, Vec<u32>);

fn sorting_first_place() -> anyhow::Result<FirstPlace> {
    let s = Scene::from(&scene("tabletop_sorting")?);
    let plan = rules::compile("sort the objects into the containers by category", &s, "")?;
    let place = id_of(&plan, Action::Place, 0)?;
    let old_dest = plan.subtask(place).and_then(|p| p.destination.clone()).and_then(|d| d.r#ref);
    let completed: Vec<u32> =
        plan.subtasks.iter().take_while(|st| st.subtask_id != place).map(|st| st.subtask_id).collect();
    Ok(FirstPlace(s, plan, place, old_dest, completed))
}

#[test]
fn failed_place_with_budget_spent_uses_another_container() -> anyhow::Result<()> {
    let FirstPlace(s, plan, place, old_dest, completed) = sorting_first_place()?;
    let fb = feedback(&plan, place, pb::SubtaskStatus::Failed, &[PredicateKey::Inside], 2);
    let r = rules::replan::replan(&plan, &fb, &completed, &s)?;
    assert_kept(&plan, &r.plan, &completed);
    let new_place = r.plan.subtask(place).ok_or_else(|| anyhow::anyhow!("place kept"))?;
    let new_dest = new_place.destination.clone().and_then(|d| d.r#ref);
    assert_ne!(new_dest, old_dest, "{}", r.rationale);
    assert!(r.rationale.contains("instead"), "{}", r.rationale);
    // Re-ground, re-pick, then the place.
    let i = r.plan.subtasks.iter().position(|st| st.subtask_id == place).unwrap_or(0);
    let max_old = plan.subtasks.iter().map(|st| st.subtask_id).max().unwrap_or(0);
    assert!(
        r.plan.subtasks[..i].iter().any(|st| st.manipulation.action == Some(Action::Pick) && st.subtask_id > max_old)
    );
    // Deterministic.
    assert_eq!(rules::replan::replan(&plan, &fb, &completed, &s)?, r);
    Ok(())
}

#[test]
fn a_place_that_never_opened_the_hand_goes_back_to_the_destination_without_a_re_pick() -> anyhow::Result<()> {
    let FirstPlace(s, plan, place, old_dest, completed) = sorting_first_place()?;
    let max_old = plan.subtasks.iter().map(|st| st.subtask_id).max().unwrap_or(0);
    let inserted = |p: &Plan| -> Vec<(SubtaskType, Option<Action>)> {
        p.subtasks.iter().filter(|st| st.subtask_id > max_old).map(|st| (st.kind, st.manipulation.action)).collect()
    };
    // within the budget: walk to the same container again and place
    let fb = feedback(&plan, place, pb::SubtaskStatus::Failed, &[PredicateKey::Inside, PredicateKey::GripperOpen], 0);
    let r = rules::replan::replan(&plan, &fb, &completed, &s)?;
    assert_kept(&plan, &r.plan, &completed);
    assert_eq!(inserted(&r.plan), [(SubtaskType::Locomotion, None)], "{}", r.rationale);
    let dest = r.plan.subtask(place).and_then(|p| p.destination.clone()).and_then(|d| d.r#ref);
    assert_eq!(dest, old_dest);
    assert!(r.rationale.contains("still in hand"), "{}", r.rationale);
    // spent: another container, still no pick
    let fb = feedback(&plan, place, pb::SubtaskStatus::Failed, &[PredicateKey::Inside, PredicateKey::GripperOpen], 2);
    let r = rules::replan::replan(&plan, &fb, &completed, &s)?;
    assert_kept(&plan, &r.plan, &completed);
    assert!(inserted(&r.plan).iter().all(|(_, a)| *a != Some(Action::Pick)), "{}", r.rationale);
    let dest = r.plan.subtask(place).and_then(|p| p.destination.clone()).and_then(|d| d.r#ref);
    assert_ne!(dest, old_dest, "{}", r.rationale);
    Ok(())
}

#[test]
fn a_place_walked_back_to_as_often_as_its_retries_goes_elsewhere() -> anyhow::Result<()> {
    let FirstPlace(s, plan, place, old_dest, completed) = sorting_first_place()?;
    let dest_of = |p: &Plan| p.subtask(place).and_then(|p| p.destination.clone()).and_then(|d| d.r#ref);
    let max_retry = plan.subtask(place).map(|p| p.max_retry).unwrap_or(0);
    assert!(max_retry >= 1);
    // each replan walks back to the same container without spending a
    // retry (the agent reports 0), until as many walks as retries stand
    // before the place
    let keys = [PredicateKey::Inside, PredicateKey::GripperOpen];
    let mut now = plan.clone();
    for walk in 0..max_retry {
        let r =
            rules::replan::replan(&now, &feedback(&now, place, pb::SubtaskStatus::Failed, &keys, 0), &completed, &s)?;
        assert_eq!(dest_of(&r.plan), old_dest, "walk {walk}: {}", r.rationale);
        assert!(r.rationale.contains("approach the destination again"), "{}", r.rationale);
        now = r.plan;
    }
    let r = rules::replan::replan(&now, &feedback(&now, place, pb::SubtaskStatus::Failed, &keys, 0), &completed, &s)?;
    assert_kept(&now, &r.plan, &completed);
    assert_ne!(dest_of(&r.plan), old_dest, "{}", r.rationale);
    assert!(r.rationale.contains("instead"), "{}", r.rationale);
    // the walks of another subtask do not count: the first place of the
    // original plan, with nothing before it, still walks back
    let r = rules::replan::replan(&plan, &feedback(&plan, place, pb::SubtaskStatus::Failed, &keys, 0), &completed, &s)?;
    assert_eq!(dest_of(&r.plan), old_dest, "{}", r.rationale);
    Ok(())
}

#[test]
fn failed_place_within_budget_keeps_the_container() -> anyhow::Result<()> {
    let s = Scene::from(&scene("tabletop_sorting")?);
    let plan = rules::compile("sort the objects into the containers by category", &s, "")?;
    let place = id_of(&plan, Action::Place, 0)?;
    let fb = feedback(&plan, place, pb::SubtaskStatus::Failed, &[PredicateKey::Inside], 0);
    let r = rules::replan::replan(&plan, &fb, &[], &s)?;
    assert_eq!(
        r.plan.subtask(place).and_then(|p| p.destination.clone()),
        plan.subtask(place).and_then(|p| p.destination.clone())
    );
    assert!(r.plan.subtask(place).is_some_and(|p| p.timeout_sec > 30.0), "adapted timeout");
    Ok(())
}

#[test]
fn object_lost_while_carrying_is_picked_again() -> anyhow::Result<()> {
    let s = Scene::from(&scene("deliver_basket")?);
    let plan = rules::compile("deliver the basket to the table", &s, "")?;
    let carry = plan
        .subtasks
        .iter()
        .find(|st| st.kind == SubtaskType::Locomotion && st.locomotion.gait == Some(cybo_model::Gait::Carry))
        .map(|st| st.subtask_id)
        .ok_or_else(|| anyhow::anyhow!("no carry"))?;
    let fb = feedback(&plan, carry, pb::SubtaskStatus::Blocked, &[PredicateKey::Holding], 0);
    let r = rules::replan::replan(&plan, &fb, &[1, 2], &s)?;
    assert_kept(&plan, &r.plan, &[1, 2]);
    let kinds: Vec<SubtaskType> = r.plan.subtasks.iter().map(|st| st.kind).collect();
    assert_eq!(
        kinds[2..6],
        [SubtaskType::Perception, SubtaskType::Locomotion, SubtaskType::Manipulation, SubtaskType::Locomotion]
    );
    assert_eq!(r.plan.subtasks[4].target.r#ref.as_deref(), Some("basket_1"), "refs unchanged");
    Ok(())
}

#[test]
fn unseen_target_is_regrounded() -> anyhow::Result<()> {
    let s = Scene::from(&scene("kitchen")?);
    let plan = rules::compile("put the blue cup into the tray", &s, "")?;
    let pick = id_of(&plan, Action::Pick, 0)?;
    let fb = feedback(&plan, pick, pb::SubtaskStatus::Blocked, &[PredicateKey::Visible], 0);
    let r = rules::replan::replan(&plan, &fb, &[1], &s)?;
    let i = r.plan.subtasks.iter().position(|st| st.subtask_id == pick).unwrap_or(0);
    let before = &r.plan.subtasks[i - 1];
    assert_eq!(before.kind, SubtaskType::Perception);
    assert!(before.name.starts_with("reground_"), "{}", before.name);
    assert!(before.target.relations.is_empty(), "bare phrase");
    Ok(())
}

#[test]
fn bad_feedback_is_an_error() -> anyhow::Result<()> {
    let s = Scene::from(&scene("kitchen")?);
    let plan = rules::compile("fetch the bottle", &s, "")?;
    let mut fb = feedback(&plan, 1, pb::SubtaskStatus::Failed, &[], 0);
    if let Some(st) = fb.subtask.as_mut() {
        st.subtask_id = 99;
    }
    assert!(matches!(rules::replan::replan(&plan, &fb, &[], &s), Err(rules::RulesError::Replan(_))));
    let fb = feedback(&plan, 1, pb::SubtaskStatus::Failed, &[], 0);
    assert!(matches!(rules::replan::replan(&plan, &fb, &[1], &s), Err(rules::RulesError::Replan(_))));
    let done = feedback(&plan, 1, pb::SubtaskStatus::Done, &[], 0);
    assert!(matches!(rules::replan::replan(&plan, &done, &[], &s), Err(rules::RulesError::Replan(_))));
    Ok(())
}

#[test]
fn a_sort_with_its_own_rules_sends_each_kind_where_it_says() -> anyhow::Result<()> {
    let s = Scene::from(&scene("tabletop_sorting")?);
    // the bin is a "drink bin", but the instruction says drinks go into the basket
    let plan = rules::compile("Sort the things on the table: fruit into the bin, drinks into the basket", &s, "")?;
    let dest_of = |obj: &str| {
        plan.subtasks
            .iter()
            .filter(|st| st.manipulation.action == Some(Action::Place))
            .find(|st| st.target.r#ref.as_deref() == Some(obj))
            .and_then(|st| st.destination.as_ref().and_then(|d| d.r#ref.clone()))
    };
    for (obj, dest) in [("apple_1", "bin_1"), ("banana_1", "bin_1"), ("bottle_1", "basket_1"), ("can_1", "basket_1")] {
        assert_eq!(dest_of(obj).as_deref(), Some(dest), "{obj}");
    }
    let err = rules::compile("sort the things on the table: fruit", &s, "").err().map(|e| e.to_string());
    assert!(err.as_deref().is_some_and(|e| e.contains("needs a kind and a container")), "{err:?}");
    Ok(())
}

/// A REACHABLE that fails with the object farther below the shoulder than
/// the arm reaches (on the floor) has no recovery: the replan is an error
/// saying why, not another approach 0.1 m closer. Within reach vertically,
/// the approach is retried closer as before.
#[test]
fn an_object_out_of_reach_below_the_shoulder_has_no_recovery() -> anyhow::Result<()> {
    let FirstPlace(s, plan, place, _, completed) = sorting_first_place()?;
    // The locomotion subtask before the first place's pick: its approach.
    let approach = plan
        .subtasks
        .iter()
        .take_while(|st| st.subtask_id != place)
        .filter(|st| st.kind == SubtaskType::Locomotion)
        .last()
        .map(|st| st.subtask_id)
        .ok_or_else(|| anyhow::anyhow!("no approach"))?;
    let completed: Vec<u32> = completed.into_iter().filter(|id| *id < approach).collect();
    let with_gap = |gap: f64| {
        let mut fb = feedback(&plan, approach, pb::SubtaskStatus::Failed, &[PredicateKey::Reachable], 2);
        if let Some(p) = fb.failing[0].predicate.as_mut() {
            p.args = vec![pb::PredicateArg { role: "object".to_owned(), r#ref: "bottle_1".to_owned() }];
        }
        let d = |name: &str, value: f64| pb::Diagnostic { name: name.to_owned(), value, unit: "m".to_owned() };
        fb.diagnostics = vec![
            d("success_conditions[0].reach_distance", 0.95),
            d("success_conditions[0].reach_height_gap", gap),
            d("success_conditions[0].threshold", 0.55),
        ];
        rules::replan::replan(&plan, &fb, &completed, &s)
    };
    let err = with_gap(0.86).expect_err("no stance reaches the floor").to_string();
    assert!(err.contains("`bottle_1` is 0.86 m below the shoulder") && err.contains("0.55 m reach"), "{err}");
    let err = with_gap(-0.7).expect_err("nor a high shelf").to_string();
    assert!(err.contains("0.70 m above the shoulder"), "{err}");
    let r = with_gap(0.3)?;
    assert!(r.rationale.contains("closer"), "{}", r.rationale);
    assert_kept(&plan, &r.plan, &completed);
    // Arrived, and the target not in the workspace at all (uncertain, not
    // measured): a new look, not a step closer.
    let mut fb = feedback(&plan, approach, pb::SubtaskStatus::Failed, &[PredicateKey::Reachable], 2);
    fb.uncertain = true;
    let r = rules::replan::replan(&plan, &fb, &completed, &s)?;
    assert!(r.rationale.contains("re-ground"), "{}", r.rationale);
    assert_kept(&plan, &r.plan, &completed);
    let max_old = plan.subtasks.iter().map(|st| st.subtask_id).max().unwrap_or(0);
    assert!(r.plan.subtasks.iter().any(|st| st.subtask_id > max_old && st.kind == SubtaskType::Perception));
    Ok(())
}
