//! Writes the synthetic frames of the lift benchmark for the Open3D peer
//! (`tests/peers/open3d_lift.py`) and times our lift on them.
//!
//! `cargo run --release -p cybo-grounding --example lift_peer -- OUT_DIR [ITERATIONS]`
//! writes per case `<case>.depth` (u16 LE, mm), `<case>.mask` (u8, 0/1, the
//! segmentation mask before erosion) and `<case>.json` (intrinsics, camera
//! pose, truth, our estimate and our median time).

#[path = "../tests/support/raycast.rs"]
mod raycast;

use std::time::Instant;

use cybo_grounding::frame::{Intrinsics, RayTable, U16Image};
use cybo_grounding::lift::{LiftParams, LiftScratch, lift};
use cybo_grounding::mask::Mask;
use raycast::{CX, CY, FX, FY, H, Noise, Object, W};

fn v3(v: &nalgebra::Vector3<f64>) -> String {
    format!("[{:.6}, {:.6}, {:.6}]", v.x, v.y, v.z)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let out =
        std::path::PathBuf::from(args.next().ok_or_else(|| anyhow::anyhow!("usage: lift_peer OUT_DIR [ITERATIONS]"))?);
    let iters: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(200);
    std::fs::create_dir_all(&out)?;
    let cases = [
        (
            "box_0.8m_noiseless",
            Object::boxed(2, "box", &["box"], [200, 30, 30], [0.75, 0.0, 0.85], [0.06, 0.06, 0.10]),
            Noise::NONE,
        ),
        (
            "box_0.8m_d435",
            Object::boxed(2, "box", &["box"], [200, 30, 30], [0.75, 0.0, 0.85], [0.06, 0.06, 0.10]),
            Noise::d435(1),
        ),
        (
            "cup_1.1m_d435",
            Object::cylinder(2, "cup", &["cup"], [30, 60, 200], [1.0, 0.0, 0.80], 0.04, 0.05),
            Noise::d435(2),
        ),
        (
            "bottle_1.5m_d435",
            Object::cylinder(2, "bottle", &["bottle"], [30, 160, 60], [1.4, 0.0, 0.85], 0.035, 0.1),
            Noise::d435(3),
        ),
    ];
    let rays = RayTable::new(&Intrinsics { width: W, height: H, fx: FX, fy: FY, cx: CX, cy: CY });
    let params = LiftParams::default();
    for (name, obj, noise) in cases {
        let (truth_c, truth_d) = obj.truth();
        let target = [truth_c.x, truth_c.y, 0.75];
        let scene = vec![raycast::table(1), obj];
        let pose = raycast::head(target);
        let r = raycast::render(&scene, &pose, noise);
        let mask = Mask::from_fn(W, H, (0, 0, W, H), |u, v| r.ids[(v * W + u) as usize] == 2);
        let mask_bytes: Vec<u8> = r.ids.iter().map(|&i| u8::from(i == 2)).collect();
        let depth_bytes: Vec<u8> = r.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        let depth = U16Image { width: W, height: H, data: r.depth.into() };
        let mut scratch = LiftScratch::default();
        let mut times = Vec::with_capacity(iters);
        let mut last = None;
        for _ in 0..iters.max(1) {
            let t = Instant::now();
            let l = lift(&depth, &rays, &pose, &mask, 0.9, &params, &mut scratch);
            times.push(t.elapsed().as_secs_f64() * 1e6);
            last = Some(l);
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        let l = last.ok_or_else(|| anyhow::anyhow!("no lift"))?.map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        let m = pose.to_homogeneous();
        let rows: Vec<String> = (0..4)
            .map(|i| format!("[{:.9}, {:.9}, {:.9}, {:.9}]", m[(i, 0)], m[(i, 1)], m[(i, 2)], m[(i, 3)]))
            .collect();
        let json = format!(
            "{{\n  \"name\": \"{name}\",\n  \"width\": {W}, \"height\": {H}, \"fx\": {FX}, \"fy\": {FY}, \"cx\": {CX}, \"cy\": {CY},\n  \
             \"camera_to_world\": [{}],\n  \"erode_px\": {},\n  \"mask_pixels\": {},\n  \"truth_center\": {}, \"truth_dims\": {},\n  \
             \"ours_center\": {}, \"ours_dims\": {}, \"ours_median_us\": {median:.2}, \"ours_points\": {}\n}}\n",
            rows.join(", "),
            params.erode_px,
            mask.area(),
            v3(&truth_c),
            v3(&truth_d),
            v3(&l.centroid),
            v3(&l.aabb.dims()),
            l.support_points,
        );
        std::fs::write(out.join(format!("{name}.depth")), depth_bytes)?;
        std::fs::write(out.join(format!("{name}.mask")), mask_bytes)?;
        std::fs::write(out.join(format!("{name}.json")), json)?;
        println!("{name}: {} mask px, ours {median:.1} us median over {iters}", mask.area());
    }
    Ok(())
}
