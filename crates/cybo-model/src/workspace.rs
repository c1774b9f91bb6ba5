//! The object-centric workspace state W_t (§III-B) as domain types, with
//! conversions to and from `cybo_proto::v1::WorkspaceState`.
//!
//! Units: metres, radians, world frame with z up. The proto → domain
//! conversion ([`TryFrom`]) is where bad input becomes a [`ValidationErrors`]
//! naming the field (`objects[2].aabb`, `objects[0].confidence`): NaN or
//! infinite coordinates, a confidence outside [0, 1], an inverted box, a
//! negative extent or sigma, duplicate refs, relations that name no object,
//! two effectors for one hand. A converted state is always well-formed, so
//! the supervisor never has to re-check it.

use cybo_proto::v1 as pb;

/// Whether two entity phrases name the same thing: equal up to case and
/// runs of white space. The one rule the agent and execution use to find a
/// subtask's destination by phrase in the workspace state.
pub fn same_phrase(a: &str, b: &str) -> bool {
    a.split_whitespace().map(str::to_lowercase).eq(b.split_whitespace().map(str::to_lowercase))
}
use serde::{Deserialize, Serialize};

use crate::validate::ValidationErrors;

type Res<T> = Result<T, ValidationErrors>;

/// Observation time, nanoseconds (the sensor's or the simulator's clock;
/// never the wall clock of a service).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
pub struct Stamp {
    pub nanos: i64,
}

impl Stamp {
    pub const fn from_nanos(nanos: i64) -> Self {
        Stamp { nanos }
    }

    /// Observation time from seconds (rounded to the nanosecond).
    pub fn from_secs_f64(secs: f64) -> Self {
        Stamp { nanos: (secs * 1e9).round() as i64 }
    }

    /// Seconds from `earlier` to `self` (negative when `earlier` is later).
    pub fn secs_since(self, earlier: Stamp) -> f64 {
        (self.nanos as i128 - earlier.nanos as i128) as f64 / 1e9
    }
}

/// A vector or point, m.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Vec3 { x, y, z }
    }

    /// The components as an array.
    pub const fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }

    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

/// A unit quaternion (Hamilton convention, w first). Conversions only check
/// that it is finite and not zero; users normalise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quat {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Quat {
    pub const IDENTITY: Quat = Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 };
}

impl Default for Quat {
    fn default() -> Self {
        Quat::IDENTITY
    }
}

/// A pose in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vec3,
    pub orientation: Quat,
}

/// An axis-aligned box in the world frame, `min ≤ max` on every axis.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    /// Centre of the box, m.
    pub fn center(&self) -> Vec3 {
        Vec3::new((self.min.x + self.max.x) * 0.5, (self.min.y + self.max.y) * 0.5, (self.min.z + self.max.z) * 0.5)
    }
}

/// An oriented box: centre (world), half extents (box frame), rotation of the
/// box frame in the world.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Obb {
    pub center: Vec3,
    pub half_extents: Vec3,
    pub orientation: Quat,
}

/// Where an object's mask came from: the frame and the candidate index.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MaskRef {
    pub stamp: Stamp,
    pub phrase: String,
    pub candidate: u32,
}

/// One entity of W_t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectState {
    /// The plan's ref, or an internal id (`_e3`) for an entity without one.
    pub r#ref: String,
    pub internal: bool,
    pub phrase: String,
    pub category: String,
    /// Centroid of the lifted points, m.
    pub centroid: Vec3,
    /// Extent b: the world AABB's size, m.
    pub extent: Vec3,
    pub aabb: Aabb,
    /// Oriented box; `None` when the grounding gave none (use the AABB).
    pub obb: Option<Obb>,
    /// Dominant surface normal, for flat objects.
    pub normal: Option<Vec3>,
    /// q in [0, 1].
    pub confidence: f64,
    pub mask: Option<MaskRef>,
    /// Frames since last seen (0 = seen in this frame).
    pub stale_for: u32,
    pub visible: bool,
    pub track_id: u64,
    /// 1-σ position uncertainty of the centroid, m.
    pub position_sigma: f64,
    /// The last estimates jumped inconsistently.
    pub inconsistent: bool,
    /// Number of 3D points behind the estimate.
    pub support_points: u32,
    /// Other phrases the same object answered to.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub aliases: Vec<String>,
}

