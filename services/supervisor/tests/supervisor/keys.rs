//! Table-driven: every predicate key true, false and at its threshold.

use crate::common::*;
use cybo_model::{HandSide, Op, PredicateKey as K, PredicateValue as V, Quat};
use cybo_supervisor::{History, RobotView, evaluate};

struct Case {
    name: &'static str,
    pred: cybo_model::Predicate,
    objects: Vec<cybo_model::ObjectState>,
    robot: Option<RobotView>,
    holds: bool,
    /// Expected φ, when the case pins it.
    phi: Option<f64>,
}

fn case(
    name: &'static str,
    pred: cybo_model::Predicate,
    objects: Vec<cybo_model::ObjectState>,
    robot: Option<RobotView>,
    holds: bool,
    phi: Option<f64>,
) -> Case {
    Case { name, pred, objects, robot, holds, phi }
}

fn cup(min_z: f64) -> cybo_model::ObjectState {
    object("obj_1", [-0.05, -0.05, min_z], [0.05, 0.05, min_z + 0.1])
}

fn with_conf(mut o: cybo_model::ObjectState, q: f64) -> cybo_model::ObjectState {
    o.confidence = q;
    o
}

fn with_sigma(mut o: cybo_model::ObjectState, s: f64) -> cybo_model::ObjectState {
    o.position_sigma = s;
    o
}

fn num(key: K, args: &[(&str, &str)], op: Op, v: f64) -> cybo_model::Predicate {
    pred(key, args, op, V::Number(v), 1)
}

fn identity_base(hands: Vec<cybo_model::EffectorState>) -> Option<RobotView> {
    Some(robot(Some(base_at([0.0, 0.0, 0.0], Quat::IDENTITY)), hands))
}

