//! The lift hot path: one entity from a 640×480 frame (after segmentation),
//! budget ≤ 1 ms on one core; and the sim segmenter on a tabletop frame of
//! ten instances (the table ≈ 60 % of the image) asked ten phrases.
//! And a whole grounding tick's segmentation and lifting (`tick_`): the sim
//! segmenter asked the phrases of a scene, then every candidate lifted, on
//! the tabletop above and on a desk seen from farther (≈ 70k pixels) with
//! small things on it.
//! `cargo bench -p cybo-grounding --bench lift` (`-- segment` for the
//! segmenter alone, `-- mask_` for the mask morphology, `-- tick_` for the
//! ticks).

#[path = "../tests/support/raycast.rs"]
mod raycast;

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use cybo_grounding::frame::{Intrinsics, Label, RayTable, U16Image};
use cybo_grounding::lift::{LiftParams, LiftScratch, lift};
use cybo_grounding::mask::Mask;
use cybo_grounding::segment::{SegmentInput, SimNoise, SimSegmenter};
use raycast::{CX, CY, FX, FY, H, Noise, Object, W};

fn bench(c: &mut Criterion) {
    // a 12×12×20 cm box 0.8 m away fills ≈ 15k pixels; a cup at 1.1 m ≈ 3k;
    // the table ≈ 225k, the biggest mask an episode lifts
    let cases = [
        ("box_0.8m", 2, Object::boxed(2, "box", &["box"], [200, 30, 30], [0.75, 0.0, 0.85], [0.06, 0.06, 0.10])),
        ("cup_1.1m", 2, Object::cylinder(2, "cup", &["cup"], [30, 60, 200], [1.0, 0.0, 0.80], 0.04, 0.05)),
        ("table", 1, Object::cylinder(2, "cup", &["cup"], [30, 60, 200], [1.0, 0.0, 0.80], 0.04, 0.05)),
    ];
    let rays = RayTable::new(&Intrinsics { width: W, height: H, fx: FX, fy: FY, cx: CX, cy: CY });
    let params = LiftParams::default();
    for (name, id, obj) in cases {
        let scene = vec![raycast::table(1), obj];
        let pose = raycast::head([1.0, 0.0, 0.75]);
        let r = raycast::render(&scene, &pose, Noise::d435(1));
        let mask = Mask::from_fn(W, H, (0, 0, W, H), |u, v| r.ids[(v * W + u) as usize] == id);
        let depth = U16Image { width: W, height: H, data: r.depth.into() };
        let mut scratch = LiftScratch::default();
        eprintln!("{name}: {} mask pixels", mask.area());
        c.bench_function(&format!("lift_640x480_{name}"), |b| {
            b.iter(|| lift(black_box(&depth), &rays, &pose, black_box(&mask), 0.9, &params, &mut scratch))
        });
    }
}

/// Ten instances on and around the table, seen from the head camera.
fn tabletop() -> Vec<Object> {
    vec![
        raycast::table(1),
        Object::cylinder(2, "cup", &["red cup", "cup"], [200, 30, 30], [0.95, -0.15, 0.80], 0.04, 0.05),
        Object::cylinder(3, "cup", &["blue cup"], [30, 60, 200], [1.05, 0.10, 0.80], 0.04, 0.05),
        Object::cylinder(4, "mug", &["mug"], [240, 240, 240], [0.90, 0.25, 0.80], 0.045, 0.05),
        Object::cylinder(5, "bottle", &["water bottle", "bottle"], [40, 120, 220], [1.20, -0.30, 0.87], 0.035, 0.12),
        Object::cylinder(6, "can", &["soda can", "can"], [220, 20, 20], [1.10, -0.05, 0.81], 0.033, 0.06),
        Object::cylinder(7, "bowl", &["bowl"], [230, 200, 150], [1.25, 0.30, 0.78], 0.08, 0.03),
        Object::boxed(8, "tray", &["tray"], [60, 60, 60], [1.35, 0.0, 0.76], [0.18, 0.12, 0.01]),
        Object::boxed(9, "basket", &["basket"], [150, 100, 40], [1.40, -0.45, 0.83], [0.12, 0.10, 0.08]),
        Object::boxed(10, "box", &["cardboard box", "box"], [180, 140, 90], [0.85, 0.45, 0.82], [0.06, 0.06, 0.07]),
    ]
}

/// The simulated segmenter's input for one frame (instance ids, labels and
/// depth of a rendered view).
fn sim_input<'a>(
    phrases: &'a [String],
    ids: &'a U16Image,
    labels: &'a [Label],
    depth: &'a U16Image,
    stamp_nanos: i64,
) -> SegmentInput<'a> {
    SegmentInput {
        size: (W, H),
        image: None,
        phrases,
        score_threshold: 0.0,
        instance_ids: Some(black_box(ids)),
        labels,
        stamp_nanos,
        depth: Some(depth),
    }
}