/// A pairwise relation derived from W_t (see the proto for the fields' meaning).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PairRelation {
    pub a: String,
    pub b: String,
    /// m
    pub centroid_distance: f64,
    /// m, 0 when touching or overlapping
    pub gap_distance: f64,
    /// m, a.min_z − b.max_z
    pub height_gap: f64,
    /// fraction of a's footprint over b
    pub footprint_overlap: f64,
    /// fraction of a's volume inside b
    pub containment_ratio: f64,
    /// rad between principal axes
    pub alignment_angle: f64,
}

/// Which hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum HandSide {
    Left,
    Right,
}

impl HandSide {
    /// The reserved plan reference of this hand (`left_hand`, `right_hand`).
    pub fn as_ref_name(self) -> &'static str {
        match self {
            HandSide::Left => "left_hand",
            HandSide::Right => "right_hand",
        }
    }

    /// The hand a reserved reference names.
    pub fn from_ref_name(r: &str) -> Option<HandSide> {
        match r {
            "left_hand" => Some(HandSide::Left),
            "right_hand" => Some(HandSide::Right),
            _ => None,
        }
    }
}

/// An end effector, for hand-object relations.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EffectorState {
    pub side: HandSide,
    /// Grasp point in the world frame.
    pub pose: Pose,
    /// 0 = open, 1 = closed.
    pub closure: f64,
    /// The hand reports contact with an object.
    pub has_object: bool,
}

/// The workspace state W_t.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct WorkspaceState {
    pub stamp: Stamp,
    pub objects: Vec<ObjectState>,
    pub relations: Vec<PairRelation>,
    pub effectors: Vec<EffectorState>,
    /// The robot's base (pelvis) pose, when the grounding knows it.
    pub base_pose: Option<Pose>,
    /// Refs of entities gone from where they were last seen (looked for
    /// there in clear view and not found); never also in `objects`.
    pub absent: Vec<String>,
}

impl WorkspaceState {
    /// The object with this ref.
    pub fn object(&self, r: &str) -> Option<&ObjectState> {
        self.objects.iter().find(|o| o.r#ref == r)
    }

    /// The effector of this hand.
    pub fn effector(&self, side: HandSide) -> Option<&EffectorState> {
        self.effectors.iter().find(|e| e.side == side)
    }

    /// The relation from `a` to `b`, if the grounding derived it.
    pub fn relation(&self, a: &str, b: &str) -> Option<&PairRelation> {
        self.relations.iter().find(|r| r.a == a && r.b == b)
    }
}

// ---------------------------------------------------------------------------
// proto -> domain
// ---------------------------------------------------------------------------

/// Collects the errors of one conversion.
#[derive(Default)]
pub(crate) struct Errs(pub(crate) ValidationErrors);

impl Errs {
    pub(crate) fn push(&mut self, path: impl Into<String>, msg: impl Into<String>) {
        self.0.push(path, msg);
    }

    pub(crate) fn finite(&mut self, v: f64, path: &str) -> f64 {
        if !v.is_finite() {
            self.push(path, format!("must be a finite number, got {v}"));
        }
        v
    }

    pub(crate) fn not_nan(&mut self, v: f64, path: &str) -> f64 {
        if v.is_nan() {
            self.push(path, "must not be NaN");
        }
        v
    }

    pub(crate) fn unit_interval(&mut self, v: f64, path: &str) -> f64 {
        if !(0.0..=1.0).contains(&v) {
            self.push(path, format!("must be in [0, 1], got {v}"));
        }
        v
    }

    pub(crate) fn non_negative(&mut self, v: f64, path: &str) -> f64 {
        if !(v.is_finite() && v >= 0.0) {
            self.push(path, format!("must be a finite non-negative number, got {v}"));
        }
        v
    }

