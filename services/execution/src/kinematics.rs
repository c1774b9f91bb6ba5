//! Arm kinematics as the MPC and the primitives see it.
//!
//! [`ArmKinematics`] is the small interface the controllers are written
//! against. [`SerialChain`] is a generic revolute chain (product of
//! exponentials, analytic Jacobian) used for a planar test arm and for
//! [`SerialChain::g1_like`], an approximation of the G1 arm from the link
//! offsets of Unitree's MJCF (waist roll and pitch held at zero, the grasp
//! frame 0.10 m past the wrist yaw joint). When the `cybo-g1` crate provides
//! `ArmChain`, it implements the same trait (see [`crate::g1`] once it
//! exists) and replaces the approximation.
//!
//! All frames are the pelvis frame: x forward, y left, z up.

use nalgebra::{Isometry3, Matrix3xX, Matrix6xX, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Which arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Side {
    /// The robot's left arm.
    Left,
    /// The robot's right arm.
    Right,
}

impl Side {
    /// +1 for left, −1 for right (the sign of y of that arm's shoulder).
    pub fn sign(self) -> f64 {
        match self {
            Side::Left => 1.0,
            Side::Right => -1.0,
        }
    }
}

/// Limits of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointBounds {
    /// Lower position limit, rad.
    pub lower: f64,
    /// Upper position limit, rad.
    pub upper: f64,
    /// Velocity limit, rad/s (the hardware's; the MPC applies its own tighter cap too).
    pub velocity: f64,
}

/// What the arm controllers need from a kinematic model.
pub trait ArmKinematics: std::fmt::Debug + Send + Sync {
    /// Which arm this is.
    fn side(&self) -> Side;
    /// Number of joints of the chain (7, or 8 with the waist yaw).
    fn dof(&self) -> usize;
    /// Index of each chain joint in the G1's 29-joint order.
    fn joint_indices(&self) -> &[usize];
    /// Joint limits, one per chain joint.
    fn bounds(&self) -> &[JointBounds];
    /// Grasp frame in the pelvis frame.
    fn fk(&self, q: &[f64]) -> Isometry3<f64>;
    /// Geometric Jacobian of the grasp frame in the pelvis frame, linear rows first.
    fn jacobian(&self, q: &[f64]) -> Matrix6xX<f64>;
    /// Elbow position in the pelvis frame.
    fn elbow(&self, q: &[f64]) -> Vector3<f64>;
    /// Jacobian of [`ArmKinematics::elbow`]; the default is central finite differences.
    fn elbow_jacobian(&self, q: &[f64]) -> Matrix3xX<f64> {
        let n = self.dof();
        let mut j = Matrix3xX::zeros(n);
        let mut qq = q.to_vec();
        let h = 1e-6;
        for c in 0..n {
            qq[c] = q[c] + h;
            let a = self.elbow(&qq);
            qq[c] = q[c] - h;
            let b = self.elbow(&qq);
            qq[c] = q[c];
            j.set_column(c, &((a - b) / (2.0 * h)));
        }
        j
    }
    /// A comfortable posture the null-space cost pulls towards.
    fn rest_posture(&self) -> Vec<f64>;
    /// Where the arm waits while the other one works or the body walks:
    /// hanging at the body's side, the hand within the base's footprint
    /// (`None`: the model has no such posture and an idle arm stays put).
    fn stowed_posture(&self) -> Option<Vec<f64>> {
        None
    }
    /// The centre of the reachable workspace (the shoulder), pelvis frame.
    fn shoulder(&self) -> Vector3<f64>;
    /// Radius of the reachable sphere around [`ArmKinematics::shoulder`], m.
    fn reach(&self) -> f64;
    /// The joint (index in the G1's 29-joint order) that leans the chain's
    /// base forward — the waist pitch for an arm-only G1 chain — when the
    /// chain itself does not include it; `None` for models without one.
    fn lean_joint(&self) -> Option<usize> {
        None
    }
    /// Pose, in the pelvis frame, of the frame [`ArmKinematics::fk`] works in,
    /// given all 29 measured joints: identity unless joints outside the chain
    /// (the waist, for an arm-only G1 chain) move the chain's base.
    fn base_correction(&self, _q29: &[f64]) -> Isometry3<f64> {
        Isometry3::identity()
    }
}

