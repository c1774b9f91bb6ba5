//! `cybo run "INSTRUCTION"`: the main job. Starts the six services in this
//! process (each a real gRPC server on an ephemeral loopback port) unless
//! `--remote` points at running ones, runs the task on the simulated body,
//! prints live progress and checks the outcome against the simulator's
//! ground truth.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;

use cybo_agent::episode::{self, Clients, Endpoints, EpisodeOptions, EpisodeReport};
use cybo_proto::v1 as pb;
use cybo_runtime::Config;

use crate::services::ServiceKind;

/// The scene picker the agent uses for a task without `options.scene`.
pub use cybo_agent::scene_pick::pick_scene;

/// The built-in scenes with their default instructions.
pub fn builtin_scenes() -> Vec<(String, String)> {
    cybo_sim::builtin_scene_names()
        .into_iter()
        .filter_map(|n| cybo_sim::builtin_scene(n).ok().map(|s| (n.to_owned(), s.scene.instruction.clone())))
        .collect()
}

/// Endpoints from a running `cybo up`'s addresses.
pub fn endpoints(addr: impl Fn(ServiceKind) -> Option<SocketAddr>) -> Option<Endpoints> {
    Some(Endpoints {
        planner: addr(ServiceKind::Planner)?.to_string(),
        grounding: addr(ServiceKind::Grounding)?.to_string(),
        supervisor: addr(ServiceKind::Supervisor)?.to_string(),
        execution: addr(ServiceKind::Execution)?.to_string(),
        bridge: addr(ServiceKind::Bridge)?.to_string(),
    })
}

/// A config whose six servers (and the agent's HTTP API) listen on
/// ephemeral loopback ports, so several stacks run side by side.
pub fn ephemeral(mut config: Config) -> Config {
    let any = SocketAddr::from(([127, 0, 0, 1], 0));
    config.agent.listen = any;
    config.agent.http_listen = any;
    config.planner.listen = any;
    config.grounding.listen = any;
    config.supervisor.listen = any;
    config.execution.listen = any;
    config.bridge.listen = any;
    // `run` and `bench` drive the loop directly; the agent service they also
    // start keeps nothing on disk.
    config.agent.store = ":memory:".to_owned();
    config.agent.episodes_dir = String::new();
    config
}

/// Prints the live progress of a task.
#[derive(Debug, Default)]
pub struct Printer {
    pub quiet: bool,
}

impl Printer {
    pub fn line(&self, ev: &pb::TaskEvent) -> Option<String> {
        let kind = pb::TaskEventKind::try_from(ev.kind).unwrap_or(pb::TaskEventKind::Unspecified);
        let t = ev.stamp.map(|s| s.nanos as f64 * 1e-9).unwrap_or(0.0);
        match kind {
            pb::TaskEventKind::Plan => {
                let rev = ev.plan.as_ref()?;
                Some(format!("[{t:7.1}s] plan r{}: {}\n{}", rev.revision, rev.reason, plan_table(rev.plan.as_ref()?)))
            }
            pb::TaskEventKind::Subtask | pb::TaskEventKind::Verdict | pb::TaskEventKind::Recovery => {
                Some(format!("[{t:7.1}s] {}", ev.message))
            }
            pb::TaskEventKind::State | pb::TaskEventKind::Log => Some(format!("[{t:7.1}s] {}", ev.message)),
            pb::TaskEventKind::Unspecified => None,
        }
    }
}

