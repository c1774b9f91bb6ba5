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

criterion_group!(benches, bench_render, bench_step);
criterion_main!(benches);
