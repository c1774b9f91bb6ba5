//! Kinematics and URDF data checks against numbers worked out independently
//! from the URDF's `<origin>` elements (a separate 4×4 matrix chain below,
//! written from the file by hand; it shares no code with the crate).

use cybo_g1::{ArmChain, JOINT_NAMES, NUM_MOTORS, Side, index, joint_limits};
use proptest::prelude::*;

type M4 = [[f64; 4]; 4];

fn mul(a: &M4, b: &M4) -> M4 {
    let mut c = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            for k in 0..4 {
                c[i][j] += a[i][k] * b[k][j];
            }
        }
    }
    c
}

fn rx(a: f64) -> M4 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]]
}
fn ry(a: f64) -> M4 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]]
}
fn rz(a: f64) -> M4 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
}
fn tr(x: f64, y: f64, z: f64) -> M4 {
    [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]]
}
/// URDF origin: translate, then R = Rz(yaw)·Ry(pitch)·Rx(roll).
fn origin(xyz: [f64; 3], rpy: [f64; 3]) -> M4 {
    mul(&tr(xyz[0], xyz[1], xyz[2]), &mul(&rz(rpy[2]), &mul(&ry(rpy[1]), &rx(rpy[0]))))
}

#[derive(Clone, Copy)]
enum Ax {
    X,
    Y,
    Z,
}
fn rot(ax: Ax, a: f64) -> M4 {
    match ax {
        Ax::X => rx(a),
        Ax::Y => ry(a),
        Ax::Z => rz(a),
    }
}

/// Independent chain of one arm, written from g1_29dof.urdf by hand.
/// `q` = [waist yaw, roll, pitch, 7 arm joints].
fn reference_fk(side: Side, q: &[f64; 10]) -> M4 {
    let s = if side == Side::Left { 1.0 } else { -1.0 };
    let steps: [([f64; 3], [f64; 3], Ax); 10] = [
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], Ax::Z),          // waist_yaw
        ([-0.0039635, 0.0, 0.035], [0.0, 0.0, 0.0], Ax::X), // waist_roll
        ([0.0, 0.0, 0.019], [0.0, 0.0, 0.0], Ax::Y),        // waist_pitch
        (
            [0.0039563, if side == Side::Left { 0.10022 } else { -0.10021 }, 0.23778],
            [s * 0.27931, 5.4949e-05, -s * 0.00019159],
            Ax::Y,
        ), // shoulder_pitch
        ([0.0, s * 0.038, -0.013831], [-s * 0.27925, 0.0, 0.0], Ax::X), // shoulder_roll
        ([0.0, s * 0.00624, -0.1032], [0.0, 0.0, 0.0], Ax::Z), // shoulder_yaw
        ([0.015783, 0.0, -0.080518], [0.0, 0.0, 0.0], Ax::Y), // elbow
        ([0.100, s * 0.00188791, -0.010], [0.0, 0.0, 0.0], Ax::X), // wrist_roll
        ([0.038, 0.0, 0.0], [0.0, 0.0, 0.0], Ax::Y),        // wrist_pitch
        ([0.046, 0.0, 0.0], [0.0, 0.0, 0.0], Ax::Z),        // wrist_yaw
    ];
    let mut t = tr(0.0, 0.0, 0.0);
    for (i, (xyz, rpy, ax)) in steps.iter().enumerate() {
        t = mul(&t, &mul(&origin(*xyz, *rpy), &rot(*ax, q[i])));
    }
    // hand palm joint, then the 5 cm grasp offset
    let t = mul(&t, &tr(0.0415, s * 0.003, 0.0));
    mul(&t, &tr(0.05, 0.0, 0.0))
}

