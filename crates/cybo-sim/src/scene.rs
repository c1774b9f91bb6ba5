//! Scene files: the TOML schema, its validation and seeded placement.
//!
//! The format is documented for users in `docs/scenes.md`. A [`SceneSpec`] is
//! the file as written; [`SceneSpec::instantiate`] draws every position that
//! is given as a region from a seeded RNG and returns a [`Layout`] of concrete
//! poses. Errors name the field (`object[2].size[1]`, `goal[0].args.support`).

use std::collections::{BTreeMap, HashMap};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::error::{SimError, invalid};

/// An RGB colour, 0..255 per channel.
pub type Rgb = [u8; 3];

/// The whole scene file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// Name, default instruction, description.
    pub scene: SceneMeta,
    /// The room: a floor and four walls.
    #[serde(default)]
    pub room: RoomSpec,
    /// Where the robot starts.
    pub robot: RobotSpec,
    /// Head camera intrinsics and range.
    #[serde(default)]
    pub camera: CameraSpec,
    /// Depth noise model.
    #[serde(default)]
    pub noise: NoiseSpec,
    /// Physics step and material.
    #[serde(default)]
    pub physics: PhysicsSpec,
    /// Grasp tolerance and failure model.
    #[serde(default)]
    pub grasp: GraspSpec,
    /// Tables, desks, counters, shelves: solid boxes standing on the floor.
    #[serde(default)]
    pub furniture: Vec<FurnitureSpec>,
    /// Open-top containers (tray, basket, bin).
    #[serde(default, rename = "container")]
    pub containers: Vec<ContainerSpec>,
    /// Movable objects.
    #[serde(default, rename = "object")]
    pub objects: Vec<ObjectSpec>,
    /// People.
    #[serde(default, rename = "person")]
    pub people: Vec<PersonSpec>,
    /// The ground-truth goal: every condition must hold.
    #[serde(default)]
    pub goal: Vec<ConditionSpec>,
}

/// `[scene]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneMeta {
    /// Scene name (`tidy-desk`).
    pub name: String,
    /// The default instruction a person would give.
    pub instruction: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
}

/// `[room]`: floor at z = 0, walls around the rectangle centred on the origin.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoomSpec {
    /// Floor size x, y, m.
    pub size: [f64; 2],
    /// Wall height (the ceiling), m.
    pub height: f64,
    /// Floor colour.
    pub floor_color: Rgb,
    /// Wall and ceiling colour.
    pub wall_color: Rgb,
}

impl Default for RoomSpec {
    fn default() -> Self {
        Self { size: [8.0, 8.0], height: 2.8, floor_color: [150, 130, 110], wall_color: [215, 215, 205] }
    }
}

/// A horizontal region, `min`..`max` (m) in the frame of whatever it is
/// relative to.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Lower corner x, y.
    pub min: [f64; 2],
    /// Upper corner x, y.
    pub max: [f64; 2],
}

/// Where something goes: exactly one of `at` or `region`, optionally `yaw`
/// or `yaw_range` (rad). Flattened into furniture, containers, objects,
/// people and the robot.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Placement {
    /// Fixed x, y (m).
    #[serde(default)]
    pub at: Option<[f64; 2]>,
    /// Region to draw x, y from (uniform).
    #[serde(default)]
    pub region: Option<Region>,
    /// Fixed yaw (rad).
    #[serde(default)]
    pub yaw: Option<f64>,
    /// Range to draw the yaw from (rad).
    #[serde(default)]
    pub yaw_range: Option<[f64; 2]>,
}

/// `[robot]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// Start position on the floor (world frame) and heading.
    #[serde(flatten)]
    pub start: Placement,
}

/// `[camera]`: a D435-like colour stream; depth is aligned to it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// Depth below this is invalid (0), m.
    pub min_range: f64,
    /// Depth beyond this is invalid (0), m.
    pub max_range: f64,
    /// Initial camera pitch, rad, about the camera's y axis; positive looks
    /// down. The URDF's `d435_joint` mounts it at 0.8308 rad.
    pub pitch: f64,
}

impl Default for CameraSpec {
    fn default() -> Self {
        // One real D435 colour unit at 640×480 (reference/perception.md).
        Self {
            width: 640,
            height: 480,
            fx: 612.41,
            fy: 610.65,
            cx: 314.25,
            cy: 237.78,
            min_range: 0.15,
            max_range: 10.0,
            pitch: crate::camera::DEFAULT_CAMERA_PITCH,
        }
    }
}

/// `[noise]`: the depth noise model. All draws are seeded.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseSpec {
    /// Off: exact depth (rounded to mm), no dropouts, no flying pixels.
    pub enabled: bool,
    /// σ_z = k·z² (m, z in m). Default `None`: k = 0.08 / (fx · 0.050), the
    /// D435 RMS model with subpixel 0.08 and a 50 mm baseline.
    pub depth_k: Option<f64>,
    /// Probability that a valid pixel reads 0.
    pub dropout: f64,
    /// Probability that a pixel on a depth edge becomes a flying pixel
    /// (depth drawn between the two sides).
    pub flying_pixel: f64,
    /// Depth step between neighbours that counts as an edge, m.
    pub edge_threshold: f64,
}