fn predicate_text(p: &pb::Predicate) -> String {
    let args: Vec<String> = p.args.iter().map(|a| a.r#ref.clone()).collect();
    let value = match p.value.as_ref().and_then(|v| v.kind.as_ref()) {
        Some(pb::predicate_value::Kind::BoolValue(b)) => b.to_string(),
        Some(pb::predicate_value::Kind::NumberValue(n)) => format!("{n}"),
        Some(pb::predicate_value::Kind::StringValue(s)) => format!("{s:?}"),
        None => "?".to_owned(),
    };
    let op = match pb::Op::try_from(p.op).unwrap_or(pb::Op::Unspecified) {
        pb::Op::Eq => "==",
        pb::Op::Ne => "!=",
        pb::Op::Lt => "<",
        pb::Op::Le => "<=",
        pb::Op::Gt => ">",
        pb::Op::Ge => ">=",
        pb::Op::Unspecified => "?",
    };
    format!("{}({}) {op} {value} x{}", p.key, args.join(", "), p.stable_frames)
}

/// The plan as an indented list: one subtask a line, with its conditions.
pub fn plan_table(plan: &pb::Plan) -> String {
    let mut out = String::new();
    for st in &plan.subtasks {
        let kind = pb::SubtaskType::try_from(st.r#type).map(|t| t.as_str_name()).unwrap_or("?");
        let target = st.target.as_ref();
        let phrase = target.map(|t| t.phrase.as_str()).unwrap_or("");
        let r = target.and_then(|t| t.r#ref.as_deref()).unwrap_or("-");
        let dest = st.destination.as_ref().map(|d| format!(" -> {}", d.phrase)).unwrap_or_default();
        let _ = writeln!(
            out,
            "    {:>2}. {:<13} {:<24} {phrase} ({r}){dest}",
            st.subtask_id,
            kind.trim_start_matches("SUBTASK_TYPE_"),
            st.name
        );
        for p in &st.preconditions {
            let _ = writeln!(out, "          pre:  {}", predicate_text(p));
        }
        for p in &st.success_conditions {
            let _ = writeln!(out, "          done: {}", predicate_text(p));
        }
    }
    out
}

/// Whether `condition` text (`INSIDE(container=tray_1|basket_1, object=cup_1)`)
/// names `id` as an argument value.
fn mentions(condition: &str, id: &str) -> bool {
    condition.split(['(', ')', ',', '|', '=', ' ']).any(|w| w == id)
}

/// The outcome block printed at the end.
pub fn outcome_text(report: &EpisodeReport, wall_sec: f64) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "agent: {}", report.outcome);
    match &report.ground_truth {
        Some(gt) => {
            let ok = gt.goal.iter().filter(|c| c.satisfied).count();
            let verdict = if gt.goal_satisfied { "SUCCESS" } else { "FAILURE" };
            let _ = writeln!(out, "ground truth: {verdict} ({ok}/{} goal conditions)", gt.goal.len());
            for c in &gt.goal {
                let _ = writeln!(out, "  [{}] {}", if c.satisfied { "x" } else { " " }, c.condition);
                if c.satisfied {
                    continue;
                }
                // where the objects it names really are
                for o in gt.objects.iter().filter(|o| mentions(&c.condition, &o.id)) {
                    let Some(p) = o.pose.as_ref().and_then(|p| p.position) else { continue };
                    let held = if o.held_by.is_empty() { String::new() } else { format!(", held by {}", o.held_by) };
                    let _ = writeln!(out, "        {} is at ({:.3}, {:.3}, {:.3}){held}", o.id, p.x, p.y, p.z);
                }
            }
            if report.premature_done() {
                let _ = writeln!(out, "note: the agent declared success but the ground truth disagrees");
            }
        }
        None => {
            let _ = writeln!(out, "ground truth: not available on this body");
        }
    }
    let _ = writeln!(
        out,
        "observation time {:.1} s, {} ticks ({} frames grounded), {} retries, {} replans, {} recoveries; wall {:.1} s",
        report.task_sec, report.ticks, report.frames, report.retries, report.replans, report.recoveries, wall_sec
    );
    out
}

/// Runs one task on services at `endpoints`, printing progress unless quiet.
pub async fn run_task(
    endpoints: &Endpoints,
    task_id: &str,
    instruction: &str,
    opts: &EpisodeOptions,
    printer: &Printer,
) -> Result<EpisodeReport, episode::EpisodeError> {
    let mut clients = Clients::connect(endpoints).await?;
    let cancel = AtomicBool::new(false);
    let quiet = printer.quiet;
    let mut sink = |ev: pb::TaskEvent| {
        if !quiet && let Some(line) = printer.line(&ev) {
            println!("{line}");
        }
    };
    let run = episode::run_episode(&mut clients, task_id, instruction, opts, &mut sink, &cancel);
    tracing::Instrument::instrument(run, cybo_runtime::telemetry::task_span(task_id, "sim")).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_condition_mentions_its_argument_values_only() {
        let c = "INSIDE(container=tray_1|basket_1, object=cup_1)";
        for id in ["tray_1", "basket_1", "cup_1"] {
            assert!(mentions(c, id), "{id}");
        }
        for id in ["cup", "tray", "basket", "cup_10"] {
            assert!(!mentions(c, id), "{id}");
        }
    }

    #[test]
    fn ephemeral_stacks_share_no_port() {
        let c = ephemeral(cybo_runtime::Config::default());
        let ports = [
            c.agent.listen,
            c.agent.http_listen,
            c.planner.listen,
            c.grounding.listen,
            c.supervisor.listen,
            c.execution.listen,
            c.bridge.listen,
        ];
        assert!(ports.iter().all(|a| a.port() == 0 && a.ip().is_loopback()), "{ports:?}");
    }

    #[test]
    fn the_agent_s_copy_of_the_builtin_scenes_is_the_simulator_s() {
        let agent: Vec<(String, String)> =
            cybo_agent::scene_pick::BUILTIN_SCENES.iter().map(|(n, i)| ((*n).to_owned(), (*i).to_owned())).collect();
        assert_eq!(agent, builtin_scenes(), "update cybo_agent::scene_pick::BUILTIN_SCENES");
    }
}