fn assert_pose_eq(side: Side, q10: &[f64; 10]) {
    let reference = reference_fk(side, q10);
    let with_waist = ArmChain::g1(side, true).fk(q10);
    let m = with_waist.to_homogeneous();
    for i in 0..3 {
        for j in 0..4 {
            assert!(
                (m[(i, j)] - reference[i][j]).abs() < 1e-9,
                "{side:?} q={q10:?} entry ({i},{j}): {} vs {}",
                m[(i, j)],
                reference[i][j]
            );
        }
    }
    if q10[..3] == [0.0, 0.0, 0.0] {
        let no_waist = ArmChain::g1(side, false).fk(&q10[3..]);
        assert!((no_waist.to_homogeneous() - m).abs().max() < 1e-12);
    }
}

#[test]
fn zero_pose_matches_hand_numbers() {
    // (The right shoulder sits at y = −0.10021 in the URDF, the left at 0.10022.)
    // At q = 0: x = sum of the forward offsets (0.0039563 − 0.0039635 + 0.015783
    // + 0.100 + 0.038 + 0.046 + 0.0415 + 0.05) up to the 6e-5 rad residual roll
    // of the shoulder; z = 0.035 + 0.019 + 0.23778 + (0.038 sin 0.27931 −
    // 0.013831 cos 0.27931) − 0.1032 − 0.080518 − 0.010.
    let p = ArmChain::g1(Side::Left, false).fk(&[0.0; 7]).translation.vector;
    let x = 0.0039563 - 0.0039635 + 0.015783 + 0.100 + 0.038 + 0.046 + 0.0415 + 0.05;
    let z =
        0.035 + 0.019 + 0.23778 + (0.038 * 0.27931f64.sin() - 0.013831 * 0.27931f64.cos()) - 0.1032 - 0.080518 - 0.010;
    assert!((p.x - x).abs() < 2e-4, "x {} vs {x}", p.x);
    assert!((p.z - z).abs() < 2e-4, "z {} vs {z}", p.z);
    assert!(p.y > 0.15 && p.y < 0.2, "left hand on the left: y {}", p.y);
    let r = ArmChain::g1(Side::Right, false).fk(&[0.0; 7]).translation.vector;
    assert!((r.x - p.x).abs() < 1e-9 && (r.y + p.y).abs() < 2e-5 && (r.z - p.z).abs() < 1e-9);
}