impl Default for NoiseSpec {
    fn default() -> Self {
        Self { enabled: true, depth_k: None, dropout: 0.002, flying_pixel: 0.5, edge_threshold: 0.05 }
    }
}

/// `[physics]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhysicsSpec {
    /// Largest physics substep, s (each `step(dt)` is split evenly).
    pub max_substep: f64,
    /// Gravity, m/s² (downwards).
    pub gravity: f64,
    /// Friction coefficient of every surface.
    pub friction: f64,
    /// Restitution of every surface.
    pub restitution: f64,
    /// Fastest a penetration is pushed apart, m/s. A held object follows
    /// the hand kinematically and can be moved into a bottle or a basket's
    /// wall within one substep; at the engine's default (10 m/s) the
    /// overlap flung a 0.4 kg bottle off the table, where a hand pushing
    /// into it would only shove it.
    pub max_corrective_velocity: f64,
}

impl Default for PhysicsSpec {
    fn default() -> Self {
        Self { max_substep: 0.005, gravity: 9.81, friction: 0.8, restitution: 0.0, max_corrective_velocity: 1.0 }
    }
}

/// `[grasp]`: when a closing hand attaches an object.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspSpec {
    /// Largest distance from the grasp point to the object's surface, m.
    pub tolerance: f64,
    /// Failure chance of a perfectly placed grasp.
    pub base_failure: f64,
    /// Added failure chance at the tolerance limit (grows with (d/tol)²).
    pub offset_failure: f64,
    /// Added failure chance for an object lying on its side (grows with tilt/90°).
    pub tilt_failure: f64,
}

impl Default for GraspSpec {
    fn default() -> Self {
        Self { tolerance: 0.04, base_failure: 0.02, offset_failure: 0.3, tilt_failure: 0.3 }
    }
}

/// `[[furniture]]`: a solid box standing on the floor.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FurnitureSpec {
    /// Unique id (`desk_1`).
    pub id: String,
    /// Category (`desk`, `table`, `counter`, `shelf`).
    pub category: String,
    /// Phrases a person might use.
    #[serde(default)]
    pub phrases: Vec<String>,
    /// Colour.
    pub color: Rgb,
    /// Full size x, y, z, m; the top is at height z.
    pub size: [f64; 3],
    /// Position of the footprint centre (world).
    #[serde(flatten)]
    pub place: Placement,
}

/// `[[container]]`: an open-top box (floor and four walls).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContainerSpec {
    /// Unique id.
    pub id: String,
    /// Category (`tray`, `basket`, `bin`).
    pub category: String,
    /// Phrases.
    #[serde(default)]
    pub phrases: Vec<String>,
    /// Colour.
    pub color: Rgb,
    /// Outer size x, y, z, m.
    pub size: [f64; 3],
    /// Wall and floor thickness, m.
    #[serde(default = "default_wall")]
    pub wall: f64,
    /// Mass, kg.
    #[serde(default = "default_container_mass")]
    pub mass: f64,
    /// Id of the furniture it stands on; absent: the floor.
    #[serde(default)]
    pub on: Option<String>,
    /// Whether a hand may pick it up.
    #[serde(default = "yes")]
    pub graspable: bool,
    /// Position relative to the support's top centre (support frame), or world on the floor.
    #[serde(flatten)]
    pub place: Placement,
}

fn default_wall() -> f64 {
    0.01
}
fn default_container_mass() -> f64 {
    0.4
}
fn yes() -> bool {
    true
}
fn default_presence() -> f64 {
    1.0
}

/// Shape of an object.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ShapeKind {
    /// A box of `size`.
    Box,
    /// An upright cylinder: diameter `size[0]` (= `size[1]`), height `size[2]`.
    Cylinder,
    /// A sphere: diameter `size[0]` (= `size[1]` = `size[2]`).
    Sphere,
}

/// `[[object]]`: a movable rigid object.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Unique id.
    pub id: String,
    /// Category (`bottle`, `cup`).
    pub category: String,
    /// Phrases.
    #[serde(default)]
    pub phrases: Vec<String>,
    /// Colour.
    pub color: Rgb,
    /// Shape.
    pub shape: ShapeKind,
    /// Size x, y, z, m (see [`ShapeKind`]).
    pub size: [f64; 3],
    /// Mass, kg.
    pub mass: f64,
    /// Id of the furniture or container it stands on; absent: the floor.
    #[serde(default)]
    pub on: Option<String>,
    /// Probability that it is present at all (distractors); goals may only
    /// name objects with presence 1.
    #[serde(default = "default_presence")]
    pub presence: f64,
    /// Position relative to the support's top centre, or world on the floor.
    #[serde(flatten)]
    pub place: Placement,
}

/// `[[person]]`: a standing person who takes an object offered to them.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PersonSpec {
    /// Unique id.
    pub id: String,
    /// Phrases (default `["person"]`).
    #[serde(default)]
    pub phrases: Vec<String>,
    /// Clothing colour.
    #[serde(default = "default_person_color")]
    pub color: Rgb,
    /// Height, m.
    #[serde(default = "default_person_height")]
    pub height: f64,
    /// Height of the receiving hand, m.
    #[serde(default = "default_hand_height")]
    pub hand_height: f64,
    /// How far in front of the body the receiving hand is, m.
    #[serde(default = "default_hand_forward")]
    pub hand_forward: f64,
    /// An object held by the robot within this distance of the hand is taken, m.
    #[serde(default = "default_reach")]
    pub reach: f64,
    /// ...after being offered for this long, s.
    #[serde(default = "default_take_after")]
    pub take_after: f64,
    /// Position on the floor (world) and the direction faced.
    #[serde(flatten)]
    pub place: Placement,
}

