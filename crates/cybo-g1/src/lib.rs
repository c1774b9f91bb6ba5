//! The Unitree G1 robot model as data, for the simulator, the execution
//! service (arm MPC) and the `g1` bridge.
//!
//! * The 29-DoF joint order of Unitree's low-level protocol
//!   (`reference/g1-protocol.md`): [`NUM_MOTORS`], [`JOINT_NAMES`], [`index`].
//! * Per-joint limits read from Unitree's URDF (`g1_29dof.urdf`, embedded with
//!   `include_str!` and parsed once, lazily): [`joint_limits`].
//! * Arm kinematic chains from the pelvis frame through the 7 arm joints
//!   (optionally behind the 3 waist joints) to a grasp point: [`ArmChain`].
//! * Generic forward kinematics of any URDF link: [`Model::link_pose`]
//!   (the simulator uses it for the torso and the head camera `d435_link`).
//! * The pretrained walking policy file: [`policy_motion_pt`].
//!
//! Frames follow the URDF: the pelvis frame has x forward, y left, z up.
//! Units: metres, radians, rad/s, N·m.
//!
//! The data files under `third_party/unitree/` are Unitree's, under their
//! BSD-3 licences kept beside them; no Unitree code is used.

use std::collections::HashMap;
use std::sync::LazyLock;

use nalgebra::{Isometry3, Matrix6xX, Translation3, Unit, UnitQuaternion, Vector3};

mod chain;
pub use chain::{ArmChain, GRASP_OFFSET, Side};

/// Number of body motors in the low-level protocol (legs, waist, arms; hands excluded).
pub const NUM_MOTORS: usize = 29;

/// URDF joint names in the 29-DoF protocol order (index into `motor_cmd` / `motor_state`).
pub const JOINT_NAMES: [&str; NUM_MOTORS] = [
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
];

/// Index of the first waist joint (yaw); roll and pitch follow.
pub const WAIST_YAW: usize = 12;
/// Index of the waist pitch joint (positive leans the torso forward).
pub const WAIST_PITCH: usize = 14;
/// Index of the first left-arm joint (shoulder pitch); 7 joints follow.
pub const LEFT_ARM_START: usize = 15;
/// Index of the first right-arm joint (shoulder pitch); 7 joints follow.
pub const RIGHT_ARM_START: usize = 22;

/// Pelvis height above the floor when standing, m (the MJCF model's
/// `pelvis pos="0 0 0.793"`).
pub const STAND_PELVIS_HEIGHT: f64 = 0.793;

/// Default (standing) leg joint angles of one leg, rad, in protocol order
/// (hip pitch, hip roll, hip yaw, knee, ankle pitch, ankle roll): the
/// walking policy's default pose.
pub const DEFAULT_LEG_Q: [f64; 6] = [-0.1, 0.0, 0.0, 0.3, -0.2, 0.0];

/// The URDF link carrying the head RGB-D camera (RealSense D435).
pub const CAMERA_LINK: &str = "d435_link";

/// The default 29-joint standing pose, rad: legs at [`DEFAULT_LEG_Q`],
/// waist and arms at zero.
pub fn default_q() -> [f64; NUM_MOTORS] {
    let mut q = [0.0; NUM_MOTORS];
    q[..6].copy_from_slice(&DEFAULT_LEG_Q);
    q[6..12].copy_from_slice(&DEFAULT_LEG_Q);
    q
}

/// Index of a joint in the 29-DoF order. Accepts the URDF name
/// (`left_elbow_joint`) or the name without `_joint` (`left_elbow`).
pub fn index(name: &str) -> Option<usize> {
    JOINT_NAMES.iter().position(|n| *n == name || n.strip_suffix("_joint") == Some(name))
}