    pub(crate) fn vec3(&mut self, v: pb::Vec3, path: &str) -> Vec3 {
        let out = Vec3::new(v.x, v.y, v.z);
        for (axis, c) in [("x", v.x), ("y", v.y), ("z", v.z)] {
            if !c.is_finite() {
                self.push(format!("{path}.{axis}"), format!("must be a finite number, got {c}"));
            }
        }
        out
    }

    pub(crate) fn req_vec3(&mut self, v: Option<pb::Vec3>, path: &str) -> Vec3 {
        match v {
            Some(v) => self.vec3(v, path),
            None => {
                self.push(path, "must be set");
                Vec3::default()
            }
        }
    }

    fn non_negative_vec3(&mut self, v: Option<pb::Vec3>, path: &str) -> Vec3 {
        let out = self.req_vec3(v, path);
        for (axis, c) in [("x", out.x), ("y", out.y), ("z", out.z)] {
            if c < 0.0 {
                self.push(format!("{path}.{axis}"), format!("must not be negative, got {c}"));
            }
        }
        out
    }

    /// A missing orientation is the identity.
    pub(crate) fn quat(&mut self, q: Option<pb::Quat>, path: &str) -> Quat {
        let Some(q) = q else {
            return Quat::IDENTITY;
        };
        let out = Quat { w: q.w, x: q.x, y: q.y, z: q.z };
        let n2 = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
        if !n2.is_finite() {
            self.push(path, "must be finite");
        } else if n2 < 1e-12 {
            self.push(path, "must not be the zero quaternion");
        }
        out
    }

    pub(crate) fn pose(&mut self, p: pb::Pose, path: &str) -> Pose {
        Pose {
            position: self.req_vec3(p.position, &format!("{path}.position")),
            orientation: self.quat(p.orientation, &format!("{path}.orientation")),
        }
    }

    fn aabb(&mut self, b: Option<pb::Aabb>, path: &str) -> Aabb {
        let Some(b) = b else {
            self.push(path, "must be set");
            return Aabb::default();
        };
        let min = self.req_vec3(b.min, &format!("{path}.min"));
        let max = self.req_vec3(b.max, &format!("{path}.max"));
        for (axis, lo, hi) in [("x", min.x, max.x), ("y", min.y, max.y), ("z", min.z, max.z)] {
            if lo > hi {
                self.push(path, format!("inverted on {axis}: min {lo} > max {hi}"));
            }
        }
        Aabb { min, max }
    }

    fn obb(&mut self, b: pb::OrientedBox, path: &str) -> Obb {
        Obb {
            center: self.req_vec3(b.center, &format!("{path}.center")),
            half_extents: self.non_negative_vec3(b.half_extents, &format!("{path}.half_extents")),
            orientation: self.quat(b.orientation, &format!("{path}.orientation")),
        }
    }

    pub(crate) fn stamp(&mut self, s: Option<pb::Stamp>, path: &str) -> Stamp {
        match s {
            Some(s) if s.nanos >= 0 => Stamp::from_nanos(s.nanos),
            Some(s) => {
                self.push(path, format!("must not be negative, got {} ns", s.nanos));
                Stamp::from_nanos(s.nanos)
            }
            None => {
                self.push(path, "must be set");
                Stamp::default()
            }
        }
    }

    pub(crate) fn hand_side(&mut self, raw: i32, path: &str) -> Option<HandSide> {
        match pb::HandSide::try_from(raw) {
            Ok(pb::HandSide::Left) => Some(HandSide::Left),
            Ok(pb::HandSide::Right) => Some(HandSide::Right),
            Ok(pb::HandSide::Unspecified) => {
                self.push(path, "must be set");
                None
            }
            Err(_) => {
                self.push(path, format!("unknown enum value {raw}"));
                None
            }
        }
    }

