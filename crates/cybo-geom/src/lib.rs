//! Geometry primitives and the BDDL-style relation measures of the project.
//!
//! One definition shared by the simulator's ground truth (`cybo-sim`), the
//! grounding service (pairwise relations) and the supervisor (predicate
//! measures φ), so that all three agree on what "on top of", "inside" and
//! "next to" mean. Everything is `f64`, in metres and radians, world frame
//! with **z up** (gravity along −z).
//!
//! The definitions follow BEHAVIOR's BDDL checkers as summarised in the
//! project's `reference/perception.md`:
//!
//! | relation | measures | boolean |
//! |---|---|---|
//! | ontop / `SUPPORTED_BY(A,B)` | [`footprint_overlap`], [`height_gap`] | [`supported_by`] |
//! | inside / `INSIDE(A,B)` | [`containment_ratio`] | [`inside`] (open-top), [`inside_closed`] |
//! | nextto / `NEAR(A,B)` | [`gap_distance`], [`near_threshold`] | [`near`] |
//! | `UPRIGHT(A)` | [`upright_angle`] | — |
//! | `ALIGNED` | [`alignment_angle`] | — |
//!
//! All functions are pure, total (no panics, no NaN from finite input) and
//! cheap enough to run for every pair of objects in every frame.

use nalgebra::{Point3, UnitQuaternion, Vector3};

/// Default vertical tolerance ε_z of [`supported_by`], m (BDDL's ≈ 1–2 cm;
/// perception adds 2σ_z of its depth noise on top).
pub const DEFAULT_EPS_Z: f64 = 0.02;
/// Default tolerance ε of [`inside`], m.
pub const DEFAULT_EPS_INSIDE: f64 = 0.01;
/// Minimum fraction of A's footprint over B's top face for [`supported_by`].
pub const SUPPORT_MIN_OVERLAP: f64 = 0.5;

/// Below this a length, area or volume counts as degenerate.
const TINY: f64 = 1e-12;

/// An axis-aligned box in the world frame, m. `min ≤ max` per axis is the
/// caller's contract; the constructors sort the corners so it always holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Lower corner (m).
    pub min: Vector3<f64>,
    /// Upper corner (m).
    pub max: Vector3<f64>,
}

impl Aabb {
    /// The box spanned by two corners, in any order.
    pub fn new(a: Vector3<f64>, b: Vector3<f64>) -> Self {
        Self { min: a.inf(&b), max: a.sup(&b) }
    }

    /// The box with this centre and these half extents (absolute values taken).
    pub fn from_center_half_extents(center: Vector3<f64>, half: Vector3<f64>) -> Self {
        let h = half.abs();
        Self { min: center - h, max: center + h }
    }

    /// The smallest box holding every point (`None` for no points).
    pub fn from_points<'a, I: IntoIterator<Item = &'a Vector3<f64>>>(points: I) -> Option<Self> {
        let mut it = points.into_iter();
        let first = *it.next()?;
        let mut b = Self { min: first, max: first };
        for p in it {
            b.min = b.min.inf(p);
            b.max = b.max.sup(p);
        }
        Some(b)
    }

    /// Centre, m.
    pub fn center(&self) -> Vector3<f64> {
        (self.min + self.max) * 0.5
    }

    /// Full side lengths (dims), m.
    pub fn dims(&self) -> Vector3<f64> {
        (self.max - self.min).map(|d| d.max(0.0))
    }

    /// Half extents, m.
    pub fn half_extents(&self) -> Vector3<f64> {
        self.dims() * 0.5
    }

    /// Volume, m³.
    pub fn volume(&self) -> f64 {
        let d = self.dims();
        d.x * d.y * d.z
    }

    /// Area of the xy footprint, m².
    pub fn footprint_area(&self) -> f64 {
        let d = self.dims();
        d.x * d.y
    }

    /// Whether the point lies in the closed box.
    pub fn contains_point(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The intersection box, or `None` when the boxes do not overlap (touching
    /// faces give a zero-thickness box).
    pub fn intersection(&self, other: &Aabb) -> Option<Aabb> {
        let min = self.min.sup(&other.min);
        let max = self.max.inf(&other.max);
        if (0..3).all(|i| min[i] <= max[i]) { Some(Aabb { min, max }) } else { None }
    }

    /// The same box moved by `t`.
    pub fn translated(&self, t: &Vector3<f64>) -> Aabb {
        Aabb { min: self.min + t, max: self.max + t }
    }
}

/// An oriented box: `center` (m, world), `half_extents` (m, box frame) and the
/// box frame's `rotation` relative to the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obb {
    /// Centre in the world frame, m.
    pub center: Vector3<f64>,
    /// Half side lengths along the box's own axes, m.
    pub half_extents: Vector3<f64>,
    /// Orientation of the box frame in the world frame.
    pub rotation: UnitQuaternion<f64>,
}

impl Obb {
    /// An oriented box.
    pub fn new(center: Vector3<f64>, half_extents: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        Self { center, half_extents: half_extents.abs(), rotation }
    }