/// Errors of this crate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum G1Error {
    /// The URDF text could not be read.
    #[error("urdf: {0}")]
    Urdf(String),
    /// A joint vector had the wrong length.
    #[error("{field}: expected {expected} joint values, got {got}")]
    WrongLength {
        /// Which argument.
        field: &'static str,
        /// Length required.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// A joint vector held a NaN or infinite value.
    #[error("{field}[{index}]: not a finite number")]
    NotFinite {
        /// Which argument.
        field: &'static str,
        /// Position in it.
        index: usize,
    },
    /// No such link in the model.
    #[error("unknown link {0:?}")]
    UnknownLink(String),
}

/// Limits of one joint, from the URDF `<limit>` element.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimit {
    /// Lower position limit, rad.
    pub lower: f64,
    /// Upper position limit, rad.
    pub upper: f64,
    /// Velocity limit, rad/s.
    pub velocity: f64,
    /// Effort limit, N·m.
    pub effort: f64,
}

impl JointLimit {
    /// `q` clamped into [lower, upper].
    pub fn clamp(&self, q: f64) -> f64 {
        q.clamp(self.lower, self.upper)
    }

    /// Whether `q` is within [lower, upper].
    pub fn contains(&self, q: f64) -> bool {
        q >= self.lower && q <= self.upper
    }
}

/// Kind of a URDF joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotates about its axis.
    Revolute,
    /// Rigid.
    Fixed,
    /// Anything else in the file (the floating base); treated as rigid.
    Other,
}

/// One URDF joint.
#[derive(Debug, Clone, PartialEq)]
pub struct UrdfJoint {
    /// Joint name.
    pub name: String,
    /// Kind.
    pub kind: JointKind,
    /// Parent link.
    pub parent: String,
    /// Child link.
    pub child: String,
    /// Child frame in the parent frame at q = 0 (`<origin xyz rpy>`).
    pub origin: Isometry3<f64>,
    /// Rotation axis in the joint frame (unit).
    pub axis: Unit<Vector3<f64>>,
    /// Limits, for revolute joints.
    pub limit: Option<JointLimit>,
}

impl UrdfJoint {
    /// Child frame in the parent frame at joint angle `q` (rad).
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        match self.kind {
            JointKind::Revolute => self.origin * UnitQuaternion::from_axis_angle(&self.axis, q),
            _ => self.origin,
        }
    }
}

/// The parsed URDF: joints by name, the joint that ends in each link.
#[derive(Debug, Clone)]
pub struct Model {
    joints: Vec<UrdfJoint>,
    by_child: HashMap<String, usize>,
    by_name: HashMap<String, usize>,
    limits: [JointLimit; NUM_MOTORS],
    root: String,
}

fn parse_vec3(s: Option<&str>, default: Vector3<f64>, what: &str) -> Result<Vector3<f64>, G1Error> {
    let Some(s) = s else { return Ok(default) };
    let v: Result<Vec<f64>, _> = s.split_whitespace().map(str::parse::<f64>).collect();
    match v {
        Ok(v) if v.len() == 3 => Ok(Vector3::new(v[0], v[1], v[2])),
        _ => Err(G1Error::Urdf(format!("{what}: bad triple {s:?}"))),
    }
}

fn parse_f64(node: roxmltree::Node<'_, '_>, attr: &str, what: &str) -> Result<f64, G1Error> {
    node.attribute(attr)
        .ok_or_else(|| G1Error::Urdf(format!("{what}: missing {attr}")))?
        .trim()
        .parse::<f64>()
        .map_err(|e| G1Error::Urdf(format!("{what}.{attr}: {e}")))
}

