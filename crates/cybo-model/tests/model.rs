//! Plan model tests: the paper's appendix example, a table of invalid plans
//! with the exact path each error names, and proptest round trips
//! domain → JSON → domain and domain → proto → domain.

use cybo_model::{Plan, parse_plan_json, parse_plan_json_unchecked};
use cybo_proto::v1 as pb;
use serde_json::{Value, json};

const APPENDIX: &str = include_str!("fixtures/appendix.json");

fn appendix_value() -> Value {
    serde_json::from_str(APPENDIX).expect("fixture is JSON")
}

#[test]
fn appendix_example_parses_validates_and_round_trips_unchanged() {
    let plan = parse_plan_json(APPENDIX).expect("the appendix plan is valid");
    assert_eq!(plan.task_id, "6e0d3831");
    assert_eq!(plan.subtasks.len(), 1);
    // JSON -> domain -> proto -> (bytes) -> proto -> domain -> JSON
    let wire = pb::Plan::from(&plan);
    let bytes = prost::Message::encode_to_vec(&wire);
    let decoded: pb::Plan = prost::Message::decode(bytes.as_slice()).expect("decodes");
    let back = Plan::try_from(decoded).expect("valid on the way back");
    assert_eq!(back, plan);
    let json_back = serde_json::to_value(&back).expect("serializes");
    assert_eq!(json_back, appendix_value(), "JSON changed:\n{}", back.to_json_pretty());
}

/// Applies `edit` to the appendix plan and returns the error paths.
fn paths_after(edit: impl FnOnce(&mut Value)) -> Vec<String> {
    let mut v = appendix_value();
    edit(&mut v);
    match parse_plan_json(&v.to_string()) {
        Ok(_) => vec![],
        Err(e) => e.errors.into_iter().map(|e| e.path).collect(),
    }
}

fn st(v: &mut Value) -> &mut Value {
    &mut v["subtasks"][0]
}