fn cases() -> Vec<Case> {
    let ob = [("object", "obj_1")];
    let on = [("object", "obj_1"), ("support", "table_1")];
    let inside = [("object", "obj_1"), ("container", "tray_1")];
    let rel = [("object", "obj_1"), ("reference", "box_1")];
    let tray = || object("tray_1", [0.0, 0.0, 0.0], [1.0, 1.0, 0.5]);
    let closed_at = |p: [f64; 3]| vec![hand(HandSide::Right, p, 1.0, true)];
    vec![
        // VISIBLE: φ = q when seen now, else 0; holds when φ >= 0.5.
        case("visible true", is(K::Visible, &ob, 1), vec![cup(0.0)], None, true, Some(0.9)),
        case("visible at threshold", is(K::Visible, &ob, 1), vec![with_conf(cup(0.0), 0.5)], None, true, Some(0.5)),
        case("visible below", is(K::Visible, &ob, 1), vec![with_conf(cup(0.0), 0.49)], None, false, Some(0.49)),
        case("visible absent", is(K::Visible, &ob, 1), vec![], None, false, Some(0.0)),
        case("not visible == false", pred(K::Visible, &ob, Op::Eq, V::Bool(false), 1), vec![], None, true, Some(0.0)),
        // SUPPORTED_BY: φ = |gap| over the support; eps_z = 0.015 + 2σ.
        case("on: resting", is(K::SupportedBy, &on, 1), vec![cup(0.0), table()], None, true, Some(0.0)),
        case("on: at eps_z", is(K::SupportedBy, &on, 1), vec![cup(0.015), table()], None, true, Some(0.015)),
        case("on: above eps_z", is(K::SupportedBy, &on, 1), vec![cup(0.016), table()], None, false, Some(0.016)),
        case(
            "on: noise widens eps_z",
            is(K::SupportedBy, &on, 1),
            vec![with_sigma(cup(0.02), 0.003), with_sigma(table(), 0.004)],
            None,
            true,
            Some(0.02),
        ),
        case(
            "on: off the edge",
            is(K::SupportedBy, &on, 1),
            vec![object("obj_1", [0.96, 0.0, 0.0], [1.06, 0.1, 0.1]), table()],
            None,
            false,
            Some(f64::INFINITY),
        ),
        // INSIDE: open-top containment ratio >= 0.5.
        case(
            "inside: in the tray",
            is(K::Inside, &inside, 1),
            vec![object("obj_1", [0.4, 0.4, 0.01], [0.6, 0.6, 0.9]), tray()],
            None,
            true,
            Some(1.0),
        ),
        case(
            "inside: half over the wall",
            is(K::Inside, &inside, 1),
            vec![object("obj_1", [0.5, 0.25, 0.125], [1.5, 0.75, 0.375]), tray()],
            None,
            true,
            Some(0.5),
        ),
        case(
            "inside: on the rim",
            is(K::Inside, &inside, 1),
            vec![object("obj_1", [0.4, 0.4, 0.5], [0.6, 0.6, 0.7]), tray()],
            None,
            false,
            Some(0.0),
        ),
        // NEAR: φ = gap − (mean dims sum)/6 <= 0.
        case(
            "near: touching",
            is(K::Near, &rel, 1),
            vec![
                object("obj_1", [-0.75, 0.0, 0.0], [0.0, 0.75, 0.75]),
                object("box_1", [0.0, 0.0, 0.0], [0.75, 0.75, 0.75]),
            ],
            None,
            true,
            Some(-0.25),
        ),
        case(
            "near: at the BDDL tolerance",
            is(K::Near, &rel, 1),
            vec![
                object("obj_1", [-0.75, 0.0, 0.0], [0.0, 0.75, 0.75]),
                object("box_1", [0.25, 0.0, 0.0], [1.0, 0.75, 0.75]),
            ],
            None,
            true,
            Some(0.0),
        ),
        case(
            "near: too far",
            is(K::Near, &rel, 1),
            vec![
                object("obj_1", [-0.75, 0.0, 0.0], [0.0, 0.75, 0.75]),
                object("box_1", [0.5, 0.0, 0.0], [1.25, 0.75, 0.75]),
            ],
            None,
            false,
            Some(0.25),
        ),
        // DISTANCE: centroid distance op v.
        case(
            "distance at v",
            num(K::Distance, &rel, Op::Le, 0.5),
            vec![at("obj_1", [0.0, 0.0, 0.0]), at("box_1", [0.5, 0.0, 0.0])],
            None,
            true,
            Some(0.5),
        ),
        case(
            "distance over v",
            num(K::Distance, &rel, Op::Le, 0.5),
            vec![at("obj_1", [0.0, 0.0, 0.0]), at("box_1", [0.75, 0.0, 0.0])],
            None,
            false,
            Some(0.75),
        ),
        case(
            "distance strict at v",
            num(K::Distance, &rel, Op::Lt, 0.5),
            vec![at("obj_1", [0.0, 0.0, 0.0]), at("box_1", [0.5, 0.0, 0.0])],
            None,
            false,
            Some(0.5),
        ),
        // HEIGHT_ABOVE: object.min_z − reference.max_z op v.
        case(
            "height above at v",
            num(K::HeightAbove, &[("object", "obj_1"), ("reference", "table_1")], Op::Ge, 0.125),
            vec![cup(0.125), table()],
            None,
            true,
            Some(0.125),
        ),
        case(
            "height above below v",
            num(K::HeightAbove, &[("object", "obj_1"), ("reference", "table_1")], Op::Ge, 0.125),
            vec![cup(0.0625), table()],
            None,
            false,
            Some(0.0625),
        ),
        // HOLDING: distance to a closed hand with contact <= 0.05 (+2σ).
        case(
            "holding in hand",
            is(K::Holding, &ob, 1),
            vec![at("obj_1", [0.25, 0.0, 0.0])],
            identity_base(closed_at([0.25, 0.0, 0.0])),
            true,
            Some(0.0),
        ),
        case(
            "holding at threshold",
            is(K::Holding, &ob, 1),
            vec![at("obj_1", [0.0, 0.0, 0.0])],
            identity_base(closed_at([0.05, 0.0, 0.0])),
            true,
            Some(0.05),
        ),
        case(
            "holding open hand",
            is(K::Holding, &[("object", "obj_1"), ("hand", "right_hand")], 1),
            vec![at("obj_1", [0.0, 0.0, 0.0])],
            identity_base(vec![hand(HandSide::Right, [0.0, 0.0, 0.0], 0.1, false)]),
            false,
            Some(f64::INFINITY),
        ),
        case(
            "holding: other hand named",
            is(K::Holding, &[("object", "obj_1"), ("hand", "left_hand")], 1),
            vec![at("obj_1", [0.0, 0.0, 0.0])],
            identity_base(vec![
                hand(HandSide::Right, [0.0, 0.0, 0.0], 1.0, true),
                hand(HandSide::Left, [1.0, 0.0, 0.0], 0.0, false),
            ]),
            false,
            Some(f64::INFINITY),
        ),
        // GRIPPER_OPEN: closure <= 0.2.
        case(
            "gripper open",
            is(K::GripperOpen, &[("hand", "right_hand")], 1),
            vec![],
            identity_base(vec![hand(HandSide::Right, [0.0; 3], 0.0, false)]),
            true,
            Some(0.0),
        ),
        case(
            "gripper at threshold",
            is(K::GripperOpen, &[("hand", "right_hand")], 1),
            vec![],
            identity_base(vec![hand(HandSide::Right, [0.0; 3], 0.2, false)]),
            true,
            Some(0.2),
        ),
        case(
            "gripper closed",
            is(K::GripperOpen, &[("hand", "right_hand")], 1),
            vec![],
            identity_base(vec![hand(HandSide::Right, [0.0; 3], 0.25, false)]),
            false,
            Some(0.25),
        ),
        // REACHABLE: shoulder to the nearest point of the box <= 0.55 (G1
        // shoulder at (0.004, ±0.1, 0.292); `at` boxes are ±1 cm).
        case(
            "reachable",
            is(K::Reachable, &ob, 1),
            vec![at("obj_1", [0.4, -0.1, 0.292])],
            identity_base(vec![]),
            true,
            None,
        ),
        case(
            "reachable just inside",
            is(K::Reachable, &ob, 1),
            vec![at("obj_1", [0.564 - 1e-9, -0.1, 0.292])],
            identity_base(vec![]),
            true,
            None,
        ),
        case(
            "reachable just outside",
            is(K::Reachable, &ob, 1),
            vec![at("obj_1", [0.564 + 1e-9, -0.1, 0.292])],
            identity_base(vec![]),
            false,
            None,
        ),
        case(
            "reachable by number",
            num(K::Reachable, &[("object", "obj_1"), ("hand", "left_hand")], Op::Le, 0.3),
            vec![at("obj_1", [0.214, 0.1, 0.292])],
            identity_base(vec![]),
            true,
            None,
        ),
        // ALIGNED: principal-axis angle (sign-free) <= 0.26 rad.
        case(
            "aligned",
            is(K::Aligned, &rel, 1),
            vec![
                oriented("obj_1", [0.2, 0.05, 0.05], axis_angle([0.0, 0.0, 1.0], 0.2)),
                oriented("box_1", [0.3, 0.1, 0.1], Quat::IDENTITY),
            ],
            None,
            true,
            None,
        ),
        case(
            "aligned, axis reversed",
            is(K::Aligned, &rel, 1),
            vec![
                oriented("obj_1", [0.2, 0.05, 0.05], axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI - 0.1)),
                oriented("box_1", [0.3, 0.1, 0.1], Quat::IDENTITY),
            ],
            None,
            true,
            None,
        ),
        case(
            "misaligned",
            is(K::Aligned, &rel, 1),
            vec![
                oriented("obj_1", [0.2, 0.05, 0.05], axis_angle([0.0, 0.0, 1.0], 0.3)),
                oriented("box_1", [0.3, 0.1, 0.1], Quat::IDENTITY),
            ],
            None,
            false,
            None,
        ),
        // UPRIGHT: tilt of the up axis <= 0.35 rad.
        case(
            "upright",
            is(K::Upright, &ob, 1),
            vec![oriented("obj_1", [0.05, 0.05, 0.1], axis_angle([1.0, 0.0, 0.0], 0.3))],
            None,
            true,
            None,
        ),
        case(
            "toppled",
            is(K::Upright, &ob, 1),
            vec![oriented("obj_1", [0.05, 0.05, 0.1], axis_angle([1.0, 0.0, 0.0], 0.4))],
            None,
            false,
            None,
        ),
        // CLEARED: count of (category) objects still on the support <= 0.
        case(
            "cleared: two cups left",
            is(K::Cleared, &[("support", "table_1")], 1),
            vec![table(), cup(0.0), object("cup_2", [0.3, 0.3, 0.0], [0.4, 0.4, 0.1])],
            None,
            false,
            Some(2.0),
        ),
        case(
            "cleared: empty",
            is(K::Cleared, &[("support", "table_1")], 1),
            vec![table(), object("cup_2", [0.3, 0.3, 0.3], [0.4, 0.4, 0.4])],
            None,
            true,
            Some(0.0),
        ),
        case(
            "cleared: only cups count",
            {
                let mut p = is(K::Cleared, &[("support", "table_1")], 1);
                p.categories = vec!["cup".to_owned()];
                p
            },
            vec![table(), object("book_1", [0.3, 0.3, 0.0], [0.4, 0.4, 0.1])],
            None,
            true,
            Some(0.0),
        ),
        // PERSON_NEAR: horizontal base-person distance <= 1.0.
        case(
            "person near",
            is(K::PersonNear, &[("person", "person_1")], 1),
            vec![at("person_1", [0.75, 0.0, 1.0])],
            identity_base(vec![]),
            true,
            Some(0.75),
        ),
        case(
            "person at 1 m",
            is(K::PersonNear, &[("person", "person_1")], 1),
            vec![at("person_1", [1.0, 0.0, 1.0])],
            identity_base(vec![]),
            true,
            Some(1.0),
        ),
        case(
            "person far",
            is(K::PersonNear, &[("person", "person_1")], 1),
            vec![at("person_1", [1.5, 0.0, 1.0])],
            identity_base(vec![]),
            false,
            Some(1.5),
        ),
        // HANDED_OVER: object at the person, not in a robot hand.
        case(
            "handed over",
            is(K::HandedOver, &[("object", "obj_1"), ("person", "person_1")], 1),
            vec![at("obj_1", [1.0, 0.0, 1.0]), object("person_1", [0.9, -0.3, 0.0], [1.2, 0.3, 1.7])],
            identity_base(vec![hand(HandSide::Right, [0.3, 0.0, 1.0], 0.0, false)]),
            true,
            Some(0.0),
        ),
        case(
            "still in the robot's hand",
            is(K::HandedOver, &[("object", "obj_1"), ("person", "person_1")], 1),
            vec![at("obj_1", [0.85, 0.0, 1.0]), object("person_1", [0.9, -0.3, 0.0], [1.2, 0.3, 1.7])],
            identity_base(vec![hand(HandSide::Right, [0.85, 0.0, 1.0], 1.0, true)]),
            false,
            Some(f64::INFINITY),
        ),
        // BALANCED: pelvis tilt <= 0.35 rad.
        case(
            "balanced",
            is(K::Balanced, &[], 1),
            vec![],
            Some(robot(Some(base_at([0.0; 3], axis_angle([0.0, 1.0, 0.0], 0.1))), vec![])),
            true,
            None,
        ),
        case(
            "falling",
            is(K::Balanced, &[], 1),
            vec![],
            Some(robot(Some(base_at([0.0; 3], axis_angle([0.0, 1.0, 0.0], 0.5))), vec![])),
            false,
            None,
        ),
        // NO_COLLISION: clearance to unnamed obstacles >= 0.
        case(
            "no collision",
            is(K::NoCollision, &[], 1),
            vec![object("box_9", [1.0, 1.0, 0.0], [1.5, 1.5, 1.0])],
            identity_base(vec![hand(HandSide::Right, [0.3, -0.2, 0.9], 0.0, false)]),
            true,
            None,
        ),
        case(
            "hand in an obstacle",
            is(K::NoCollision, &[], 1),
            vec![object("box_9", [0.25, -0.3, 0.8], [0.5, 0.0, 1.0])],
            identity_base(vec![hand(HandSide::Right, [0.3, -0.2, 0.9], 0.0, false)]),
            false,
            None,
        ),
        // WITHIN_WORKSPACE: distance outside the arm box <= 0.
        case(
            "hands in workspace",
            is(K::WithinWorkspace, &[], 1),
            vec![],
            identity_base(vec![hand(HandSide::Right, [0.3, -0.2, 0.3], 0.0, false)]),
            true,
            Some(0.0),
        ),
        case(
            "hand outside",
            is(K::WithinWorkspace, &[], 1),
            vec![],
            identity_base(vec![hand(HandSide::Right, [1.3, -0.2, 0.3], 0.0, false)]),
            false,
            Some(0.5),
        ),
    ]
}