fn default_person_color() -> Rgb {
    [60, 90, 160]
}
fn default_person_height() -> f64 {
    1.7
}
fn default_hand_height() -> f64 {
    1.0
}
fn default_hand_forward() -> f64 {
    0.35
}
fn default_reach() -> f64 {
    0.25
}
fn default_take_after() -> f64 {
    0.5
}

/// `[[goal]]`: one ground-truth condition, `key(args) == value`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ConditionSpec {
    /// Predicate key (`INSIDE`).
    pub key: String,
    /// Role → entity id, or a list of ids of which any one will do.
    pub args: BTreeMap<String, ArgValue>,
    /// Required truth value.
    #[serde(default = "yes")]
    pub value: bool,
}

/// An argument: one id or any of several.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum ArgValue {
    /// One id.
    One(String),
    /// Any of these ids.
    Any(Vec<String>),
}

impl ArgValue {
    /// The ids.
    pub fn ids(&self) -> Vec<String> {
        match self {
            ArgValue::One(s) => vec![s.clone()],
            ArgValue::Any(v) => v.clone(),
        }
    }
}

/// What an entity is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EntityKind {
    /// The floor (z = 0).
    Floor,
    /// The walls and ceiling.
    Wall,
    /// Static furniture.
    Furniture,
    /// An open-top container with this wall/floor thickness, m.
    Container {
        /// Wall and floor thickness, m.
        wall: f64,
    },
    /// A movable object.
    Object,
    /// A person.
    Person,
}

/// Geometry in the entity's own frame (centred at its origin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Box with half extents, m.
    Box {
        /// Half extents, m.
        half: Vector3<f64>,
    },
    /// Cylinder along the local z axis.
    Cylinder {
        /// Radius, m.
        radius: f64,
        /// Half height, m.
        half_height: f64,
    },
    /// Sphere.
    Sphere {
        /// Radius, m.
        radius: f64,
    },
}

impl Shape {
    /// Half extents of the shape's own bounding box, m.
    pub fn half_extents(&self) -> Vector3<f64> {
        match *self {
            Shape::Box { half } => half,
            Shape::Cylinder { radius, half_height } => Vector3::new(radius, radius, half_height),
            Shape::Sphere { radius } => Vector3::repeat(radius),
        }
    }
}

/// A resolved entity: identity, looks and geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct EntityInfo {
    /// Scene id (`cup_1`).
    pub id: String,
    /// Category.
    pub category: String,
    /// Phrases.
    pub phrases: Vec<String>,
    /// Colour.
    pub color: Rgb,
    /// Kind.
    pub kind: EntityKind,
    /// Shape (the outer box for containers; the body cylinder for people).
    pub shape: Shape,
    /// Mass, kg (0 for static things).
    pub mass: f64,
    /// Whether a hand can pick it up.
    pub graspable: bool,
}

/// A person's behaviour parameters, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct PersonParams {
    /// Receiving hand height, m.
    pub hand_height: f64,
    /// Hand distance in front of the body, m.
    pub hand_forward: f64,
    /// Take distance, m.
    pub reach: f64,
    /// Offer time before taking, s.
    pub take_after: f64,
}

/// The scene with every region drawn: concrete poses for a seed.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The scene as written.
    pub spec: SceneSpec,
    /// Seed used.
    pub seed: u64,
    /// Entities (floor and walls first) with their initial poses
    /// (centre of the shape, world frame).
    pub entities: Vec<(EntityInfo, Isometry3<f64>)>,
    /// Person parameters by entity index.
    pub people: Vec<(usize, PersonParams)>,
    /// Robot start x, y (m) and yaw (rad).
    pub robot_start: (f64, f64, f64),
}

/// Radius of the robot's footprint circle used for furniture collision, m.
pub const ROBOT_RADIUS: f64 = 0.22;
/// Radius of a person's footprint circle, m.
pub const PERSON_RADIUS: f64 = 0.2;

const PLACEMENT_TRIES: usize = 400;
/// Clearance kept between items placed on the same support, m.
const PLACEMENT_GAP: f64 = 0.015;

fn finite_pos(field: &str, v: f64) -> Result<(), SimError> {
    if !v.is_finite() || v <= 0.0 {
        return Err(invalid(field, format!("must be a positive number, got {v}")));
    }
    Ok(())
}

fn check_size(field: &str, s: &[f64; 3]) -> Result<(), SimError> {
    for (i, v) in s.iter().enumerate() {
        finite_pos(&format!("{field}[{i}]"), *v)?;
    }
    Ok(())
}

fn check_prob(field: &str, v: f64) -> Result<(), SimError> {
    if !(0.0..=1.0).contains(&v) {
        return Err(invalid(field, format!("must be within 0..1, got {v}")));
    }
    Ok(())
}

