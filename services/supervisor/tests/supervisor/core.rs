//! Stable frames, status transitions, uncertainty, invariants, feedback.

use crate::common::*;
use cybo_model::{ConditionKind, PredicateKey as K, Quat, SubtaskStatus as S, Vec3};
use cybo_supervisor::eval::{EvalConfig, EvalError, Evaluator};
use cybo_supervisor::feedback::feedback;
use cybo_supervisor::{History, evaluate};
use proptest::prelude::*;

/// A cup seen with confidence `q` (VISIBLE holds iff q >= 0.5).
fn seen(t: f64, q: f64) -> cybo_model::WorkspaceState {
    let mut c = object("obj_1", [-0.05, -0.05, 0.0], [0.05, 0.05, 0.1]);
    c.confidence = q;
    ws(t, vec![c, table()])
}

fn on_table(t: f64, min_z: f64) -> cybo_model::WorkspaceState {
    ws(t, vec![object("obj_1", [-0.05, -0.05, min_z], [0.05, 0.05, min_z + 0.1]), table()])
}

const ON: [(&str, &str); 2] = [("object", "obj_1"), ("support", "table_1")];

proptest! {
    /// sat(p, t) holds iff eval held in each of the last n frames, and the
    /// stable count is the run of trailing holds.
    #[test]
    fn sat_iff_last_n_evals_hold(evals in proptest::collection::vec(any::<bool>(), 1..40), n in 1u32..6) {
        let st = subtask(vec![], vec![is(K::Visible, &[("object", "obj_1")], n)], 100.0);
        let mut h = History::new();
        for (t, e) in evals.iter().enumerate() {
            let v = evaluate(&mut h, &st, &seen(t as f64 * 0.1, if *e { 0.9 } else { 0.1 }), None)
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            let r = &v.predicates[0];
            let n = n as usize;
            let want = t + 1 >= n && evals[t + 1 - n..=t].iter().all(|x| *x);
            prop_assert_eq!(r.holds, *e);
            prop_assert_eq!(r.satisfied, want);
            let run = evals[..=t].iter().rev().take_while(|x| **x).count() as u32;
            prop_assert_eq!(r.stable_count, run);
            prop_assert_eq!(v.status == S::Done, want);
        }
    }

    /// With stable_frames > 1, frames that never hold n times in a row never
    /// give `done`, however they alternate.
    #[test]
    fn transient_truth_never_done(evals in proptest::collection::vec(any::<bool>(), 1..40), n in 2u32..6) {
        let st = subtask(vec![], vec![is(K::SupportedBy, &ON, n)], 100.0);
        let mut h = History::new();
        let mut run = 0u32;
        for (t, e) in evals.iter().enumerate() {
            run = if *e { run + 1 } else { 0 };
            let v = evaluate(&mut h, &st, &on_table(t as f64 * 0.1, if *e { 0.0 } else { 0.05 }), None)
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(v.status == S::Done, run >= n);
        }
    }
}

#[test]
fn a_single_true_frame_is_not_done() {
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 3)], 30.0);
    let mut h = History::new();
    let mut statuses = vec![];
    for (t, z) in [0.05, 0.0, 0.05, 0.0, 0.0, 0.0].iter().enumerate() {
        let v = evaluate(&mut h, &st, &on_table(t as f64 * 0.1, *z), None).expect("evaluates");
        statuses.push(v.status);
    }
    use S::*;
    assert_eq!(statuses, vec![InProgress, InProgress, InProgress, InProgress, InProgress, Done]);
}

