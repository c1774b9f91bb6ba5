//! Property tests: MPC limits on random targets, row screening against the
//! full QP, convergence of reachable
//! targets, unreachable ones reported, paths that avoid obstacles.

use crate::sim::{KinSim, standing};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use cybo_execution::coordinator::{ExecStatus, Executor, ExecutorConfig, Reason, StepInput};
use cybo_execution::g1::G1Arm;
use cybo_execution::kinematics::{ArmKinematics, Side};
use cybo_execution::mpc::{BodyPoint, HalfSpace, MpcConfig, MpcTarget, UpperBodyMpc};
use cybo_execution::nav::{NavConfig, plan_path};
use cybo_execution::types::{
    Action, ArmRequest, Feedback, LocomotionSpec, ManipulationSpec, Obstacle, Subtask, SubtaskKind, TargetHandle,
};
use nalgebra::Vector3;
use proptest::prelude::*;

fn mpc_cfg() -> MpcConfig {
    MpcConfig { time_limit: 1.0, ..MpcConfig::default() }
}

fn table_halfspaces(top: f64) -> Vec<HalfSpace> {
    vec![
        HalfSpace { point: BodyPoint::Hand, normal: [0.0, 0.0, 1.0], offset: top + 0.015 },
        HalfSpace { point: BodyPoint::Elbow, normal: [0.0, 0.0, 1.0], offset: top + 0.03 },
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    /// Every output stage respects joint and velocity limits exactly, and the
    /// applied posture keeps hand and elbow above the table (nonlinear FK,
    /// within the linearisation error the margin absorbs).
    #[test]
    fn mpc_respects_every_limit(
        tx in 0.0f64..0.7, ty in -0.7f64..0.3, tz in -0.4f64..0.5,
        top in -0.12f64..-0.02, side in prop::bool::ANY,
    ) {
        let side = if side { Side::Left } else { Side::Right };
        let arm = G1Arm::new(side, false);
        let mut mpc = UpperBodyMpc::new(&arm, mpc_cfg()).unwrap();
        let ty = -(ty * side.sign());
        let target = MpcTarget { position: Vector3::new(tx, ty, tz), orientation: None };
        let hs = table_halfspaces(top);
        let mut q = arm.rest_posture();
        let mut u = vec![0.0; arm.dof()];
        let cfg = mpc.config().clone();
        for _ in 0..25 {
            let sol = mpc.solve(&arm, &q, &u, &target, &hs).unwrap();
            for (k, (p, v)) in sol.positions.iter().zip(&sol.velocities).enumerate() {
                for (j, b) in arm.bounds().iter().enumerate() {
                    prop_assert!(p[j] >= b.lower + cfg.joint_margin - 1e-9 && p[j] <= b.upper - cfg.joint_margin + 1e-9,
                        "stage {k} joint {j}: {} not in [{}, {}]", p[j], b.lower, b.upper);
                    prop_assert!(v[j].abs() <= b.velocity.min(cfg.max_joint_speed) + 1e-9, "stage {k} joint {j} speed {}", v[j]);
                }
            }
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
            for c in UpperBodyMpc::clearances(&arm, &q, &hs) {
                prop_assert!(c >= -2e-3, "half-space violated by {c}");
            }
        }
    }

    /// Row screening changes nothing: from random postures (anywhere within
    /// the joint limits, so limits come within reach) towards random
    /// targets, every tick's solution keeps every row of the full QP and is
    /// as good as the full QP's optimum, solved afresh with every row (both
    /// tightly). Positions are not compared: where the cost is nearly flat
    /// (the small posture and trust weights) two solves at 1e-10 land
    /// 1.7e-4 rad apart; a binding row left out breaks that row by
    /// centimetres.
    #[test]
    fn row_screening_gives_the_full_qps_solution(
        tx in 0.0f64..0.7, ty in -0.7f64..0.3, tz in -0.4f64..0.5,
        top in -0.12f64..-0.02, f in prop::collection::vec(0.0f64..1.0, 7),
    ) {
        let arm = G1Arm::new(Side::Right, false);
        let mut mpc = UpperBodyMpc::new(&arm, MpcConfig { tolerance: 1e-10, ..mpc_cfg() }).unwrap();
        let target = MpcTarget { position: Vector3::new(tx, ty, tz), orientation: None };
        let hs = table_halfspaces(top);
        let mut q: Vec<f64> = arm.bounds().iter().zip(&f).map(|(b, f)| b.lower + 0.03 + f * (b.upper - b.lower - 0.06)).collect();
        let mut u = vec![0.0; arm.dof()];
        let (nx, m, _) = mpc.dimensions();
        for _ in 0..12 {
            let sol = mpc.solve(&arm, &q, &u, &target, &hs).unwrap();
            let qp = mpc.last_qp();
            let (pc, pr, ac, ar) = mpc.pattern();
            let p = CscMatrix::new(nx, nx, pc.to_vec(), pr.to_vec(), qp.p.clone());
            let a = CscMatrix::new(m, nx, ac.to_vec(), ar.to_vec(), qp.a.clone());
            let settings = DefaultSettingsBuilder::default()
                .verbose(false).tol_gap_abs(1e-10).tol_gap_rel(1e-10).tol_feas(1e-10).build().unwrap();
            let mut full = DefaultSolver::new(&p, &qp.q, &a, &qp.b, &[SupportedConeT::NonnegativeConeT(m)], settings).unwrap();
            full.solve();
            prop_assert_eq!(full.solution.status, SolverStatus::Solved);
            let x = mpc.last_raw_solution().unwrap();
            // every row of the full QP: A x ≤ b
            let mut ax = vec![0.0; m];
            for c in 0..nx {
                for i in a.colptr[c]..a.colptr[c + 1] {
                    ax[a.rowval[i]] += a.nzval[i] * x[c];
                }
            }
            let worst = ax.iter().zip(&qp.b).map(|(l, r)| (l - r) / (1.0 + r.abs())).fold(f64::NEG_INFINITY, f64::max);
            prop_assert!(worst < 1e-6, "a row of the full QP broken by {worst} ({:?})", mpc.stats());
            // ½ xᵀPx + qᵀx, P given as its upper triangle
            let cost = |x: &[f64]| {
                let mut v: f64 = x.iter().zip(&qp.q).map(|(a, b)| a * b).sum();
                for c in 0..nx {
                    for i in p.colptr[c]..p.colptr[c + 1] {
                        let r = p.rowval[i];
                        let w = if r == c { 0.5 } else { 1.0 };
                        v += w * p.nzval[i] * x[r] * x[c];
                    }
                }
                v
            };
            let (mine, best) = (cost(x), cost(&full.solution.x));
            prop_assert!(mine <= best + 1e-7 * (1.0 + best.abs()), "cost {mine} against the full QP's {best} ({:?})", mpc.stats());
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
        }
        prop_assert!(mpc.stats().rows < m, "{:?}", mpc.stats());
    }

    /// Targets made from reachable postures (above the table) converge.
    #[test]
    fn reachable_targets_converge(
        q1 in -0.9f64..0.3, q2 in 0.0f64..0.5, q3 in -0.4f64..0.4, q4 in 0.2f64..1.2,
    ) {
        let arm = G1Arm::new(Side::Right, false);
        let goal_q = [q1, -q2, q3, q4, 0.0, 0.0, 0.0];
        let goal = arm.fk(&goal_q).translation.vector;
        let top = goal.z.min(arm.elbow(&goal_q).z) - 0.06;
        let hs = table_halfspaces(top);
        let mut mpc = UpperBodyMpc::new(&arm, mpc_cfg()).unwrap();
        let target = MpcTarget { position: goal, orientation: None };
        let mut q = arm.rest_posture();
        let mut u = vec![0.0; 7];
        let mut err = f64::INFINITY;
        for _ in 0..120 {
            let sol = mpc.solve(&arm, &q, &u, &target, &hs).unwrap();
            q = sol.positions[0].clone();
            u = sol.velocities[0].clone();
            err = (arm.fk(&q).translation.vector - goal).norm();
            if err < 0.005 { break; }
        }
        prop_assert!(err < 0.01, "did not converge: {err} to {goal:?}");
    }

    /// Paths never cut through an inflated obstacle footprint.
    #[test]
    fn paths_avoid_obstacles(
        boxes in prop::collection::vec((0.5f64..4.5, -2.0f64..2.0, 0.1f64..0.6, 0.1f64..0.6, -1.5f64..1.5), 1..5),
        gx in 3.0f64..5.5, gy in -2.5f64..2.5,
    ) {
        let obstacles: Vec<Obstacle> = boxes.iter().enumerate().map(|(i, b)| Obstacle {
            id: format!("box_{i}"), center: [b.0, b.1, 0.4], half_extents: [b.2, b.3, 0.4], yaw: b.4,
        }).collect();
        let refs: Vec<&Obstacle> = obstacles.iter().collect();
        let cfg = NavConfig::default();
        let start = [0.0, 0.0];
        let goal = [gx, gy];
        let free = |p: [f64; 2]| obstacles.iter().all(|o| o.footprint_distance(p) >= cfg.robot_radius);
        prop_assume!(free(start) && free(goal));
        if let Ok(path) = plan_path(start, goal, &refs, &cfg) {
            prop_assert_eq!(path.points[0], start);
            prop_assert_eq!(*path.points.last().unwrap(), goal);
            for w in path.points.windows(2) {
                for k in 0..=40 {
                    let t = k as f64 / 40.0;
                    let p = [w[0][0] + t * (w[1][0] - w[0][0]), w[0][1] + t * (w[1][1] - w[0][1])];
                    for o in &obstacles {
                        prop_assert!(o.footprint_distance(p) >= cfg.robot_radius - 1e-6, "{p:?} hits {}", o.id);
                    }
                }
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 6, ..ProptestConfig::default() })]

    /// Out-of-reach targets (repositioning disabled) are reported, never claimed.
    #[test]
    fn unreachable_targets_are_reported(dx in 0.75f64..1.2, dy in -0.4f64..0.4, z in 0.4f64..1.6) {
        let target = TargetHandle { ref_id: "obj_1".into(), centroid: [dx, dy, z], extent: [0.05; 3], yaw: 0.0, confidence: 1.0 };
        let mut sim = KinSim::new(standing(0.0, 0.0, 0.0), vec![], vec![target]);
        let mut cfg = ExecutorConfig::default();
        cfg.mpc.time_limit = 1.0;
        cfg.max_repositions = 0;
        let mut ex = Executor::new(cfg).unwrap();
        let sub = Subtask {
            subtask_id: 1, kind: SubtaskKind::Manipulation,
            manipulation: Some(ManipulationSpec { arm: ArmRequest::Auto, action: Action::Reach, use_upper_body_mpc: true }),
            locomotion: LocomotionSpec::default(), timeout_sec: 30.0,
        };
        let t = sim.object("obj_1").clone();
        ex.begin(&sub, Some(&t), None, &sim.world(), &sim.state).unwrap();
        let mut last = ExecStatus::Running;
        for _ in 0..200 {
            let w = sim.world();
            let out = ex.step(StepInput { state: &sim.state, world: &w, target: None, destination: None, feedback: Feedback::nominal() }).unwrap();
            sim.apply(&out, 0.1);
            last = out.status;
            if last != ExecStatus::Running { break; }
        }
        prop_assert_eq!(last, ExecStatus::NeedsRecovery(Reason::Unreachable));
    }
}
