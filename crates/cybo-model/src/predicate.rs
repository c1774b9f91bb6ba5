//! Predicates `p = <k, a, op, v, n>` and the registry of keys.
//!
//! The registry is the single catalogue of what each key means: its argument
//! roles, the scalar measure φ(k, a; W_t) the supervisor computes, the unit of
//! that measure, the default threshold and the value types and ops it accepts.
//! The planner prints it into VLM prompts, validation checks plans against it
//! and the supervisor evaluates it.

use std::fmt;

use indexmap::IndexMap;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// A predicate key. Unknown keys are rejected when parsing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum PredicateKey {
    Visible,
    SupportedBy,
    Inside,
    Near,
    Distance,
    HeightAbove,
    Holding,
    GripperOpen,
    Reachable,
    Aligned,
    Upright,
    Cleared,
    PersonNear,
    HandedOver,
    Balanced,
    NoCollision,
    WithinWorkspace,
}

/// Comparator of a predicate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
pub enum Op {
    #[serde(rename = "==")]
    Eq,
    #[serde(rename = "!=")]
    Ne,
    #[serde(rename = "<")]
    Lt,
    #[serde(rename = "<=")]
    Le,
    #[serde(rename = ">")]
    Gt,
    #[serde(rename = ">=")]
    Ge,
}

impl Op {
    /// All ops, in the order they are documented.
    pub const ALL: [Op; 6] = [Op::Eq, Op::Ne, Op::Lt, Op::Le, Op::Gt, Op::Ge];

    /// The symbol as written in plans.
    pub fn symbol(self) -> &'static str {
        match self {
            Op::Eq => "==",
            Op::Ne => "!=",
            Op::Lt => "<",
            Op::Le => "<=",
            Op::Gt => ">",
            Op::Ge => ">=",
        }
    }

    /// `lhs op rhs` on numbers. `==` and `!=` compare within `f64::EPSILON`
    /// scaled to the magnitude, since measures are continuous.
    pub fn compare(self, lhs: f64, rhs: f64) -> bool {
        let eq = (lhs - rhs).abs() <= f64::EPSILON * lhs.abs().max(rhs.abs()).max(1.0);
        match self {
            Op::Eq => eq,
            Op::Ne => !eq,
            Op::Lt => lhs < rhs,
            Op::Le => lhs <= rhs,
            Op::Gt => lhs > rhs,
            Op::Ge => lhs >= rhs,
        }
    }

    /// `lhs op rhs` on booleans; `None` for an ordering op.
    pub fn compare_bool(self, lhs: bool, rhs: bool) -> Option<bool> {
        match self {
            Op::Eq => Some(lhs == rhs),
            Op::Ne => Some(lhs != rhs),
            _ => None,
        }
    }
}

impl fmt::Display for Op {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.symbol())
    }
}

/// The target value `v` of a predicate.
#[derive(Debug, Clone, PartialEq, JsonSchema)]
#[schemars(untagged)]
pub enum PredicateValue {
    Bool(bool),
    Number(f64),
    Text(String),
}

impl PredicateValue {
    /// The value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            PredicateValue::Bool(_) => "boolean",
            PredicateValue::Number(_) => "number",
            PredicateValue::Text(_) => "string",
        }
    }
}

impl Serialize for PredicateValue {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            PredicateValue::Bool(b) => s.serialize_bool(*b),
            PredicateValue::Number(n) => crate::plan::serialize_number(*n, s),
            PredicateValue::Text(t) => s.serialize_str(t),
        }
    }
}

impl<'de> Deserialize<'de> for PredicateValue {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = PredicateValue;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a boolean, a number or a string")
            }
            fn visit_bool<E>(self, v: bool) -> Result<Self::Value, E> {
                Ok(PredicateValue::Bool(v))
            }
            fn visit_i64<E>(self, v: i64) -> Result<Self::Value, E> {
                Ok(PredicateValue::Number(v as f64))
            }
            fn visit_u64<E>(self, v: u64) -> Result<Self::Value, E> {
                Ok(PredicateValue::Number(v as f64))
            }
            fn visit_f64<E>(self, v: f64) -> Result<Self::Value, E> {
                Ok(PredicateValue::Number(v))
            }
            fn visit_str<E>(self, v: &str) -> Result<Self::Value, E> {
                Ok(PredicateValue::Text(v.to_owned()))
            }
        }
        d.deserialize_any(V)
    }
}