#[test]
fn blocked_then_ready_then_done() {
    let st = subtask(vec![is(K::Visible, &[("object", "obj_1")], 2)], vec![is(K::SupportedBy, &ON, 2)], 30.0);
    let mut h = History::new();
    // Not seen: blocked, with the failing precondition named.
    let v = evaluate(&mut h, &st, &ws(0.0, vec![table()]), None).expect("evaluates");
    assert_eq!(v.status, S::Blocked);
    assert!(v.reason.contains("VISIBLE (preconditions[0])"), "{}", v.reason);
    let f = feedback(&st, &v, &ws(0.0, vec![table()]), 0).expect("feedback when blocked");
    assert_eq!(f.failing.iter().map(|p| p.path.as_str()).collect::<Vec<_>>(), vec!["preconditions[0]"]);
    assert_eq!(f.failing[0].args[0].r#ref, "obj_1");
    assert!(f.failing[0].args[0].object.is_none());
    // Seen once: settling (holds, not yet 2 frames): in progress, not blocked.
    let v = evaluate(&mut h, &st, &on_table(0.1, 0.0), None).expect("evaluates");
    assert_eq!(v.status, S::InProgress);
    assert!(v.reason.contains("stable"), "{}", v.reason);
    assert!(feedback(&st, &v, &on_table(0.1, 0.0), 0).is_none());
    // Seen twice and resting twice: done.
    let v = evaluate(&mut h, &st, &on_table(0.2, 0.0), None).expect("evaluates");
    assert_eq!(v.status, S::Done, "{v:?}");
    assert!(!v.uncertain && !v.reobserve);
}

#[test]
fn ready_latches_so_an_occluded_target_does_not_block() {
    let st = subtask(vec![is(K::Visible, &[("object", "obj_1")], 1)], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    let mut h = History::new();
    let v = evaluate(&mut h, &st, &on_table(0.0, 0.2), None).expect("evaluates");
    assert_eq!(v.status, S::InProgress);
    let mut hidden = on_table(0.1, 0.2);
    hidden.objects[0].visible = false;
    hidden.objects[0].stale_for = 1;
    let v = evaluate(&mut h, &st, &hidden, None).expect("evaluates");
    assert_eq!(v.status, S::InProgress, "{}", v.reason);
    assert!(!v.predicates[0].holds);
    // Without the latch the paper's literal rule blocks.
    let strict = Evaluator::new(EvalConfig { latch_ready: false, done_when_met: false, ..Default::default() });
    let mut h = History::new();
    strict.evaluate(&mut h, &st, &on_table(0.0, 0.2), None).expect("evaluates");
    let v = strict.evaluate(&mut h, &st, &hidden, None).expect("evaluates");
    assert_eq!(v.status, S::Blocked);
}

#[test]
fn each_precondition_latches_on_its_own() {
    // VISIBLE holds first (the object still lifted off the table), then
    // SUPPORTED_BY (the object put down, now hidden): each was verified, so
    // the subtask is ready, and done when its success condition holds.
    let st = subtask(
        vec![is(K::Visible, &[("object", "obj_1")], 1), is(K::SupportedBy, &ON, 1)],
        vec![is(K::SupportedBy, &ON, 1)],
        30.0,
    );
    let mut hidden = on_table(0.1, 0.0);
    hidden.objects[0].visible = false;
    hidden.objects[0].stale_for = 1;
    let mut h = History::new();
    let v = evaluate(&mut h, &st, &on_table(0.0, 0.2), None).expect("evaluates");
    assert_eq!(v.status, S::Blocked, "{}", v.reason);
    assert!(v.reason.contains("SUPPORTED_BY") && !v.reason.contains("VISIBLE"), "{}", v.reason);
    let v = evaluate(&mut h, &st, &hidden, None).expect("evaluates");
    assert!(!v.predicates[0].holds);
    assert_eq!(v.status, S::Done, "{}", v.reason);
    // without the latch both must hold at once
    let strict = Evaluator::new(EvalConfig { latch_ready: false, done_when_met: false, ..Default::default() });
    let mut h = History::new();
    strict.evaluate(&mut h, &st, &on_table(0.0, 0.2), None).expect("evaluates");
    let v = strict.evaluate(&mut h, &st, &hidden, None).expect("evaluates");
    assert_eq!(v.status, S::Blocked, "{}", v.reason);
}

#[test]
fn timeout_counts_observation_time() {
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 1)], 1.0);
    let mut h = History::new();
    let mut out = vec![];
    // Stamps from 100 s on; the calls themselves take microseconds.
    for t in [100.0, 100.5, 101.0, 101.25] {
        let v = evaluate(&mut h, &st, &on_table(t, 0.3), None).expect("evaluates");
        out.push((v.status, v.elapsed_sec));
    }
    assert_eq!(out[0], (S::InProgress, 0.0));
    assert_eq!(out[2], (S::InProgress, 1.0), "at the timeout, not past it");
    assert_eq!(out[3].0, S::Failed);
    assert!((out[3].1 - 1.25).abs() < 1e-9);
    let v = evaluate(&mut h, &st, &on_table(101.5, 0.3), None).expect("evaluates");
    assert!(v.reason.contains("timeout"), "{}", v.reason);
    let f = feedback(&st, &v, &on_table(101.5, 0.3), 1).expect("feedback when failed");
    assert_eq!(f.failing.len(), 1);
    assert_eq!(f.failing[0].path, "success_conditions[0]");
    assert_eq!(f.failing[0].args[1].object.as_ref().map(|o| o.r#ref.as_str()), Some("table_1"));
    assert!(
        f.diagnostics.iter().any(|d| d.name == "success_conditions[0].height_gap" && (d.value - 0.3).abs() < 1e-12)
    );
    assert_eq!(f.retries, 1);
}

#[test]
fn uncertain_when_confidence_drops_and_never_done() {
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    let mut h = History::new();
    let v = evaluate(&mut h, &st, &on_table(0.0, 0.0), None).expect("evaluates");
    assert_eq!(v.status, S::Done);
    let mut low = on_table(0.1, 0.0);
    low.objects[0].confidence = 0.3;
    let v = evaluate(&mut h, &st, &low, None).expect("evaluates");
    assert!(v.uncertain && v.reobserve);
    assert_eq!(v.status, S::InProgress);
    assert!(v.predicates[0].holds && v.predicates[0].satisfied && v.predicates[0].uncertain);
    // (Confident in the previous frame: the threshold is 0.5 less the
    // hysteresis.)
    assert!(v.predicates[0].detail.contains("confidence 0.30 < 0.45"), "{}", v.predicates[0].detail);
    assert_eq!(v.diagnostic("obj_1.confidence"), Some(0.3));
}

/// A confidence hovering at the threshold does not flip the verdict frame
/// by frame: once confident, an argument turns weak only below
/// `min_confidence − confidence_hysteresis`, and once weak it is confident
/// again only from `min_confidence` up. Without the hysteresis every frame
/// under 0.5 is uncertain.
#[test]
fn confidence_at_the_threshold_has_hysteresis() {
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    let frame = |t: f64, q: f64| {
        let mut w = on_table(t, 0.0);
        w.objects[0].confidence = q;
        w
    };
    let run = |cfg: EvalConfig| {
        let e = Evaluator::new(cfg);
        let mut h = History::new();
        [0.48, 0.52, 0.47, 0.46, 0.44, 0.48, 0.49, 0.50, 0.46]
            .iter()
            .enumerate()
            .map(|(k, &q)| e.evaluate(&mut h, &st, &frame(k as f64 * 0.1, q), None).expect("evaluates").uncertain)
            .collect::<Vec<_>>()
    };
    assert_eq!(
        run(EvalConfig::default()),
        [true, false, false, false, true, true, true, false, false],
        "weak at first below 0.5; confident from 0.52 down to 0.46; weak from 0.44 until 0.50"
    );
    let plain = EvalConfig { confidence_hysteresis: 0.0, ..EvalConfig::default() };
    assert_eq!(run(plain), [true, false, true, true, true, true, true, false, true]);
}

#[test]
fn stale_inconsistent_and_jumping_tracks_are_uncertain() {
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    for edit in [
        Box::new(|o: &mut cybo_model::ObjectState| o.stale_for = 4) as Box<dyn Fn(&mut cybo_model::ObjectState)>,
        Box::new(|o| o.inconsistent = true),
    ] {
        let mut w = on_table(0.0, 0.0);
        edit(&mut w.objects[0]);
        let v = evaluate(&mut History::new(), &st, &w, None).expect("evaluates");
        assert!(v.uncertain && v.status != S::Done, "{v:?}");
    }
    // 1 m in 0.1 s is faster than anything the robot moves.
    let mut h = History::new();
    evaluate(&mut h, &st, &on_table(0.0, 0.0), None).expect("evaluates");
    let mut w = ws(0.1, vec![object("obj_1", [0.95, -0.05, 0.0], [1.05, 0.05, 0.1]), table()]);
    w.objects[0].centroid = Vec3::new(1.0, 0.0, 0.05);
    let v = evaluate(&mut h, &st, &w, None).expect("evaluates");
    assert!(v.uncertain, "{v:?}");
    assert!(v.predicates[0].detail.contains("jumped"), "{}", v.predicates[0].detail);
    // A plausible motion is not.
    let v = evaluate(&mut h, &st, &on_table(0.2, 0.0), None);
    assert!(v.map(|v| v.predicates[0].detail.contains("jumped")).unwrap_or(false), "back again is a jump too");
}

#[test]
fn invariant_violation_fails_after_n_frames() {
    let balanced = is(K::Balanced, &[], 2);
    let st = subtask(vec![balanced], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    let upright = robot(Some(base_at([0.0, 0.0, 0.75], Quat::IDENTITY)), vec![]);
    let tilted = robot(Some(base_at([0.0, 0.0, 0.75], axis_angle([0.0, 1.0, 0.0], 0.8))), vec![]);
    let mut h = History::new();
    let v = evaluate(&mut h, &st, &on_table(0.0, 0.3), Some(&upright)).expect("evaluates");
    assert_eq!(v.status, S::InProgress);
    assert_eq!(v.predicates[0].kind, ConditionKind::Invariant);
    let v = evaluate(&mut h, &st, &on_table(0.1, 0.3), Some(&tilted)).expect("evaluates");
    assert_eq!(v.status, S::InProgress, "one frame is not yet a violation with n = 2");
    // No robot state: not evaluable, does not count either way.
    let v = evaluate(&mut h, &st, &on_table(0.2, 0.3), None).expect("evaluates");
    assert_eq!(v.status, S::InProgress);
    assert!(v.uncertain);
    let v = evaluate(&mut h, &st, &on_table(0.3, 0.3), Some(&tilted)).expect("evaluates");
    assert_eq!(v.status, S::Failed);
    assert!(v.reason.contains("invariant BALANCED"), "{}", v.reason);
    let f = feedback(&st, &v, &on_table(0.3, 0.3), 0).expect("feedback");
    assert!(f.failing.iter().any(|p| p.path == "preconditions[0]"));
    // Even when the success conditions hold.
    let mut h = History::new();
    let st = subtask(vec![is(K::Balanced, &[], 1)], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    let v = evaluate(&mut h, &st, &on_table(0.0, 0.0), Some(&tilted)).expect("evaluates");
    assert_eq!(v.status, S::Failed);
}

#[test]
fn a_repeated_stamp_replaces_the_frame_and_time_never_goes_back() {
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 2)], 30.0);
    let mut h = History::new();
    for _ in 0..3 {
        let v = evaluate(&mut h, &st, &on_table(0.5, 0.0), None).expect("evaluates");
        assert_eq!(v.predicates[0].stable_count, 1);
    }
    assert_eq!(h.frames(), 1);
    let v = evaluate(&mut h, &st, &on_table(0.6, 0.0), None).expect("evaluates");
    assert_eq!(v.status, S::Done);
    let e = evaluate(&mut h, &st, &on_table(0.4, 0.0), None);
    assert!(matches!(e, Err(EvalError::StampRegressed { .. })), "{e:?}");
}

