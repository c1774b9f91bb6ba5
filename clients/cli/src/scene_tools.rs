//! `cybo plan` and `cybo sim show`: the planner and the simulated scenes
//! from the command line.

use std::path::Path;

use cybo_proto::v1 as pb;
use cybo_sim::{EntityKind, Sim};

/// Loads a scene by built-in name or from a TOML file path.
pub fn load_scene(scene: &str) -> anyhow::Result<cybo_sim::SceneSpec> {
    let path = Path::new(scene);
    if scene.ends_with(".toml") || path.exists() {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read {scene}: {e}"))?;
        Ok(cybo_sim::SceneSpec::from_toml(&text, scene)?)
    } else {
        Ok(cybo_sim::builtin_scene(scene)?)
    }
}

/// What a complete survey of the scene would report to the planner: every
/// piece of furniture, container, object and person, with what it rests on
/// (judged from the true boxes with the BDDL ontop test). This is the
/// scene's full content, for `cybo plan --scene`; during a task the agent
/// builds the summary from what it actually perceives.
pub fn scene_summary(spec: &cybo_sim::SceneSpec, seed: u64) -> anyhow::Result<pb::SceneSummary> {
    let sim = Sim::new(spec, seed)?;
    let truth = sim.ground_truth();
    let layout = sim.layout();
    let mut entities = Vec::new();
    for (info, _) in &layout.entities {
        let container = matches!(info.kind, EntityKind::Container { .. });
        if matches!(info.kind, EntityKind::Floor | EntityKind::Wall) {
            continue;
        }
        let Some(me) = truth.iter().find(|t| t.id == info.id) else {
            continue;
        };
        let support = truth
            .iter()
            .filter(|t| t.id != info.id && matches!(t.kind, EntityKind::Furniture | EntityKind::Container { .. }))
            .filter(|t| cybo_geom::supported_by(&me.aabb, &t.aabb, 0.03))
            .map(|t| t.id.clone())
            .next();
        entities.push(pb::SceneEntity {
            r#ref: info.id.clone(),
            category: info.category.clone(),
            phrases: info.phrases.clone(),
            support,
            container,
            size: Some({
                let d = me.aabb.dims();
                pb::Vec3 { x: d.x, y: d.y, z: d.z }
            }),
        });
    }
    Ok(pb::SceneSummary { entities })
}

/// Renders the scene's first frame (RGB | depth | ids) to a PNG.
pub fn sim_show(spec: &cybo_sim::SceneSpec, seed: u64, out: &Path) -> anyhow::Result<String> {
    let mut sim = Sim::new(spec, seed)?;
    let obs = sim.observe();
    cybo_sim::image::write_frame_png(&obs.frame, out)?;
    let labels: Vec<String> = obs.labels.iter().map(|l| format!("{}={}", l.instance, l.entity)).collect();
    Ok(format!(
        "{}: {}x{} RGB | depth | instance ids -> {} (seed {seed}; ids: {})",
        spec.scene.name,
        obs.frame.width,
        obs.frame.height,
        out.display(),
        labels.join(", ")
    ))
}
