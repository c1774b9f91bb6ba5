//! The monitoring function φ(k, a; W_t) of every predicate key, in the unit
//! the registry (`cybo_model::REGISTRY`) documents.
//!
//! Geometry comes from `cybo-geom` (BDDL-style measures); this module only
//! chooses which boxes and points to feed it. Each measure also reports its
//! named components for the diagnostics vector d_t.

use cybo_geom as geom;
use cybo_model::{Aabb, EffectorState, HandSide, ObjectState, Pose, Predicate, PredicateKey, Quat, Vec3};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::eval::EvalConfig;

/// A named continuous component of a measure, for d_t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Component {
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
}

/// Up to four components without allocating.
#[derive(Debug, Clone, Default)]
pub struct Components {
    items: [Option<Component>; 4],
}

impl Components {
    fn push(&mut self, name: &'static str, value: f64, unit: &'static str) {
        if let Some(slot) = self.items.iter_mut().find(|s| s.is_none()) {
            *slot = Some(Component { name, value, unit });
        }
    }

    /// The components, in the order pushed.
    pub fn iter(&self) -> impl Iterator<Item = &Component> {
        self.items.iter().flatten()
    }
}

/// φ with its components, or why it cannot be evaluated.
#[derive(Debug, Clone, Default)]
pub struct Measure {
    /// `None`: not evaluable from this W_t.
    pub phi: Option<f64>,
    pub components: Components,
    /// Why φ is missing.
    pub missing: Option<String>,
}

impl Measure {
    fn value(phi: f64) -> Self {
        Measure { phi: Some(phi), ..Default::default() }
    }

    fn missing(why: String) -> Self {
        Measure { phi: None, missing: Some(why), ..Default::default() }
    }

    fn with(mut self, name: &'static str, value: f64, unit: &'static str) -> Self {
        self.components.push(name, value, unit);
        self
    }
}

/// Everything φ may read at time t.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub objects: &'a [ObjectState],
    pub hands: &'a [EffectorState],
    pub base: Option<&'a Pose>,
    /// Refs the subtask names (not obstacles for NO_COLLISION).
    pub named: &'a [String],
}

impl<'a> Scene<'a> {
    pub fn object(&self, r: &str) -> Option<&'a ObjectState> {
        self.objects.iter().find(|o| o.r#ref == r)
    }

    fn hands_for(&self, role: Option<&str>) -> impl Iterator<Item = &'a EffectorState> {
        let side = role.and_then(HandSide::from_ref_name);
        self.hands.iter().filter(move |h| side.is_none_or(|s| h.side == s))
    }
}

pub(crate) fn v3(v: Vec3) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

pub(crate) fn gbox(b: &Aabb) -> geom::Aabb {
    geom::Aabb { min: v3(b.min), max: v3(b.max) }
}

pub(crate) fn rot(q: Quat) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))
}

/// The object's principal axis (world): the OBB axis of largest half
/// extent, or the AABB's longest side when there is no OBB.
fn principal_axis(o: &ObjectState) -> Vector3<f64> {
    let (half, r) = match &o.obb {
        Some(b) => (v3(b.half_extents), rot(b.orientation)),
        None => (gbox(&o.aabb).half_extents(), UnitQuaternion::identity()),
    };
    let k = if half.x >= half.y && half.x >= half.z {
        0
    } else if half.y >= half.z {
        1
    } else {
        2
    };
    let mut e = Vector3::zeros();
    e[k] = 1.0;
    r * e
}

/// The shoulder of `side` in the world frame.
fn shoulder(base: &Pose, side: HandSide, cfg: &EvalConfig) -> Vector3<f64> {
    let [x, y, z] = cfg.shoulder_offset;
    let y = match side {
        HandSide::Left => y.abs(),
        HandSide::Right => -y.abs(),
    };
    v3(base.position) + rot(base.orientation) * Vector3::new(x, y, z)
}