fn check_nonneg(field: &str, v: f64) -> Result<(), SimError> {
    if !v.is_finite() || v < 0.0 {
        return Err(invalid(field, format!("must be a finite number ≥ 0, got {v}")));
    }
    Ok(())
}

impl Placement {
    fn validate(&self, field: &str) -> Result<(), SimError> {
        match (&self.at, &self.region) {
            (Some(_), Some(_)) => {
                return Err(invalid(format!("{field}.region"), "give either `at` or `region`, not both"));
            }
            (None, None) => {
                return Err(invalid(format!("{field}.at"), "missing: give `at = [x, y]` or `region = { min, max }`"));
            }
            (Some(a), None) => {
                for (i, v) in a.iter().enumerate() {
                    if !v.is_finite() {
                        return Err(invalid(format!("{field}.at[{i}]"), "not a finite number"));
                    }
                }
            }
            (None, Some(r)) => {
                for i in 0..2 {
                    if !(r.min[i].is_finite() && r.max[i].is_finite()) {
                        return Err(invalid(format!("{field}.region"), "not finite"));
                    }
                    if r.min[i] > r.max[i] {
                        return Err(invalid(
                            format!("{field}.region.min[{i}]"),
                            format!("greater than max ({} > {})", r.min[i], r.max[i]),
                        ));
                    }
                }
            }
        }
        if self.yaw.is_some() && self.yaw_range.is_some() {
            return Err(invalid(format!("{field}.yaw_range"), "give either `yaw` or `yaw_range`, not both"));
        }
        if let Some(y) = self.yaw
            && !y.is_finite()
        {
            return Err(invalid(format!("{field}.yaw"), "not a finite number"));
        }
        if let Some([a, b]) = self.yaw_range
            && !(a.is_finite() && b.is_finite() && a <= b)
        {
            return Err(invalid(format!("{field}.yaw_range"), "needs finite [lo, hi] with lo ≤ hi"));
        }
        Ok(())
    }

    fn draw(&self, rng: &mut ChaCha8Rng) -> (Vector2<f64>, f64) {
        let xy = match (&self.at, &self.region) {
            (Some(a), _) => Vector2::new(a[0], a[1]),
            (None, Some(r)) => Vector2::new(draw_range(rng, r.min[0], r.max[0]), draw_range(rng, r.min[1], r.max[1])),
            (None, None) => Vector2::zeros(),
        };
        let yaw = match (self.yaw, self.yaw_range) {
            (Some(y), _) => y,
            (None, Some([a, b])) => draw_range(rng, a, b),
            _ => 0.0,
        };
        (xy, yaw)
    }

    fn is_random(&self) -> bool {
        self.region.is_some() || self.yaw_range.is_some()
    }
}

fn draw_range(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo { rng.random_range(lo..hi) } else { lo }
}

fn check_meta(field: &str, id: &str, category: &str, ids: &mut HashMap<String, String>) -> Result<(), SimError> {
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        return Err(invalid(format!("{field}.id"), format!("{id:?}: use letters, digits, `_` or `-`")));
    }
    if category.trim().is_empty() {
        return Err(invalid(format!("{field}.category"), "must not be empty"));
    }
    if let Some(prev) = ids.insert(id.to_string(), field.to_string()) {
        return Err(invalid(format!("{field}.id"), format!("{id:?} is already used by {prev}")));
    }
    Ok(())
}

/// Footprint of something placed: centre, yaw, half extents in xy.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    c: Vector2<f64>,
    yaw: f64,
    h: Vector2<f64>,
}

impl Footprint {
    /// Separating-axis test of two rectangles (with a gap).
    fn overlaps(&self, o: &Footprint, gap: f64) -> bool {
        let axes = |yaw: f64| {
            let (s, c) = yaw.sin_cos();
            [Vector2::new(c, s), Vector2::new(-s, c)]
        };
        let (a1, a2) = (axes(self.yaw), axes(o.yaw));
        let d = o.c - self.c;
        for ax in a1.iter().chain(a2.iter()) {
            let ra = self.h.x * a1[0].dot(ax).abs() + self.h.y * a1[1].dot(ax).abs();
            let rb = o.h.x * a2[0].dot(ax).abs() + o.h.y * a2[1].dot(ax).abs();
            if d.dot(ax).abs() > ra + rb + gap {
                return false;
            }
        }
        true
    }

    /// Distance from a point to the rectangle (0 inside).
    pub(crate) fn point_distance(&self, p: &Vector2<f64>) -> f64 {
        let (s, c) = self.yaw.sin_cos();
        let d = p - self.c;
        let local = Vector2::new(c * d.x + s * d.y, -s * d.x + c * d.y);
        let q = Vector2::new(local.x.clamp(-self.h.x, self.h.x), local.y.clamp(-self.h.y, self.h.y));
        (local - q).norm()
    }
}

/// Distance from a point to a yawed rectangle of half extents `h` centred at `c` (0 inside).
pub(crate) fn rect_point_distance(c: Vector2<f64>, yaw: f64, h: Vector2<f64>, p: &Vector2<f64>) -> f64 {
    Footprint { c, yaw, h }.point_distance(p)
}

fn iso(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw))
}