    pub(crate) fn done<T>(self, v: T) -> Res<T> {
        if self.0.is_empty() { Ok(v) } else { Err(self.0) }
    }
}

/// Converts one object; errors are pushed with `path` as prefix.
pub(crate) fn object_from_pb(o: pb::ObjectState, path: &str, c: &mut Errs) -> ObjectState {
    if o.r#ref.is_empty() {
        c.push(format!("{path}.ref"), "must not be empty");
    }
    let centroid = c.req_vec3(o.centroid, &format!("{path}.centroid"));
    let extent = c.non_negative_vec3(o.extent, &format!("{path}.extent"));
    let aabb = c.aabb(o.aabb, &format!("{path}.aabb"));
    let obb = o.obb.map(|b| c.obb(b, &format!("{path}.obb")));
    let normal = o.normal.map(|n| c.vec3(n, &format!("{path}.normal")));
    let confidence = c.unit_interval(o.confidence, &format!("{path}.confidence"));
    let position_sigma = c.non_negative(o.position_sigma, &format!("{path}.position_sigma"));
    let mask = o.mask.map(|m| MaskRef {
        stamp: m.stamp.map(|s| Stamp::from_nanos(s.nanos)).unwrap_or_default(),
        phrase: m.phrase,
        candidate: m.candidate,
    });
    ObjectState {
        r#ref: o.r#ref,
        internal: o.internal,
        phrase: o.phrase,
        category: o.category,
        centroid,
        extent,
        aabb,
        obb,
        normal,
        confidence,
        mask,
        stale_for: o.stale_for,
        visible: o.visible,
        track_id: o.track_id,
        position_sigma,
        inconsistent: o.inconsistent,
        support_points: o.support_points,
        aliases: o.aliases,
    }
}

impl TryFrom<pb::ObjectState> for ObjectState {
    type Error = ValidationErrors;

    fn try_from(o: pb::ObjectState) -> Res<Self> {
        let mut c = Errs::default();
        let out = object_from_pb(o, "", &mut c);
        // Paths were built with a leading '.' for an empty prefix.
        let Errs(mut e) = c;
        for err in &mut e.errors {
            if let Some(rest) = err.path.strip_prefix('.') {
                err.path = rest.to_owned();
            }
        }
        Errs(e).done(out)
    }
}

impl TryFrom<pb::WorkspaceState> for WorkspaceState {
    type Error = ValidationErrors;