fn bench_segment(c: &mut Criterion) {
    let scene = tabletop();
    let pose = raycast::head([1.0, 0.0, 0.75]);
    let r = raycast::render(&scene, &pose, Noise::d435(1));
    let ids = U16Image { width: W, height: H, data: r.ids.into() };
    let depth = U16Image { width: W, height: H, data: r.depth.into() };
    let labels: Vec<Label> =
        scene.iter().map(|o| Label { id: o.id, category: o.category.clone(), phrases: o.phrases.clone() }).collect();
    let table_px = ids.data.iter().filter(|&&i| i == 1).count();
    eprintln!("tabletop: table {table_px} of {} pixels", W * H);
    let phrases: Vec<String> = ["desk", "red cup", "blue cup", "mug", "bottle", "can", "bowl", "tray", "basket", "box"]
        .map(String::from)
        .into();
    let seg = SimSegmenter::new(SimNoise::default(), 0.3);
    let mut stamp = 0i64;
    c.bench_function("segment_sync_640x480_10x10", |b| {
        b.iter(|| {
            stamp += 33_000_000; // a fresh noise draw each frame, as in an episode
            seg.segment_sync(&sim_input(&phrases, &ids, &labels, &depth, stamp))
        })
    });
    let table = Mask::from_fn(W, H, (0, 0, W, H), |u, v| ids.data[(v * W + u) as usize] == 1);
    c.bench_function("mask_table_dilated_1", |b| b.iter(|| black_box(&table).dilated(1)));
    c.bench_function("mask_table_eroded_2", |b| b.iter(|| black_box(&table).eroded(2)));
    c.bench_function("mask_table_jittered_boundary", |b| {
        let mut n = 0u32;
        b.iter(|| {
            black_box(&table).jittered_boundary(|| {
                n = n.wrapping_add(1);
                n.is_multiple_of(7)
            })
        })
    });
}

/// A desk 2 m ahead (top at 0.75 m) with small things on it, and a box
/// beside it, seen from the head camera.
fn desk() -> Vec<Object> {
    vec![
        Object::boxed(1, "desk", &["desk", "table"], [150, 110, 70], [2.1, 0.0, 0.375], [0.4, 0.7, 0.375]),
        Object::cylinder(2, "cup", &["red cup", "cup"], [200, 30, 30], [1.9, -0.2, 0.80], 0.04, 0.05),
        Object::cylinder(3, "mug", &["mug"], [240, 240, 240], [2.0, 0.25, 0.80], 0.045, 0.05),
        Object::cylinder(4, "bottle", &["water bottle", "bottle"], [40, 120, 220], [2.2, -0.4, 0.87], 0.035, 0.12),
        Object::boxed(5, "book", &["book"], [90, 30, 120], [2.15, 0.05, 0.765], [0.10, 0.14, 0.015]),
        Object::boxed(6, "tray", &["tray"], [60, 60, 60], [2.3, 0.45, 0.76], [0.18, 0.12, 0.01]),
        Object::boxed(7, "basket", &["basket"], [150, 100, 40], [1.6, -0.9, 0.15], [0.15, 0.12, 0.15]),
    ]
}

fn bench_tick(c: &mut Criterion) {
    let rays = RayTable::new(&Intrinsics { width: W, height: H, fx: FX, fy: FY, cx: CX, cy: CY });
    let params = LiftParams::default();
    let tabletop_phrases = ["desk", "red cup", "blue cup", "mug", "bottle", "can", "bowl", "tray", "basket", "box"];
    let desk_phrases = ["desk", "red cup", "mug", "bottle", "book", "tray", "basket"];
    let cases = [
        ("tabletop", tabletop(), raycast::head([1.0, 0.0, 0.75]), &tabletop_phrases[..]),
        ("desk", desk(), raycast::head([2.0, 0.0, 0.6]), &desk_phrases[..]),
    ];
    for (name, scene, pose, phrases) in cases {
        let r = raycast::render(&scene, &pose, Noise::d435(1));
        let ids = U16Image { width: W, height: H, data: r.ids.into() };
        let depth = U16Image { width: W, height: H, data: r.depth.into() };
        let labels: Vec<Label> = scene
            .iter()
            .map(|o| Label { id: o.id, category: o.category.clone(), phrases: o.phrases.clone() })
            .collect();
        let areas: Vec<usize> = scene.iter().map(|o| ids.data.iter().filter(|&&i| i == o.id).count()).collect();
        eprintln!("tick {name}: instance areas {areas:?}");
        let phrases: Vec<String> = phrases.iter().map(|s| (*s).to_owned()).collect();
        let seg = SimSegmenter::new(SimNoise::default(), 0.3);
        let mut scratch = LiftScratch::default();
        let mut stamp = 0i64;
        c.bench_function(&format!("tick_640x480_{name}_segment_lift"), |b| {
            b.iter(|| {
                stamp += 33_000_000;
                let input = sim_input(&phrases, &ids, &labels, &depth, stamp);
                let mut lifted = 0usize;
                for pc in seg.segment_sync(&input).into_iter().flatten() {
                    for cand in &pc.candidates {
                        let l = lift(black_box(&depth), &rays, &pose, &cand.mask, cand.score, &params, &mut scratch);
                        lifted += usize::from(l.is_ok());
                    }
                }
                lifted
            })
        });
    }
}

criterion_group!(benches, bench, bench_segment, bench_tick);
criterion_main!(benches);
