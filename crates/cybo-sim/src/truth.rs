//! Ground truth: predicate keys evaluated on the true state, and the goal.
//!
//! Measures and thresholds (the geometry is `cybo-geom`'s, shared with
//! grounding and the supervisor):
//!
//! | key | roles | measure (unit) | holds when |
//! |---|---|---|---|
//! | `VISIBLE` | object | id pixels in the latest frame (px) | ≥ [`VISIBLE_MIN_PIXELS`] |
//! | `SUPPORTED_BY` | object, support | A.min_z − top_z (m) | `cybo_geom::supported_by`, ε_z = [`SUPPORT_EPS_Z`]; a container's top is its inner floor |
//! | `INSIDE` | object, container | fraction of A's volume in B | `cybo_geom::inside` (open top), ε = [`INSIDE_EPS`] |
//! | `NEAR` | object, reference | box gap (m) | `cybo_geom::near` |
//! | `DISTANCE` | object, reference | centroid distance (m) | always (a measure) |
//! | `HEIGHT_ABOVE` | object, support | A.min_z − B.max_z (m) | > 0 |
//! | `HOLDING` | object, [hand] | 1 held / 0 | a robot hand holds it (`hand`: left, right) |
//! | `GRIPPER_OPEN` | hand | closure | closure ≤ 0.1 |
//! | `REACHABLE` | object | distance from the nearer shoulder (m) | ≤ [`REACH_RADIUS`] |
//! | `UPRIGHT` | object | tilt of its z axis (rad) | ≤ [`UPRIGHT_MAX_TILT`]; spheres always |
//! | `CLEARED` | support, category | objects of those categories on it and not inside a container standing there (count) | 0 |
//! | `PERSON_NEAR` | person | base-to-person distance (m) | ≤ [`PERSON_NEAR_DISTANCE`] |
//! | `HANDED_OVER` | object, person | 1 taken / 0 | the person holds it |
//! | `BALANCED` | — | 1 | always (the simulated base cannot fall) |
//! | `NO_COLLISION` | — | 1 / 0 | the base hit nothing in the last step |
//! | `WITHIN_WORKSPACE` | — | 1 / 0 | the base is inside the room |
//!
//! An argument may name several ids (any of them will do): the predicate
//! holds if it holds for some combination, and the measure reported is that
//! combination's (else the first one's). `ALIGNED` needs an axis that the
//! true state does not define and is not offered here.

use std::collections::BTreeMap;

use cybo_geom::{Aabb, containment_ratio, gap_distance, height_gap, inside, near, supported_by, upright_angle};

use crate::error::{SimError, bad_query};
use crate::scene::{ArgValue, EntityKind, Shape};
use crate::sim::{Holder, Sim, container_parts};

/// VISIBLE: least id pixels.
pub const VISIBLE_MIN_PIXELS: u32 = 200;
/// SUPPORTED_BY: vertical tolerance, m.
pub const SUPPORT_EPS_Z: f64 = 0.02;
/// INSIDE: tolerance, m.
pub const INSIDE_EPS: f64 = 0.01;
/// UPRIGHT: largest tilt, rad (15°).
pub const UPRIGHT_MAX_TILT: f64 = 0.2618;
/// REACHABLE: largest distance from a shoulder, m.
pub const REACH_RADIUS: f64 = 0.6;
/// PERSON_NEAR: largest base-to-person distance, m.
pub const PERSON_NEAR_DISTANCE: f64 = 1.2;

/// Result of one predicate on the true state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthValue {
    /// Whether it holds.
    pub holds: bool,
    /// The scalar measure φ (see the module table for units).
    pub measure: f64,
}

/// One goal condition's truth.
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionStatus {
    /// Index in the scene's goal list.
    pub index: usize,
    /// Key.
    pub key: String,
    /// Arguments.
    pub args: BTreeMap<String, Vec<String>>,
    /// Whether `key(args) == value`.
    pub satisfied: bool,
    /// The measure.
    pub measure: f64,
}

