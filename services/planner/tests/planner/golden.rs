//! The golden corpus: every instruction of `tests/golden/corpus.toml`
//! compiled by the rule planner must equal its reviewed snapshot in
//! `tests/golden/plans/<name>.json` and pass validation. `CYBO_BLESS=1`
//! rewrites the snapshots (review the diff before committing).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cybo_model::{Action, SubtaskType};
use cybo_planner::{Scene, rules};
use cybo_proto::v1 as pb;
use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Corpus {
    scenes: BTreeMap<String, SceneDef>,
    case: Vec<Case>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneDef {
    entities: Vec<EntityDef>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EntityDef {
    r#ref: String,
    category: String,
    #[serde(default)]
    phrases: Vec<String>,
    support: Option<String>,
    #[serde(default)]
    container: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Case {
    name: String,
    scene: String,
    instruction: String,
}

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn summary(def: &SceneDef) -> pb::SceneSummary {
    pb::SceneSummary {
        entities: def
            .entities
            .iter()
            .map(|e| pb::SceneEntity {
                r#ref: e.r#ref.clone(),
                category: e.category.clone(),
                phrases: e.phrases.clone(),
                support: e.support.clone(),
                container: e.container,
                size: None,
            })
            .collect(),
    }
}

fn corpus() -> anyhow::Result<Corpus> {
    let text = std::fs::read_to_string(dir().join("corpus.toml"))?;
    Ok(toml::from_str(&text)?)
}

/// The scene summary named `name` in the corpus.
pub(crate) fn scene(name: &str) -> anyhow::Result<pb::SceneSummary> {
    let c = corpus()?;
    let def = c.scenes.get(name).ok_or_else(|| anyhow::anyhow!("no scene {name}"))?;
    Ok(summary(def))
}

#[test]
fn golden_corpus_matches_the_reviewed_snapshots() -> anyhow::Result<()> {
    let c = corpus()?;
    anyhow::ensure!(c.case.len() >= 40, "the corpus needs at least 40 instructions, has {}", c.case.len());
    let bless = std::env::var("CYBO_BLESS").is_ok_and(|v| v == "1");
    let mut failures = Vec::new();
    let mut names = std::collections::BTreeSet::new();
    for case in &c.case {
        anyhow::ensure!(names.insert(case.name.clone()), "duplicate case {}", case.name);
        let def = c.scenes.get(&case.scene).ok_or_else(|| anyhow::anyhow!("{}: no scene {}", case.name, case.scene))?;
        let scene = Scene::from(&summary(def));
        let plan = match rules::compile(&case.instruction, &scene, "") {
            Ok(p) => p,
            Err(e) => {
                failures.push(format!("{}: {e}", case.name));
                continue;
            }
        };
        let json = format!("{}\n", plan.to_json_pretty());
        // The snapshot parses and validates on its own.
        cybo_model::parse_plan_json(&json).map_err(|e| anyhow::anyhow!("{}: {e}", case.name))?;
        check_shape(&case.name, &plan)?;
        let path = dir().join("plans").join(format!("{}.json", case.name));
        if bless {
            std::fs::write(&path, &json)?;
            continue;
        }
        match std::fs::read_to_string(&path) {
            Ok(expected) if expected == json => {}
            Ok(expected) => {
                failures.push(format!("{}: differs from {}\n{}", case.name, path.display(), diff(&expected, &json)))
            }
            Err(e) => {
                failures.push(format!("{}: no snapshot {} ({e}); run with CYBO_BLESS=1", case.name, path.display()))
            }
        }
    }
    if !bless {
        // No stale snapshots.
        for entry in std::fs::read_dir(dir().join("plans"))? {
            let name = entry?.file_name().to_string_lossy().trim_end_matches(".json").to_owned();
            if !names.contains(&name) {
                failures.push(format!("snapshot {name}.json has no case"));
            }
        }
    }
    anyhow::ensure!(failures.is_empty(), "{} golden failures:\n{}", failures.len(), failures.join("\n"));
    Ok(())
}

fn diff(expected: &str, actual: &str) -> String {
    let (e, a): (Vec<&str>, Vec<&str>) = (expected.lines().collect(), actual.lines().collect());
    for i in 0..e.len().max(a.len()) {
        let (x, y) = (e.get(i).copied().unwrap_or(""), a.get(i).copied().unwrap_or(""));
        if x != y {
            return format!("  line {}: expected {x:?}\n  line {}: actual   {y:?}", i + 1, i + 1);
        }
    }
    String::new()
}

/// Structural rules every rule plan keeps.
fn check_shape(name: &str, plan: &cybo_model::Plan) -> anyhow::Result<()> {
    let first_manip = plan.subtasks.iter().position(|s| s.kind == SubtaskType::Manipulation);
    if let Some(i) = first_manip {
        anyhow::ensure!(
            plan.subtasks[..i].iter().any(|s| s.kind == SubtaskType::Locomotion),
            "{name}: manipulation before any locomotion"
        );
    }
    for s in &plan.subtasks {
        anyhow::ensure!(!s.success_conditions.is_empty(), "{name}: subtask {} has no success condition", s.subtask_id);
        anyhow::ensure!(!s.preconditions.is_empty(), "{name}: subtask {} has no precondition", s.subtask_id);
        anyhow::ensure!(!s.failure_handlers.is_empty(), "{name}: subtask {} has no failure handler", s.subtask_id);
        anyhow::ensure!(s.timeout_sec > 0.0 && s.max_retry >= 1, "{name}: subtask {} budget", s.subtask_id);
        if s.manipulation.action == Some(Action::Place) || s.manipulation.action == Some(Action::Handover) {
            anyhow::ensure!(s.destination.is_some(), "{name}: subtask {} has no destination", s.subtask_id);
        }
    }
    Ok(())
}

#[test]
fn instructions_outside_the_grammar_are_errors_listing_what_is_supported() -> anyhow::Result<()> {
    let kitchen = Scene::from(&scene("kitchen")?);
    for text in [
        "dance the tango",
        "what time is it?",
        "I'm in a bad mood",
        "",
        "put the cup",
        "pick up the table",
        "bring me the person",
    ] {
        match rules::compile(text, &kitchen, "") {
            Err(e @ rules::RulesError::Unsupported { .. }) => {
                let m = e.to_string();
                anyhow::ensure!(m.contains("It supports") && m.contains("tidy"), "{text:?}: {m}");
            }
            other => anyhow::bail!("{text:?}: expected Unsupported, got {other:?}"),
        }
    }
    Ok(())
}

#[test]
fn understood_but_unexpandable_instructions_name_what_the_scene_lacks() -> anyhow::Result<()> {
    let empty = Scene::default();
    for (text, needle) in [
        ("tidy up the desk", "no desk is known"),
        ("sort the objects into the containers by category", "no containers"),
    ] {
        match rules::compile(text, &empty, "") {
            Err(e @ rules::RulesError::Scene { .. }) => {
                anyhow::ensure!(e.to_string().contains(needle), "{text:?}: {e}");
            }
            other => anyhow::bail!("{text:?}: expected Scene, got {other:?}"),
        }
    }
    // A container for every category, or an error naming the object.
    let mut s = scene("tabletop_sorting")?;
    s.entities.push(pb::SceneEntity {
        r#ref: "pen_1".into(),
        category: "pen".into(),
        phrases: vec!["pen".into()],
        support: Some("table_1".into()),
        container: false,
        size: None,
    });
    let err = rules::compile("sort the objects by category", &Scene::from(&s), "").err().map(|e| e.to_string());
    anyhow::ensure!(err.as_deref().is_some_and(|e| e.contains("pen_1")), "{err:?}");
    Ok(())
}

#[test]
fn task_ids_are_given_or_derived() -> anyhow::Result<()> {
    let s = Scene::from(&scene("fetch_bottle")?);
    assert_eq!(rules::compile("fetch the bottle", &s, "abc")?.task_id, "abc");
    assert_eq!(rules::compile("fetch the bottle", &s, "")?.task_id, rules::task_id_for("fetch the bottle"));
    Ok(())
}