/// One revolute joint of a [`SerialChain`].
#[derive(Debug, Clone, PartialEq)]
pub struct RevoluteJoint {
    /// Pose of the joint frame in its parent's frame at q = 0.
    pub origin: Isometry3<f64>,
    /// Rotation axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    /// Limits.
    pub bounds: JointBounds,
}

/// A generic chain of revolute joints.
#[derive(Debug, Clone)]
pub struct SerialChain {
    side: Side,
    joints: Vec<RevoluteJoint>,
    tool: Isometry3<f64>,
    elbow_joint: usize,
    indices: Vec<usize>,
    bounds: Vec<JointBounds>,
    rest: Vec<f64>,
    shoulder_joint: usize,
    reach: f64,
}

fn iso(t: [f64; 3], q_wxyz: [f64; 4]) -> Isometry3<f64> {
    let [w, x, y, z] = q_wxyz;
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
    )
}

impl SerialChain {
    /// A chain from its joints; `elbow_joint` is the index of the joint whose
    /// origin is the elbow, `shoulder_joint` the one whose origin is the reach centre.
    pub fn new(
        side: Side,
        joints: Vec<RevoluteJoint>,
        tool: Isometry3<f64>,
        elbow_joint: usize,
        shoulder_joint: usize,
        indices: Vec<usize>,
        rest: Vec<f64>,
    ) -> Self {
        let bounds = joints.iter().map(|j| j.bounds).collect();
        let reach = joints.iter().skip(shoulder_joint + 1).map(|j| j.origin.translation.vector.norm()).sum::<f64>()
            + tool.translation.vector.norm();
        Self { side, joints, tool, elbow_joint, indices, bounds, rest, shoulder_joint, reach }
    }

    /// A planar arm in the pelvis x–z plane: joints about −y (positive angle
    /// lifts), links along x, base at `base`. For unit tests.
    pub fn planar(base: [f64; 3], links: &[f64], velocity: f64) -> Self {
        let mut joints = Vec::new();
        let mut prev = 0.0;
        for (k, &l) in links.iter().enumerate() {
            let origin =
                if k == 0 { iso(base, [1.0, 0.0, 0.0, 0.0]) } else { iso([prev, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]) };
            joints.push(RevoluteJoint {
                origin,
                axis: Unit::new_normalize(Vector3::new(0.0, -1.0, 0.0)),
                bounds: JointBounds { lower: -2.5, upper: 2.5, velocity },
            });
            prev = l;
        }
        let n = links.len();
        let tool = iso([prev, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]);
        let mut rest = vec![0.0; n];
        if n >= 2 {
            rest[0] = 0.3;
            rest[1] = -0.6;
        }
        Self::new(Side::Right, joints, tool, n.saturating_sub(1).min(1), 0, (0..n).collect(), rest)
    }