/// Condition-level goal truth (like BDDL's checker).
#[derive(Debug, Clone, PartialEq)]
pub struct GoalStatus {
    /// Indices of satisfied conditions.
    pub satisfied: Vec<usize>,
    /// Indices of unsatisfied conditions.
    pub unsatisfied: Vec<usize>,
    /// Every condition.
    pub conditions: Vec<ConditionStatus>,
}

impl GoalStatus {
    /// Every condition holds.
    pub fn done(&self) -> bool {
        self.unsatisfied.is_empty()
    }
}

const ALIASES: &[(&str, &[&str])] = &[
    ("object", &["object", "obj", "target"]),
    ("support", &["support", "surface", "on"]),
    ("container", &["container", "receptacle", "in"]),
    ("reference", &["reference", "other", "target", "to"]),
    ("person", &["person", "recipient", "user"]),
    ("hand", &["hand", "arm"]),
    ("category", &["category", "categories"]),
];

fn role<'a>(args: &'a BTreeMap<String, ArgValue>, name: &str) -> Option<(&'a str, Vec<String>)> {
    let names = ALIASES.iter().find(|(n, _)| *n == name).map(|(_, a)| *a).unwrap_or(&[]);
    for n in names {
        if let Some((k, v)) = args.get_key_value(*n) {
            return Some((k.as_str(), v.ids()));
        }
    }
    None
}

fn need<'a>(args: &'a BTreeMap<String, ArgValue>, name: &str) -> Result<(&'a str, Vec<String>), SimError> {
    role(args, name).ok_or_else(|| bad_query(format!("args.{name}"), "missing"))
}

impl Sim {
    fn idx(&self, field: &str, id: &str) -> Result<usize, SimError> {
        self.entity_index(id).ok_or_else(|| bad_query(format!("args.{field}"), format!("unknown entity {id:?}")))
    }

    /// The box whose top face supports things: a container's inner floor,
    /// otherwise the entity's box.
    fn support_box(&self, i: usize) -> Aabb {
        let e = &self.entities[i];
        if let (EntityKind::Container { wall }, Shape::Box { half }) = (e.info.kind, e.info.shape) {
            let (c, hh) = container_parts(&half, wall)[0];
            let center = e.pose * nalgebra::Point3::from(c);
            return cybo_geom::Obb::new(center.coords, hh, e.pose.rotation).aabb();
        }
        self.entity_aabb(i)
    }

    /// Whether entity `i` is inside some container (open-top definition).
    fn in_any_container(&self, i: usize) -> bool {
        let a = self.entity_aabb(i);
        (0..self.entities.len()).any(|c| {
            c != i
                && matches!(self.entities[c].info.kind, EntityKind::Container { .. })
                && inside(&a, &self.entity_aabb(c), INSIDE_EPS)
        })
    }

    fn held_by_robot(&self, i: usize) -> bool {
        matches!(self.entities[i].holder, Some(Holder::Hand(_)))
    }

    fn supported(&self, a: usize, b: usize) -> TruthValue {
        let ab = self.entity_aabb(a);
        let sb = self.support_box(b);
        TruthValue {
            holds: self.entities[a].holder.is_none() && supported_by(&ab, &sb, SUPPORT_EPS_Z),
            measure: height_gap(&ab, &sb),
        }
    }

    fn binary<F: Fn(&Sim, usize, usize) -> TruthValue>(
        &self,
        (ra, ids_a): (&str, Vec<String>),
        (rb, ids_b): (&str, Vec<String>),
        f: F,
    ) -> Result<TruthValue, SimError> {
        let mut first = None;
        for a in &ids_a {
            let ia = self.idx(ra, a)?;
            for b in &ids_b {
                let ib = self.idx(rb, b)?;
                let v = f(self, ia, ib);
                if v.holds {
                    return Ok(v);
                }
                first.get_or_insert(v);
            }
        }
        first.ok_or_else(|| bad_query(format!("args.{ra}"), "no ids"))
    }

