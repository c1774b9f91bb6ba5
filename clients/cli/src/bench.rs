//! `cybo bench`: the paper's task suite × seeds × variants on the simulated
//! body, in parallel across cores (one full in-process service stack per
//! worker: each worker is one robot), with success judged by the simulator's
//! ground truth, printed beside the paper's tables and written as JSON per
//! episode.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use cybo_agent::episode::EpisodeOptions;
use cybo_runtime::Config;
use serde::Serialize;
use tokio::sync::Mutex;

use crate::run::{Printer, endpoints, ephemeral, run_task};

/// An ablation variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The full system.
    Full,
    /// W/O supervisor: subtasks end when execution says so; no recovery.
    NoSupervisor,
    /// Stable frames forced to 1.
    StableFrames1,
    /// No replanning.
    NoReplan,
}

impl Variant {
    pub const ALL: [Variant; 4] = [Variant::Full, Variant::NoSupervisor, Variant::StableFrames1, Variant::NoReplan];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Full => "full",
            Variant::NoSupervisor => "no-supervisor",
            Variant::StableFrames1 => "stable-frames-1",
            Variant::NoReplan => "no-replan",
        }
    }

    pub fn parse(s: &str) -> Option<Variant> {
        Variant::ALL.into_iter().find(|v| v.name() == s)
    }

    fn apply(self, opts: &mut EpisodeOptions) {
        match self {
            Variant::Full => {}
            Variant::NoSupervisor => opts.no_supervisor = true,
            Variant::StableFrames1 => opts.stable_frames = Some(1),
            Variant::NoReplan => opts.no_replan = true,
        }
    }
}

/// A scene of the suite: its name, the text or name the bridge loads, and
/// the default instruction.
#[derive(Debug, Clone)]
pub struct SuiteScene {
    pub name: String,
    /// A built-in name, or a scene file's TOML.
    pub load: String,
    pub instruction: String,
}

/// The paper's eight tasks (the built-in scenes).
pub fn paper_suite() -> Vec<SuiteScene> {
    crate::run::builtin_scenes()
        .into_iter()
        .map(|(name, instruction)| SuiteScene { load: name.clone(), name, instruction })
        .collect()
}

/// Every `*.toml` scene file of a folder, sorted by name.
pub fn suite_from_dir(dir: &Path) -> anyhow::Result<Vec<SuiteScene>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("cannot read scene folder {}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    let mut out = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(&f).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", f.display()))?;
        let spec = cybo_sim::SceneSpec::from_toml(&text, &f.display().to_string())
            .map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
        out.push(SuiteScene { name: spec.scene.name.clone(), load: text, instruction: spec.scene.instruction.clone() });
    }
    if out.is_empty() {
        anyhow::bail!("no *.toml scene files in {}", dir.display());
    }
    Ok(out)
}

/// One episode's result, as written to JSON.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub scene: String,
    pub seed: u64,
    pub variant: Variant,
    pub instruction: String,
    /// Ground truth: every goal condition holds at the end.
    pub success: bool,
    pub unsatisfied: Vec<String>,
    /// The agent declared every subtask done while the ground truth disagrees.
    pub premature_done: bool,
    pub agent_success: bool,
    pub outcome: String,
    pub retries: u32,
    pub replans: u32,
    pub recoveries: u32,
    pub ticks: u64,
    /// Ticks whose frame was rendered and grounded.
    pub frames: u64,
    pub sim_sec: f64,
    pub wall_sec: f64,
    /// Set when the episode could not run (an upstream error).
    pub error: Option<String>,
}

/// The paper's numbers (10 trials each).
pub fn paper_numbers(scene: &str) -> (Option<u32>, Option<u32>, Option<u32>) {
    // (Being-0, Cybo-Waiter paper, paper W/O supervisor)
    match scene {
        "fetch-bottle" => (Some(9), Some(9), None),
        "deliver-basket" => (Some(8), Some(8), None),
        "grasp-bottle" => (Some(8), Some(10), None),
        "place-basket" => (Some(6), Some(9), None),
        "place-coffee" => (Some(6), Some(8), None),
        "tidy-desk" => (None, Some(7), Some(5)),
        "tabletop-sorting" => (None, Some(8), Some(6)),
        "bring-me-a-drink" => (None, Some(9), Some(7)),
        _ => (None, None, None),
    }
}