/// A predicate assertion of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Predicate {
    pub key: PredicateKey,
    /// Role → reference (a plan ref such as `obj_1`, a groundable name such
    /// as `table_1`, or a reserved name such as `right_hand`), in the order
    /// written. `null` values (strict structured output) are dropped.
    #[serde(deserialize_with = "crate::plan::deserialize_args")]
    #[schemars(with = "IndexMap<String, String>")]
    pub args: IndexMap<String, String>,
    pub op: Op,
    pub value: PredicateValue,
    pub stable_frames: u32,
    /// `CLEARED` only: the categories that must be gone from the support
    /// (empty: every movable object).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub categories: Vec<String>,
}

impl Predicate {
    /// The reference bound to `role`, if any.
    pub fn arg(&self, role: &str) -> Option<&str> {
        self.args.get(role).map(String::as_str)
    }
}

/// What an argument role refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoleKind {
    /// A grounded entity (object, container, support, person).
    Entity,
    /// A hand: `left_hand` or `right_hand`.
    Hand,
}

/// An argument role of a key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RoleSpec {
    pub name: &'static str,
    pub kind: RoleKind,
    pub required: bool,
}

/// Which value types a key accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueKind {
    /// `true`/`false` with `==` or `!=`: whether the relation holds.
    Bool,
    /// A threshold on the measure φ, with any op.
    Number,
    /// Either: `true` compares φ with the default threshold, a number
    /// overrides it.
    BoolOrNumber,
}

impl ValueKind {
    /// Human-readable list of the accepted types.
    pub fn describe(self) -> &'static str {
        match self {
            ValueKind::Bool => "a boolean",
            ValueKind::Number => "a number",
            ValueKind::BoolOrNumber => "a boolean or a number",
        }
    }
}

/// The registry entry of one key.
#[derive(Debug, Clone, Copy)]
pub struct KeySpec {
    pub key: PredicateKey,
    pub roles: &'static [RoleSpec],
    pub value: ValueKind,
    /// What φ measures.
    pub measure: &'static str,
    /// Unit of φ.
    pub unit: &'static str,
    /// The boolean form holds when `φ <default_op> default_threshold`.
    pub default_op: Op,
    pub default_threshold: f64,
    /// A safety/feasibility invariant, held throughout a subtask.
    pub invariant: bool,
    /// Tolerance tied to depth noise: when the value is boolean, the
    /// threshold widens toward holding by this many σ, where σ is the
    /// combined 1-σ position uncertainty of the entity arguments
    /// (√Σσᵢ², m). 0 for measures that are not metric distances from depth.
    pub noise_sigmas: f64,
    pub doc: &'static str,
}

const fn role(name: &'static str, kind: RoleKind, required: bool) -> RoleSpec {
    RoleSpec { name, kind, required }
}

const OBJECT: RoleSpec = role("object", RoleKind::Entity, true);
const HAND_OPT: RoleSpec = role("hand", RoleKind::Hand, false);

