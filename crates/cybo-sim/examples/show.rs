//! Render a scene's first frame as RGB | depth | ids side by side:
//! `cargo run -p cybo-sim --example show -- tidy-desk 1 out.png [pitch]`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let scene = args.next().unwrap_or_else(|| "tidy-desk".into());
    let seed: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(0);
    let out = args.next().unwrap_or_else(|| format!("{scene}-{seed}.png"));
    let mut sim = cybo_sim::Sim::builtin(&scene, seed)?;
    // Optional 4th argument: camera pitch (rad), reached before the frame.
    if let Some(p) = args.next().and_then(|s| s.parse::<f64>().ok()) {
        let cmd = cybo_sim::BodyCommand { camera_pitch: Some(p), ..Default::default() };
        sim.step(&cmd, 1.0)?;
    }
    let obs = sim.observe();
    cybo_sim::image::write_frame_png(&obs.frame, std::path::Path::new(&out))?;
    println!("{out}: {} — {}", scene, sim.instruction());
    Ok(())
}
