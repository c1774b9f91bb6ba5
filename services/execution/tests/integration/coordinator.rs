//! Every primitive completes on the kinematic arm; the coordinator walks,
//! repositions, pauses and reports.

use crate::sim::{KinSim, standing};
use cybo_execution::coordinator::{ExecStatus, Executor, ExecutorConfig, Reason, StepInput, TickOutput};
use cybo_execution::gait::Primitive;
use cybo_execution::kinematics::Side;
use cybo_execution::primitives::Phase;
use cybo_execution::types::{
    Action, ArmRequest, Feedback, LocomotionSpec, ManipulationSpec, Obstacle, Pose2, Subtask, SubtaskKind, TargetHandle,
};
use std::collections::BTreeSet;

#[test]
fn a_far_target_without_a_clear_stance_is_walked_to_for_a_closer_look() {
    // the cup seen in the middle of the table: no stance within reach is
    // clear of it, but from 4.5 m that may be the coarse view
    let mut sim = KinSim::new(standing(-3.0, 0.0, 0.0), vec![table()], vec![cup(1.5, 0.0)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let sub = walk_to_target();
    let t = sim.object("obj_1").clone();
    let info = ex.begin(&sub, Some(&t), None, &sim.world(), &sim.state).unwrap();
    assert!(info.approach);
    for _ in 0..1500 {
        let out = walk_tick(&mut ex, &mut sim, Some(&t));
        match out.status {
            ExecStatus::Running => continue,
            // looked again from 1 m: still no stance, and it says so
            ExecStatus::NeedsRecovery(reason) => {
                assert_eq!(reason, Reason::NoStance);
                let p = sim.state.pose2();
                assert!((p.x - 0.5).abs() < 0.15 && p.y.abs() < 0.15, "stopped at {p:?}");
                return;
            }
            other => panic!("{other:?}"),
        }
    }
    panic!("did not arrive: {:?}", sim.state.pose2());
}

#[test]
fn a_walk_blocked_just_short_of_its_stance_has_arrived() {
    // the table's near edge is really nearer than the workspace says: the
    // base stops at x = 0.75, about 14 cm short of the stance (x ≈ 0.89,
    // 0.26 m clear of the perceived edge at 1.15), and the walk ends there
    // instead of pushing on until the timeout
    let mut sim = KinSim::new(standing(0.0, 0.0, 0.0), vec![table()], vec![cup(1.25, 0.0)]);
    sim.stop_x = Some(0.75);
    let mut ex = Executor::new(cfg()).unwrap();
    let t = sim.object("obj_1").clone();
    ex.begin(&walk_to_target(), Some(&t), None, &sim.world(), &sim.state).unwrap();
    for i in 0..600 {
        let out = walk_tick(&mut ex, &mut sim, Some(&t));
        match out.status {
            ExecStatus::Running => continue,
            ExecStatus::Succeeded => {
                let p = sim.state.pose2();
                assert!((p.x - 0.75).abs() < 1e-9, "stopped at {p:?}");
                assert!(i < 150, "took {i} ticks");
                return;
            }
            other => panic!("{other:?}"),
        }
    }
    panic!("never arrived: {:?}", sim.state.pose2());
}

#[test]
fn idle_arms_hang_at_the_side_inside_the_base_footprint() {
    // tidy-desk seed 2: the unused left forearm, held forward at the desk's
    // height, swept a bottle off the desk as the body turned at its edge
    let mut sim = KinSim::new(standing(0.0, 0.0, 0.0), vec![table()], vec![cup(1.25, 0.0)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let t = sim.object("obj_1").clone();
    let reach = |hand: nalgebra::Vector3<f64>, sim: &KinSim| {
        let p = sim.state.pose2();
        (hand.x - p.x).hypot(hand.y - p.y)
    };
    // arms at zero: both hands 0.3 m in front of the pelvis
    assert!(reach(sim.hand_world(Side::Left), &sim) > 0.25);
    ex.begin(&walk_to_target(), Some(&t), None, &sim.world(), &sim.state).unwrap();
    for _ in 0..40 {
        walk_tick(&mut ex, &mut sim, Some(&t));
    }
    for side in [Side::Left, Side::Right] {
        let arm = ex.arm(side);
        let stow = arm.stowed_posture().expect("the G1 arm has a stowed posture");
        for (j, want) in arm.joint_indices().iter().zip(&stow) {
            assert!((sim.state.q[*j] - want).abs() < 1e-6, "{side:?} joint {j}: {} vs {want}", sim.state.q[*j]);
        }
        let r = reach(sim.hand_world(side), &sim);
        assert!(r < 0.22, "{side:?} hand {r:.3} m from the base axis");
        assert!(sim.hand_world(side).z < 0.7, "{side:?} hand below a desk's top");
    }
    // a right-arm reach moves the right arm; the left stays stowed
    let sim2 = KinSim::new(standing(0.95, 0.15, 0.0), vec![table()], vec![cup(1.24, -0.15)]);
    let t = sim2.object("obj_1").clone();
    ex.begin(&manip(2, Action::Reach, ArmRequest::Right, true), Some(&t), None, &sim2.world(), &sim2.state).unwrap();
    let world = sim2.world();
    let out = ex
        .step(StepInput {
            state: &sim2.state,
            world: &world,
            target: None,
            destination: None,
            feedback: Feedback::nominal(),
        })
        .unwrap();
    let sides: Vec<Side> = out.arms.iter().map(|a| a.side).collect();
    assert_eq!(sides, vec![Side::Right, Side::Left], "the reach's arm, then the stowing one");
    // its setpoints go from the measured posture towards the stowed one
    let left = ex.arm(Side::Left);
    let stow = left.stowed_posture().unwrap();
    let last = out.arms[1].points.last().unwrap();
    assert_eq!(out.arms[1].joint_indices, left.joint_indices());
    for ((next, want), j) in last.q.iter().zip(&stow).zip(left.joint_indices()) {
        let now = sim2.state.q[*j];
        assert!((next - want).abs() <= (now - want).abs(), "joint {j}: {now} -> {next}, stowed {want}");
    }
}

/// One nominal tick of a walk, applied to the body.
fn walk_tick(ex: &mut Executor, sim: &mut KinSim, target: Option<&TargetHandle>) -> TickOutput {
    let world = sim.world();
    let out = ex
        .step(StepInput { state: &sim.state, world: &world, target, destination: None, feedback: Feedback::nominal() })
        .unwrap();
    sim.apply(&out, 0.1);
    out
}

/// A LOCOMOTION subtask to the target's stance.
fn walk_to_target() -> Subtask {
    Subtask {
        subtask_id: 1,
        kind: SubtaskKind::Locomotion,
        manipulation: None,
        locomotion: LocomotionSpec::default(),
        timeout_sec: 120.0,
    }
}

fn cfg() -> ExecutorConfig {
    let mut c = ExecutorConfig::default();
    c.mpc.time_limit = 1.0; // debug builds of Clarabel are slow
    c
}

fn table() -> Obstacle {
    Obstacle { id: "table_1".into(), center: [1.5, 0.0, 0.375], half_extents: [0.35, 0.6, 0.375], yaw: 0.0 }
}

fn cup(x: f64, y: f64) -> TargetHandle {
    TargetHandle {
        ref_id: "obj_1".into(),
        centroid: [x, y, 0.80],
        extent: [0.07, 0.07, 0.10],
        yaw: 0.0,
        confidence: 0.9,
    }
}

fn bin() -> TargetHandle {
    TargetHandle {
        ref_id: "bin_1".into(),
        centroid: [1.25, -0.45, 0.80],
        extent: [0.16, 0.16, 0.10],
        yaw: 0.0,
        confidence: 0.9,
    }
}

fn manip(id: u32, action: Action, arm: ArmRequest, mpc: bool) -> Subtask {
    Subtask {
        subtask_id: id,
        kind: SubtaskKind::Manipulation,
        manipulation: Some(ManipulationSpec { arm, action, use_upper_body_mpc: mpc }),
        locomotion: LocomotionSpec::default(),
        timeout_sec: 60.0,
    }
}

struct Run {
    last: TickOutput,
    phases: Vec<Phase>,
    gaits: BTreeSet<Primitive>,
}

fn run(
    ex: &mut Executor,
    sim: &mut KinSim,
    sub: &Subtask,
    target: &str,
    dest: Option<&str>,
    fb: impl Fn(&KinSim) -> Feedback,
    max_ticks: usize,
) -> Run {
    let t = sim.object(target).clone();
    let d = dest.map(|d| sim.object(d).clone());
    ex.begin(sub, Some(&t), d.as_ref(), &sim.world(), &sim.state).unwrap();
    let mut phases = Vec::new();
    let mut gaits = BTreeSet::new();
    for _ in 0..max_ticks {
        let world = sim.world();
        let t = sim.object(target).clone();
        let d = dest.map(|d| sim.object(d).clone());
        let out = ex
            .step(StepInput {
                state: &sim.state,
                world: &world,
                target: Some(&t),
                destination: d.as_ref(),
                feedback: fb(sim),
            })
            .unwrap();
        if phases.last() != Some(&out.phase) {
            phases.push(out.phase);
        }
        if out.base.velocity.vx.abs() + out.base.velocity.vy.abs() + out.base.velocity.wz.abs() > 1e-9 {
            gaits.insert(out.base.gait.primitive());
        }
        for a in &out.arms {
            for p in &a.points {
                assert!(p.q.iter().all(|v| v.is_finite()));
            }
        }
        sim.apply(&out, 0.1);
        if out.status != ExecStatus::Running {
            return Run { last: out, phases, gaits };
        }
    }
    panic!("no result after {max_ticks} ticks; phases {phases:?}");
}

fn nominal(_: &KinSim) -> Feedback {
    Feedback::nominal()
}

#[test]
fn pick_and_place_from_afar_with_the_mpc() {
    let mut sim = KinSim::new(standing(0.0, 0.3, 0.0), vec![table()], vec![cup(1.24, 0.05), bin()]);
    let mut ex = Executor::new(cfg()).unwrap();
    let r =
        run(&mut ex, &mut sim, &manip(1, Action::Place, ArmRequest::Auto, true), "obj_1", Some("bin_1"), nominal, 900);
    assert_eq!(r.last.status, ExecStatus::Succeeded, "phases {:?}", r.phases);
    assert!(r.last.complete);
    for p in [
        Phase::Approach,
        Phase::PreGrasp,
        Phase::GraspApproach,
        Phase::Close,
        Phase::Lift,
        Phase::Clear,
        Phase::OverDestination,
        Phase::Lower,
        Phase::Release,
        Phase::Retreat,
    ] {
        assert!(r.phases.contains(&p), "missing {p:?} in {:?}", r.phases);
    }
    assert!(r.gaits.contains(&Primitive::ForwardWalk), "{:?}", r.gaits);
    let c = sim.object("obj_1").centroid;
    let b = bin();
    assert!((c[0] - b.centroid[0]).abs() < 0.08 && (c[1] - b.centroid[1]).abs() < 0.08, "cup at {c:?}");
    assert!(sim.objects.iter().all(|o| o.attached.is_none()));
}

#[test]
fn a_target_in_reach_but_out_of_view_is_turned_to_before_the_grasp() {
    // the cup within the right hand's reach but 35° to the right (the last
    // place left the body facing the tray; the camera sees ±27.6°): the
    // base turns in place first, then grasps
    let mut sim = KinSim::new(standing(0.95, 0.15, 0.0), vec![table()], vec![cup(1.24, -0.05)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let t = sim.object("obj_1").clone();
    let start = sim.state.pose2();
    let info =
        ex.begin(&manip(1, Action::Grasp, ArmRequest::Right, false), Some(&t), None, &sim.world(), &sim.state).unwrap();
    assert!(info.approach, "a turn first");
    let r = run(&mut ex, &mut sim, &manip(1, Action::Grasp, ArmRequest::Right, false), "obj_1", None, nominal, 400);
    assert_eq!(r.last.status, ExecStatus::Succeeded, "{:?}", r.phases);
    let p = sim.state.pose2();
    assert!(p.dist([start.x, start.y]) < 0.02, "turned where it stood: {start:?} -> {p:?}");
    let l = p.to_local([1.24, -0.05]);
    assert!(l[1].atan2(l[0]).abs() < 0.42, "the cup is in view: {l:?}");
    assert!(r.gaits.iter().all(|g| matches!(g, Primitive::TurnLeft | Primitive::TurnRight)), "{:?}", r.gaits);
    assert!(sim.objects[0].attached.is_some(), "grasped");
    // facing it already: no turn
    let sim = KinSim::new(standing(0.95, 0.15, -0.5), vec![table()], vec![cup(1.24, -0.05)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let t = sim.object("obj_1").clone();
    let info =
        ex.begin(&manip(1, Action::Grasp, ArmRequest::Right, false), Some(&t), None, &sim.world(), &sim.state).unwrap();
    assert!(!info.approach);
}

#[test]
fn grasp_lift_release_retract_each_complete_with_the_ik_fallback() {
    let mut sim = KinSim::new(standing(0.95, 0.15, 0.0), vec![table()], vec![cup(1.24, -0.05)]);
    let mut ex = Executor::new(cfg()).unwrap();
    for (k, a) in [Action::Reach, Action::Grasp, Action::Lift, Action::Release, Action::Retract].into_iter().enumerate()
    {
        let r = run(&mut ex, &mut sim, &manip(k as u32, a, ArmRequest::Right, false), "obj_1", None, nominal, 400);
        assert_eq!(r.last.status, ExecStatus::Succeeded, "{a:?}: {:?}", r.phases);
        if a == Action::Lift {
            assert!(sim.object("obj_1").centroid[2] > 0.88, "lifted: {:?}", sim.object("obj_1").centroid);
        }
    }
    assert!(sim.objects[0].attached.is_none());
}

/// The body beside the table holding the cup it has just grasped, and a
/// person's hand 1.8 m away.
fn holding_the_cup_for_a_person() -> (KinSim, Executor) {
    let person = TargetHandle {
        ref_id: "hand_1".into(),
        centroid: [0.3, -1.6, 1.0],
        extent: [0.1, 0.1, 0.1],
        yaw: 0.0,
        confidence: 0.8,
    };
    let mut sim = KinSim::new(standing(0.95, 0.15, 0.0), vec![table()], vec![cup(1.24, -0.05), person]);
    let mut ex = Executor::new(cfg()).unwrap();
    let g = run(&mut ex, &mut sim, &manip(1, Action::Grasp, ArmRequest::Right, true), "obj_1", None, nominal, 400);
    assert_eq!(g.last.status, ExecStatus::Succeeded);
    (sim, ex)
}

#[test]
fn a_handover_taken_on_the_way_opens_the_empty_hand_and_retracts() {
    let (mut sim, mut ex) = holding_the_cup_for_a_person();
    let sub = manip(2, Action::Handover, ArmRequest::Auto, true);
    let t = sim.object("obj_1").clone();
    let d = sim.object("hand_1").clone();
    ex.begin(&sub, Some(&t), Some(&d), &sim.world(), &sim.state).unwrap();
    let mut phases = Vec::new();
    for i in 0..600 {
        if i == 5 {
            // the person reaches for it while the robot walks up, and has it
            sim.objects[0].attached = None;
            sim.objects[0].handle.centroid = [0.3, -1.6, 1.0];
        }
        let world = sim.world();
        let out = ex
            .step(StepInput {
                state: &sim.state,
                world: &world,
                target: Some(&t),
                destination: Some(&d),
                feedback: Feedback::nominal(),
            })
            .unwrap();
        if phases.last() != Some(&out.phase) {
            phases.push(out.phase);
        }
        sim.apply(&out, 0.1);
        if out.status != ExecStatus::Running {
            assert_eq!(out.status, ExecStatus::Succeeded, "{phases:?}");
            assert!(phases.contains(&Phase::Release) && phases.contains(&Phase::Retract), "{phases:?}");
            assert!(!phases.contains(&Phase::Present), "nothing left to present: {phases:?}");
            assert!(sim.state.right_hand.closure < 0.1, "the hand is open");
            return;
        }
    }
    panic!("never finished: {phases:?}");
}

#[test]
fn handover_waits_for_the_take_and_carries_while_walking() {
    let (mut sim, mut ex) = holding_the_cup_for_a_person();
    // the person takes it once the hand has been presented for a second
    let taken = |s: &KinSim| Feedback {
        handed_over: (s.hand_world(Side::Right) - s.object("hand_1").center()).norm() < 0.2,
        ..Feedback::nominal()
    };
    let r = run(
        &mut ex,
        &mut sim,
        &manip(2, Action::Handover, ArmRequest::Auto, true),
        "obj_1",
        Some("hand_1"),
        taken,
        900,
    );
    assert_eq!(r.last.status, ExecStatus::Succeeded, "{:?}", r.phases);
    assert!(r.phases.contains(&Phase::WaitTake) && r.phases.contains(&Phase::Retract), "{:?}", r.phases);
    assert!(r.gaits.contains(&Primitive::CarryAndWalk), "carry gait while holding: {:?}", r.gaits);
}

#[test]
fn bimanual_reach_uses_both_arms() {
    let mut box_ = cup(1.24, 0.0);
    box_.extent = [0.2, 0.3, 0.12];
    let mut sim = KinSim::new(standing(0.92, 0.0, 0.0), vec![table()], vec![box_]);
    let mut ex = Executor::new(cfg()).unwrap();
    let r = run(&mut ex, &mut sim, &manip(1, Action::Reach, ArmRequest::Both, true), "obj_1", None, nominal, 300);
    assert_eq!(r.last.status, ExecStatus::Succeeded, "{:?}", r.phases);
    assert_eq!(r.last.telemetry.arms, vec![Side::Left, Side::Right]);
    let (l, rr) = (sim.hand_world(Side::Left), sim.hand_world(Side::Right));
    assert!(l.y - rr.y > 0.2, "hands apart: {l:?} {rr:?}");
}

#[test]
fn locomotion_subtask_walks_to_the_stance_around_the_table() {
    let mut sim = KinSim::new(standing(3.0, 0.0, std::f64::consts::PI), vec![table()], vec![cup(1.3, 0.0)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let sub = walk_to_target();
    let t = sim.object("obj_1").clone();
    ex.begin(&sub, Some(&t), None, &sim.world(), &sim.state).unwrap();
    let tb = table();
    for _ in 0..1500 {
        let out = walk_tick(&mut ex, &mut sim, None);
        let p = sim.state.pose2();
        assert!(tb.footprint_distance([p.x, p.y]) > 0.15, "{p:?}");
        if out.status == ExecStatus::Succeeded {
            let l = p.to_local([1.3, 0.0]);
            assert!(l[0] > 0.25 && l[0] < 0.55, "target ahead: {l:?}");
            return;
        }
        assert_eq!(out.status, ExecStatus::Running);
    }
    panic!("did not arrive: {:?}", sim.state.pose2());
}

#[test]
fn safety_pauses_and_tracking_faults_request_recovery() {
    let mut sim = KinSim::new(standing(0.95, 0.15, 0.0), vec![table()], vec![cup(1.24, -0.15)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let sub = manip(1, Action::Reach, ArmRequest::Right, true);
    let t = sim.object("obj_1").clone();
    ex.begin(&sub, Some(&t), None, &sim.world(), &sim.state).unwrap();
    let world = sim.world();
    let unsafe_fb = Feedback { safety_ok: false, ..Feedback::nominal() };
    let out = ex
        .step(StepInput { state: &sim.state, world: &world, target: None, destination: None, feedback: unsafe_fb })
        .unwrap();
    assert_eq!(out.status, ExecStatus::Paused(Reason::Safety));
    for a in &out.arms {
        assert_eq!(a.points.len(), 1);
        for (i, v) in a.joint_indices.iter().zip(&a.points[0].q) {
            assert_eq!(*v, sim.state.q[*i], "held at the measured posture");
        }
    }
    // the body stops following: after a few ticks the arm pauses for recovery
    sim.freeze_arms = true;
    let mut status = ExecStatus::Running;
    for _ in 0..60 {
        let out = ex
            .step(StepInput {
                state: &sim.state,
                world: &world,
                target: None,
                destination: None,
                feedback: Feedback::nominal(),
            })
            .unwrap();
        sim.apply(&out, 0.1);
        status = out.status;
        if status != ExecStatus::Running {
            break;
        }
    }
    assert_eq!(status, ExecStatus::NeedsRecovery(Reason::TrackingError));
}

#[test]
fn unreachable_targets_are_reported() {
    // on a high shelf, and repositioning is not allowed
    let shelf = Obstacle { id: "shelf_1".into(), center: [1.5, 0.0, 0.9], half_extents: [0.2, 0.5, 0.9], yaw: 0.0 };
    let mut high = cup(1.32, 0.0);
    high.centroid[2] = 1.85;
    let mut sim = KinSim::new(standing(0.95, 0.0, 0.0), vec![shelf], vec![high]);
    let mut c = cfg();
    c.max_repositions = 0;
    let mut ex = Executor::new(c).unwrap();
    let r = run(&mut ex, &mut sim, &manip(1, Action::Reach, ArmRequest::Right, true), "obj_1", None, nominal, 300);
    assert_eq!(r.last.status, ExecStatus::NeedsRecovery(Reason::Unreachable), "{:?}", r.phases);
}

#[test]
fn bad_input_names_the_field() {
    let sim = KinSim::new(standing(0.0, 0.0, 0.0), vec![table()], vec![cup(1.3, 0.0)]);
    let mut ex = Executor::new(cfg()).unwrap();
    let sub = manip(1, Action::Grasp, ArmRequest::Auto, true);
    let err = ex.begin(&sub, None, None, &sim.world(), &sim.state).unwrap_err();
    assert_eq!(err.field(), Some("target"));
    let t = sim.object("obj_1").clone();
    let mut bad = sim.state.clone();
    bad.q[17] = f64::NAN;
    assert_eq!(ex.begin(&sub, Some(&t), None, &sim.world(), &bad).unwrap_err().field(), Some("robot_state.q[17]"));
    let mut loco = Subtask { kind: SubtaskKind::Locomotion, manipulation: None, ..sub.clone() };
    loco.locomotion.gait_id = Some(12);
    assert_eq!(
        ex.begin(&loco, Some(&t), None, &sim.world(), &sim.state).unwrap_err().field(),
        Some("subtask.locomotion.gait_id")
    );
    loco.locomotion =
        LocomotionSpec { goal: Some(Pose2 { x: f64::NAN, y: 0.0, yaw: 0.0 }), ..LocomotionSpec::default() };
    assert_eq!(
        ex.begin(&loco, None, None, &sim.world(), &sim.state).unwrap_err().field(),
        Some("subtask.locomotion.goal[0]")
    );
    let place = manip(2, Action::Place, ArmRequest::Auto, true);
    assert_eq!(ex.begin(&place, Some(&t), None, &sim.world(), &sim.state).unwrap_err().field(), Some("destination"));
    let world = sim.world();
    let err = ex
        .step(StepInput {
            state: &sim.state,
            world: &world,
            target: None,
            destination: None,
            feedback: Feedback::nominal(),
        })
        .unwrap_err();
    assert!(matches!(err, cybo_execution::ExecError::FailedPrecondition(_)), "{err}");
}

#[test]
fn the_waist_can_join_the_arm_chain() {
    let mut sim = KinSim::new(standing(0.95, 0.15, 0.0), vec![table()], vec![cup(1.24, -0.15)]);
    let mut c = cfg();
    c.include_waist = true;
    let mut ex = Executor::new(c).unwrap();
    assert_eq!(ex.arm(Side::Right).dof(), 10);
    let r = run(&mut ex, &mut sim, &manip(1, Action::Reach, ArmRequest::Right, true), "obj_1", None, nominal, 300);
    assert_eq!(r.last.status, ExecStatus::Succeeded, "{:?}", r.phases);
    assert_eq!(r.last.arms[0].joint_indices[..3], [12, 13, 14]);
}

#[test]
fn the_torso_leans_to_grasp_far_across_the_table() {
    // 18 cm behind the table's edge, from the closest stance clear of it:
    // beyond the upright arm, within reach once the torso leans forward
    let far = || KinSim::new(standing(0.94, 0.2, 0.0), vec![table()], vec![cup(1.33, 0.02)]);
    let grasp = manip(1, Action::Grasp, ArmRequest::Right, true);

    let mut upright = cfg();
    upright.max_lean = 0.0;
    let mut sim = far();
    let mut ex = Executor::new(upright).unwrap();
    let r = run(&mut ex, &mut sim, &grasp, "obj_1", None, nominal, 600);
    assert_ne!(r.last.status, ExecStatus::Succeeded, "upright: {:?}", r.phases);
    assert!(sim.state.q[cybo_g1::WAIST_PITCH].abs() < 1e-12, "no lean when disabled");

    let mut sim = far();
    let mut ex = Executor::new(cfg()).unwrap();
    let r = run(&mut ex, &mut sim, &grasp, "obj_1", None, nominal, 600);
    assert_eq!(r.last.status, ExecStatus::Succeeded, "leaning: {:?}", r.phases);
    let lean = sim.state.q[cybo_g1::WAIST_PITCH];
    assert!(lean > 0.05 && lean <= ex.config().max_lean + 1e-9, "lean {lean}");
    assert!(sim.objects[0].attached.is_some(), "the cup is in the hand");
    // RETRACT straightens the torso up again
    let r = run(&mut ex, &mut sim, &manip(2, Action::Retract, ArmRequest::Right, true), "obj_1", None, nominal, 300);
    assert_eq!(r.last.status, ExecStatus::Succeeded, "{:?}", r.phases);
    assert!(sim.state.q[cybo_g1::WAIST_PITCH].abs() < 1e-6, "upright again");
}
