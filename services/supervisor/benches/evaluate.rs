//! One frame of a 20-predicate subtask through the pure core.
//! `cargo bench -p cybo-supervisor --bench evaluate`; budget ≤ 20 µs.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use cybo_model::{
    Aabb, EffectorState, HandSide, ObjectState, Op, Pose, Predicate, PredicateKey as K, PredicateValue, Quat, Stamp,
    Subtask, SubtaskType, Target, Vec3, WorkspaceState,
};
use cybo_supervisor::{Evaluator, History, RobotView};

fn object(r: &str, min: [f64; 3], max: [f64; 3]) -> ObjectState {
    ObjectState {
        r#ref: r.to_owned(),
        internal: false,
        phrase: r.to_owned(),
        category: r.split('_').next().unwrap_or_default().to_owned(),
        centroid: Vec3::new((min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0, (min[2] + max[2]) / 2.0),
        extent: Vec3::new(max[0] - min[0], max[1] - min[1], max[2] - min[2]),
        aabb: Aabb { min: Vec3::new(min[0], min[1], min[2]), max: Vec3::new(max[0], max[1], max[2]) },
        obb: None,
        normal: Some(Vec3::new(0.0, 0.0, 1.0)),
        confidence: 0.9,
        mask: None,
        stale_for: 0,
        visible: true,
        track_id: 1,
        position_sigma: 0.003,
        inconsistent: false,
        support_points: 400,
        aliases: vec![],
    }
}

fn p(key: K, args: &[(&str, &str)], value: PredicateValue, op: Op) -> Predicate {
    Predicate {
        key,
        args: args.iter().map(|(a, b)| ((*a).to_owned(), (*b).to_owned())).collect(),
        op,
        value,
        stable_frames: 5,
        categories: vec![],
    }
}

fn t(key: K, args: &[(&str, &str)]) -> Predicate {
    p(key, args, PredicateValue::Bool(true), Op::Eq)
}

/// The tidy-desk mix: 8 preconditions (3 invariants), 12 success conditions.
fn subtask() -> Subtask {
    let c1 = [("object", "obj_1")];
    let on = [("object", "obj_1"), ("support", "table_1")];
    let tray = [("object", "obj_1"), ("container", "tray_1")];
    let rel = [("object", "obj_1"), ("reference", "tray_1")];
    let pre = vec![
        t(K::Visible, &c1),
        t(K::Visible, &[("object", "tray_1")]),
        t(K::SupportedBy, &[("object", "tray_1"), ("support", "table_1")]),
        t(K::Reachable, &c1),
        t(K::GripperOpen, &[("hand", "left_hand")]),
        t(K::Balanced, &[]),
        t(K::NoCollision, &[]),
        t(K::WithinWorkspace, &[]),
    ];
    let success = vec![
        t(K::Inside, &tray),
        t(K::SupportedBy, &on),
        t(K::Near, &rel),
        p(K::Distance, &rel, PredicateValue::Number(0.3), Op::Le),
        p(K::HeightAbove, &[("object", "obj_1"), ("reference", "table_1")], PredicateValue::Number(-0.01), Op::Ge),
        t(K::Upright, &c1),
        t(K::Aligned, &rel),
        p(K::Holding, &c1, PredicateValue::Bool(false), Op::Eq),
        t(K::Cleared, &[("support", "desk_1")]),
        p(K::PersonNear, &[("person", "person_1")], PredicateValue::Number(3.0), Op::Le),
        t(K::Visible, &[("object", "cup_2")]),
        t(K::SupportedBy, &[("object", "cup_2"), ("support", "table_1")]),
    ];
    Subtask {
        subtask_id: 1,
        kind: SubtaskType::Perception,
        name: "bench".to_owned(),
        target: Target { r#ref: Some("obj_1".to_owned()), phrase: "bottle".to_owned(), ..Default::default() },
        destination: None,
        manipulation: Default::default(),
        locomotion: Default::default(),
        preconditions: pre,
        success_conditions: success,
        failure_handlers: vec![],
        timeout_sec: 60.0,
        max_retry: 0,
    }
}

fn workspace(t: f64) -> WorkspaceState {
    WorkspaceState {
        stamp: Stamp::from_secs_f64(t),
        objects: vec![
            object("table_1", [0.2, -0.6, 0.0], [1.0, 0.6, 0.75]),
            object("tray_1", [0.3, -0.2, 0.75], [0.6, 0.1, 0.8]),
            object("obj_1", [0.4, -0.1, 0.76], [0.46, -0.04, 0.96]),
            object("cup_2", [0.7, 0.2, 0.75], [0.78, 0.28, 0.85]),
            object("desk_1", [2.0, 1.0, 0.0], [3.0, 2.0, 0.7]),
            object("book_3", [0.7, -0.4, 0.75], [0.9, -0.25, 0.78]),
            object("person_1", [2.0, -1.0, 0.0], [2.4, -0.6, 1.7]),
            object("chair_1", [-1.0, 1.0, 0.0], [-0.5, 1.5, 0.9]),
        ],
        ..Default::default()
    }
}

fn robot() -> RobotView {
    let hand = |side, y| EffectorState {
        side,
        pose: Pose { position: Vec3::new(0.25, y, 0.85), orientation: Quat::IDENTITY },
        closure: 0.0,
        has_object: false,
    };
    RobotView {
        stamp: None,
        base_pose: Some(Pose { position: Vec3::new(0.0, 0.0, 0.75), orientation: Quat::IDENTITY }),
        hands: vec![hand(HandSide::Left, 0.2), hand(HandSide::Right, -0.2)],
    }
}

fn bench(c: &mut Criterion) {
    let st = subtask();
    assert_eq!(st.preconditions.len() + st.success_conditions.len(), 20);
    let eval = Evaluator::default();
    let robot = robot();
    let frames: Vec<WorkspaceState> = (0..1000).map(|i| workspace(i as f64 * 0.1)).collect();
    c.bench_function("evaluate_20_predicates", |b| {
        let mut history = History::new();
        let mut i = 0usize;
        b.iter(|| {
            // Stamps must not go back: restart the history at the end of the stream.
            if i == frames.len() {
                history = History::new();
                i = 0;
            }
            let v = eval.evaluate(&mut history, &st, &frames[i], Some(&robot));
            i += 1;
            black_box(v)
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
