//! Criterion benches: rendering a 640×480 RGB-D + ids frame, and 10 ms of
//! simulated time of a task scene (with the body walking and an arm moving).
//!
//! Run: `cargo bench -p cybo-sim --bench sim`.

use criterion::{Criterion, criterion_group, criterion_main};
use cybo_sim::{BaseCommand, BodyCommand, JointTarget, Sim};
use std::hint::black_box;

fn bench_render(c: &mut Criterion) {
    for scene in ["tidy-desk", "bring-me-a-drink"] {
        let Ok(mut sim) = Sim::builtin(scene, 1) else { return };
        c.bench_function(&format!("render_640x480_rgbd_ids/{scene}"), |b| {
            b.iter(|| black_box(sim.render().depth.len()))
        });
    }
}

fn bench_step(c: &mut Criterion) {
    let Ok(mut sim) = Sim::builtin("tidy-desk", 1) else { return };
    // Let things settle, then walk in place-ish and swing an arm.
    for _ in 0..20 {
        let _ = sim.step(&BodyCommand::stand(), 0.05);
    }
    let mut k = 0u64;
    c.bench_function("step_10ms_sim_time/tidy-desk", |b| {
        b.iter(|| {
            k += 1;
            let s = if (k / 200).is_multiple_of(2) { 1.0 } else { -1.0 };
            let cmd = BodyCommand {
                base: Some(BaseCommand { vx: 0.0, vy: 0.0, wz: 0.3 * s, gait_id: if s > 0.0 { 10 } else { 11 } }),
                joint_targets: vec![
                    JointTarget { index: 15, position: -0.6 * s },
                    JointTarget { index: 18, position: 0.8 },
                ],
                ..Default::default()
            };
            black_box(sim.step(&cmd, 0.010).is_ok())
        })
    });
}

/// 10 ms steps while objects are in motion: every 0.5 s of sim time the
/// three clutter objects are dropped again from 20 cm above the desk.
fn bench_step_dynamic(c: &mut Criterion) {
    let Ok(mut sim) = Sim::builtin("tidy-desk", 1) else { return };
    let start: Vec<_> = sim
        .ground_truth()
        .into_iter()
        .filter(|e| ["cup_1", "bottle_1", "can_1"].contains(&e.id.as_str()))
        .map(|e| (e.id, e.pose))
        .collect();
    let mut k = 0u64;
    c.bench_function("step_10ms_sim_time/tidy-desk-objects-falling", |b| {
        b.iter(|| {
            if k.is_multiple_of(50) {
                for (id, pose) in &start {
                    let mut p = *pose;
                    p.translation.z += 0.2;
                    let _ = sim.set_entity_pose(id, p);
                }
            }
            k += 1;
            black_box(sim.step(&BodyCommand::stand(), 0.010).is_ok())
        })
    });
}

criterion_group!(benches, bench_render, bench_step, bench_step_dynamic);
criterion_main!(benches);
