//! Upper-body MPC (7 DoF, N = 20) in closed loop over 1000 correlated ticks.
//!
//! Prints the median and p99 of Clarabel's solve time and of the whole tick
//! (linearisation + update + solve), writes them to
//! `target/cybo-bench/mpc.json`, and with `CYBO_MPC_DUMP=<file>` dumps every
//! QP of the loop for the OSQP peer (`tests/peers/mpc_osqp.py`).
//!
//! For instruction-count profiling (`valgrind --tool=callgrind`, which does
//! not care about the machine's load), `CYBO_MPC_TICKS=<n>` shortens the
//! closed loop, `CYBO_MPC_TIME_LIMIT=<s>` raises the per-solve time limit
//! (valgrind is ~50× slower) and `CYBO_BENCH_STATS_ONLY=1` skips the
//! criterion part.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use criterion::{Criterion, criterion_group, criterion_main};
use cybo_execution::g1::G1Arm;
use cybo_execution::kinematics::{ArmKinematics, Side};
use cybo_execution::mpc::{BodyPoint, HalfSpace, MpcConfig, MpcStatus, MpcTarget, UpperBodyMpc};
use nalgebra::Vector3;
use std::io::Write;
use std::time::Instant;

const TICKS: usize = 1000;

fn ticks() -> usize {
    std::env::var("CYBO_MPC_TICKS").ok().and_then(|v| v.parse().ok()).filter(|&t| t > 0).unwrap_or(TICKS)
}

fn stats_only() -> bool {
    std::env::var_os("CYBO_BENCH_STATS_ONLY").is_some()
}

thread_local! {
    static ITERS: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn arm() -> Box<dyn ArmKinematics> {
    Box::new(G1Arm::new(Side::Right, false))
}

/// A slowly moving target in front of the right shoulder, above the table.
fn target(k: usize) -> MpcTarget {
    let t = k as f64 * 0.05;
    MpcTarget {
        position: Vector3::new(
            0.30 + 0.06 * (0.7 * t).sin(),
            -0.20 + 0.08 * (0.45 * t).sin(),
            0.02 + 0.06 * (0.9 * t).cos(),
        ),
        orientation: None,
    }
}

fn halfspaces() -> Vec<HalfSpace> {
    let table = -0.05;
    vec![
        HalfSpace { point: BodyPoint::Hand, normal: [0.0, 0.0, 1.0], offset: table + 0.02 },
        HalfSpace { point: BodyPoint::Elbow, normal: [0.0, 0.0, 1.0], offset: table + 0.05 },
        // a box to the robot's right: keep the hand left of y = -0.32
        HalfSpace { point: BodyPoint::Hand, normal: [0.0, 1.0, 0.0], offset: -0.32 },
        // keep the elbow out of the torso
        HalfSpace { point: BodyPoint::Elbow, normal: [0.0, -1.0, 0.0], offset: 0.08 },
    ]
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() as f64 - 1.0) * q).round() as usize;
    v[i]
}

struct Loop {
    arm: Box<dyn ArmKinematics>,
    mpc: UpperBodyMpc,
    q: Vec<f64>,
    u: Vec<f64>,
    k: usize,
    hs: Vec<HalfSpace>,
}

impl Loop {
    fn new() -> Self {
        let arm = arm();
        let mut cfg = MpcConfig::default();
        if let Some(t) = std::env::var("CYBO_MPC_TOL").ok().and_then(|v| v.parse().ok()) {
            cfg.tolerance = t;
        }
        // valgrind runs ~50x slower: give it room so no solve stops at the limit
        if let Some(t) = std::env::var("CYBO_MPC_TIME_LIMIT").ok().and_then(|v| v.parse().ok()) {
            cfg.time_limit = t;
        }
        let mpc = UpperBodyMpc::new(arm.as_ref(), cfg).unwrap();
        let q = arm.rest_posture();
        let u = vec![0.0; arm.dof()];
        Self { arm, mpc, q, u, k: 0, hs: halfspaces() }
    }
    fn tick(&mut self) -> (f64, f64, bool) {
        let t0 = Instant::now();
        let sol = self.mpc.solve(self.arm.as_ref(), &self.q, &self.u, &target(self.k), &self.hs).unwrap();
        let wall = t0.elapsed().as_secs_f64();
        self.q.clone_from(&sol.positions[0]);
        self.u.clone_from(&sol.velocities[0]);
        self.k += 1;
        ITERS.with(|v| v.borrow_mut().push(sol.iterations as f64));
        let solved = matches!(sol.status, MpcStatus::Solved | MpcStatus::AlmostSolved);
        if !solved && std::env::var_os("CYBO_MPC_VERBOSE").is_some() {
            eprintln!(
                "tick {} status {:?} iterations {} time {:.0} µs",
                self.k,
                sol.status,
                sol.iterations,
                sol.solve_time * 1e6
            );
        }
        (sol.solve_time, wall, solved)
    }
}

