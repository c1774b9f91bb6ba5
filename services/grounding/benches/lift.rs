//! The lift hot path: one entity from a 640×480 frame (after segmentation),
//! budget ≤ 1 ms on one core. `cargo bench -p cybo-grounding --bench lift`.

#[path = "../tests/support/raycast.rs"]
mod raycast;

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use cybo_grounding::frame::{Intrinsics, RayTable, U16Image};
use cybo_grounding::lift::{LiftParams, LiftScratch, lift};
use cybo_grounding::mask::Mask;
use raycast::{CX, CY, FX, FY, H, Noise, Object, W};

fn bench(c: &mut Criterion) {
    // a 12×12×20 cm box 0.8 m away fills ≈ 25k pixels; a cup at 1.1 m ≈ 4k
    let cases = [
        ("box_0.8m", Object::boxed(2, "box", &["box"], [200, 30, 30], [0.75, 0.0, 0.85], [0.06, 0.06, 0.10])),
        ("cup_1.1m", Object::cylinder(2, "cup", &["cup"], [30, 60, 200], [1.0, 0.0, 0.80], 0.04, 0.05)),
    ];
    let rays = RayTable::new(&Intrinsics { width: W, height: H, fx: FX, fy: FY, cx: CX, cy: CY });
    let params = LiftParams::default();
    for (name, obj) in cases {
        let scene = vec![raycast::table(1), obj];
        let pose = raycast::head([1.0, 0.0, 0.75]);
        let r = raycast::render(&scene, &pose, Noise::d435(1));
        let mask = Mask::from_fn(W, H, (0, 0, W, H), |u, v| r.ids[(v * W + u) as usize] == 2);
        let depth = U16Image { width: W, height: H, data: r.depth };
        let mut scratch = LiftScratch::default();
        eprintln!("{name}: {} mask pixels", mask.area());
        c.bench_function(&format!("lift_640x480_{name}"), |b| {
            b.iter(|| lift(black_box(&depth), &rays, &pose, black_box(&mask), 0.9, &params, &mut scratch))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