#[test]
fn invalid_plans_name_the_faulty_field() {
    type Edit = Box<dyn FnOnce(&mut Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "unknown key",
            Box::new(|v| st(v)["preconditions"][0]["key"] = json!("FLYING")),
            "subtasks[0].preconditions[0].key",
        ),
        ("unknown op", Box::new(|v| st(v)["preconditions"][0]["op"] = json!("=~")), "subtasks[0].preconditions[0].op"),
        (
            "missing role",
            Box::new(|v| {
                st(v)["success_conditions"][0]["args"].as_object_mut().map(|a| a.remove("support"));
            }),
            "subtasks[0].success_conditions[0].args.support",
        ),
        (
            "unknown role",
            Box::new(|v| st(v)["preconditions"][0]["args"]["container"] = json!("obj_1")),
            "subtasks[0].preconditions[0].args.container",
        ),
        (
            "mistyped arg",
            Box::new(|v| st(v)["preconditions"][0]["args"]["object"] = json!(7)),
            "subtasks[0].preconditions[0].args.object",
        ),
        (
            "ungroundable reference",
            Box::new(|v| st(v)["success_conditions"][0]["args"]["support"] = json!("the table")),
            "subtasks[0].success_conditions[0].args.support",
        ),
        (
            "local handle never introduced",
            Box::new(|v| st(v)["success_conditions"][0]["args"]["support"] = json!("obj_9")),
            "subtasks[0].success_conditions[0].args.support",
        ),
        (
            "stable_frames zero",
            Box::new(|v| st(v)["preconditions"][0]["stable_frames"] = json!(0)),
            "subtasks[0].preconditions[0].stable_frames",
        ),
        ("zero timeout", Box::new(|v| st(v)["timeout_sec"] = json!(0)), "subtasks[0].timeout_sec"),
        ("negative timeout", Box::new(|v| st(v)["timeout_sec"] = json!(-5.5)), "subtasks[0].timeout_sec"),
        (
            "duplicate subtask id",
            Box::new(|v| {
                let copy = v["subtasks"][0].clone();
                if let Some(a) = v["subtasks"].as_array_mut() {
                    a.push(copy);
                }
            }),
            "subtasks[1].subtask_id",
        ),
        (
            "value of the wrong type",
            Box::new(|v| st(v)["preconditions"][0]["value"] = json!(0.5)),
            "subtasks[0].preconditions[0].value",
        ),
        (
            "string value",
            Box::new(|v| st(v)["success_conditions"][0]["value"] = json!("yes")),
            "subtasks[0].success_conditions[0].value",
        ),
        (
            "ordering op on a boolean",
            Box::new(|v| st(v)["preconditions"][0]["op"] = json!("<")),
            "subtasks[0].preconditions[0].op",
        ),
        ("unknown subtask type", Box::new(|v| st(v)["type"] = json!("DANCE")), "subtasks[0].type"),
        (
            "manipulation without action",
            Box::new(|v| {
                st(v)["manipulation"].as_object_mut().map(|m| m.remove("action"));
            }),
            "subtasks[0].manipulation.action",
        ),
        (
            "place without destination",
            Box::new(|v| {
                st(v).as_object_mut().map(|m| m.remove("destination"));
            }),
            "subtasks[0].destination",
        ),
        ("empty phrase", Box::new(|v| st(v)["target"]["phrase"] = json!(" ")), "subtasks[0].target.phrase"),
        (
            "unknown gait id",
            Box::new(|v| st(v)["locomotion"] = json!({"gait_id": 12})),
            "subtasks[0].locomotion.gait_id",
        ),
        (
            "gait id outside the gait's group",
            Box::new(|v| st(v)["locomotion"] = json!({"gait": "FORWARD", "gait_id": 4})),
            "subtasks[0].locomotion.gait_id",
        ),
        ("unknown field", Box::new(|v| st(v)["colour"] = json!("red")), "subtasks[0].colour"),
        (
            "hand given to an entity role",
            Box::new(|v| st(v)["preconditions"][0]["args"]["object"] = json!("right_hand")),
            "subtasks[0].preconditions[0].args.object",
        ),
        ("no subtasks", Box::new(|v| v["subtasks"] = json!([])), "subtasks"),
        ("empty task id", Box::new(|v| v["task_id"] = json!("")), "task_id"),
        (
            "relation without reference",
            Box::new(|v| st(v)["target"]["relations"] = json!([{"relation": "ON"}])),
            "subtasks[0].target.relations[0]",
        ),
        ("too many retries", Box::new(|v| st(v)["max_retry"] = json!(99)), "subtasks[0].max_retry"),
        (
            "categories on the wrong key",
            Box::new(|v| st(v)["preconditions"][0]["categories"] = json!(["cup"])),
            "subtasks[0].preconditions[0].categories",
        ),
    ];
    assert!(cases.len() >= 15);
    let mut failures = Vec::new();
    for (name, edit, want) in cases {
        let got = paths_after(edit);
        if got.first().map(String::as_str) != Some(want) {
            failures.push(format!("{name}: want {want}, got {got:?}"));
        }
    }
    assert!(failures.is_empty(), "\n{}", failures.join("\n"));
}

#[test]
fn every_error_is_reported_not_just_the_first() {
    let paths = paths_after(|v| {
        st(v)["timeout_sec"] = json!(0);
        st(v)["preconditions"][0]["stable_frames"] = json!(0);
    });
    assert_eq!(paths, vec!["subtasks[0].timeout_sec", "subtasks[0].preconditions[0].stable_frames"]);
}

#[test]
fn refs_of_earlier_subtasks_are_known_and_null_args_dropped() {
    let mut v = appendix_value();
    let mut second = v["subtasks"][0].clone();
    second["subtask_id"] = json!(2);
    second["target"] = json!({"phrase": "tray", "attributes": [], "relations": []});
    second["preconditions"] = json!([{"key": "HOLDING", "args": {"object": "obj_1", "hand": null}, "op": "==", "value": true, "stable_frames": 1}]);
    if let Some(a) = v["subtasks"].as_array_mut() {
        a.push(second);
    }
    let plan = parse_plan_json(&v.to_string()).expect("valid");
    assert_eq!(plan.subtasks[1].preconditions[0].args.len(), 1);
}