/// Predicate keys a goal may use, with the roles each takes
/// (role `category` holds categories, not ids).
pub(crate) fn goal_roles(key: &str) -> Option<&'static [&'static str]> {
    Some(match key {
        "SUPPORTED_BY" => &["object", "support"],
        "INSIDE" => &["object", "container"],
        "NEAR" => &["object", "reference"],
        "HOLDING" => &["object"],
        "HANDED_OVER" => &["object", "person"],
        "CLEARED" => &["support", "category"],
        "UPRIGHT" => &["object"],
        "PERSON_NEAR" => &["person"],
        _ => return None,
    })
}

impl SceneSpec {
    /// Parse TOML text (`file` only names it in errors) and validate it.
    pub fn from_toml(text: &str, file: &str) -> Result<SceneSpec, SimError> {
        let spec: SceneSpec =
            toml::from_str(text).map_err(|e| SimError::Parse { file: file.to_string(), message: e.to_string() })?;
        spec.validate()?;
        Ok(spec)
    }

    /// Read and parse a scene file.
    pub fn from_file(path: &std::path::Path) -> Result<SceneSpec, SimError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| SimError::Io { path: path.display().to_string(), message: e.to_string() })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Check every value; errors name the field.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.scene.name.trim().is_empty() {
            return Err(invalid("scene.name", "must not be empty"));
        }
        if self.scene.instruction.trim().is_empty() {
            return Err(invalid("scene.instruction", "must not be empty"));
        }
        finite_pos("room.size[0]", self.room.size[0])?;
        finite_pos("room.size[1]", self.room.size[1])?;
        finite_pos("room.height", self.room.height)?;
        self.robot.start.validate("robot")?;
        let c = &self.camera;
        if c.width == 0 || c.width > 4096 {
            return Err(invalid("camera.width", format!("must be 1..4096, got {}", c.width)));
        }
        if c.height == 0 || c.height > 4096 {
            return Err(invalid("camera.height", format!("must be 1..4096, got {}", c.height)));
        }
        finite_pos("camera.fx", c.fx)?;
        finite_pos("camera.fy", c.fy)?;
        if !c.cx.is_finite() {
            return Err(invalid("camera.cx", "not a finite number"));
        }
        if !c.cy.is_finite() {
            return Err(invalid("camera.cy", "not a finite number"));
        }
        finite_pos("camera.min_range", c.min_range)?;
        finite_pos("camera.max_range", c.max_range)?;
        if c.max_range <= c.min_range || c.max_range > 65.0 {
            return Err(invalid("camera.max_range", "must exceed min_range and be ≤ 65 m (u16 millimetres)"));
        }
        if !(c.pitch.is_finite() && c.pitch.abs() <= crate::camera::MAX_CAMERA_PITCH) {
            return Err(invalid("camera.pitch", format!("must be within ±{} rad", crate::camera::MAX_CAMERA_PITCH)));
        }
        let n = &self.noise;
        if let Some(k) = n.depth_k {
            check_nonneg("noise.depth_k", k)?;
        }
        check_prob("noise.dropout", n.dropout)?;
        check_prob("noise.flying_pixel", n.flying_pixel)?;
        finite_pos("noise.edge_threshold", n.edge_threshold)?;
        let p = &self.physics;
        finite_pos("physics.max_substep", p.max_substep)?;
        if p.max_substep > 0.05 {
            return Err(invalid("physics.max_substep", "must be ≤ 0.05 s"));
        }
        check_nonneg("physics.gravity", p.gravity)?;
        check_nonneg("physics.friction", p.friction)?;
        check_prob("physics.restitution", p.restitution)?;
        finite_pos("physics.max_corrective_velocity", p.max_corrective_velocity)?;
        let g = &self.grasp;
        finite_pos("grasp.tolerance", g.tolerance)?;
        check_prob("grasp.base_failure", g.base_failure)?;
        check_prob("grasp.offset_failure", g.offset_failure)?;
        check_prob("grasp.tilt_failure", g.tilt_failure)?;

        let mut ids: HashMap<String, String> = HashMap::new();
        ids.insert("floor".into(), "the floor".into());
        ids.insert("wall".into(), "the walls".into());
        let mut kinds: HashMap<String, char> = HashMap::new();
        for (i, f) in self.furniture.iter().enumerate() {
            let field = format!("furniture[{i}]");
            check_meta(&field, &f.id, &f.category, &mut ids)?;
            check_size(&format!("{field}.size"), &f.size)?;
            f.place.validate(&field)?;
            kinds.insert(f.id.clone(), 'f');
        }
        for (i, c) in self.containers.iter().enumerate() {
            let field = format!("container[{i}]");
            check_meta(&field, &c.id, &c.category, &mut ids)?;
            check_size(&format!("{field}.size"), &c.size)?;
            finite_pos(&format!("{field}.wall"), c.wall)?;
            if 2.0 * c.wall >= c.size[0].min(c.size[1]) || c.wall >= c.size[2] {
                return Err(invalid(format!("{field}.wall"), "too thick for the container's size"));
            }
            finite_pos(&format!("{field}.mass"), c.mass)?;
            c.place.validate(&field)?;
            if let Some(on) = &c.on
                && kinds.get(on) != Some(&'f')
            {
                return Err(invalid(format!("{field}.on"), format!("{on:?} is not a furniture id defined above")));
            }
            kinds.insert(c.id.clone(), 'c');
        }
        for (i, o) in self.objects.iter().enumerate() {
            let field = format!("object[{i}]");
            check_meta(&field, &o.id, &o.category, &mut ids)?;
            check_size(&format!("{field}.size"), &o.size)?;
            match o.shape {
                ShapeKind::Cylinder if (o.size[0] - o.size[1]).abs() > 1e-9 => {
                    return Err(invalid(
                        format!("{field}.size[1]"),
                        "a cylinder needs size[0] == size[1] (the diameter)",
                    ));
                }
                ShapeKind::Sphere if (o.size[0] - o.size[1]).abs() > 1e-9 || (o.size[0] - o.size[2]).abs() > 1e-9 => {
                    return Err(invalid(format!("{field}.size"), "a sphere needs three equal sizes (the diameter)"));
                }
                _ => {}
            }
            finite_pos(&format!("{field}.mass"), o.mass)?;
            check_prob(&format!("{field}.presence"), o.presence)?;
            o.place.validate(&field)?;
            if let Some(on) = &o.on
                && !matches!(kinds.get(on), Some('f') | Some('c'))
            {
                return Err(invalid(
                    format!("{field}.on"),
                    format!("{on:?} is not a furniture or container id defined above"),
                ));
            }
            kinds.insert(o.id.clone(), if o.presence < 1.0 { 'd' } else { 'o' });
        }
        for (i, p) in self.people.iter().enumerate() {
            let field = format!("person[{i}]");
            check_meta(&field, &p.id, "person", &mut ids)?;
            finite_pos(&format!("{field}.height"), p.height)?;
            finite_pos(&format!("{field}.hand_height"), p.hand_height)?;
            check_nonneg(&format!("{field}.hand_forward"), p.hand_forward)?;
            finite_pos(&format!("{field}.reach"), p.reach)?;
            check_nonneg(&format!("{field}.take_after"), p.take_after)?;
            if p.hand_height >= p.height {
                return Err(invalid(format!("{field}.hand_height"), "must be below the person's height"));
            }
            p.place.validate(&field)?;
            kinds.insert(p.id.clone(), 'p');
        }
        if self.goal.is_empty() {
            return Err(invalid("goal", "a scene needs at least one goal condition"));
        }
        for (i, g) in self.goal.iter().enumerate() {
            let field = format!("goal[{i}]");
            let roles = goal_roles(&g.key).ok_or_else(|| {
                invalid(format!("{field}.key"), format!("{:?} is not a ground-truth goal key (SUPPORTED_BY, INSIDE, NEAR, HOLDING, HANDED_OVER, CLEARED, UPRIGHT, PERSON_NEAR)", g.key))
            })?;
            for r in g.args.keys() {
                if !roles.contains(&r.as_str()) {
                    return Err(invalid(format!("{field}.args.{r}"), format!("{} takes {}", g.key, roles.join(", "))));
                }
            }
            for r in roles.iter() {
                let v = g.args.get(*r).ok_or_else(|| invalid(format!("{field}.args.{r}"), "missing"))?;
                let ids_here = v.ids();
                if ids_here.is_empty() {
                    return Err(invalid(format!("{field}.args.{r}"), "empty list"));
                }
                if *r == "category" {
                    continue;
                }
                for id in ids_here {
                    match kinds.get(&id) {
                        None => return Err(invalid(format!("{field}.args.{r}"), format!("unknown id {id:?}"))),
                        Some('d') => {
                            return Err(invalid(
                                format!("{field}.args.{r}"),
                                format!("{id:?} is a distractor (presence < 1)"),
                            ));
                        }
                        Some(_) => {}
                    }
                }
            }
        }
        Ok(())
    }

    /// Draw every region and yaw range from `seed` and return concrete poses.
    pub fn instantiate(&self, seed: u64) -> Result<Layout, SimError> {
        self.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let [rx, ry] = self.room.size;
        let rh = self.room.height;
        let mut entities: Vec<(EntityInfo, Isometry3<f64>)> = vec![
            (
                EntityInfo {
                    id: "floor".into(),
                    category: "floor".into(),
                    phrases: vec!["floor".into()],
                    color: self.room.floor_color,
                    kind: EntityKind::Floor,
                    shape: Shape::Box { half: Vector3::new(rx / 2.0, ry / 2.0, 0.05) },
                    mass: 0.0,
                    graspable: false,
                },
                iso(0.0, 0.0, -0.05, 0.0),
            ),
            (
                EntityInfo {
                    id: "wall".into(),
                    category: "wall".into(),
                    phrases: vec!["wall".into()],
                    color: self.room.wall_color,
                    kind: EntityKind::Wall,
                    shape: Shape::Box { half: Vector3::new(rx / 2.0, ry / 2.0, rh / 2.0) },
                    mass: 0.0,
                    graspable: false,
                },
                iso(0.0, 0.0, rh / 2.0, 0.0),
            ),
        ];
        // Footprints on each support (by support id; "floor" for the floor).
        let mut on_support: HashMap<String, Vec<Footprint>> = HashMap::new();
        // Support frames: id → (top-centre pose, half extents of the usable top).
        let mut supports: HashMap<String, (Isometry3<f64>, Vector2<f64>)> = HashMap::new();
        let room_half = Vector2::new(rx / 2.0, ry / 2.0);
        let in_room = |fp: &Footprint| -> bool {
            let (s, c) = fp.yaw.sin_cos();
            let ex = fp.h.x * c.abs() + fp.h.y * s.abs();
            let ey = fp.h.x * s.abs() + fp.h.y * c.abs();
            fp.c.x.abs() + ex <= room_half.x && fp.c.y.abs() + ey <= room_half.y
        };

        for (i, f) in self.furniture.iter().enumerate() {
            let field = format!("furniture[{i}]");
            let h = Vector2::new(f.size[0] / 2.0, f.size[1] / 2.0);
            let mut placed = None;
            for _ in 0..PLACEMENT_TRIES {
                let (xy, yaw) = f.place.draw(&mut rng);
                let fp = Footprint { c: xy, yaw, h };
                let free = on_support.get("floor").is_none_or(|v| v.iter().all(|o| !o.overlaps(&fp, 0.0)));
                if in_room(&fp) && free {
                    placed = Some(fp);
                    break;
                }
                if !f.place.is_random() {
                    break;
                }
            }
            let fp = placed.ok_or_else(|| SimError::Placement {
                field: format!("{field}.{}", if f.place.is_random() { "region" } else { "at" }),
                tries: PLACEMENT_TRIES,
            })?;
            on_support.entry("floor".into()).or_default().push(fp);
            let pose = iso(fp.c.x, fp.c.y, f.size[2] / 2.0, fp.yaw);
            supports.insert(f.id.clone(), (iso(fp.c.x, fp.c.y, f.size[2], fp.yaw), h));
            entities.push((
                EntityInfo {
                    id: f.id.clone(),
                    category: f.category.clone(),
                    phrases: phrases_or(&f.phrases, &f.category),
                    color: f.color,
                    kind: EntityKind::Furniture,
                    shape: Shape::Box { half: Vector3::new(f.size[0], f.size[1], f.size[2]) / 2.0 },
                    mass: 0.0,
                    graspable: false,
                },
                pose,
            ));
        }

        let mut place_on = |rng: &mut ChaCha8Rng,
                            field: &str,
                            on: &Option<String>,
                            place: &Placement,
                            half: Vector3<f64>,
                            supports: &HashMap<String, (Isometry3<f64>, Vector2<f64>)>|
         -> Result<Isometry3<f64>, SimError> {
            let key = on.clone().unwrap_or_else(|| "floor".to_string());
            let (frame, top_half) = match on {
                Some(s) => {
                    *supports.get(s).ok_or_else(|| invalid(format!("{field}.on"), format!("unknown support {s:?}")))?
                }
                None => (Isometry3::identity(), room_half),
            };
            let fhalf = Vector2::new(half.x, half.y);
            for _ in 0..PLACEMENT_TRIES {
                let (xy, yaw) = place.draw(rng);
                let local = Footprint { c: xy, yaw, h: fhalf };
                // Must lie on the support's top (or in the room).
                let (s, c) = yaw.sin_cos();
                let ex = fhalf.x * c.abs() + fhalf.y * s.abs();
                let ey = fhalf.x * s.abs() + fhalf.y * c.abs();
                let inside_top = xy.x.abs() + ex <= top_half.x + 1e-9 && xy.y.abs() + ey <= top_half.y + 1e-9;
                let free = on_support.get(&key).is_none_or(|v| v.iter().all(|o| !o.overlaps(&local, PLACEMENT_GAP)));
                if inside_top && free {
                    on_support.entry(key.clone()).or_default().push(local);
                    let p = frame * iso(xy.x, xy.y, half.z, yaw);
                    return Ok(p);
                }
                if !place.is_random() {
                    let what = if inside_top {
                        "overlaps something already placed there"
                    } else {
                        "is not on the support's top"
                    };
                    return Err(invalid(format!("{field}.at"), what));
                }
            }
            Err(SimError::Placement { field: format!("{field}.region"), tries: PLACEMENT_TRIES })
        };

        for (i, c) in self.containers.iter().enumerate() {
            let field = format!("container[{i}]");
            let half = Vector3::new(c.size[0], c.size[1], c.size[2]) / 2.0;
            let pose = place_on(&mut rng, &field, &c.on, &c.place, half, &supports)?;
            // Objects may stand on the container's inner floor.
            let floor_top = pose * nalgebra::Point3::new(0.0, 0.0, -half.z + c.wall);
            let frame = Isometry3::from_parts(Translation3::from(floor_top.coords), pose.rotation);
            supports.insert(c.id.clone(), (frame, Vector2::new(half.x - c.wall, half.y - c.wall)));
            entities.push((
                EntityInfo {
                    id: c.id.clone(),
                    category: c.category.clone(),
                    phrases: phrases_or(&c.phrases, &c.category),
                    color: c.color,
                    kind: EntityKind::Container { wall: c.wall },
                    shape: Shape::Box { half },
                    mass: c.mass,
                    graspable: c.graspable,
                },
                pose,
            ));
        }
        for (i, o) in self.objects.iter().enumerate() {
            let field = format!("object[{i}]");
            // Presence is drawn even for certain objects so that the stream
            // of draws does not depend on the values.
            let present: f64 = rng.random();
            let shape = match o.shape {
                ShapeKind::Box => Shape::Box { half: Vector3::new(o.size[0], o.size[1], o.size[2]) / 2.0 },
                ShapeKind::Cylinder => Shape::Cylinder { radius: o.size[0] / 2.0, half_height: o.size[2] / 2.0 },
                ShapeKind::Sphere => Shape::Sphere { radius: o.size[0] / 2.0 },
            };
            if present >= o.presence {
                continue;
            }
            let pose = place_on(&mut rng, &field, &o.on, &o.place, shape.half_extents(), &supports)?;
            entities.push((
                EntityInfo {
                    id: o.id.clone(),
                    category: o.category.clone(),
                    phrases: phrases_or(&o.phrases, &o.category),
                    color: o.color,
                    kind: EntityKind::Object,
                    shape,
                    mass: o.mass,
                    graspable: true,
                },
                pose,
            ));
        }
        let mut people = Vec::new();
        let mut floor_circles: Vec<(Vector2<f64>, f64)> = Vec::new();
        let furniture_fps: Vec<Footprint> = on_support.get("floor").cloned().unwrap_or_default();
        let circle_free = |c: &Vector2<f64>, r: f64, circles: &[(Vector2<f64>, f64)]| -> bool {
            furniture_fps.iter().all(|f| f.point_distance(c) > r)
                && c.x.abs() + r <= room_half.x
                && c.y.abs() + r <= room_half.y
                && circles.iter().all(|(o, orad)| (o - c).norm() > r + orad + 0.1)
        };
        let (rxy, ryaw) = {
            let mut got = None;
            for _ in 0..PLACEMENT_TRIES {
                let (xy, yaw) = self.robot.start.draw(&mut rng);
                if circle_free(&xy, ROBOT_RADIUS, &floor_circles) {
                    got = Some((xy, yaw));
                    break;
                }
                if !self.robot.start.is_random() {
                    break;
                }
            }
            got.ok_or_else(|| SimError::Placement { field: "robot.region".into(), tries: PLACEMENT_TRIES })?
        };
        floor_circles.push((rxy, ROBOT_RADIUS + 0.3));
        for (i, p) in self.people.iter().enumerate() {
            let field = format!("person[{i}]");
            let mut got = None;
            for _ in 0..PLACEMENT_TRIES {
                let (xy, yaw) = p.place.draw(&mut rng);
                if circle_free(&xy, PERSON_RADIUS, &floor_circles) {
                    got = Some((xy, yaw));
                    break;
                }
                if !p.place.is_random() {
                    break;
                }
            }
            let (xy, yaw) =
                got.ok_or_else(|| SimError::Placement { field: format!("{field}.region"), tries: PLACEMENT_TRIES })?;
            floor_circles.push((xy, PERSON_RADIUS));
            people.push((
                entities.len(),
                PersonParams {
                    hand_height: p.hand_height,
                    hand_forward: p.hand_forward,
                    reach: p.reach,
                    take_after: p.take_after,
                },
            ));
            let phrases = if p.phrases.is_empty() { vec!["person".to_string()] } else { p.phrases.clone() };
            entities.push((
                EntityInfo {
                    id: p.id.clone(),
                    category: "person".into(),
                    phrases,
                    color: p.color,
                    kind: EntityKind::Person,
                    shape: Shape::Cylinder { radius: PERSON_RADIUS, half_height: p.height / 2.0 },
                    mass: 0.0,
                    graspable: false,
                },
                iso(xy.x, xy.y, p.height / 2.0, yaw),
            ));
        }
        Ok(Layout { spec: self.clone(), seed, entities, people, robot_start: (rxy.x, rxy.y, ryaw) })
    }
}