fn closed_loop_stats() {
    let ticks = ticks();
    let mut l = Loop::new();
    let dump_path = std::env::var_os("CYBO_MPC_DUMP");
    let mut dump = dump_path.as_ref().map(|p| std::io::BufWriter::new(std::fs::File::create(p).unwrap()));
    let mut solve = Vec::with_capacity(ticks);
    let mut wall = Vec::with_capacity(ticks);
    let mut errors = Vec::with_capacity(ticks);
    let mut not_solved = 0;
    for k in 0..ticks {
        let (s, w, solved) = l.tick();
        solve.push(s);
        wall.push(w);
        let err = (l.arm.fk(&l.q).translation.vector - target(k).position).norm();
        errors.push(err);
        let qp = l.mpc.last_qp();
        if let Some(f) = dump.as_mut() {
            if k == 0 {
                let (nx, m, meq) = l.mpc.dimensions();
                let (pc, pr, ac, ar) = l.mpc.pattern();
                let header = format!(
                    "{{\"n\":{nx},\"m\":{m},\"m_eq\":{meq},\"ticks\":{ticks},\"tolerance\":{},\"p_colptr\":{:?},\"p_rowval\":{:?},\"a_colptr\":{:?},\"a_rowval\":{:?},\"dof\":{},\"horizon\":{},\"dt\":{},\"x_first\":\"q1\"}}\n",
                    l.mpc.config().tolerance,
                    pc,
                    pr,
                    ac,
                    ar,
                    l.arm.dof(),
                    l.mpc.config().horizon,
                    l.mpc.config().dt
                );
                f.write_all(header.as_bytes()).unwrap();
            }
            let x = l.mpc.last_raw_solution().unwrap().to_vec();
            for v in qp.p.iter().chain(&qp.q).chain(&qp.a).chain(&qp.b).chain(&x).chain([&s]) {
                f.write_all(&v.to_le_bytes()).unwrap();
            }
        }
        if !solved {
            not_solved += 1;
        }
    }
    drop(dump);
    if let Some((kkt, l)) = l.mpc.kkt_nonzeros() {
        println!("kkt nonzeros {kkt}, factor nonzeros {l} (last solve)");
    }
    let st = l.mpc.stats();
    println!(
        "row screening: {} solves, {} of them re-solves, {} solvers built; {} of {} rows in the last solve",
        st.solves,
        st.resolves,
        st.builds,
        st.rows,
        l.mpc.dimensions().1
    );
    let med_s = quantile(&mut solve.clone(), 0.5);
    let p99_s = quantile(&mut solve.clone(), 0.99);
    let med_w = quantile(&mut wall.clone(), 0.5);
    let p99_w = quantile(&mut wall.clone(), 0.99);
    let med_e = quantile(&mut errors.clone(), 0.5);
    let mut iters = ITERS.with(|v| v.borrow().clone());
    let med_it = quantile(&mut iters, 0.5);
    let max_it = quantile(&mut iters, 1.0);
    println!(
        "mpc closed loop, {ticks} ticks, 7 DoF, N=20: clarabel solve median {:.1} µs, p99 {:.1} µs; whole tick median {:.1} µs, p99 {:.1} µs; median tracking error {:.2} mm; iterations median {med_it} max {max_it}; unsolved {not_solved}",
        med_s * 1e6,
        p99_s * 1e6,
        med_w * 1e6,
        p99_w * 1e6,
        med_e * 1e3
    );
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/cybo-bench");
    std::fs::create_dir_all(&dir).unwrap();
    let json = format!(
        "{{\"ticks\":{ticks},\"solve_median_s\":{med_s},\"solve_p99_s\":{p99_s},\"tick_median_s\":{med_w},\"tick_p99_s\":{p99_w},\"median_error_m\":{med_e}}}\n"
    );
    std::fs::write(dir.join("mpc.json"), json).unwrap();
}

fn bench(c: &mut Criterion) {
    closed_loop_stats();
    if stats_only() {
        return;
    }
    let mut l = Loop::new();
    c.bench_function("mpc_closed_loop_tick_7dof_n20", |b| {
        b.iter(|| {
            if l.k >= TICKS {
                l = Loop::new();
            }
            l.tick()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