#[test]
fn every_key_true_false_and_at_threshold() {
    let cases = cases();
    for key in K::all() {
        let n = cases.iter().filter(|c| c.pred.key == key).count();
        let t = cases.iter().filter(|c| c.pred.key == key && c.holds).count();
        assert!(t >= 1 && n - t >= 1, "{key}: needs a true and a false case");
    }
    for c in cases {
        let st = subtask(vec![], vec![c.pred.clone()], 30.0);
        let mut h = History::new();
        let w = ws(0.0, c.objects);
        let v = evaluate(&mut h, &st, &w, c.robot.as_ref()).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        let r = &v.predicates[0];
        assert_eq!(r.holds, c.holds, "{}: {r:?}", c.name);
        assert_eq!(r.satisfied, c.holds, "{}: stable_frames 1", c.name);
        if let Some(phi) = c.phi {
            let m = r.measure.unwrap_or(f64::NAN);
            assert!(m == phi || (m - phi).abs() < 1e-12, "{}: φ = {m}, want {phi}", c.name);
        }
        assert_eq!(r.unit, c.pred.key.spec().unit, "{}", c.name);
        if let Some(m) = r.margin {
            assert!(m.is_nan() || (m >= 0.0) == c.holds || m == 0.0, "{}: margin {m} vs holds {}", c.name, c.holds);
        }
    }
}