    fn unary<F: Fn(&Sim, usize) -> TruthValue>(
        &self,
        (r, ids): (&str, Vec<String>),
        f: F,
    ) -> Result<TruthValue, SimError> {
        let mut first = None;
        for a in &ids {
            let v = f(self, self.idx(r, a)?);
            if v.holds {
                return Ok(v);
            }
            first.get_or_insert(v);
        }
        first.ok_or_else(|| bad_query(format!("args.{r}"), "no ids"))
    }

    /// Evaluate a predicate key on the true state. `args` maps roles to ids
    /// (see the module documentation for keys, roles, measures).
    pub fn evaluate(&self, key: &str, args: &BTreeMap<String, ArgValue>) -> Result<TruthValue, SimError> {
        let tv = |holds: bool, measure: f64| TruthValue { holds, measure };
        Ok(match key {
            "VISIBLE" => self.unary(need(args, "object")?, |s, i| {
                let px = s.pixel_counts.get(i + 1).copied().unwrap_or(0);
                tv(px >= VISIBLE_MIN_PIXELS, px as f64)
            })?,
            "SUPPORTED_BY" => {
                self.binary(need(args, "object")?, need(args, "support")?, |s, a, b| s.supported(a, b))?
            }
            "INSIDE" => self.binary(need(args, "object")?, need(args, "container")?, |s, a, b| {
                let (ab, bb) = (s.entity_aabb(a), s.entity_aabb(b));
                tv(!s.held_by_robot(a) && a != b && inside(&ab, &bb, INSIDE_EPS), containment_ratio(&ab, &bb))
            })?,
            "NEAR" => self.binary(need(args, "object")?, need(args, "reference")?, |s, a, b| {
                let (ab, bb) = (s.entity_aabb(a), s.entity_aabb(b));
                tv(near(&ab, &bb), gap_distance(&ab, &bb))
            })?,
            "DISTANCE" => self.binary(need(args, "object")?, need(args, "reference")?, |s, a, b| {
                let d = cybo_geom::centroid_distance(&s.entity_aabb(a), &s.entity_aabb(b));
                tv(true, d)
            })?,
            "HEIGHT_ABOVE" => self.binary(need(args, "object")?, need(args, "support")?, |s, a, b| {
                let g = height_gap(&s.entity_aabb(a), &s.entity_aabb(b));
                tv(g > 0.0, g)
            })?,
            "HOLDING" => {
                let hand = match role(args, "hand") {
                    None => None,
                    Some((_, v)) => match v.first().map(String::as_str) {
                        Some("left") | Some("LEFT") => Some(0),
                        Some("right") | Some("RIGHT") => Some(1),
                        Some("any") | Some("ANY") | None => None,
                        Some(other) => {
                            return Err(bad_query("args.hand", format!("{other:?} is not left, right or any")));
                        }
                    },
                };
                self.unary(need(args, "object")?, |s, i| {
                    let held = match s.entities[i].holder {
                        Some(Holder::Hand(h)) => hand.is_none_or(|want| want == h),
                        _ => false,
                    };
                    tv(held, if held { 1.0 } else { 0.0 })
                })?
            }
            "GRIPPER_OPEN" => {
                let (_, v) = need(args, "hand")?;
                let h = match v.first().map(String::as_str) {
                    Some("left") | Some("LEFT") => 0,
                    Some("right") | Some("RIGHT") => 1,
                    other => return Err(bad_query("args.hand", format!("{other:?} is not left or right"))),
                };
                let c = self.body.closure[h];
                tv(c <= 0.1, c)
            }
            "REACHABLE" => self.unary(need(args, "object")?, |s, i| {
                let c = s.entity_aabb(i).center();
                let d = (0..2)
                    .map(|h| {
                        let frames = s.body.chains[h].joint_frames(&s.body.chains[h].select(&s.body.q));
                        let sh = frames.get(3).map(|f| f.translation.vector).unwrap_or_default();
                        (s.body.pelvis() * nalgebra::Point3::from(sh) - nalgebra::Point3::from(c)).norm()
                    })
                    .fold(f64::INFINITY, f64::min);
                tv(d <= REACH_RADIUS, d)
            })?,
            "UPRIGHT" => self.unary(need(args, "object")?, |s, i| {
                if matches!(s.entities[i].info.shape, Shape::Sphere { .. }) {
                    return tv(true, 0.0);
                }
                let a = upright_angle(&s.entities[i].pose.rotation);
                tv(a <= UPRIGHT_MAX_TILT, a)
            })?,
            "CLEARED" => {
                let (rs, supports) = need(args, "support")?;
                let (_, cats) = need(args, "category")?;
                let mut first = None;
                for sid in &supports {
                    let si = self.idx(rs, sid)?;
                    let count = (0..self.entities.len())
                        .filter(|&i| {
                            i != si
                                && matches!(
                                    self.entities[i].info.kind,
                                    EntityKind::Object | EntityKind::Container { .. }
                                )
                                && cats.iter().any(|c| *c == self.entities[i].info.category)
                                && self.supported(i, si).holds
                                && !self.in_any_container(i)
                        })
                        .count();
                    let v = tv(count == 0, count as f64);
                    if v.holds {
                        return Ok(v);
                    }
                    first.get_or_insert(v);
                }
                first.ok_or_else(|| bad_query("args.support", "no ids"))?
            }
            "PERSON_NEAR" => self.unary(need(args, "person")?, |s, i| {
                let p = s.entities[i].pose.translation.vector;
                let d = ((p.x - s.body.x).powi(2) + (p.y - s.body.y).powi(2)).sqrt();
                tv(d <= PERSON_NEAR_DISTANCE, d)
            })?,
            "HANDED_OVER" => self.binary(need(args, "object")?, need(args, "person")?, |s, a, b| {
                let taken = s.entities[a].holder == Some(Holder::Person(b));
                tv(taken, if taken { 1.0 } else { 0.0 })
            })?,
            "BALANCED" => tv(true, 1.0),
            "NO_COLLISION" => {
                let hit = self.robot_state().collision.is_some();
                tv(!hit, if hit { 0.0 } else { 1.0 })
            }
            "WITHIN_WORKSPACE" => {
                let [rx, ry] = self.layout().spec.room.size;
                let ok = self.body.x.abs() <= rx / 2.0 && self.body.y.abs() <= ry / 2.0;
                tv(ok, if ok { 1.0 } else { 0.0 })
            }
            other => return Err(bad_query("key", format!("{other:?} is not a known predicate key"))),
        })
    }