/// Whether a hand is closed on something (not open by GRIPPER_OPEN's
/// default threshold, and reporting contact).
fn closed_on_object(h: &EffectorState) -> bool {
    let open = PredicateKey::GripperOpen.spec();
    h.has_object && !open.default_op.compare(h.closure, open.default_threshold)
}

/// Distance from the object to the nearest hand closed on something (∞ when
/// none is).
fn grasp_distance<'a>(o: &ObjectState, hands: impl Iterator<Item = &'a EffectorState>) -> f64 {
    hands
        .filter(|h| closed_on_object(h))
        .map(|h| geom::point_distance(&v3(o.centroid), &v3(h.pose.position)))
        .fold(f64::INFINITY, f64::min)
}

fn need<'a>(scene: &Scene<'a>, p: &Predicate, role: &str) -> Result<&'a ObjectState, String> {
    match p.arg(role) {
        None => Err(format!("role `{role}` is not bound")),
        Some(r) => scene.object(r).ok_or_else(|| format!("`{r}` is not in the workspace state")),
    }
}

fn need_base<'a>(scene: &Scene<'a>) -> Result<&'a Pose, String> {
    scene.base.ok_or_else(|| "no base pose (robot state or workspace)".to_owned())
}

/// The value, or return "not evaluable" with the reason.
macro_rules! tri {
    ($e:expr) => {
        match $e {
            Ok(v) => v,
            Err(why) => return Measure::missing(why),
        }
    };
}