fn phrases_or(p: &[String], category: &str) -> Vec<String> {
    if p.is_empty() { vec![category.to_string()] } else { p.to_vec() }
}

/// The scenes shipped with the crate: (name, TOML text).
pub const BUILTIN_SCENES: [(&str, &str); 8] = [
    ("fetch-bottle", include_str!("../scenes/fetch-bottle.toml")),
    ("deliver-basket", include_str!("../scenes/deliver-basket.toml")),
    ("grasp-bottle", include_str!("../scenes/grasp-bottle.toml")),
    ("place-basket", include_str!("../scenes/place-basket.toml")),
    ("place-coffee", include_str!("../scenes/place-coffee.toml")),
    ("tidy-desk", include_str!("../scenes/tidy-desk.toml")),
    ("tabletop-sorting", include_str!("../scenes/tabletop-sorting.toml")),
    ("bring-me-a-drink", include_str!("../scenes/bring-me-a-drink.toml")),
];

/// A built-in scene by name, parsed and validated.
pub fn builtin_scene(name: &str) -> Result<SceneSpec, SimError> {
    let (_, text) = BUILTIN_SCENES.iter().find(|(n, _)| *n == name).ok_or_else(|| {
        crate::error::bad_query(
            "scene",
            format!("unknown built-in scene {name:?}; known: {}", builtin_scene_names().join(", ")),
        )
    })?;
    SceneSpec::from_toml(text, &format!("{name}.toml"))
}

/// Names of the built-in scenes.
pub fn builtin_scene_names() -> Vec<&'static str> {
    BUILTIN_SCENES.iter().map(|(n, _)| *n).collect()
}