    /// An approximation of the G1 arm (optionally with the waist yaw first),
    /// from the link offsets and joint ranges of Unitree's `g1_29dof.xml`.
    /// Velocity limits are the URDF's 37 rad/s (shoulders, elbow, wrist roll)
    /// and 22 rad/s (wrist pitch, yaw).
    pub fn g1_like(side: Side, include_waist: bool) -> Self {
        let s = side.sign();
        let b = |lower: f64, upper: f64, velocity: f64| JointBounds { lower, upper, velocity };
        let (roll_lo, roll_hi) = match side {
            Side::Left => (-1.5882, 2.2515),
            Side::Right => (-2.2515, 1.5882),
        };
        let ax = |x: f64, y: f64, z: f64| Unit::new_normalize(Vector3::new(x, y, z));
        let mut joints = Vec::new();
        let mut indices = Vec::new();
        // torso offset above the waist yaw joint (waist roll, pitch at zero)
        let torso = [-0.0039635, 0.0, 0.035 + 0.019];
        let shoulder_pitch_origin =
            iso([0.0039563, s * 0.10022, 0.23778], [0.990264, s * 0.139201, 1.38722e-05, -s * 9.86868e-05]);
        if include_waist {
            joints.push(RevoluteJoint {
                origin: Isometry3::identity(),
                axis: ax(0.0, 0.0, 1.0),
                bounds: b(-2.618, 2.618, 32.0),
            });
            indices.push(12);
            joints.push(RevoluteJoint {
                origin: iso(torso, [1.0, 0.0, 0.0, 0.0]) * shoulder_pitch_origin,
                axis: ax(0.0, 1.0, 0.0),
                bounds: b(-3.0892, 2.6704, 37.0),
            });
        } else {
            joints.push(RevoluteJoint {
                origin: iso(torso, [1.0, 0.0, 0.0, 0.0]) * shoulder_pitch_origin,
                axis: ax(0.0, 1.0, 0.0),
                bounds: b(-3.0892, 2.6704, 37.0),
            });
        }
        let base = if side == Side::Left { 15 } else { 22 };
        indices.extend(base..base + 7);
        let rest_arm = [0.0, 0.15 * s, 0.0, 0.3, 0.0, 0.0, 0.0];
        let more = [
            (
                iso([0.0, s * 0.038, -0.013831], [0.990268, -s * 0.139172, 0.0, 0.0]),
                ax(1.0, 0.0, 0.0),
                b(roll_lo, roll_hi, 37.0),
            ),
            (iso([0.0, s * 0.00624, -0.1032], [1.0, 0.0, 0.0, 0.0]), ax(0.0, 0.0, 1.0), b(-2.618, 2.618, 37.0)),
            (
                iso([0.015783, 0.0, -0.080518], [1.0, 0.0, 0.0, 0.0]),
                ax(0.0, 1.0, 0.0),
                b(-std::f64::consts::FRAC_PI_3, 2.0944, 37.0),
            ),
            (iso([0.1, s * 0.00188791, -0.01], [1.0, 0.0, 0.0, 0.0]), ax(1.0, 0.0, 0.0), b(-1.97222, 1.97222, 37.0)),
            (iso([0.038, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]), ax(0.0, 1.0, 0.0), b(-1.61443, 1.61443, 22.0)),
            (iso([0.046, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]), ax(0.0, 0.0, 1.0), b(-1.61443, 1.61443, 22.0)),
        ];
        for (origin, axis, bounds) in more {
            joints.push(RevoluteJoint { origin, axis, bounds });
        }
        let w = usize::from(include_waist);
        let mut rest = vec![0.0; w];
        rest.extend_from_slice(&rest_arm);
        let tool = iso([0.10, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]);
        Self::new(side, joints, tool, w + 3, w, indices, rest)
    }

    /// The pose of every joint frame (after its rotation) and of the tool.
    pub fn frames(&self, q: &[f64]) -> (Vec<Isometry3<f64>>, Isometry3<f64>) {
        let mut t = Isometry3::identity();
        let mut out = Vec::with_capacity(self.joints.len());
        for (j, qi) in self.joints.iter().zip(q.iter().copied().chain(std::iter::repeat(0.0))) {
            t = t * j.origin * UnitQuaternion::from_axis_angle(&j.axis, qi);
            out.push(t);
        }
        let tool = t * self.tool;
        (out, tool)
    }
}