/// φ(k, a; W_t) of `p`. `sigma` is the combined position σ of the entity
/// arguments (m), used where a tolerance is tied to depth noise.
pub fn measure(p: &Predicate, scene: &Scene<'_>, sigma: f64, cfg: &EvalConfig) -> Measure {
    match p.key {
        PredicateKey::Visible => {
            let Some(r) = p.arg("object") else {
                return Measure::missing("role `object` is not bound".to_owned());
            };
            match scene.object(r) {
                None => Measure::value(0.0),
                Some(o) => {
                    let q = if o.visible && o.stale_for == 0 { o.confidence } else { 0.0 };
                    Measure::value(q).with("confidence", o.confidence, "score")
                }
            }
        }
        PredicateKey::SupportedBy => {
            let a = tri!(need(scene, p, "object"));
            let s = tri!(need(scene, p, "support"));
            let (ga, gs) = (gbox(&a.aabb), gbox(&s.aabb));
            let overlap = geom::footprint_overlap(&ga, &gs);
            let gap = geom::height_gap(&ga, &gs);
            let above = ga.center().z > gs.max.z;
            let phi = if overlap >= geom::SUPPORT_MIN_OVERLAP && above { gap.abs() } else { f64::INFINITY };
            Measure::value(phi).with("height_gap", gap, "m").with("footprint_overlap", overlap, "ratio")
        }
        PredicateKey::Inside => {
            let a = tri!(need(scene, p, "object"));
            let c = tri!(need(scene, p, "container"));
            let (ga, gc) = (gbox(&a.aabb), gbox(&c.aabb));
            let eps = geom::DEFAULT_EPS_INSIDE + 2.0 * sigma;
            let mut open = gc;
            open.max.z = open.max.z.max(ga.max.z);
            let rim_gap = ga.min.z - gc.max.z;
            let phi =
                if rim_gap < 0.0 && ga.min.z >= gc.min.z - eps { geom::containment_ratio(&ga, &open) } else { 0.0 };
            Measure::value(phi)
                .with("containment_ratio", geom::containment_ratio(&ga, &gc), "ratio")
                .with("rim_gap", rim_gap, "m")
        }
        PredicateKey::Near => {
            let a = tri!(need(scene, p, "object"));
            let b = tri!(need(scene, p, "reference"));
            let (ga, gb) = (gbox(&a.aabb), gbox(&b.aabb));
            let gap = geom::gap_distance(&ga, &gb);
            let tol = geom::near_threshold(&ga, &gb);
            Measure::value(gap - tol).with("gap_distance", gap, "m").with("near_threshold", tol, "m")
        }
        PredicateKey::Distance => {
            let a = tri!(need(scene, p, "object"));
            let b = tri!(need(scene, p, "reference"));
            let d = geom::point_distance(&v3(a.centroid), &v3(b.centroid));
            Measure::value(d).with("centroid_distance", d, "m")
        }
        PredicateKey::HeightAbove => {
            let a = tri!(need(scene, p, "object"));
            let b = tri!(need(scene, p, "reference"));
            let g = geom::height_gap(&gbox(&a.aabb), &gbox(&b.aabb));
            Measure::value(g).with("height_gap", g, "m")
        }
        PredicateKey::Holding => {
            let o = tri!(need(scene, p, "object"));
            if scene.hands_for(p.arg("hand")).next().is_none() {
                return Measure::missing("no state for the hand".to_owned());
            }
            let d = grasp_distance(o, scene.hands_for(p.arg("hand")));
            let m = Measure::value(d);
            if d.is_finite() { m.with("grasp_distance", d, "m") } else { m }
        }
        PredicateKey::GripperOpen => match scene.hands_for(p.arg("hand")).next() {
            None => Measure::missing("no state for the hand".to_owned()),
            Some(h) => Measure::value(h.closure).with("closure", h.closure, "ratio"),
        },
        PredicateKey::Reachable => {
            let o = tri!(need(scene, p, "object"));
            let base = tri!(need_base(scene));
            let sides: &[HandSide] = match p.arg("hand").and_then(HandSide::from_ref_name) {
                Some(HandSide::Left) => &[HandSide::Left],
                Some(HandSide::Right) => &[HandSide::Right],
                None => &[HandSide::Left, HandSide::Right],
            };
            // to the nearest point of the box: a hand reaches into a tray
            // at its near side, not at its centre
            let b = gbox(&o.aabb);
            // With it, the vertical part alone (> 0: the box is below the
            // shoulder, < 0: above it): no stance shortens that (the body
            // walks, it does not crouch), so the planner can tell "closer"
            // from "never" (an object on the floor).
            let (mut d, mut gap) = (f64::INFINITY, f64::INFINITY);
            for s in sides {
                let at = shoulder(base, *s, cfg);
                d = d.min(geom::point_aabb_distance(&at, &b));
                let g = (at.z - b.max.z).max(0.0) + (at.z - b.min.z).min(0.0);
                if g.abs() < gap.abs() {
                    gap = g;
                }
            }
            Measure::value(d).with("reach_distance", d, "m").with("reach_height_gap", gap, "m")
        }
        PredicateKey::Aligned => {
            let a = tri!(need(scene, p, "object"));
            let b = tri!(need(scene, p, "reference"));
            let theta = geom::alignment_angle(&principal_axis(a), &principal_axis(b));
            // An axis and its opposite are the same axis.
            let phi = theta.min(std::f64::consts::PI - theta);
            Measure::value(phi).with("alignment_angle", phi, "rad")
        }
        PredicateKey::Upright => {
            let o = tri!(need(scene, p, "object"));
            let tilt = match (&o.obb, &o.normal) {
                (Some(b), _) => geom::upright_angle(&rot(b.orientation)),
                (None, Some(n)) => geom::alignment_angle(&v3(*n), &Vector3::z()),
                (None, None) => return Measure::missing(format!("`{}` has no orientation estimate", o.r#ref)),
            };
            Measure::value(tilt).with("upright_angle", tilt, "rad")
        }
        PredicateKey::Cleared => {
            let s = tri!(need(scene, p, "support"));
            let gs = gbox(&s.aabb);
            let spec = PredicateKey::SupportedBy.spec();
            let count = scene
                .objects
                .iter()
                .filter(|o| o.r#ref != s.r#ref && o.category != cfg.person_category)
                .filter(|o| p.categories.is_empty() || p.categories.contains(&o.category))
                .filter(|o| o.stale_for <= cfg.max_stale_frames)
                .filter(|o| {
                    let ga = gbox(&o.aabb);
                    let sig = (o.position_sigma.powi(2) + s.position_sigma.powi(2)).sqrt();
                    let eps = spec.default_threshold + spec.noise_sigmas * sig;
                    geom::supported_by(&ga, &gs, eps)
                })
                .count() as f64;
            Measure::value(count).with("remaining", count, "count")
        }
        PredicateKey::PersonNear => {
            let person = tri!(need(scene, p, "person"));
            let base = tri!(need_base(scene));
            let d = (v3(person.centroid) - v3(base.position)).xy().norm();
            Measure::value(d).with("person_distance", d, "m")
        }
        PredicateKey::HandedOver => {
            let o = tri!(need(scene, p, "object"));
            let person = tri!(need(scene, p, "person"));
            let hold = PredicateKey::Holding.spec();
            let held = grasp_distance(o, scene.hands.iter()) <= hold.default_threshold + hold.noise_sigmas * sigma;
            let d = geom::point_aabb_distance(&v3(o.centroid), &gbox(&person.aabb));
            let phi = if held { f64::INFINITY } else { d };
            let m = Measure::value(phi).with("handover_distance", d, "m");
            if scene.hands.is_empty() {
                Measure { missing: Some("no hand state: cannot tell whether the robot still holds it".into()), ..m }
            } else {
                m
            }
        }
        PredicateKey::Balanced => {
            let base = tri!(need_base(scene));
            let tilt = geom::upright_angle(&rot(base.orientation));
            Measure::value(tilt).with("tilt", tilt, "rad")
        }
        PredicateKey::NoCollision => {
            if scene.hands.is_empty() && scene.base.is_none() {
                return Measure::missing("no hand or base state".to_owned());
            }
            let mut hand_c = f64::INFINITY;
            let mut base_c = f64::INFINITY;
            for o in scene.objects.iter().filter(|o| !scene.named.contains(&o.r#ref)) {
                let b = gbox(&o.aabb);
                for h in scene.hands {
                    hand_c = hand_c.min(geom::point_aabb_distance(&v3(h.pose.position), &b) - cfg.hand_radius);
                }
                if let Some(base) = scene.base
                    && b.max.z > cfg.floor_clearance
                    && b.min.z < cfg.body_height
                {
                    let mut p = v3(base.position);
                    p.z = (b.min.z + b.max.z) * 0.5;
                    base_c = base_c.min(geom::point_aabb_distance(&p, &b) - cfg.base_radius);
                }
            }
            let mut m = Measure::value(hand_c.min(base_c));
            if hand_c.is_finite() {
                m = m.with("hand_clearance", hand_c, "m");
            }
            if base_c.is_finite() {
                m = m.with("base_clearance", base_c, "m");
            }
            m
        }
        PredicateKey::WithinWorkspace => {
            let base = tri!(need_base(scene));
            let r = rot(base.orientation);
            let bp = v3(base.position);
            let bx = geom::Aabb::new(Vector3::from(cfg.arm_workspace_min), Vector3::from(cfg.arm_workspace_max));
            let outside = |w: Vector3<f64>| geom::point_aabb_distance(&(r.inverse() * (w - bp)), &bx);
            let d = match p.arg("object") {
                Some(_) => outside(v3(tri!(need(scene, p, "object")).centroid)),
                None => {
                    if scene.hands.is_empty() {
                        return Measure::missing("no hand state".to_owned());
                    }
                    scene.hands.iter().map(|h| outside(v3(h.pose.position))).fold(0.0, f64::max)
                }
            };
            Measure::value(d).with("outside_distance", d, "m")
        }
    }
}