#[test]
fn known_configurations_match_independent_chain() {
    let cases: [[f64; 10]; 5] = [
        [0.0; 10],
        [0.0, 0.0, 0.0, -1.0, 0.3, 0.2, 1.2, 0.1, -0.2, 0.3],
        [0.4, 0.1, -0.2, 0.5, -0.4, 1.0, -0.5, 1.5, 0.7, -0.9],
        [-1.0, -0.3, 0.3, -2.0, 1.0, -1.5, 2.0, -1.0, 1.2, 1.4],
        [0.0, 0.0, 0.0, 1.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ];
    for side in Side::BOTH {
        for q in &cases {
            assert_pose_eq(side, q);
        }
    }
}

#[test]
fn elbow_frame_is_where_the_urdf_puts_it() {
    // Elbow joint frame at q = 0: torso offsets + shoulder chain down to the elbow origin.
    let c = ArmChain::g1(Side::Left, false);
    let frames = c.joint_frames(&[0.0; 7]);
    assert_eq!(frames.len(), 7);
    let elbow = frames[3].translation.vector;
    let x = 0.0039563 - 0.0039635 + 0.015783;
    assert!((elbow.x - x).abs() < 2e-4, "{elbow:?}");
    assert!(elbow.z < 0.2 && elbow.z > 0.1, "{elbow:?}");
}

#[test]
fn joint_indices_and_limits_come_from_the_urdf() {
    assert_eq!(NUM_MOTORS, 29);
    assert_eq!(index("left_elbow"), Some(18));
    assert_eq!(index("right_wrist_yaw_joint"), Some(28));
    assert_eq!(index("waist_yaw"), Some(12));
    assert_eq!(index("nose"), None);
    let l = joint_limits();
    // values read off g1_29dof.urdf
    let knee = l[index("left_knee").unwrap_or(usize::MAX).min(28)];
    assert_eq!((knee.lower, knee.upper, knee.effort, knee.velocity), (-0.087267, 2.8798, 139.0, 20.0));
    let sp = l[15];
    assert_eq!((sp.lower, sp.upper, sp.effort, sp.velocity), (-3.0892, 2.6704, 25.0, 37.0));
    let rsr = l[23];
    assert_eq!((rsr.lower, rsr.upper), (-2.2515, 1.5882));
    let wp = l[20];
    assert_eq!((wp.lower, wp.upper, wp.effort, wp.velocity), (-1.614429558, 1.614429558, 5.0, 22.0));
    let waist_roll = l[13];
    assert_eq!((waist_roll.lower, waist_roll.upper), (-0.52, 0.52));
    let c = ArmChain::g1(Side::Right, true);
    assert_eq!(c.dof(), 10);
    assert_eq!(c.joint_indices(), &[12, 13, 14, 22, 23, 24, 25, 26, 27, 28]);
    assert_eq!(c.limits()[3], l[22]);
    assert_eq!(JOINT_NAMES[c.joint_indices()[6]], "right_elbow_joint");
    assert_eq!(ArmChain::g1(Side::Left, false).joint_indices(), &[15, 16, 17, 18, 19, 20, 21]);
}

#[test]
fn wrong_length_q_never_panics() {
    let c = ArmChain::g1(Side::Left, false);
    assert!(c.try_fk(&[0.0; 3]).is_err());
    assert!(c.try_jacobian(&[0.0; 9]).is_err());
    assert!(c.try_fk(&[f64::NAN; 7]).is_err());
    let short = c.fk(&[0.0; 3]);
    assert_eq!(short, c.fk(&[0.0; 7]));
    assert_eq!(c.jacobian(&[]).ncols(), 7);
    assert_eq!(c.joint_frames(&[0.0; 20]).len(), 7);
}

#[test]
fn camera_link_is_on_the_head() {
    let q = cybo_g1::default_q();
    let cam = cybo_g1::camera_in_pelvis(&q).ok();
    let p = cam.map(|c| c.translation.vector).unwrap_or_default();
    // torso offsets (−0.0039635, 0, 0.054) + d435 origin (0.0576235, 0.01753, 0.41987)
    assert!((p.x - (0.0576235 - 0.0039635)).abs() < 1e-9);
    assert!((p.z - (0.054 + 0.41987)).abs() < 1e-9);
    assert!(cybo_g1::camera_in_pelvis(&[0.0; 3]).is_err());
    assert!(!cybo_g1::policy_motion_pt().is_empty());
    assert!(cybo_g1::urdf().contains("g1_29dof"));
}

proptest! {
    #[test]
    fn jacobian_matches_finite_differences(q in prop::array::uniform10(-1.0f64..1.0), side in prop::bool::ANY) {
        let side = if side { Side::Left } else { Side::Right };
        let c = ArmChain::g1(side, true);
        let q = c.clamp(&q);
        let j = c.jacobian(&q);
        let h = 1e-6;
        let t0 = c.fk(&q);
        for k in 0..c.dof() {
            let mut qp = q.clone();
            qp[k] += h;
            let t1 = c.fk(&qp);
            let dp = (t1.translation.vector - t0.translation.vector) / h;
            let dr = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
            for r in 0..3 {
                prop_assert!((j[(r, k)] - dp[r]).abs() < 1e-5, "lin ({r},{k}) {} vs {}", j[(r, k)], dp[r]);
                prop_assert!((j[(r + 3, k)] - dr[r]).abs() < 1e-5, "ang ({r},{k}) {} vs {}", j[(r + 3, k)], dr[r]);
            }
        }
    }

    #[test]
    fn fk_matches_reference_anywhere(q in prop::array::uniform10(-2.0f64..2.0)) {
        assert_pose_eq(Side::Left, &q);
        assert_pose_eq(Side::Right, &q);
    }
}