    /// An axis-aligned box as an oriented one (identity rotation).
    pub fn from_aabb(b: &Aabb) -> Self {
        Self { center: b.center(), half_extents: b.half_extents(), rotation: UnitQuaternion::identity() }
    }

    /// The eight corners in the world frame.
    pub fn corners(&self) -> [Vector3<f64>; 8] {
        let h = self.half_extents;
        let mut out = [Vector3::zeros(); 8];
        for (i, c) in out.iter_mut().enumerate() {
            let s = Vector3::new(
                if i & 1 == 0 { -h.x } else { h.x },
                if i & 2 == 0 { -h.y } else { h.y },
                if i & 4 == 0 { -h.z } else { h.z },
            );
            *c = self.center + self.rotation * s;
        }
        out
    }

    /// The world-aligned box enclosing this one (what BDDL's checkers use).
    pub fn aabb(&self) -> Aabb {
        let r = self.rotation.to_rotation_matrix();
        let m = r.matrix().abs();
        let e = m * self.half_extents;
        Aabb::from_center_half_extents(self.center, e)
    }

    /// Whether a world point lies in the closed box.
    pub fn contains_point(&self, p: &Vector3<f64>) -> bool {
        let local = self.rotation.inverse() * (p - self.center);
        (0..3).all(|i| local[i].abs() <= self.half_extents[i])
    }