/// Every key with its specification, in documentation order.
pub const REGISTRY: &[KeySpec] = &[
    KeySpec {
        key: PredicateKey::Visible,
        roles: &[OBJECT],
        value: ValueKind::Bool,
        measure: "detection confidence q of the object in the current frame (0 when not seen)",
        unit: "score in [0,1]",
        default_op: Op::Ge,
        default_threshold: 0.5,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "the object is segmented with enough score, mask area and valid depth",
    },
    KeySpec {
        key: PredicateKey::SupportedBy,
        roles: &[OBJECT, role("support", RoleKind::Entity, true)],
        value: ValueKind::Bool,
        measure: "|object.min_z - support.max_z| while >= 50% of the object's footprint overlaps the support's top and its centroid is above it (infinite otherwise); the boolean tolerance is eps_z = 0.015 m + 2 sigma",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.015,
        invariant: false,
        noise_sigmas: 2.0,
        doc: "BDDL ontop: the object rests on the support",
    },
    KeySpec {
        key: PredicateKey::Inside,
        roles: &[OBJECT, role("container", RoleKind::Entity, true)],
        value: ValueKind::Bool,
        measure: "fraction of the object's box inside the container's box raised to an open top (the container's walls extended upward), 0 unless the object's bottom is below the rim and not below the floor (eps 0.01 m + 2 sigma)",
        unit: "ratio in [0,1]",
        default_op: Op::Ge,
        default_threshold: 0.5,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "BDDL inside, for open-top containers",
    },
    KeySpec {
        key: PredicateKey::Near,
        roles: &[OBJECT, role("reference", RoleKind::Entity, true)],
        value: ValueKind::Bool,
        measure: "gap distance between the boxes minus the BDDL nextto tolerance (mean over xyz of (dims_a + dims_b)/6)",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.0,
        invariant: false,
        noise_sigmas: 2.0,
        doc: "BDDL nextto",
    },
    KeySpec {
        key: PredicateKey::Distance,
        roles: &[OBJECT, role("reference", RoleKind::Entity, true)],
        value: ValueKind::Number,
        measure: "distance between the centroids",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.1,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "centroid distance compared with the value",
    },
    KeySpec {
        key: PredicateKey::HeightAbove,
        roles: &[OBJECT, role("reference", RoleKind::Entity, true)],
        value: ValueKind::Number,
        measure: "object.min_z - reference.max_z",
        unit: "m",
        default_op: Op::Ge,
        default_threshold: 0.05,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "vertical clearance of the object over the reference",
    },
    KeySpec {
        key: PredicateKey::Holding,
        roles: &[OBJECT, HAND_OPT],
        value: ValueKind::Bool,
        measure: "distance from the object's centroid to the closed hand's grasp point (infinite when the hand is open or empty)",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.05,
        invariant: false,
        noise_sigmas: 2.0,
        doc: "the object is in the hand (any hand when none is given)",
    },
    KeySpec {
        key: PredicateKey::GripperOpen,
        roles: &[role("hand", RoleKind::Hand, true)],
        value: ValueKind::Bool,
        measure: "hand closure",
        unit: "ratio in [0,1] (0 open)",
        default_op: Op::Le,
        default_threshold: 0.2,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "the hand is open",
    },
    KeySpec {
        key: PredicateKey::Reachable,
        roles: &[OBJECT, HAND_OPT],
        value: ValueKind::BoolOrNumber,
        measure: "distance from the arm's shoulder to the nearest point of the object's box",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.55,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "the object is within the arm's reach from the current stance",
    },
    KeySpec {
        key: PredicateKey::Aligned,
        roles: &[OBJECT, role("reference", RoleKind::Entity, true)],
        value: ValueKind::BoolOrNumber,
        measure: "angle between the object's principal axis and the reference's",
        unit: "rad",
        default_op: Op::Le,
        default_threshold: 0.26,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "principal axes aligned (default 15 degrees)",
    },
    KeySpec {
        key: PredicateKey::Upright,
        roles: &[OBJECT],
        value: ValueKind::Bool,
        measure: "tilt of the object's up axis from world z",
        unit: "rad",
        default_op: Op::Le,
        default_threshold: 0.35,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "the object stands upright (default 20 degrees)",
    },
    KeySpec {
        key: PredicateKey::Cleared,
        roles: &[role("support", RoleKind::Entity, true)],
        value: ValueKind::Bool,
        measure: "number of movable objects of the given categories still supported by the support",
        unit: "count",
        default_op: Op::Le,
        default_threshold: 0.0,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "the support holds no more objects of the given categories",
    },
    KeySpec {
        key: PredicateKey::PersonNear,
        roles: &[role("person", RoleKind::Entity, true)],
        value: ValueKind::BoolOrNumber,
        measure: "horizontal distance from the robot base to the person",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 1.0,
        invariant: false,
        noise_sigmas: 0.0,
        doc: "the robot stands close enough to the person for a hand-over",
    },
    KeySpec {
        key: PredicateKey::HandedOver,
        roles: &[OBJECT, role("person", RoleKind::Entity, true)],
        value: ValueKind::Bool,
        measure: "distance from the object's centroid to the person's box while no robot hand holds it (infinite while held)",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.15,
        invariant: false,
        noise_sigmas: 2.0,
        doc: "the person has taken the object",
    },
    KeySpec {
        key: PredicateKey::Balanced,
        roles: &[],
        value: ValueKind::Bool,
        measure: "tilt of the pelvis from upright",
        unit: "rad",
        default_op: Op::Le,
        default_threshold: 0.35,
        invariant: true,
        noise_sigmas: 0.0,
        doc: "safety invariant: the robot is not falling",
    },
    KeySpec {
        key: PredicateKey::NoCollision,
        roles: &[],
        value: ValueKind::Bool,
        measure: "smallest clearance between the robot's hands (4 cm spheres) and body (15 cm column around the base) and the obstacles: the objects the subtask does not name",
        unit: "m",
        default_op: Op::Ge,
        default_threshold: 0.0,
        invariant: true,
        noise_sigmas: 0.0,
        doc: "safety invariant: no unintended contact",
    },
    KeySpec {
        key: PredicateKey::WithinWorkspace,
        roles: &[role("object", RoleKind::Entity, false)],
        value: ValueKind::Bool,
        measure: "distance of the hands (or the object) outside the arm workspace box",
        unit: "m",
        default_op: Op::Le,
        default_threshold: 0.0,
        invariant: true,
        noise_sigmas: 0.0,
        doc: "safety invariant: motion stays in the allowed workspace",
    },
];