#[test]
fn diagnostics_carry_measures_margins_and_counts() {
    let st = subtask(vec![is(K::Visible, &[("object", "obj_1")], 1)], vec![is(K::SupportedBy, &ON, 3)], 30.0);
    let v = evaluate(&mut History::new(), &st, &on_table(0.0, 0.01), None).expect("evaluates");
    let d = |n: &str| v.diagnostic(n).unwrap_or(f64::NAN);
    assert!((d("success_conditions[0].height_gap") - 0.01).abs() < 1e-12);
    assert_eq!(d("success_conditions[0].footprint_overlap"), 1.0);
    assert!((d("success_conditions[0].threshold") - 0.015).abs() < 1e-12);
    assert!((d("success_conditions[0].margin") - 0.005).abs() < 1e-12);
    assert_eq!(d("success_conditions[0].stable_count"), 1.0);
    assert_eq!(d("preconditions[0].stable_count"), 1.0);
    assert_eq!(d("obj_1.confidence"), 0.9);
    assert_eq!(d("table_1.confidence"), 0.9);
    assert_eq!(d("elapsed_sec"), 0.0);
    assert!(v.diagnostics.iter().all(|d| d.value.is_finite()));
}

#[test]
fn a_changed_predicate_list_restarts_the_history() {
    let mut h = History::new();
    let st = subtask(vec![], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    evaluate(&mut h, &st, &on_table(0.0, 0.0), None).expect("evaluates");
    let st2 = subtask(vec![is(K::Visible, &[("object", "obj_1")], 1)], vec![is(K::SupportedBy, &ON, 1)], 30.0);
    let v = evaluate(&mut h, &st2, &on_table(5.0, 0.0), None).expect("evaluates");
    assert_eq!(v.elapsed_sec, 0.0);
    assert_eq!(h.frames(), 1);
}

#[test]
fn an_entity_gone_from_where_it_was_seen_fails_its_placement_for_certain() {
    let inside = [("object", "obj_1"), ("container", "table_1")];
    let st = subtask(vec![], vec![is(K::Inside, &inside, 3), is(K::SupportedBy, &ON, 3)], 30.0);
    // not in the workspace: unevaluable, uncertain
    let v = evaluate(&mut History::new(), &st, &ws(0.0, vec![table()]), None).expect("evaluates");
    assert!(v.predicates.iter().all(|p| !p.holds && p.uncertain), "{:?}", v.predicates);
    // looked for where it was and gone: false for certain, and said so
    let mut gone = ws(0.0, vec![table()]);
    gone.absent = vec!["obj_1".to_owned()];
    let v = evaluate(&mut History::new(), &st, &gone, None).expect("evaluates");
    for p in &v.predicates {
        assert!(!p.holds && !p.uncertain, "{p:?}");
        assert!(p.detail.contains("`obj_1` is gone from where it was last seen"), "{}", p.detail);
    }
    assert!(!v.uncertain, "{v:?}");
    // a negated condition is not decided by absence
    let not_inside = pred(K::Inside, &inside, cybo_model::Op::Eq, cybo_model::PredicateValue::Bool(false), 1);
    let st = subtask(vec![], vec![not_inside], 30.0);
    let v = evaluate(&mut History::new(), &st, &gone, None).expect("evaluates");
    assert!(v.predicates[0].uncertain, "{:?}", v.predicates[0]);
}

#[test]
fn a_stale_object_last_seen_far_from_its_container_is_not_in_it_for_certain() {
    let inside = [("object", "bottle_1"), ("container", "tray_1")];
    let st = subtask(vec![], vec![is(K::Inside, &inside, 3)], 30.0);
    let tray = object("tray_1", [0.3, -0.6, 0.75], [0.6, -0.4, 0.8]);
    let bottle = |x: f64, sigma: f64| {
        let mut b = object("bottle_1", [x - 0.03, -0.53, 0.0], [x + 0.03, -0.47, 0.22]);
        b.stale_for = 60;
        b.confidence = 0.0;
        b.visible = false;
        b.position_sigma = sigma;
        b
    };
    // on the floor 3.3 m from the tray, σ 0.6 m: 3σ + 0.1 = 1.9 m < 3.3 m
    let v =
        evaluate(&mut History::new(), &st, &ws(0.0, vec![tray.clone(), bottle(3.9, 0.6)]), None).expect("evaluates");
    let p = &v.predicates[0];
    assert!(!p.holds && !p.uncertain, "{p:?}");
    assert!(p.detail.contains("`bottle_1` was last seen") && p.detail.contains("from `tray_1`"), "{}", p.detail);
    // the same σ and 1 m off: a stale estimate could be that wrong
    let v =
        evaluate(&mut History::new(), &st, &ws(0.0, vec![tray.clone(), bottle(1.6, 0.6)]), None).expect("evaluates");
    assert!(v.predicates[0].uncertain, "{:?}", v.predicates[0]);
    // a faded container decides nothing
    let mut faded_tray = tray;
    faded_tray.stale_for = 60;
    let v = evaluate(&mut History::new(), &st, &ws(0.0, vec![faded_tray, bottle(3.9, 0.6)]), None).expect("evaluates");
    assert!(v.predicates[0].uncertain, "{:?}", v.predicates[0]);
}

/// REACHABLE reports the vertical part of the shoulder's distance to the
/// box (`reach_height_gap`, > 0 below the shoulder, < 0 above): the part no
/// stance shortens, which tells the planner an object on the floor from
/// one a step away.
#[test]
fn reachable_reports_how_far_below_or_above_the_shoulder_the_box_is() {
    let st = subtask(vec![], vec![is(K::Reachable, &[("object", "obj_1")], 1)], 30.0);
    // The base frame at the origin puts the shoulders at z = 0.292.
    let base = Some(robot(Some(base_at([0.0, 0.0, 0.0], Quat::IDENTITY)), vec![]));
    let gap = |min: [f64; 3], max: [f64; 3]| {
        let v = evaluate(&mut History::new(), &st, &ws(0.0, vec![object("obj_1", min, max)]), base.as_ref())
            .expect("evaluates");
        v.diagnostic("success_conditions[0].reach_height_gap").unwrap_or(f64::NAN)
    };
    // On the "floor" 0.9 m below: its top is 0.67 m under the shoulder.
    assert!((gap([0.2, -0.1, -0.6], [0.3, 0.0, -0.378]) - 0.67).abs() < 1e-9);
    // Above: its bottom 0.3 m over the shoulder.
    assert!((gap([0.2, -0.1, 0.592], [0.3, 0.0, 0.7]) + 0.3).abs() < 1e-9);
    // Spanning the shoulder's height: nothing to bridge vertically.
    assert_eq!(gap([1.5, -0.1, 0.0], [1.6, 0.0, 0.5]), 0.0);
}

/// A precondition the outcome itself undid (HOLDING once the person took
/// the drink; here VISIBLE of an object the hand now hides) does not keep a
/// met subtask from being done; the paper's literal rule (no latch,
/// `done_when_met` off) blocks it.
#[test]
fn a_met_subtask_is_done_though_a_precondition_fails_now() {
    let st = subtask(vec![is(K::Visible, &[("object", "obj_1")], 1)], vec![is(K::SupportedBy, &ON, 2)], 30.0);
    let hidden = |t: f64| {
        let mut w = on_table(t, 0.0);
        w.objects[0].visible = false;
        w.objects[0].stale_for = 1;
        w
    };
    let mut h = History::new();
    let v = evaluate(&mut h, &st, &hidden(0.0), None).expect("evaluates");
    assert!(!v.predicates[0].holds && !v.uncertain, "{v:?}");
    assert_eq!(v.status, S::Blocked, "not yet stable: {}", v.reason);
    let v = evaluate(&mut h, &st, &hidden(0.1), None).expect("evaluates");
    assert_eq!(v.status, S::Done, "{}", v.reason);
    let strict = Evaluator::new(EvalConfig { latch_ready: false, done_when_met: false, ..Default::default() });
    let mut h = History::new();
    strict.evaluate(&mut h, &st, &hidden(0.0), None).expect("evaluates");
    let v = strict.evaluate(&mut h, &st, &hidden(0.1), None).expect("evaluates");
    assert_eq!(v.status, S::Blocked, "{}", v.reason);
}