#[test]
fn proto_errors_name_the_field() {
    let plan = parse_plan_json(APPENDIX).expect("valid");
    let mut wire = pb::Plan::from(&plan);
    wire.subtasks[0].preconditions[0].key = "NOPE".into();
    wire.subtasks[0].success_conditions[0].op = 0;
    let err = Plan::try_from(wire).expect_err("invalid");
    assert_eq!(err.paths(), vec!["subtasks[0].preconditions[0].key", "subtasks[0].success_conditions[0].op"]);
}

#[test]
fn syntax_errors_carry_a_path() {
    let err = parse_plan_json_unchecked(r#"{"task_id": "x", "command": "c", "subtasks": [{"subtask_id": "one"}]}"#)
        .expect_err("bad type");
    assert_eq!(err.first_path(), Some("subtasks[0].subtask_id"));
}

mod roundtrip {
    use cybo_model::*;
    use indexmap::IndexMap;
    use proptest::prelude::*;

    fn key() -> impl Strategy<Value = PredicateKey> {
        proptest::sample::select(PredicateKey::all().collect::<Vec<_>>())
    }

    fn op() -> impl Strategy<Value = Op> {
        proptest::sample::select(Op::ALL.to_vec())
    }

    fn value() -> impl Strategy<Value = PredicateValue> {
        prop_oneof![
            any::<bool>().prop_map(PredicateValue::Bool),
            (-1.0e6f64..1.0e6).prop_map(PredicateValue::Number),
            (-1000i64..1000).prop_map(|n| PredicateValue::Number(n as f64)),
            "[a-z]{0,8}".prop_map(PredicateValue::Text),
        ]
    }

    fn predicate() -> impl Strategy<Value = Predicate> {
        (
            key(),
            proptest::collection::vec(("[a-z]{1,8}", "[a-z]{1,6}_[0-9]"), 0..3),
            op(),
            value(),
            0u32..50,
            proptest::collection::vec("[a-z]{1,6}", 0..2),
        )
            .prop_map(|(key, args, op, value, stable_frames, categories)| Predicate {
                key,
                args: args.into_iter().collect::<IndexMap<_, _>>(),
                op,
                value,
                stable_frames,
                categories,
            })
    }

    fn opt_string() -> impl Strategy<Value = Option<String>> {
        proptest::option::of("[a-z_]{1,10}")
    }

    fn subtask() -> impl Strategy<Value = Subtask> {
        let kinds =
            proptest::sample::select(vec![SubtaskType::Manipulation, SubtaskType::Locomotion, SubtaskType::Perception]);
        let actions = proptest::option::of(proptest::sample::select(vec![
            Action::Reach,
            Action::Grasp,
            Action::Lift,
            Action::Place,
            Action::Release,
            Action::Handover,
            Action::Retract,
            Action::Pick,
        ]));
        let arms = proptest::option::of(proptest::sample::select(vec![Arm::Left, Arm::Right, Arm::Both]));
        let gaits = proptest::option::of(proptest::sample::select(vec![
            Gait::Forward,
            Gait::Backward,
            Gait::Carry,
            Gait::Run,
            Gait::Side,
            Gait::TurnLeft,
            Gait::TurnRight,
        ]));
        let relation = (
            proptest::sample::select(vec![
                RelationKind::On,
                RelationKind::In,
                RelationKind::LeftOf,
                RelationKind::ClosestToRobot,
            ]),
            opt_string(),
            opt_string(),
        )
            .prop_map(|(relation, r#ref, phrase)| Relation { relation, r#ref, phrase });
        let handler = (
            proptest::sample::select(vec![Trigger::Any, Trigger::Blocked, Trigger::Failed, Trigger::Uncertain]),
            proptest::option::of(key()),
            proptest::sample::select(vec![RecoveryAction::Reobserve, RecoveryAction::Reground, RecoveryAction::Replan]),
        )
            .prop_map(|(on, predicate, action)| FailureHandler { on, predicate, action });
        (
            (
                0u32..100,
                kinds,
                "[a-z_0-9]{0,10}",
                opt_string(),
                opt_string(),
                proptest::collection::vec("[a-z]{1,6}", 0..3),
                proptest::collection::vec(relation, 0..2),
                "[a-z ]{1,12}",
            ),
            (
                proptest::option::of(("[a-z ]{1,8}", opt_string(), opt_string())),
                arms,
                actions,
                proptest::option::of(any::<bool>()),
            ),
            (
                gaits,
                proptest::option::of(0u32..12),
                proptest::option::of(0.1f64..2.0),
                proptest::option::of(prop_oneof![Just(0.5f64), 0.1f64..1.5]),
            ),
            (
                proptest::collection::vec(predicate(), 0..3),
                proptest::collection::vec(predicate(), 0..3),
                proptest::collection::vec(handler, 0..2),
                prop_oneof![Just(30.0f64), 0.5f64..600.0],
                0u32..5,
            ),
        )
            .prop_map(|(a, b, c, d)| Subtask {
                subtask_id: a.0,
                kind: a.1,
                name: a.2,
                target: Target { r#ref: a.3, category: a.4, attributes: a.5, relations: a.6, phrase: a.7 },
                destination: b.0.map(|(phrase, r#ref, category)| Destination { phrase, r#ref, category }),
                manipulation: Manipulation { arm: b.1, action: b.2, use_upper_body_mpc: b.3 },
                locomotion: Locomotion { gait: c.0, gait_id: c.1, approach_distance: c.2, max_speed: c.3 },
                preconditions: d.0,
                success_conditions: d.1,
                failure_handlers: d.2,
                timeout_sec: d.3,
                max_retry: d.4,
            })
    }

    fn plan() -> impl Strategy<Value = Plan> {
        ("[a-f0-9]{8}", "[A-Za-z ,.']{1,40}", proptest::collection::vec(subtask(), 1..4))
            .prop_map(|(task_id, command, subtasks)| Plan { task_id, command, subtasks })
    }

    proptest! {
        /// domain -> JSON -> domain is the identity (valid or not).
        #[test]
        fn json_round_trip(p in plan()) {
            let json = serde_json::to_string(&p).expect("serializes");
            let back = parse_plan_json_unchecked(&json).expect("parses");
            prop_assert_eq!(back, p);
        }

        /// domain -> proto -> domain keeps every field (checked before
        /// validation, which random plans need not pass).
        #[test]
        fn proto_round_trip(p in plan()) {
            let wire = cybo_proto::v1::Plan::from(&p);
            let bytes = prost::Message::encode_to_vec(&wire);
            let decoded: cybo_proto::v1::Plan = prost::Message::decode(bytes.as_slice()).expect("decodes");
            prop_assert_eq!(&decoded, &wire);
            for (s, w) in p.subtasks.iter().zip(decoded.subtasks) {
                let back = cybo_model::convert::subtask_from_pb(w).expect("converts");
                prop_assert_eq!(&back, s);
            }
        }
    }
}

/// Shrunk by proptest: serde_json's default float parser is off by one ulp
/// for some values; the workspace enables `float_roundtrip`.
#[test]
fn regression_float_value_round_trips_exactly() {
    let mut v = appendix_value();
    st(&mut v)["success_conditions"][0] = json!({"key": "DISTANCE", "args": {"object": "obj_1", "reference": "table_1"}, "op": "<=", "value": 223256.367384342, "stable_frames": 1});
    let plan = parse_plan_json(&v.to_string()).expect("valid");
    let again = parse_plan_json(&serde_json::to_string(&plan).expect("serializes")).expect("valid");
    assert_eq!(again, plan);
}