impl PredicateKey {
    /// All keys, in registry order.
    pub fn all() -> impl Iterator<Item = PredicateKey> {
        REGISTRY.iter().map(|s| s.key)
    }

    /// The registry entry of this key.
    pub fn spec(self) -> &'static KeySpec {
        // The registry lists every variant once (checked by a unit test).
        REGISTRY.iter().find(|s| s.key == self).unwrap_or(&REGISTRY[0])
    }

    /// The key as written in plans, e.g. `SUPPORTED_BY`.
    pub fn as_str(self) -> &'static str {
        match self {
            PredicateKey::Visible => "VISIBLE",
            PredicateKey::SupportedBy => "SUPPORTED_BY",
            PredicateKey::Inside => "INSIDE",
            PredicateKey::Near => "NEAR",
            PredicateKey::Distance => "DISTANCE",
            PredicateKey::HeightAbove => "HEIGHT_ABOVE",
            PredicateKey::Holding => "HOLDING",
            PredicateKey::GripperOpen => "GRIPPER_OPEN",
            PredicateKey::Reachable => "REACHABLE",
            PredicateKey::Aligned => "ALIGNED",
            PredicateKey::Upright => "UPRIGHT",
            PredicateKey::Cleared => "CLEARED",
            PredicateKey::PersonNear => "PERSON_NEAR",
            PredicateKey::HandedOver => "HANDED_OVER",
            PredicateKey::Balanced => "BALANCED",
            PredicateKey::NoCollision => "NO_COLLISION",
            PredicateKey::WithinWorkspace => "WITHIN_WORKSPACE",
        }
    }

    /// Parses a key as written in plans.
    pub fn parse(s: &str) -> Option<PredicateKey> {
        PredicateKey::all().find(|k| k.as_str() == s)
    }
}

impl fmt::Display for PredicateKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Reserved references that are not grounded from images.
pub const HAND_REFS: [&str; 2] = ["left_hand", "right_hand"];

/// The predicate catalogue as text, for prompts and `--help` output.
pub fn catalogue() -> String {
    let mut out = String::new();
    for s in REGISTRY {
        let roles: Vec<String> =
            s.roles.iter().map(|r| if r.required { r.name.to_owned() } else { format!("{}?", r.name) }).collect();
        out.push_str(&format!(
            "{}({}) value: {}; phi = {} [{}]; true when phi {} {}{} — {}\n",
            s.key,
            roles.join(", "),
            s.value.describe(),
            s.measure,
            s.unit,
            s.default_op,
            s.default_threshold,
            if s.invariant { "; invariant" } else { "" },
            s.doc
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_lists_every_key_once() {
        let keys: Vec<_> = PredicateKey::all().collect();
        assert_eq!(keys.len(), 17);
        for k in &keys {
            assert_eq!(REGISTRY.iter().filter(|s| s.key == *k).count(), 1, "{k}");
            assert_eq!(k.spec().key, *k);
            assert_eq!(PredicateKey::parse(k.as_str()), Some(*k));
            let json = serde_json::to_string(k).unwrap_or_default();
            assert_eq!(json, format!("\"{}\"", k.as_str()));
        }
    }

    #[test]
    fn invariant_set_is_the_safety_keys() {
        let inv: Vec<_> = REGISTRY.iter().filter(|s| s.invariant).map(|s| s.key).collect();
        assert_eq!(inv, vec![PredicateKey::Balanced, PredicateKey::NoCollision, PredicateKey::WithinWorkspace]);
    }

    #[test]
    fn ops_compare() {
        assert!(Op::Le.compare(0.02, 0.02));
        assert!(!Op::Lt.compare(0.02, 0.02));
        assert!(Op::Eq.compare(1.0, 1.0));
        assert!(Op::Ne.compare(1.0, 1.0 + 1e-9));
        assert_eq!(Op::Eq.compare_bool(true, true), Some(true));
        assert_eq!(Op::Lt.compare_bool(true, false), None);
    }

    #[test]
    fn catalogue_names_every_key() {
        let c = catalogue();
        for k in PredicateKey::all() {
            assert!(c.contains(k.as_str()), "{k}");
        }
    }
}
