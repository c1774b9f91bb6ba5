//! Builders for subtasks, workspace states and robot views.

use cybo_model::{
    Aabb, EffectorState, HandSide, Obb, ObjectState, Op, Pose, Predicate, PredicateKey, PredicateValue, Quat, Stamp,
    Subtask, SubtaskType, Target, Vec3, WorkspaceState,
};
use cybo_supervisor::RobotView;
use indexmap::IndexMap;

pub(crate) fn object(r: &str, min: [f64; 3], max: [f64; 3]) -> ObjectState {
    let c = Vec3::new((min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0, (min[2] + max[2]) / 2.0);
    ObjectState {
        r#ref: r.to_owned(),
        internal: false,
        phrase: r.to_owned(),
        category: r.split('_').next().unwrap_or("thing").to_owned(),
        centroid: c,
        extent: Vec3::new(max[0] - min[0], max[1] - min[1], max[2] - min[2]),
        aabb: Aabb { min: Vec3::new(min[0], min[1], min[2]), max: Vec3::new(max[0], max[1], max[2]) },
        obb: None,
        normal: None,
        confidence: 0.9,
        mask: None,
        stale_for: 0,
        visible: true,
        track_id: 1,
        position_sigma: 0.0,
        inconsistent: false,
        support_points: 500,
        aliases: vec![],
    }
}

/// A point-like object with its centroid at `c` (a 2 cm cube).
pub(crate) fn at(r: &str, c: [f64; 3]) -> ObjectState {
    let mut o = object(r, [c[0] - 0.01, c[1] - 0.01, c[2] - 0.01], [c[0] + 0.01, c[1] + 0.01, c[2] + 0.01]);
    o.centroid = Vec3::new(c[0], c[1], c[2]);
    o
}

/// An object with an oriented box of these half extents and rotation.
pub(crate) fn oriented(r: &str, half: [f64; 3], q: Quat) -> ObjectState {
    let mut o = object(r, [-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]);
    o.obb = Some(Obb { center: Vec3::default(), half_extents: Vec3::new(half[0], half[1], half[2]), orientation: q });
    o
}

/// Rotation by `angle` about a unit axis.
pub(crate) fn axis_angle(axis: [f64; 3], angle: f64) -> Quat {
    let (s, c) = (angle / 2.0).sin_cos();
    Quat { w: c, x: axis[0] * s, y: axis[1] * s, z: axis[2] * s }
}

/// The table of most cases: top face at z = 0.
pub(crate) fn table() -> ObjectState {
    object("table_1", [-1.0, -1.0, -0.75], [1.0, 1.0, 0.0])
}

pub(crate) fn ws(t: f64, objects: Vec<ObjectState>) -> WorkspaceState {
    WorkspaceState { stamp: Stamp::from_secs_f64(t), objects, ..Default::default() }
}

pub(crate) fn hand(side: HandSide, p: [f64; 3], closure: f64, has_object: bool) -> EffectorState {
    EffectorState {
        side,
        pose: Pose { position: Vec3::new(p[0], p[1], p[2]), orientation: Quat::IDENTITY },
        closure,
        has_object,
    }
}

pub(crate) fn robot(base: Option<Pose>, hands: Vec<EffectorState>) -> RobotView {
    RobotView { stamp: None, base_pose: base, hands }
}

pub(crate) fn base_at(p: [f64; 3], q: Quat) -> Pose {
    Pose { position: Vec3::new(p[0], p[1], p[2]), orientation: q }
}

pub(crate) fn pred(key: PredicateKey, args: &[(&str, &str)], op: Op, value: PredicateValue, n: u32) -> Predicate {
    Predicate {
        key,
        args: args.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect::<IndexMap<_, _>>(),
        op,
        value,
        stable_frames: n,
        categories: vec![],
    }
}

/// `key(args) == true` over `n` frames.
pub(crate) fn is(key: PredicateKey, args: &[(&str, &str)], n: u32) -> Predicate {
    pred(key, args, Op::Eq, PredicateValue::Bool(true), n)
}

pub(crate) fn subtask(pre: Vec<Predicate>, success: Vec<Predicate>, timeout_sec: f64) -> Subtask {
    Subtask {
        subtask_id: 1,
        kind: SubtaskType::Perception,
        name: "test".to_owned(),
        target: Target { r#ref: Some("obj_1".to_owned()), phrase: "cup".to_owned(), ..Default::default() },
        destination: None,
        manipulation: Default::default(),
        locomotion: Default::default(),
        preconditions: pre,
        success_conditions: success,
        failure_handlers: vec![],
        timeout_sec,
        max_retry: 0,
    }
}