    fn try_from(w: pb::WorkspaceState) -> Res<Self> {
        let mut c = Errs::default();
        let stamp = c.stamp(w.stamp, "stamp");
        let mut objects: Vec<ObjectState> = Vec::with_capacity(w.objects.len());
        for (i, o) in w.objects.into_iter().enumerate() {
            let path = format!("objects[{i}]");
            let obj = object_from_pb(o, &path, &mut c);
            if !obj.r#ref.is_empty()
                && let Some(j) = objects.iter().position(|p| p.r#ref == obj.r#ref)
            {
                c.push(format!("{path}.ref"), format!("duplicate ref `{}` (also objects[{j}])", obj.r#ref));
            }
            objects.push(obj);
        }
        let mut relations = Vec::with_capacity(w.relations.len());
        for (i, r) in w.relations.into_iter().enumerate() {
            let path = format!("relations[{i}]");
            for (field, name) in [("a", &r.a), ("b", &r.b)] {
                // Hand-object relations name a hand (`left_hand`, `right_hand`).
                let hand = crate::predicate::HAND_REFS.contains(&name.as_str());
                if !hand && !objects.iter().any(|o| &o.r#ref == name) {
                    c.push(format!("{path}.{field}"), format!("`{name}` names no object of this state"));
                }
            }
            relations.push(PairRelation {
                centroid_distance: c.finite(r.centroid_distance, &format!("{path}.centroid_distance")),
                gap_distance: c.finite(r.gap_distance, &format!("{path}.gap_distance")),
                height_gap: c.finite(r.height_gap, &format!("{path}.height_gap")),
                footprint_overlap: c.unit_interval(r.footprint_overlap, &format!("{path}.footprint_overlap")),
                containment_ratio: c.unit_interval(r.containment_ratio, &format!("{path}.containment_ratio")),
                alignment_angle: c.finite(r.alignment_angle, &format!("{path}.alignment_angle")),
                a: r.a,
                b: r.b,
            });
        }
        let mut effectors: Vec<EffectorState> = Vec::with_capacity(w.effectors.len());
        for (i, e) in w.effectors.into_iter().enumerate() {
            let path = format!("effectors[{i}]");
            let side = c.hand_side(e.side, &format!("{path}.side"));
            let pose = match e.pose {
                Some(p) => c.pose(p, &format!("{path}.pose")),
                None => {
                    c.push(format!("{path}.pose"), "must be set");
                    Pose::default()
                }
            };
            let closure = c.unit_interval(e.closure, &format!("{path}.closure"));
            if let Some(side) = side {
                if let Some(j) = effectors.iter().position(|o| o.side == side) {
                    c.push(format!("{path}.side"), format!("{side:?} hand given twice (also effectors[{j}])"));
                }
                effectors.push(EffectorState { side, pose, closure, has_object: e.has_object });
            }
        }
        let base_pose = w.base_pose.map(|p| c.pose(p, "base_pose"));
        for (i, r) in w.absent.iter().enumerate() {
            let path = format!("absent[{i}]");
            if r.is_empty() {
                c.push(path, "must be a ref, got an empty string");
            } else if let Some(j) = objects.iter().position(|o| &o.r#ref == r) {
                c.push(path, format!("`{r}` is also objects[{j}]"));
            } else if w.absent[..i].contains(r) {
                c.push(path, format!("duplicate ref `{r}`"));
            }
        }
        let absent = w.absent;
        c.done(WorkspaceState { stamp, objects, relations, effectors, base_pose, absent })
    }
}

// ---------------------------------------------------------------------------
// domain -> proto
// ---------------------------------------------------------------------------

impl From<Vec3> for pb::Vec3 {
    fn from(v: Vec3) -> Self {
        pb::Vec3 { x: v.x, y: v.y, z: v.z }
    }
}

impl From<Quat> for pb::Quat {
    fn from(q: Quat) -> Self {
        pb::Quat { w: q.w, x: q.x, y: q.y, z: q.z }
    }
}

impl From<Pose> for pb::Pose {
    fn from(p: Pose) -> Self {
        pb::Pose { position: Some(p.position.into()), orientation: Some(p.orientation.into()) }
    }
}

impl From<Stamp> for pb::Stamp {
    fn from(s: Stamp) -> Self {
        pb::Stamp { nanos: s.nanos }
    }
}

impl From<Aabb> for pb::Aabb {
    fn from(b: Aabb) -> Self {
        pb::Aabb { min: Some(b.min.into()), max: Some(b.max.into()) }
    }
}

impl From<Obb> for pb::OrientedBox {
    fn from(b: Obb) -> Self {
        pb::OrientedBox {
            center: Some(b.center.into()),
            half_extents: Some(b.half_extents.into()),
            orientation: Some(b.orientation.into()),
        }
    }
}

impl From<HandSide> for pb::HandSide {
    fn from(s: HandSide) -> Self {
        match s {
            HandSide::Left => pb::HandSide::Left,
            HandSide::Right => pb::HandSide::Right,
        }
    }
}

impl From<&ObjectState> for pb::ObjectState {
    fn from(o: &ObjectState) -> Self {
        pb::ObjectState {
            r#ref: o.r#ref.clone(),
            internal: o.internal,
            phrase: o.phrase.clone(),
            category: o.category.clone(),
            centroid: Some(o.centroid.into()),
            extent: Some(o.extent.into()),
            aabb: Some(o.aabb.into()),
            obb: o.obb.map(Into::into),
            normal: o.normal.map(Into::into),
            confidence: o.confidence,
            mask: o.mask.as_ref().map(|m| pb::MaskRef {
                stamp: Some(m.stamp.into()),
                phrase: m.phrase.clone(),
                candidate: m.candidate,
            }),
            stale_for: o.stale_for,
            visible: o.visible,
            track_id: o.track_id,
            position_sigma: o.position_sigma,
            inconsistent: o.inconsistent,
            support_points: o.support_points,
            aliases: o.aliases.clone(),
        }
    }
}

impl From<&PairRelation> for pb::PairRelation {
    fn from(r: &PairRelation) -> Self {
        pb::PairRelation {
            a: r.a.clone(),
            b: r.b.clone(),
            centroid_distance: r.centroid_distance,
            gap_distance: r.gap_distance,
            height_gap: r.height_gap,
            footprint_overlap: r.footprint_overlap,
            containment_ratio: r.containment_ratio,
            alignment_angle: r.alignment_angle,
        }
    }
}

impl From<&EffectorState> for pb::EffectorState {
    fn from(e: &EffectorState) -> Self {
        pb::EffectorState {
            side: pb::HandSide::from(e.side) as i32,
            pose: Some(e.pose.into()),
            closure: e.closure,
            has_object: e.has_object,
        }
    }
}

impl From<&WorkspaceState> for pb::WorkspaceState {
    fn from(w: &WorkspaceState) -> Self {
        pb::WorkspaceState {
            stamp: Some(w.stamp.into()),
            objects: w.objects.iter().map(Into::into).collect(),
            relations: w.relations.iter().map(Into::into).collect(),
            effectors: w.effectors.iter().map(Into::into).collect(),
            base_pose: w.base_pose.map(Into::into),
            absent: w.absent.clone(),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn an_absent_ref_is_checked_against_the_objects_and_itself() {
        let base = good();
        let ok = WorkspaceState::try_from(pb::WorkspaceState { absent: vec!["bottle_1".into()], ..base.clone() });
        assert_eq!(ok.map(|w| w.absent), Ok(vec!["bottle_1".to_owned()]));
        for (absent, field, says) in [
            (vec!["".to_owned()], "absent[0]", "empty"),
            (vec!["table_1".to_owned()], "absent[0]", "also objects[1]"),
            (vec!["a_1".to_owned(), "a_1".to_owned()], "absent[1]", "duplicate"),
        ] {
            let err = WorkspaceState::try_from(pb::WorkspaceState { absent, ..base.clone() }).expect_err("refused");
            let text = err.to_string();
            assert!(text.contains(field) && text.contains(says), "{text}");
        }
    }

    #[test]
    fn phrases_match_up_to_case_and_spacing_only() {
        assert!(same_phrase("Coffee  Table", "coffee table"));
        assert!(same_phrase(" tray", "tray "));
        assert!(!same_phrase("coffee table", "table"));
        assert!(!same_phrase("coffeetable", "coffee table"));
    }

    fn coord() -> impl Strategy<Value = f64> {
        -10.0f64..10.0
    }

    fn vec3() -> impl Strategy<Value = Vec3> {
        (coord(), coord(), coord()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
    }

    fn nonneg3() -> impl Strategy<Value = Vec3> {
        (0.0f64..2.0, 0.0f64..2.0, 0.0f64..2.0).prop_map(|(x, y, z)| Vec3::new(x, y, z))
    }

    fn quat() -> impl Strategy<Value = Quat> {
        (0.1f64..1.0, -1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0).prop_map(|(w, x, y, z)| Quat { w, x, y, z })
    }

    fn pose() -> impl Strategy<Value = Pose> {
        (vec3(), quat()).prop_map(|(position, orientation)| Pose { position, orientation })
    }

    fn object(r: String) -> impl Strategy<Value = ObjectState> {
        (
            (any::<bool>(), "[a-z ]{0,8}", "[a-z]{0,6}", vec3(), nonneg3(), vec3(), nonneg3()),
            (proptest::option::of((vec3(), nonneg3(), quat())), proptest::option::of(vec3()), 0.0f64..=1.0),
            (proptest::option::of((0i64..1_000_000, "[a-z]{0,5}", 0u32..5)), 0u32..10, any::<bool>(), any::<u64>()),
            (0.0f64..0.1, any::<bool>(), any::<u32>()),
        )
            .prop_map(move |(a, b, c, d)| {
                let (internal, phrase, category, centroid, extent, lo, size) = a;
                let (obb, normal, confidence) = b;
                let (mask, stale_for, visible, track_id) = c;
                let (position_sigma, inconsistent, support_points) = d;
                ObjectState {
                    r#ref: r.clone(),
                    internal,
                    phrase,
                    category,
                    centroid,
                    extent,
                    aabb: Aabb { min: lo, max: Vec3::new(lo.x + size.x, lo.y + size.y, lo.z + size.z) },
                    obb: obb.map(|(center, half_extents, orientation)| Obb { center, half_extents, orientation }),
                    normal,
                    confidence,
                    mask: mask.map(|(n, phrase, candidate)| MaskRef { stamp: Stamp::from_nanos(n), phrase, candidate }),
                    stale_for,
                    visible,
                    track_id,
                    position_sigma,
                    inconsistent,
                    support_points,
                    aliases: vec![],
                }
            })
    }

    pub(crate) fn workspace() -> impl Strategy<Value = WorkspaceState> {
        let objects =
            (0usize..4).prop_flat_map(|n| (0..n).map(|i| object(format!("obj_{i}")).boxed()).collect::<Vec<_>>());
        (0i64..i64::MAX / 2, objects, proptest::option::of(pose()), proptest::collection::vec(any::<bool>(), 0..3))
            .prop_flat_map(|(nanos, objects, base_pose, hands)| {
                let n = objects.len();
                let rels = if n == 0 {
                    Just(Vec::new()).boxed()
                } else {
                    proptest::collection::vec(
                        (0..n, 0..n, coord(), coord(), coord(), 0.0f64..=1.0, 0.0f64..=1.0, 0.0f64..3.2),
                        0..3,
                    )
                    .boxed()
                };
                let effs = proptest::collection::vec((pose(), 0.0f64..=1.0, any::<bool>()), hands.len());
                (Just((nanos, objects, base_pose)), rels, effs)
            })
            .prop_map(|((nanos, objects, base_pose), rels, effs)| {
                let relations = rels
                    .into_iter()
                    .map(|(a, b, cd, gd, hg, fo, cr, al)| PairRelation {
                        a: objects[a].r#ref.clone(),
                        b: objects[b].r#ref.clone(),
                        centroid_distance: cd,
                        gap_distance: gd,
                        height_gap: hg,
                        footprint_overlap: fo,
                        containment_ratio: cr,
                        alignment_angle: al,
                    })
                    .collect();
                let effectors = effs
                    .into_iter()
                    .zip([HandSide::Left, HandSide::Right])
                    .map(|((pose, closure, has_object), side)| EffectorState { side, pose, closure, has_object })
                    .collect();
                // refs no object has (objects are `obj_<i>`)
                let absent = (0..(nanos % 3) as usize).map(|k| format!("gone_{k}")).collect();
                WorkspaceState { stamp: Stamp::from_nanos(nanos), objects, relations, effectors, base_pose, absent }
            })
    }

    proptest! {
        /// domain -> proto -> bytes -> proto -> domain is the identity.
        #[test]
        fn proto_round_trip(w in workspace()) {
            let wire = pb::WorkspaceState::from(&w);
            let bytes = prost::Message::encode_to_vec(&wire);
            let decoded: pb::WorkspaceState = prost::Message::decode(bytes.as_slice()).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let back = WorkspaceState::try_from(decoded).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(back, w);
        }
    }

    fn good() -> pb::WorkspaceState {
        let obj = |r: &str| pb::ObjectState {
            r#ref: r.to_owned(),
            centroid: Some(pb::Vec3 { x: 0.0, y: 0.0, z: 0.8 }),
            extent: Some(pb::Vec3 { x: 0.1, y: 0.1, z: 0.1 }),
            aabb: Some(pb::Aabb {
                min: Some(pb::Vec3 { x: -0.05, y: -0.05, z: 0.75 }),
                max: Some(pb::Vec3 { x: 0.05, y: 0.05, z: 0.85 }),
            }),
            confidence: 0.9,
            visible: true,
            ..Default::default()
        };
        pb::WorkspaceState {
            stamp: Some(pb::Stamp { nanos: 0 }),
            objects: vec![obj("obj_1"), obj("table_1")],
            ..Default::default()
        }
    }

    fn paths_after(edit: impl FnOnce(&mut pb::WorkspaceState)) -> Vec<String> {
        let mut w = good();
        edit(&mut w);
        match WorkspaceState::try_from(w) {
            Ok(_) => vec![],
            Err(e) => e.errors.into_iter().map(|e| e.path).collect(),
        }
    }

    #[test]
    fn bad_states_name_the_field() {
        type Edit = Box<dyn FnOnce(&mut pb::WorkspaceState)>;
        let cases: Vec<(Edit, &str)> = vec![
            (Box::new(|w| w.stamp = None), "stamp"),
            (Box::new(|w| w.stamp = Some(pb::Stamp { nanos: -1 })), "stamp"),
            (
                Box::new(|w| w.objects[1].centroid = Some(pb::Vec3 { x: f64::NAN, y: 0.0, z: 0.0 })),
                "objects[1].centroid.x",
            ),
            (Box::new(|w| w.objects[0].confidence = 1.5), "objects[0].confidence"),
            (Box::new(|w| w.objects[0].confidence = f64::NAN), "objects[0].confidence"),
            (
                Box::new(|w| {
                    if let Some(b) = w.objects[0].aabb.as_mut() {
                        b.min = Some(pb::Vec3 { x: 1.0, y: -0.05, z: 0.75 });
                    }
                }),
                "objects[0].aabb",
            ),
            (Box::new(|w| w.objects[1].aabb = None), "objects[1].aabb"),
            (Box::new(|w| w.objects[1].r#ref = "obj_1".to_owned()), "objects[1].ref"),
            (Box::new(|w| w.objects[0].r#ref = String::new()), "objects[0].ref"),
            (Box::new(|w| w.objects[0].position_sigma = -0.1), "objects[0].position_sigma"),
            (Box::new(|w| w.objects[0].extent = Some(pb::Vec3 { x: -1.0, y: 0.0, z: 0.0 })), "objects[0].extent.x"),
            (
                Box::new(|w| {
                    w.relations.push(pb::PairRelation { a: "obj_1".into(), b: "cup_9".into(), ..Default::default() })
                }),
                "relations[0].b",
            ),
            (
                Box::new(|w| {
                    let e = pb::EffectorState {
                        side: pb::HandSide::Left as i32,
                        pose: Some(pb::Pose { position: Some(pb::Vec3::default()), orientation: None }),
                        ..Default::default()
                    };
                    w.effectors = vec![e, e];
                }),
                "effectors[1].side",
            ),
            (
                Box::new(|w| {
                    w.effectors = vec![pb::EffectorState {
                        pose: Some(pb::Pose { position: Some(pb::Vec3::default()), orientation: None }),
                        ..Default::default()
                    }]
                }),
                "effectors[0].side",
            ),
            (
                Box::new(|w| {
                    w.base_pose = Some(pb::Pose {
                        position: Some(pb::Vec3::default()),
                        orientation: Some(pb::Quat { w: 0.0, x: 0.0, y: 0.0, z: 0.0 }),
                    })
                }),
                "base_pose.orientation",
            ),
        ];
        assert!(paths_after(|_| {}).is_empty());
        for (i, (edit, want)) in cases.into_iter().enumerate() {
            let got = paths_after(edit);
            assert_eq!(got, vec![want.to_owned()], "case {i}");
        }
    }

    #[test]
    fn object_alone_has_unprefixed_paths() {
        let mut o = good().objects.remove(0);
        o.confidence = -0.5;
        let e = ObjectState::try_from(o).err().map(|e| e.paths().join(",")).unwrap_or_default();
        assert_eq!(e, "confidence");
    }

    #[test]
    fn stamps_measure_seconds() {
        let a = Stamp::from_secs_f64(1.5);
        assert_eq!(a.nanos, 1_500_000_000);
        assert!((Stamp::from_nanos(4_000_000_000).secs_since(a) - 2.5).abs() < 1e-12);
    }
}