fn cell(x: Option<u32>) -> String {
    x.map(|n| format!("{n}/10")).unwrap_or_else(|| "-".to_owned())
}

/// The summary table beside the paper's.
pub fn summary(results: &[EpisodeResult], variants: &[Variant]) -> String {
    let mut by: BTreeMap<(String, Variant), (u32, u32, u32)> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for r in results {
        if !order.contains(&r.scene) {
            order.push(r.scene.clone());
        }
        let e = by.entry((r.scene.clone(), r.variant)).or_default();
        e.0 += u32::from(r.success);
        e.1 += 1;
        e.2 += u32::from(r.premature_done);
    }
    let mut out = String::new();
    let mut header = format!("{:<18} {:>8} {:>8} {:>10}", "task", "Being-0", "paper", "paper w/o");
    for v in variants {
        let _ = write!(header, " {:>16}", format!("ours {}", v.name()));
    }
    let _ = writeln!(out, "{header}");
    for scene in &order {
        let (b0, paper, paper_wo) = paper_numbers(scene);
        let mut line = format!("{scene:<18} {:>8} {:>8} {:>10}", cell(b0), cell(paper), cell(paper_wo));
        for v in variants {
            let text = match by.get(&(scene.clone(), *v)) {
                Some((ok, n, premature)) if *premature > 0 => format!("{ok}/{n} ({premature}p)"),
                Some((ok, n, _)) => format!("{ok}/{n}"),
                None => "-".to_owned(),
            };
            let _ = write!(line, " {text:>16}");
        }
        let _ = writeln!(out, "{line}");
    }
    let _ = writeln!(out, "(Np): N episodes where the agent declared success and the ground truth disagreed");
    out
}

/// Settings of a bench run.
#[derive(Debug, Clone)]
pub struct BenchPlan {
    pub scenes: Vec<SuiteScene>,
    pub seeds: Vec<u64>,
    pub variants: Vec<Variant>,
    pub jobs: usize,
    pub out: Option<PathBuf>,
}

/// Runs the suite; returns every episode's result, in suite order.
pub async fn run_bench(config: &Config, plan: &BenchPlan) -> anyhow::Result<Vec<EpisodeResult>> {
    let mut work: Vec<(usize, SuiteScene, u64, Variant)> = Vec::new();
    for s in &plan.scenes {
        for v in &plan.variants {
            for seed in &plan.seeds {
                work.push((work.len(), s.clone(), *seed, *v));
            }
        }
    }
    let total = work.len();
    work.reverse();
    let queue = Arc::new(Mutex::new(work));
    let results = Arc::new(Mutex::new(Vec::<(usize, EpisodeResult)>::new()));
    let started = Instant::now();
    if let Some(dir) = &plan.out {
        std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))?;
    }
    let mut workers = Vec::new();
    for w in 0..plan.jobs.max(1) {
        let up = crate::up::start(&ephemeral(config.clone())).await?;
        let ep = endpoints(|s| up.addr(s)).ok_or_else(|| anyhow::anyhow!("a service of worker {w} did not start"))?;
        let queue = queue.clone();
        let results = results.clone();
        let out = plan.out.clone();
        workers.push(tokio::spawn(async move {
            loop {
                let Some((index, scene, seed, variant)) = queue.lock().await.pop() else {
                    break;
                };
                let mut opts = EpisodeOptions { scene: Some(scene.load.clone()), seed, ..Default::default() };
                variant.apply(&mut opts);
                let t0 = Instant::now();
                let task_id = format!("bench-{}-{}-{seed}", scene.name, variant.name());
                let res = run_task(&ep, &task_id, &scene.instruction, &opts, &Printer { quiet: true }).await;
                let wall_sec = t0.elapsed().as_secs_f64();
                let result = match res {
                    Ok(r) => EpisodeResult {
                        scene: scene.name.clone(),
                        seed,
                        variant,
                        instruction: scene.instruction.clone(),
                        success: r.success(),
                        unsatisfied: r
                            .ground_truth
                            .as_ref()
                            .map(|g| g.goal.iter().filter(|c| !c.satisfied).map(|c| c.condition.clone()).collect())
                            .unwrap_or_default(),
                        premature_done: r.premature_done(),
                        agent_success: r.agent_success,
                        outcome: r.outcome.clone(),
                        retries: r.retries,
                        replans: r.replans,
                        recoveries: r.recoveries,
                        ticks: r.ticks,
                        frames: r.frames,
                        sim_sec: r.task_sec,
                        wall_sec,
                        error: None,
                    },
                    Err(e) => EpisodeResult {
                        scene: scene.name.clone(),
                        seed,
                        variant,
                        instruction: scene.instruction.clone(),
                        success: false,
                        unsatisfied: vec![],
                        premature_done: false,
                        agent_success: false,
                        outcome: String::new(),
                        retries: 0,
                        replans: 0,
                        recoveries: 0,
                        ticks: 0,
                        frames: 0,
                        sim_sec: 0.0,
                        wall_sec,
                        error: Some(e.to_string()),
                    },
                };
                if let Some(dir) = &out {
                    let file = dir.join(format!("{}-{}-{seed}.json", scene.name, variant.name()));
                    match serde_json::to_string_pretty(&result) {
                        Ok(text) => {
                            if let Err(e) = std::fs::write(&file, text) {
                                eprintln!("warning: cannot write {}: {e}", file.display());
                            }
                        }
                        Err(e) => eprintln!("warning: cannot encode a result: {e}"),
                    }
                }
                let mut all = results.lock().await;
                all.push((index, result));
                progress(all.len(), total, &all, started);
            }
            up.shutdown().await
        }));
    }
    for w in workers {
        w.await.map_err(|e| anyhow::anyhow!("a bench worker failed: {e}"))??;
    }
    eprintln!();
    let mut all = Arc::try_unwrap(results).map_err(|_| anyhow::anyhow!("results still shared"))?.into_inner();
    all.sort_by_key(|(i, _)| *i);
    Ok(all.into_iter().map(|(_, r)| r).collect())
}