    /// Volume, m³.
    pub fn volume(&self) -> f64 {
        8.0 * self.half_extents.x * self.half_extents.y * self.half_extents.z
    }
}

/// Fraction (0..1, unitless) of A's xy footprint that lies over B's top face
/// (the xy footprint of B).
///
/// A degenerate A (zero footprint area, e.g. a vertical stick seen as a
/// point) counts as 1 when its footprint centre is over B and 0 otherwise.
pub fn footprint_overlap(a: &Aabb, b: &Aabb) -> f64 {
    let area_a = a.footprint_area();
    if area_a <= TINY {
        let c = a.center();
        let over = c.x >= b.min.x && c.x <= b.max.x && c.y >= b.min.y && c.y <= b.max.y;
        return if over { 1.0 } else { 0.0 };
    }
    let ox = (a.max.x.min(b.max.x) - a.min.x.max(b.min.x)).max(0.0);
    let oy = (a.max.y.min(b.max.y) - a.min.y.max(b.min.y)).max(0.0);
    (ox * oy / area_a).clamp(0.0, 1.0)
}

/// Vertical gap A.min_z − B.max_z, m: 0 when A's bottom rests on B's top,
/// positive when A floats above it, negative when they interpenetrate.
pub fn height_gap(a: &Aabb, b: &Aabb) -> f64 {
    a.min.z - b.max.z
}

/// BDDL's ontop: A is supported by B.
///
/// True when (1) at least [`SUPPORT_MIN_OVERLAP`] (50 %) of A's footprint is
/// over B's top face, (2) |A.min_z − B.max_z| ≤ `eps_z` (m; see
/// [`DEFAULT_EPS_Z`]) and (3) A's centroid is above B's top.
pub fn supported_by(a: &Aabb, b: &Aabb, eps_z: f64) -> bool {
    footprint_overlap(a, b) >= SUPPORT_MIN_OVERLAP && height_gap(a, b).abs() <= eps_z.abs() && a.center().z > b.max.z
}

/// Fraction (0..1, unitless) of A's volume inside B.
///
/// A degenerate A (zero volume) counts as 1 when its centre is in B, else 0.
pub fn containment_ratio(a: &Aabb, b: &Aabb) -> f64 {
    let va = a.volume();
    if va <= TINY {
        return if b.contains_point(&a.center()) { 1.0 } else { 0.0 };
    }
    match a.intersection(b) {
        Some(i) => (i.volume() / va).clamp(0.0, 1.0),
        None => 0.0,
    }
}

/// Whether B surrounds A on both sides of `axis` (0 = x, 1 = y, 2 = z),
/// with tolerance `eps` (m).
fn surrounds_on_axis(a: &Aabb, b: &Aabb, axis: usize, eps: f64) -> bool {
    a.min[axis] >= b.min[axis] - eps && a.max[axis] <= b.max[axis] + eps
}

/// BDDL's inside for an **open-top container** B (tray, basket, bin, box
/// without lid): A is inside B.
///
/// True when (1) A's centre is over B's footprint (xy), (2) B surrounds A on
/// both horizontal axes (each side within tolerance `eps`, m), (3)
/// A.min_z ≥ B.min_z − `eps` and (4) A's bottom is below B's rim
/// (A.min_z < B.max_z), so something resting *on* the rim is not inside.
///
/// Deviation from BDDL, stated: BDDL also asks that A's centre be inside B's
/// box in z. A tall bottle standing in a shallow tray (the paper's tidy-desk
/// case) has its centre above the rim, so for open-top containers the centre
/// test is applied in xy only and (4) takes the place of the z part. Use
/// [`inside_closed`] for the general definition.
pub fn inside(a: &Aabb, b: &Aabb, eps: f64) -> bool {
    let eps = eps.abs();
    let c = a.center();
    let centre_over = c.x >= b.min.x && c.x <= b.max.x && c.y >= b.min.y && c.y <= b.max.y;
    centre_over
        && surrounds_on_axis(a, b, 0, eps)
        && surrounds_on_axis(a, b, 1, eps)
        && a.min.z >= b.min.z - eps
        && a.min.z < b.max.z
}

/// BDDL's general inside: A's centre is inside B's box and B surrounds A on
/// both sides (tolerance `eps`, m) of at least two of the three axes.
pub fn inside_closed(a: &Aabb, b: &Aabb, eps: f64) -> bool {
    let eps = eps.abs();
    if !b.contains_point(&a.center()) {
        return false;
    }
    (0..3).filter(|&i| surrounds_on_axis(a, b, i, eps)).count() >= 2
}

/// Per-axis gaps gᵢ = max(0, max(loA, loB) − min(hiA, hiB)), m.
pub fn axis_gaps(a: &Aabb, b: &Aabb) -> Vector3<f64> {
    Vector3::from_fn(|i, _| (a.min[i].max(b.min[i]) - a.max[i].min(b.max[i])).max(0.0))
}

/// Box-to-box gap distance d = ‖g‖, m (0 when the boxes touch or overlap).
/// Symmetric in A and B.
pub fn gap_distance(a: &Aabb, b: &Aabb) -> f64 {
    axis_gaps(a, b).norm()
}

/// The nextto threshold: mean over xyz of (dimsA + dimsB), divided by 6, m.
pub fn near_threshold(a: &Aabb, b: &Aabb) -> f64 {
    (a.dims() + b.dims()).sum() / 3.0 / 6.0
}

/// BDDL's nextto: [`gap_distance`] ≤ [`near_threshold`]. Symmetric.
pub fn near(a: &Aabb, b: &Aabb) -> bool {
    gap_distance(a, b) <= near_threshold(a, b)
}

/// Distance between the two box centres, m.
pub fn centroid_distance(a: &Aabb, b: &Aabb) -> f64 {
    (a.center() - b.center()).norm()
}

/// Distance between two points, m.
pub fn point_distance(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (a - b).norm()
}

/// Unsigned angle between `axis` and `reference_axis`, rad, in [0, π].
///
/// Lengths do not matter. A zero (or non-finite) vector gives π, the
/// most-misaligned value, so a missing axis never reads as aligned.
pub fn alignment_angle(axis: &Vector3<f64>, reference_axis: &Vector3<f64>) -> f64 {
    let na = axis.norm();
    let nb = reference_axis.norm();
    if !(na > TINY && nb > TINY && na.is_finite() && nb.is_finite()) {
        return std::f64::consts::PI;
    }
    // atan2 of |a×b| and a·b is accurate near 0 and π, unlike acos.
    let cross = axis.cross(reference_axis).norm();
    let dot = axis.dot(reference_axis);
    cross.atan2(dot)
}

/// Tilt of a body's z axis from world z, rad, in [0, π]: 0 upright, π/2 lying
/// on its side, π upside down.
pub fn upright_angle(rotation: &UnitQuaternion<f64>) -> f64 {
    let z = rotation * Vector3::z();
    alignment_angle(&z, &Vector3::z())
}

/// Distance from a point to a box (0 inside), m.
pub fn point_aabb_distance(p: &Vector3<f64>, b: &Aabb) -> f64 {
    let q = p.sup(&b.min).inf(&b.max);
    (p - q).norm()
}

/// Distance from a point to an oriented box (0 inside), m.
pub fn point_obb_distance(p: &Vector3<f64>, b: &Obb) -> f64 {
    let local = b.rotation.inverse() * (p - b.center);
    let h = b.half_extents;
    let q = local.sup(&(-h)).inf(&h);
    (local - q).norm()
}

/// Convenience: a point as a vector.
pub fn to_vector(p: &Point3<f64>) -> Vector3<f64> {
    p.coords
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(min: [f64; 3], max: [f64; 3]) -> Aabb {
        Aabb::new(Vector3::from(min), Vector3::from(max))
    }

    const EPS: f64 = 1e-12;

    #[test]
    fn footprint_overlap_hand_cases() {
        let table = bx([0.0, 0.0, 0.0], [1.0, 1.0, 0.75]);
        // fully over
        let cup = bx([0.4, 0.4, 0.75], [0.5, 0.5, 0.85]);
        assert!((footprint_overlap(&cup, &table) - 1.0).abs() < EPS);
        // half over the edge in x: x 0.95..1.05 → 0.05/0.1
        let edge = bx([0.95, 0.4, 0.75], [1.05, 0.5, 0.85]);
        assert!((footprint_overlap(&edge, &table) - 0.5).abs() < 1e-9);
        // quarter over a corner
        let corner = bx([0.95, 0.95, 0.75], [1.05, 1.05, 0.85]);
        assert!((footprint_overlap(&corner, &table) - 0.25).abs() < 1e-9);
        // off the table
        let off = bx([1.1, 0.4, 0.75], [1.2, 0.5, 0.85]);
        assert_eq!(footprint_overlap(&off, &table), 0.0);
    }

    #[test]
    fn supported_by_thresholds() {
        let table = bx([0.0, 0.0, 0.0], [1.0, 1.0, 0.75]);
        let rest = bx([0.4, 0.4, 0.75], [0.5, 0.5, 0.85]);
        assert!(supported_by(&rest, &table, DEFAULT_EPS_Z));
        assert_eq!(height_gap(&rest, &table), 0.0);
        // 1.9 cm above: still supported; 2.1 cm: not
        let hover_in = rest.translated(&Vector3::new(0.0, 0.0, 0.019));
        let hover_out = rest.translated(&Vector3::new(0.0, 0.0, 0.021));
        assert!(supported_by(&hover_in, &table, 0.02));
        assert!(!supported_by(&hover_out, &table, 0.02));
        // sunk 1.9 cm (noisy perception): supported
        let sunk = rest.translated(&Vector3::new(0.0, 0.0, -0.019));
        assert!(supported_by(&sunk, &table, 0.02));
        // overlap exactly 50 %: supported; 49 %: not
        let half = bx([0.95, 0.4, 0.75], [1.05, 0.5, 0.85]);
        assert!(supported_by(&half, &table, 0.02));
        let less = half.translated(&Vector3::new(0.001, 0.0, 0.0));
        assert!(!supported_by(&less, &table, 0.02));
        // under the table: centroid below the top
        let under = bx([0.4, 0.4, 0.0], [0.5, 0.5, 0.74]);
        assert!(!supported_by(&under, &table, 0.02));
    }

    #[test]
    fn inside_open_top_container() {
        // tray 40×30 cm, 5 cm walls, on a table top at 0.75
        let tray = bx([0.0, 0.0, 0.75], [0.4, 0.3, 0.80]);
        // a 20 cm bottle standing on the tray floor (1 cm thick)
        let bottle = bx([0.17, 0.12, 0.76], [0.23, 0.18, 0.96]);
        assert!(inside(&bottle, &tray, DEFAULT_EPS_INSIDE));
        // BDDL's strict version rejects it: its centre (z 0.86) is above the rim
        assert!(!inside_closed(&bottle, &tray, DEFAULT_EPS_INSIDE));
        // poking 0.9 cm out over a wall: inside with ε = 1 cm; 1.1 cm: not
        let poke_in = bx([0.36, 0.12, 0.76], [0.409, 0.18, 0.96]);
        let poke_out = bx([0.36, 0.12, 0.76], [0.411, 0.18, 0.96]);
        assert!(inside(&poke_in, &tray, 0.01));
        assert!(!inside(&poke_out, &tray, 0.01));
        // resting on the rim: not inside
        let on_rim = bx([0.17, 0.12, 0.80], [0.23, 0.18, 1.0]);
        assert!(!inside(&on_rim, &tray, 0.01));
        // beside the tray on the table
        let beside = bx([0.45, 0.12, 0.75], [0.5, 0.18, 0.95]);
        assert!(!inside(&beside, &tray, 0.01));
        // below the tray's bottom by more than ε
        let below = bx([0.17, 0.12, 0.70], [0.23, 0.18, 0.78]);
        assert!(!inside(&below, &tray, 0.01));
    }

    #[test]
    fn inside_closed_two_of_three() {
        let shelf = bx([0.0, 0.0, 0.0], [1.0, 0.4, 0.4]);
        // sticks out in y only: centre in, x and z surround
        let book = bx([0.2, -0.1, 0.05], [0.3, 0.3, 0.3]);
        assert!(inside_closed(&book, &shelf, 0.0));
        // sticks out in x and y
        let long = bx([-0.2, -0.1, 0.05], [0.3, 0.3, 0.3]);
        assert!(!inside_closed(&long, &shelf, 0.0));
    }

    #[test]
    fn containment_ratio_cases() {
        let b = bx([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]);
        let a = bx([0.5, 0.0, 0.0], [1.5, 1.0, 1.0]);
        assert!((containment_ratio(&a, &b) - 0.5).abs() < EPS);
        assert!((containment_ratio(&b, &b) - 1.0).abs() < EPS);
        let far = bx([2.0, 0.0, 0.0], [3.0, 1.0, 1.0]);
        assert_eq!(containment_ratio(&far, &b), 0.0);
        let point = bx([0.5, 0.5, 0.5], [0.5, 0.5, 0.5]);
        assert_eq!(containment_ratio(&point, &b), 1.0);
    }

    #[test]
    fn gap_and_near_thresholds() {
        // two 10 cm cubes; threshold = mean(0.2, 0.2, 0.2)/6 = 0.0333 m
        let a = bx([0.0, 0.0, 0.0], [0.1, 0.1, 0.1]);
        assert!((near_threshold(&a, &a) - 0.2 / 6.0).abs() < EPS);
        let b_in = a.translated(&Vector3::new(0.1 + 0.033, 0.0, 0.0));
        let b_out = a.translated(&Vector3::new(0.1 + 0.034, 0.0, 0.0));
        assert!((gap_distance(&a, &b_in) - 0.033).abs() < 1e-9);
        assert!(near(&a, &b_in));
        assert!(!near(&a, &b_out));
        // diagonal gap: 3-4-5
        let c = a.translated(&Vector3::new(0.13, 0.14, 0.0));
        assert!((gap_distance(&a, &c) - 0.05).abs() < 1e-9);
        // overlapping boxes have zero gap
        let d = a.translated(&Vector3::new(0.05, 0.05, 0.05));
        assert_eq!(gap_distance(&a, &d), 0.0);
        assert!((centroid_distance(&a, &c) - (0.13f64.powi(2) + 0.14f64.powi(2)).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn angles() {
        use std::f64::consts::{FRAC_PI_2, PI};
        assert!(upright_angle(&UnitQuaternion::identity()).abs() < EPS);
        let side = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2);
        assert!((upright_angle(&side) - FRAC_PI_2).abs() < 1e-12);
        let tilt = UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0);
        assert!((upright_angle(&tilt) - 0.3).abs() < 1e-12);
        // yaw does not tilt
        let yaw = UnitQuaternion::from_euler_angles(0.0, 0.0, 2.0);
        assert!(upright_angle(&yaw).abs() < 1e-12);
        assert!((alignment_angle(&Vector3::x(), &Vector3::y()) - FRAC_PI_2).abs() < EPS);
        assert!((alignment_angle(&Vector3::x(), &(-Vector3::x())) - PI).abs() < EPS);
        assert_eq!(alignment_angle(&Vector3::zeros(), &Vector3::x()), PI);
        assert!(alignment_angle(&Vector3::new(2.0, 0.0, 0.0), &Vector3::x()).abs() < EPS);
    }

    #[test]
    fn obb_aabb_and_contains() {
        let o = Obb::new(
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.5, 0.1, 0.1),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let a = o.aabb();
        assert!((a.dims() - Vector3::new(0.2, 1.0, 0.2)).norm() < 1e-12);
        assert!(o.contains_point(&Vector3::new(1.0, 0.45, 0.0)));
        assert!(!o.contains_point(&Vector3::new(1.45, 0.0, 0.0)));
        assert!((point_obb_distance(&Vector3::new(1.0, 0.8, 0.0), &o) - 0.3).abs() < 1e-12);
        for c in o.corners() {
            assert!(a.contains_point(&c.map(|v| v * (1.0 - 1e-12))) || a.contains_point(&c));
        }
        assert!((o.volume() - 0.04).abs() < 1e-12);
    }
}