impl Model {
    /// Parse a URDF document.
    pub fn parse(text: &str) -> Result<Model, G1Error> {
        let doc = roxmltree::Document::parse(text).map_err(|e| G1Error::Urdf(e.to_string()))?;
        let robot = doc.root_element();
        let mut joints = Vec::new();
        for j in robot.children().filter(|n| n.has_tag_name("joint")) {
            let name = j.attribute("name").ok_or_else(|| G1Error::Urdf("joint without name".into()))?.to_string();
            let kind = match j.attribute("type") {
                Some("revolute") | Some("continuous") => JointKind::Revolute,
                Some("fixed") => JointKind::Fixed,
                _ => JointKind::Other,
            };
            let child_of = |tag: &str| -> Result<Option<roxmltree::Node<'_, '_>>, G1Error> {
                Ok(j.children().find(|n| n.has_tag_name(tag)))
            };
            let link_attr = |tag: &str| -> Result<String, G1Error> {
                child_of(tag)?
                    .and_then(|n| n.attribute("link"))
                    .map(str::to_string)
                    .ok_or_else(|| G1Error::Urdf(format!("joint {name}: missing {tag}")))
            };
            let parent = link_attr("parent")?;
            let child = link_attr("child")?;
            let (xyz, rpy) = match child_of("origin")? {
                Some(o) => (
                    parse_vec3(o.attribute("xyz"), Vector3::zeros(), &name)?,
                    parse_vec3(o.attribute("rpy"), Vector3::zeros(), &name)?,
                ),
                None => (Vector3::zeros(), Vector3::zeros()),
            };
            let axis_v = parse_vec3(child_of("axis")?.and_then(|a| a.attribute("xyz")), Vector3::x(), &name)?;
            let axis = Unit::try_new(axis_v, 1e-12).ok_or_else(|| G1Error::Urdf(format!("joint {name}: zero axis")))?;
            let limit = match (kind, child_of("limit")?) {
                (JointKind::Revolute, Some(l)) => Some(JointLimit {
                    lower: parse_f64(l, "lower", &name)?,
                    upper: parse_f64(l, "upper", &name)?,
                    velocity: parse_f64(l, "velocity", &name)?,
                    effort: parse_f64(l, "effort", &name)?,
                }),
                _ => None,
            };
            // URDF rpy is fixed-axis roll-pitch-yaw: R = Rz(y)·Ry(p)·Rx(r).
            let origin =
                Isometry3::from_parts(Translation3::from(xyz), UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z));
            joints.push(UrdfJoint { name, kind, parent, child, origin, axis, limit });
        }
        let by_child: HashMap<String, usize> = joints.iter().enumerate().map(|(i, j)| (j.child.clone(), i)).collect();
        let by_name: HashMap<String, usize> = joints.iter().enumerate().map(|(i, j)| (j.name.clone(), i)).collect();
        let mut limits = [JointLimit { lower: 0.0, upper: 0.0, velocity: 0.0, effort: 0.0 }; NUM_MOTORS];
        for (i, n) in JOINT_NAMES.iter().enumerate() {
            let j = by_name.get(*n).map(|&k| &joints[k]).ok_or_else(|| G1Error::Urdf(format!("missing joint {n}")))?;
            limits[i] = j.limit.ok_or_else(|| G1Error::Urdf(format!("joint {n}: no limit")))?;
        }
        // The base of the tree: pelvis (the floating base joint's child).
        let root = "pelvis".to_string();
        Ok(Model { joints, by_child, by_name, limits, root })
    }

    /// A joint by URDF name.
    pub fn joint(&self, name: &str) -> Option<&UrdfJoint> {
        self.by_name.get(name).map(|&i| &self.joints[i])
    }

    /// All joints in file order.
    pub fn joints(&self) -> &[UrdfJoint] {
        &self.joints
    }

    /// Limits in the 29-DoF order.
    pub fn limits(&self) -> &[JointLimit; NUM_MOTORS] {
        &self.limits
    }

    /// The joints from the pelvis down to `link`, pelvis side first.
    pub fn path_to(&self, link: &str) -> Result<Vec<&UrdfJoint>, G1Error> {
        let mut out = Vec::new();
        let mut cur = link.to_string();
        while cur != self.root {
            let j = self
                .by_child
                .get(&cur)
                .map(|&i| &self.joints[i])
                .ok_or_else(|| G1Error::UnknownLink(link.to_string()))?;
            out.push(j);
            cur = j.parent.clone();
            if out.len() > self.joints.len() {
                return Err(G1Error::Urdf(format!("cycle above link {link}")));
            }
        }
        out.reverse();
        Ok(out)
    }

    /// Pose of `link` in the pelvis frame for the 29 joint angles `q` (rad).
    pub fn link_pose(&self, link: &str, q: &[f64]) -> Result<Isometry3<f64>, G1Error> {
        check_q("q", q, NUM_MOTORS)?;
        let mut t = Isometry3::identity();
        for j in self.path_to(link)? {
            let angle = index(&j.name).map(|i| q[i]).unwrap_or(0.0);
            t *= j.transform(angle);
        }
        Ok(t)
    }
}

