//! Arm kinematic chains of the G1.

use nalgebra::{Isometry3, Matrix6xX, Translation3, Unit, UnitQuaternion, Vector3};

use crate::{
    G1Error, JointKind, JointLimit, LEFT_ARM_START, Model, RIGHT_ARM_START, WAIST_YAW, check_q, geometric_jacobian,
    index,
};

/// Which arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    /// The robot's left.
    Left,
    /// The robot's right.
    Right,
}

impl Side {
    /// `"left"` or `"right"`, the URDF name prefix.
    pub fn prefix(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    /// Index of the side's shoulder pitch joint in the 29-DoF order.
    pub fn arm_start(self) -> usize {
        match self {
            Side::Left => LEFT_ARM_START,
            Side::Right => RIGHT_ARM_START,
        }
    }

    /// Both sides, left first.
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];
}

/// The grasp point in the `{side}_rubber_hand` link frame, m: 5 cm along the
/// hand's x axis (toward the fingertips) from the link origin, about the
/// middle of the palm of the G1's rubber hand. Chosen by us; the URDF has no
/// grasp frame.
pub const GRASP_OFFSET: [f64; 3] = [0.05, 0.0, 0.0];

#[derive(Debug, Clone)]
struct ChainJoint {
    /// Joint frame (at q = 0) relative to the previous movable joint's frame
    /// after its rotation (fixed joints folded in).
    origin: Isometry3<f64>,
    axis: Unit<Vector3<f64>>,
}

/// A serial chain from the pelvis frame through the arm joints (optionally
/// the waist's yaw, roll and pitch in front) to the grasp point
/// ([`GRASP_OFFSET`] on `{side}_rubber_hand`).
///
/// Joint vectors `q` given to its methods are in chain order: waist yaw,
/// roll, pitch (when included), then shoulder pitch, shoulder roll, shoulder
/// yaw, elbow, wrist roll, wrist pitch, wrist yaw. Without the waist, the
/// waist joints are taken at 0.
#[derive(Debug, Clone)]
pub struct ArmChain {
    side: Side,
    base: Isometry3<f64>,
    joints: Vec<ChainJoint>,
    tip: Isometry3<f64>,
    indices: Vec<usize>,
    limits: Vec<JointLimit>,
}

impl ArmChain {
    /// The chain of one arm of the embedded G1 model.
    ///
    /// # Panics
    /// Only if the embedded URDF is broken, which the crate's tests rule out;
    /// [`ArmChain::try_g1`] returns the error instead.
    #[allow(clippy::expect_used)]
    pub fn g1(side: Side, include_waist: bool) -> ArmChain {
        Self::try_g1(side, include_waist).expect("the embedded G1 URDF holds both arm chains")
    }

    /// The chain of one arm of the embedded G1 model, or why not.
    pub fn try_g1(side: Side, include_waist: bool) -> Result<ArmChain, G1Error> {
        Self::from_model(crate::try_model()?, side, include_waist)
    }

    /// The chain of one arm of a parsed model.
    pub fn from_model(model: &Model, side: Side, include_waist: bool) -> Result<ArmChain, G1Error> {
        let hand = format!("{}_rubber_hand", side.prefix());
        let path = model.path_to(&hand)?;
        let movable = |name: &str| -> Option<usize> {
            let i = index(name)?;
            let arm = side.arm_start()..side.arm_start() + 7;
            let waist = WAIST_YAW..WAIST_YAW + 3;
            (arm.contains(&i) || (include_waist && waist.contains(&i))).then_some(i)
        };
        let mut base = Isometry3::identity();
        let mut pending = Isometry3::identity();
        let mut joints = Vec::new();
        let mut indices = Vec::new();
        let mut limits = Vec::new();
        for j in path {
            match (j.kind, movable(&j.name)) {
                (JointKind::Revolute, Some(i)) => {
                    joints.push(ChainJoint { origin: pending * j.origin, axis: j.axis });
                    pending = Isometry3::identity();
                    indices.push(i);
                    limits.push(model.limits()[i]);
                }
                _ => {
                    // A fixed joint, or a joint held at zero: fold it in.
                    if joints.is_empty() {
                        base *= j.transform(0.0);
                    } else {
                        pending *= j.transform(0.0);
                    }
                }
            }
        }
        let expected = if include_waist { 10 } else { 7 };
        if joints.len() != expected {
            return Err(G1Error::Urdf(format!(
                "{hand}: expected {expected} movable joints on the chain, found {}",
                joints.len()
            )));
        }
        let tip = pending
            * Isometry3::from_parts(
                Translation3::new(GRASP_OFFSET[0], GRASP_OFFSET[1], GRASP_OFFSET[2]),
                UnitQuaternion::identity(),
            );
        Ok(ArmChain { side, base, joints, tip, indices, limits })
    }

