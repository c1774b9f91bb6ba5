//! Diagnostic: lifts each entity's true mask in a scene's first frame and
//! prints the lifted box beside the true one.
//!
//! `cargo run --release -p cybo-cli --example lift_diag -- SCENE SEED WALK_S PITCH`
//! (the body first walks forward at 0.4 m/s for WALK_S seconds with the head
//! at PITCH rad).
use cybo_grounding::frame::{Intrinsics, RayTable, U16Image};
use cybo_grounding::lift::{LiftParams, LiftScratch, lift};
use cybo_grounding::mask::Mask;

/// `c (x,y,z) min (x,y,z) max (x,y,z)`.
fn boxed(c: &[f64], b: &cybo_geom::Aabb) -> String {
    let v = |v: &[f64]| format!("({:.3},{:.3},{:.3})", v[0], v[1], v[2]);
    format!("c {} min {} max {}", v(c), v(b.min.as_slice()), v(b.max.as_slice()))
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let scene = args.next().unwrap_or_else(|| "tidy-desk".into());
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let walk: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let pitch: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0.6);
    let mut sim = cybo_sim::Sim::builtin(&scene, seed)?;
    let mut cmd = cybo_sim::BodyCommand::stand();
    cmd.camera_pitch = Some(pitch);
    cmd.base = Some(cybo_sim::BaseCommand { vx: 0.4, vy: 0.0, wz: 0.0, gait_id: 0 });
    let mut t = 0.0;
    while t < walk {
        sim.step(&cmd, 0.01)?;
        t += 0.01;
    }
    cmd.base = None;
    for _ in 0..100 {
        sim.step(&cmd, 0.01)?;
    }
    println!("base {:?} pitch {}", sim.base_pose().translation.vector.as_slice(), sim.robot_state().camera_pitch);
    let obs = sim.observe();
    let k = obs.camera.intrinsics;
    let k = Intrinsics { width: k.width, height: k.height, fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy };
    let rays = RayTable::new(&k);
    let depth = U16Image { width: obs.frame.width, height: obs.frame.height, data: obs.frame.depth.clone().into() };
    let p = LiftParams::default();
    let mut s = LiftScratch::default();
    for t in sim.ground_truth() {
        let ids = &obs.frame.ids;
        let w = obs.frame.width;
        let mask = Mask::from_fn(w, obs.frame.height, (0, 0, w, obs.frame.height), |u, v| {
            ids[(v * w + u) as usize] == t.instance
        });
        match lift(&depth, &rays, &obs.camera.pose, &mask, 1.0, &p, &mut s) {
            Ok(l) => {
                println!("{:10} true {}", t.id, boxed(t.aabb.center().as_slice(), &t.aabb));
                println!("{:10} lift {} n {}", "", boxed(l.centroid.as_slice(), &l.aabb), l.support_points);
            }
            Err(e) => println!("{:10} {e}", t.id),
        }
    }
    // The same frame through the noisy simulated segmenter, at a few stamps
    // (each stamp draws its own mask noise).
    let ids = U16Image { width: obs.frame.width, height: obs.frame.height, data: obs.frame.ids.clone().into() };
    let labels: Vec<cybo_grounding::frame::Label> = obs
        .labels
        .iter()
        .map(|l| cybo_grounding::frame::Label {
            id: l.instance,
            category: l.category.clone(),
            phrases: l.phrases.clone(),
        })
        .collect();
    let seg = cybo_grounding::segment::SimSegmenter::new(cybo_grounding::segment::SimNoise::default(), 0.3);
    for l in &labels {
        let Some(phrase) = l.phrases.first() else { continue };
        for stamp in 0..4i64 {
            let phrases = [phrase.clone()];
            let input = cybo_grounding::segment::SegmentInput {
                size: (ids.width, ids.height),
                image: None,
                phrases: &phrases,
                score_threshold: 0.0,
                instance_ids: Some(&ids),
                labels: &labels,
                stamp_nanos: stamp * 100_000_000,
                depth: Some(&depth),
            };
            for c in seg.segment_sync(&input)?.remove(0).candidates {
                match lift(&depth, &rays, &obs.camera.pose, &c.mask, c.score, &p, &mut s) {
                    Ok(l) => println!(
                        "{:10} noisy {} n {} cut {}",
                        phrase,
                        boxed(l.centroid.as_slice(), &l.aabb),
                        l.support_points,
                        l.truncated
                    ),
                    Err(e) => println!("{phrase:10} noisy {e}"),
                }
            }
        }
    }
    Ok(())
}