pub(crate) fn check_q(field: &'static str, q: &[f64], n: usize) -> Result<(), G1Error> {
    if q.len() != n {
        return Err(G1Error::WrongLength { field, expected: n, got: q.len() });
    }
    if let Some(i) = q.iter().position(|v| !v.is_finite()) {
        return Err(G1Error::NotFinite { field, index: i });
    }
    Ok(())
}

const URDF: &str = include_str!("../third_party/unitree/unitree_rl_gym/resources/robots/g1_description/g1_29dof.urdf");
const MOTION_PT: &[u8] = include_bytes!("../third_party/unitree/unitree_rl_gym/deploy/pre_train/g1/motion.pt");

static MODEL: LazyLock<Result<Model, G1Error>> = LazyLock::new(|| Model::parse(URDF));

/// The embedded URDF text (`g1_29dof.urdf`).
pub fn urdf() -> &'static str {
    URDF
}

/// The pretrained walking policy (`motion.pt`, a TorchScript zip; see
/// `reference/g1-protocol.md` for its tensors).
pub fn policy_motion_pt() -> &'static [u8] {
    MOTION_PT
}

/// The parsed embedded URDF (parsed once, on first use).
pub fn try_model() -> Result<&'static Model, G1Error> {
    MODEL.as_ref().map_err(Clone::clone)
}

/// The parsed embedded URDF.
///
/// # Panics
/// Only if the URDF compiled into this crate does not parse, which the
/// crate's tests rule out; use [`try_model`] to handle it anyway.
#[allow(clippy::expect_used)]
pub fn model() -> &'static Model {
    try_model().expect("the embedded G1 URDF parses (checked by the crate's tests)")
}

/// Joint limits from the URDF, in the 29-DoF order.
pub fn joint_limits() -> &'static [JointLimit; NUM_MOTORS] {
    model().limits()
}

/// Camera link (`d435_link`, x forward, y left, z up; the optical frame has
/// z forward, x right, y down) in the pelvis frame for joint angles `q`.
pub fn camera_in_pelvis(q: &[f64]) -> Result<Isometry3<f64>, G1Error> {
    model().link_pose(CAMERA_LINK, q)
}

/// A geometric Jacobian (6×n) from joint frames, joint axes (in the same
/// frame) and an end point; linear rows 0..3, angular rows 3..6.
pub(crate) fn geometric_jacobian(
    frames: &[Isometry3<f64>],
    axes: &[Unit<Vector3<f64>>],
    end: &Vector3<f64>,
) -> Matrix6xX<f64> {
    let mut j = Matrix6xX::zeros(frames.len());
    for (c, (f, a)) in frames.iter().zip(axes).enumerate() {
        let z = f.rotation * a.into_inner();
        let p = f.translation.vector;
        let lin = z.cross(&(end - p));
        for r in 0..3 {
            j[(r, c)] = lin[r];
            j[(r + 3, c)] = z[r];
        }
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_urdf_parses_with_all_29_joints() {
        let m = try_model();
        assert!(m.is_ok(), "{m:?}");
        assert!(ArmChain::try_g1(Side::Left, true).is_ok());
        assert!(ArmChain::try_g1(Side::Right, false).is_ok());
        assert_eq!(Model::parse("<robot/>").err().map(|e| matches!(e, G1Error::Urdf(_))), Some(true));
        assert!(Model::parse("not xml").is_err());
    }
}