    /// Which arm.
    pub fn side(&self) -> Side {
        self.side
    }

    /// Number of joints (7, or 10 with the waist).
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Indices of the chain's joints in the 29-DoF order.
    pub fn joint_indices(&self) -> &[usize] {
        &self.indices
    }

    /// Limits of the chain's joints (from the URDF), chain order.
    pub fn limits(&self) -> &[JointLimit] {
        &self.limits
    }

    /// The chain's joint values picked out of a full 29-joint vector.
    /// Missing entries read as 0.
    pub fn select(&self, q29: &[f64]) -> Vec<f64> {
        self.indices.iter().map(|&i| q29.get(i).copied().unwrap_or(0.0)).collect()
    }

    fn padded(&self, q: &[f64]) -> Vec<f64> {
        (0..self.dof()).map(|i| q.get(i).copied().filter(|v| v.is_finite()).unwrap_or(0.0)).collect()
    }

    fn frames_and_tip(&self, q: &[f64]) -> (Vec<Isometry3<f64>>, Isometry3<f64>) {
        let mut t = self.base;
        let mut frames = Vec::with_capacity(self.dof());
        for (j, &a) in self.joints.iter().zip(q) {
            t = t * j.origin * UnitQuaternion::from_axis_angle(&j.axis, a);
            frames.push(t);
        }
        (frames, t * self.tip)
    }

    /// Grasp frame in the pelvis frame.
    ///
    /// Never panics: a `q` of the wrong length reads missing entries as 0 and
    /// ignores extra ones, and non-finite entries read as 0. Use
    /// [`ArmChain::try_fk`] to get an error instead.
    pub fn fk(&self, q: &[f64]) -> Isometry3<f64> {
        self.frames_and_tip(&self.padded(q)).1
    }

    /// Grasp frame in the pelvis frame, or an error for a `q` of the wrong
    /// length or with non-finite values.
    pub fn try_fk(&self, q: &[f64]) -> Result<Isometry3<f64>, G1Error> {
        check_q("q", q, self.dof())?;
        Ok(self.frames_and_tip(q).1)
    }

    /// Every joint frame (after its rotation) in the pelvis frame, chain
    /// order; the elbow is entry 3 (6 with the waist). Wrong-length `q` is
    /// handled as in [`ArmChain::fk`].
    pub fn joint_frames(&self, q: &[f64]) -> Vec<Isometry3<f64>> {
        self.frames_and_tip(&self.padded(q)).0
    }

    /// [`ArmChain::joint_frames`] with an error for a bad `q`.
    pub fn try_joint_frames(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, G1Error> {
        check_q("q", q, self.dof())?;
        Ok(self.frames_and_tip(q).0)
    }

    /// Geometric Jacobian of the grasp point in the pelvis frame (6×dof):
    /// rows 0..3 linear velocity (m/s per rad/s), rows 3..6 angular velocity.
    /// Wrong-length `q` is handled as in [`ArmChain::fk`].
    pub fn jacobian(&self, q: &[f64]) -> Matrix6xX<f64> {
        self.jacobian_unchecked(&self.padded(q))
    }

    /// [`ArmChain::jacobian`] with an error for a bad `q`.
    pub fn try_jacobian(&self, q: &[f64]) -> Result<Matrix6xX<f64>, G1Error> {
        check_q("q", q, self.dof())?;
        Ok(self.jacobian_unchecked(q))
    }

    fn jacobian_unchecked(&self, q: &[f64]) -> Matrix6xX<f64> {
        let (frames, tip) = self.frames_and_tip(q);
        let axes: Vec<_> = self.joints.iter().map(|j| j.axis).collect();
        geometric_jacobian(&frames, &axes, &tip.translation.vector)
    }

    /// `q` clamped into the chain's joint limits (wrong length handled as in
    /// [`ArmChain::fk`]).
    pub fn clamp(&self, q: &[f64]) -> Vec<f64> {
        self.padded(q).iter().zip(&self.limits).map(|(v, l)| l.clamp(*v)).collect()
    }
}
