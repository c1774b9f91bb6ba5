//! [`ArmKinematics`] for the real G1 chain of the `cybo-g1` crate (from the URDF).

use crate::kinematics::{ArmKinematics, JointBounds, Side};
use cybo_g1::ArmChain;
use nalgebra::{Isometry3, Matrix3xX, Matrix6xX, Vector3};

/// One G1 arm (optionally with the waist yaw, roll and pitch in front) as the
/// controllers see it.
#[derive(Debug, Clone)]
pub struct G1Arm {
    chain: ArmChain,
    side: Side,
    bounds: Vec<JointBounds>,
    rest: Vec<f64>,
    elbow: usize,
    shoulder_joint: usize,
    reach: f64,
    /// For an arm-only chain: the URDF joints from the pelvis to the torso
    /// (with their index in the 29-joint order, if movable) and the inverse
    /// of the torso's pose with the waist at zero (what the chain's fixed
    /// base assumes). Looked up once; the lean asks for it every tick.
    torso: Option<(TorsoPath, Isometry3<f64>)>,
}

/// URDF joints from the pelvis to the torso, each with its index in the
/// 29-joint order when it moves.
type TorsoPath = Vec<(&'static cybo_g1::UrdfJoint, Option<usize>)>;

/// The G1's torso link: the arms' chains hang from it.
const TORSO_LINK: &str = "torso_link";

impl G1Arm {
    /// The arm of `side`; with `include_waist` the chain has 10 joints
    /// (waist yaw, roll, pitch first), otherwise 7.
    pub fn new(side: Side, include_waist: bool) -> Self {
        let g1_side = match side {
            Side::Left => cybo_g1::Side::Left,
            Side::Right => cybo_g1::Side::Right,
        };
        let chain = ArmChain::g1(g1_side, include_waist);
        let bounds = chain
            .limits()
            .iter()
            .map(|l| JointBounds { lower: l.lower, upper: l.upper, velocity: l.velocity })
            .collect();
        let w = if include_waist { 3 } else { 0 };
        let mut rest = vec![0.0; w];
        // upper arm down, forearm forward and slightly lowered
        rest.extend_from_slice(&[0.0, 0.15 * side.sign(), 0.0, 0.3, 0.0, 0.0, 0.0]);
        let frames = chain.joint_frames(&rest);
        let tip = chain.fk(&rest).translation.vector;
        let pts: Vec<Vector3<f64>> = frames[w..].iter().map(|f| f.translation.vector).collect();
        let reach = pts.windows(2).map(|p| (p[1] - p[0]).norm()).sum::<f64>()
            + pts.last().map(|p| (tip - p).norm()).unwrap_or(0.0);
        // (`None` — no lean — if the URDF lacked the torso link; its tests rule that out)
        let torso = if include_waist {
            None
        } else {
            let model = cybo_g1::model();
            match (model.path_to(TORSO_LINK), model.link_pose(TORSO_LINK, &[0.0; cybo_g1::NUM_MOTORS])) {
                (Ok(path), Ok(at_zero)) => {
                    Some((path.into_iter().map(|j| (j, cybo_g1::index(&j.name))).collect(), at_zero.inverse()))
                }
                _ => None,
            }
        };
        Self { chain, side, bounds, rest, elbow: w + 3, shoulder_joint: w, reach, torso }
    }

    /// The wrapped chain.
    pub fn chain(&self) -> &ArmChain {
        &self.chain
    }
}

impl ArmKinematics for G1Arm {
    fn side(&self) -> Side {
        self.side
    }
    fn dof(&self) -> usize {
        self.chain.dof()
    }
    fn joint_indices(&self) -> &[usize] {
        self.chain.joint_indices()
    }
    fn bounds(&self) -> &[JointBounds] {
        &self.bounds
    }
    fn fk(&self, q: &[f64]) -> Isometry3<f64> {
        self.chain.fk(q)
    }
    fn jacobian(&self, q: &[f64]) -> Matrix6xX<f64> {
        self.chain.jacobian(q)
    }
    fn elbow(&self, q: &[f64]) -> Vector3<f64> {
        self.chain.joint_frames(q)[self.elbow].translation.vector
    }
    /// Exact: column `c` (for joints before the elbow) is `ω_c × (p_elbow − p_c)`,
    /// with the joint's world axis `ω_c` read off the angular rows of the
    /// grasp Jacobian (for a revolute joint that column is its axis).
    fn elbow_jacobian(&self, q: &[f64]) -> Matrix3xX<f64> {
        let frames = self.chain.joint_frames(q);
        let jac = self.chain.jacobian(q);
        let pe = frames[self.elbow].translation.vector;
        let mut out = Matrix3xX::zeros(self.dof());
        for c in 0..self.elbow {
            let w = Vector3::new(jac[(3, c)], jac[(4, c)], jac[(5, c)]);
            out.set_column(c, &w.cross(&(pe - frames[c].translation.vector)));
        }
        out
    }
    fn rest_posture(&self) -> Vec<f64> {
        self.rest.clone()
    }
    /// Upper arm down and a little back, forearm hanging: the hand about
    /// 0.2 m from the pelvis axis beside the hip (inside the base's 0.22 m
    /// disc, so never over furniture the base keeps clear of) and 0.16 m
    /// below the chain's base; a forward lean of the torso moves it back.
    fn stowed_posture(&self) -> Option<Vec<f64>> {
        let w = self.dof() - 7;
        let mut q = vec![0.0; w];
        q.extend_from_slice(&[0.2, 0.1 * self.side.sign(), 0.0, 1.2, 0.0, 0.0, 0.0]);
        Some(q)
    }
    fn shoulder(&self) -> Vector3<f64> {
        self.chain.joint_frames(&self.rest)[self.shoulder_joint].translation.vector
    }
    fn reach(&self) -> f64 {
        self.reach
    }
    fn lean_joint(&self) -> Option<usize> {
        self.torso.as_ref().map(|_| cybo_g1::WAIST_PITCH)
    }
    /// The torso's pose at the measured waist joints relative to the
    /// waist-at-zero pose the arm-only chain assumes (identity for a chain that
    /// includes the waist). Only the three waist joints are read.
    fn base_correction(&self, q29: &[f64]) -> Isometry3<f64> {
        let Some((path, zero_inv)) = &self.torso else { return Isometry3::identity() };
        let angle = |i: Option<usize>| i.and_then(|i| q29.get(i)).copied().filter(|v| v.is_finite()).unwrap_or(0.0);
        path.iter().fold(Isometry3::identity(), |t, (j, i)| t * j.transform(angle(*i))) * zero_inv
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_base_correction_puts_the_arm_on_the_leaning_torso() {
        for side in [Side::Left, Side::Right] {
            let arm = G1Arm::new(side, false);
            let full = G1Arm::new(side, true);
            assert_eq!(arm.lean_joint(), Some(cybo_g1::WAIST_PITCH));
            assert_eq!(full.lean_joint(), None);
            let mut q29 = vec![0.0; cybo_g1::NUM_MOTORS];
            let q_arm = [0.3, 0.2 * side.sign(), -0.1, 0.6, 0.1, -0.2, 0.05];
            for (i, v) in arm.joint_indices().iter().zip(q_arm) {
                q29[*i] = v;
            }
            assert!((arm.base_correction(&q29).translation.vector.norm()) < 1e-12, "identity at a zero waist");
            q29[12] = 0.2;
            q29[13] = -0.1;
            q29[14] = 0.35;
            let q_full: Vec<f64> = full.joint_indices().iter().map(|&j| q29[j]).collect();
            let expected = full.fk(&q_full).translation.vector;
            let got = (arm.base_correction(&q29) * arm.fk(&q_arm)).translation.vector;
            assert!((expected - got).norm() < 1e-12, "{side:?}: {expected:?} vs {got:?}");
            // a pure forward lean moves the shoulder forward and a little down
            let mut lean = vec![0.0; cybo_g1::NUM_MOTORS];
            lean[cybo_g1::WAIST_PITCH] = 0.3;
            let s0 = arm.shoulder();
            let s1 = arm.base_correction(&lean) * nalgebra::Point3::from(s0);
            assert!(s1.x > s0.x + 0.07 && s1.z < s0.z, "{s0:?} -> {s1:?}");
            assert_eq!(full.base_correction(&q29), Isometry3::identity());
        }
    }

    #[test]
    fn elbow_jacobian_matches_finite_differences() {
        for side in [Side::Left, Side::Right] {
            for waist in [false, true] {
                let arm = G1Arm::new(side, waist);
                let q: Vec<f64> = (0..arm.dof()).map(|i| 0.2 * ((i as f64) * 1.3).cos()).collect();
                let exact = arm.elbow_jacobian(&q);
                let h = 1e-6;
                for c in 0..arm.dof() {
                    let mut a = q.clone();
                    let mut b = q.clone();
                    a[c] += h;
                    b[c] -= h;
                    let d = (arm.elbow(&a) - arm.elbow(&b)) / (2.0 * h);
                    for r in 0..3 {
                        assert!((exact[(r, c)] - d[r]).abs() < 1e-6, "{side:?} {waist} [{r},{c}]");
                    }
                }
            }
        }
    }

    #[test]
    fn rest_posture_puts_the_hand_in_front() {
        let arm = G1Arm::new(Side::Right, false);
        let p = arm.fk(&arm.rest_posture()).translation.vector;
        let s = arm.shoulder();
        assert!(p.x > 0.15, "hand in front: {p:?}");
        assert!(p.y < 0.0 && s.y < 0.0, "right side: {p:?} {s:?}");
        assert!(arm.reach() > 0.3 && arm.reach() < 0.7, "reach {}", arm.reach());
        assert!((p - s).norm() < arm.reach());
    }
}