fn progress(done: usize, total: usize, all: &[(usize, EpisodeResult)], started: Instant) {
    let ok = all.iter().filter(|(_, r)| r.success).count();
    let errors = all.iter().filter(|(_, r)| r.error.is_some()).count();
    let width = 30;
    let filled = (done * width).checked_div(total).unwrap_or(width);
    let elapsed = started.elapsed().as_secs_f64();
    let eta = if done == 0 { 0.0 } else { elapsed / done as f64 * (total - done) as f64 };
    let bar: String = "#".repeat(filled) + &"-".repeat(width - filled);
    let mut err = std::io::stderr();
    let _ = write!(
        err,
        "\r[{bar}] {done}/{total} episodes, {ok} succeeded, {errors} errors, {elapsed:.0} s elapsed, ~{eta:.0} s left "
    );
    let _ = err.flush();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(scene: &str, variant: Variant, success: bool, premature: bool) -> EpisodeResult {
        EpisodeResult {
            scene: scene.to_owned(),
            seed: 1,
            variant,
            instruction: String::new(),
            success,
            unsatisfied: vec![],
            premature_done: premature,
            agent_success: success || premature,
            outcome: String::new(),
            retries: 0,
            replans: 0,
            recoveries: 0,
            ticks: 0,
            frames: 0,
            sim_sec: 0.0,
            wall_sec: 0.0,
            error: None,
        }
    }

    #[test]
    fn summary_counts_per_scene_and_variant() {
        let rs = vec![
            result("tidy-desk", Variant::Full, true, false),
            result("tidy-desk", Variant::Full, false, false),
            result("tidy-desk", Variant::NoSupervisor, false, true),
        ];
        let s = summary(&rs, &[Variant::Full, Variant::NoSupervisor]);
        let line = s.lines().find(|l| l.starts_with("tidy-desk")).unwrap_or_default();
        assert!(line.contains("7/10") && line.contains("5/10"), "{line}");
        assert!(line.contains("1/2"), "{line}");
        assert!(line.contains("0/1 (1p)"), "{line}");
    }

    #[test]
    fn variants_parse_by_name() {
        for v in Variant::ALL {
            assert_eq!(Variant::parse(v.name()), Some(v));
        }
        assert_eq!(Variant::parse("nope"), None);
    }
}