    /// [`Sim::evaluate`] with `(role, id)` pairs.
    pub fn evaluate_pairs(&self, key: &str, args: &[(&str, &str)]) -> Result<TruthValue, SimError> {
        let map = args.iter().map(|(r, v)| (r.to_string(), ArgValue::One(v.to_string()))).collect();
        self.evaluate(key, &map)
    }

    /// The scene's goal, condition by condition, on the true state.
    pub fn goal_status(&self) -> GoalStatus {
        let mut out = GoalStatus { satisfied: Vec::new(), unsatisfied: Vec::new(), conditions: Vec::new() };
        for (i, g) in self.layout().spec.goal.iter().enumerate() {
            // Scene validation guarantees keys, roles and ids; a failure here
            // reads as unsatisfied rather than panicking.
            let v = self.evaluate(&g.key, &g.args).unwrap_or(TruthValue { holds: !g.value, measure: f64::NAN });
            let ok = v.holds == g.value;
            if ok {
                out.satisfied.push(i);
            } else {
                out.unsatisfied.push(i);
            }
            out.conditions.push(ConditionStatus {
                index: i,
                key: g.key.clone(),
                args: g.args.iter().map(|(k, v)| (k.clone(), v.ids())).collect(),
                satisfied: ok,
                measure: v.measure,
            });
        }
        out
    }
}