impl ArmKinematics for SerialChain {
    fn side(&self) -> Side {
        self.side
    }
    fn dof(&self) -> usize {
        self.joints.len()
    }
    fn joint_indices(&self) -> &[usize] {
        &self.indices
    }
    fn bounds(&self) -> &[JointBounds] {
        &self.bounds
    }
    fn fk(&self, q: &[f64]) -> Isometry3<f64> {
        self.frames(q).1
    }
    fn jacobian(&self, q: &[f64]) -> Matrix6xX<f64> {
        let (frames, tool) = self.frames(q);
        let p = tool.translation.vector;
        let mut jac = Matrix6xX::zeros(self.joints.len());
        for (c, (f, j)) in frames.iter().zip(&self.joints).enumerate() {
            let z = f.rotation * j.axis.into_inner();
            let v = z.cross(&(p - f.translation.vector));
            jac.fixed_view_mut::<3, 1>(0, c).copy_from(&v);
            jac.fixed_view_mut::<3, 1>(3, c).copy_from(&z);
        }
        jac
    }
    fn elbow(&self, q: &[f64]) -> Vector3<f64> {
        self.frames(q).0[self.elbow_joint].translation.vector
    }
    fn elbow_jacobian(&self, q: &[f64]) -> Matrix3xX<f64> {
        let (frames, _) = self.frames(q);
        let p = frames[self.elbow_joint].translation.vector;
        let mut jac = Matrix3xX::zeros(self.joints.len());
        for (c, (f, j)) in frames.iter().zip(&self.joints).enumerate().take(self.elbow_joint) {
            let z = f.rotation * j.axis.into_inner();
            jac.set_column(c, &z.cross(&(p - f.translation.vector)));
        }
        jac
    }
    fn rest_posture(&self) -> Vec<f64> {
        self.rest.clone()
    }
    fn shoulder(&self) -> Vector3<f64> {
        self.frames(&self.rest).0[self.shoulder_joint].translation.vector
    }
    fn reach(&self) -> f64 {
        self.reach
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(arm: &dyn ArmKinematics, q: &[f64]) {
        let j = arm.jacobian(q);
        let je = arm.elbow_jacobian(q);
        let h = 1e-6;
        for c in 0..arm.dof() {
            let mut a = q.to_vec();
            let mut b = q.to_vec();
            a[c] += h;
            b[c] -= h;
            let (fa, fb) = (arm.fk(&a), arm.fk(&b));
            let dp = (fa.translation.vector - fb.translation.vector) / (2.0 * h);
            let dr = (fa.rotation * fb.rotation.inverse()).scaled_axis() / (2.0 * h);
            for r in 0..3 {
                assert!((j[(r, c)] - dp[r]).abs() < 1e-6, "linear J[{r},{c}]");
                assert!((j[(3 + r, c)] - dr[r]).abs() < 1e-6, "angular J[{r},{c}]");
            }
            let de = (arm.elbow(&a) - arm.elbow(&b)) / (2.0 * h);
            for r in 0..3 {
                assert!((je[(r, c)] - de[r]).abs() < 1e-6, "elbow J[{r},{c}]");
            }
        }
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let planar = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.25, 0.1], 2.0);
        fd_check(&planar, &[0.3, -0.7, 0.4]);
        for side in [Side::Left, Side::Right] {
            for waist in [false, true] {
                let arm = SerialChain::g1_like(side, waist);
                let q: Vec<f64> = (0..arm.dof()).map(|i| 0.3 * ((i as f64) * 1.7).sin()).collect();
                fd_check(&arm, &q);
            }
        }
    }

    #[test]
    fn planar_arm_geometry() {
        let arm = SerialChain::planar([0.0, 0.0, 1.0], &[0.3, 0.2], 2.0);
        let p = arm.fk(&[0.0, 0.0]).translation.vector;
        assert!((p - Vector3::new(0.5, 0.0, 1.0)).norm() < 1e-12);
        // positive first joint lifts the hand
        assert!(arm.fk(&[0.5, 0.0]).translation.z > 1.0);
        assert!((arm.elbow(&[0.0, 0.0]) - Vector3::new(0.3, 0.0, 1.0)).norm() < 1e-12);
        assert!((arm.reach() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn g1_arms_are_mirror_images() {
        let l = SerialChain::g1_like(Side::Left, false);
        let r = SerialChain::g1_like(Side::Right, false);
        assert_eq!(l.joint_indices(), &[15, 16, 17, 18, 19, 20, 21]);
        assert_eq!(r.joint_indices(), &[22, 23, 24, 25, 26, 27, 28]);
        let pl = l.fk(&[0.0; 7]).translation.vector;
        let pr = r.fk(&[0.0; 7]).translation.vector;
        assert!((pl.x - pr.x).abs() < 1e-4 && (pl.y + pr.y).abs() < 1e-4 && (pl.z - pr.z).abs() < 1e-4);
        // hand in front of the pelvis, shoulder about 0.25 m above it
        assert!(pl.x > 0.2 && pl.y > 0.1, "{pl:?}");
        let s = l.shoulder();
        assert!(s.z > 0.2 && s.y > 0.1, "{s:?}");
        assert!(l.reach() > 0.35 && l.reach() < 0.6);
        let w = SerialChain::g1_like(Side::Left, true);
        assert_eq!(w.dof(), 8);
        assert_eq!(w.joint_indices()[0], 12);
    }
}
