//! The task store across restarts: an agent whose runtime is torn down
//! mid-task (no graceful shutdown, as a crash) loses no acknowledged task
//! or event; the running task comes back INTERRUPTED and can be resumed;
//! a graceful stop marks running tasks INTERRUPTED too. Episode records are
//! written per task and replay to the stored task.

use crate::agent::{AgentServer, is_verdict, start_agent, submit, wait_for_event, watch_all, with_fakes};
use crate::agent_fakes::Mode;
use cybo_proto::v1 as pb;
use cybo_runtime::Config;
use std::path::PathBuf;

fn temp_dir(name: &str) -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("cybo-contract-agent-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

fn on_disk(config: &mut Config, dir: &std::path::Path) {
    config.agent.store = dir.join("agent.sqlite3").display().to_string();
    config.agent.episodes_dir = dir.join("episodes").display().to_string();
}

fn state(t: &pb::Task) -> pb::TaskState {
    pb::TaskState::try_from(t.state).unwrap_or(pb::TaskState::Unspecified)
}

/// What the first agent acknowledged before it died.
struct BeforeCrash {
    failed_id: String,
    failed_events: Vec<pb::TaskEvent>,
    running_id: String,
    running_seen: Vec<pb::TaskEvent>,
}

#[test]
fn a_crash_loses_nothing_acknowledged_and_the_running_task_is_interrupted() -> anyhow::Result<()> {
    let dir = temp_dir("crash")?;
    // The first agent runs in its own runtime, which is then dropped without
    // any shutdown: its tasks are abandoned mid-flight, as by `kill -9`.
    let crashed = std::thread::spawn({
        let dir = dir.clone();
        move || -> anyhow::Result<BeforeCrash> {
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
            let result = rt.block_on(async {
                let (mut config, fakes_fail) = with_fakes(Mode::PlannerUnimplemented).await?;
                on_disk(&mut config, &dir);
                let agent = start_agent(config.clone()).await?;
                let mut client = agent.client();
                let failed_id = client.submit_task(submit("tidy", "r-fail")).await?.into_inner().task_id;
                let failed_events = watch_all(&mut client, &failed_id).await?;
                drop(fakes_fail);
                // A second agent config, pointed at ticking fakes, cannot
                // share the store while the first runs: re-point this one by
                // restarting it gracefully first.
                agent.stop().await?;
                let (mut config, fakes) = with_fakes(Mode::Tick).await?;
                on_disk(&mut config, &dir);
                let agent: AgentServer = start_agent(config).await?;
                let mut client = agent.client();
                let running_id =
                    client.submit_task(submit("Help me tidy up the desk.", "r-run")).await?.into_inner().task_id;
                let mut stream = client
                    .watch_task(pb::WatchTaskRequest { task_id: running_id.clone(), after_seq: 0 })
                    .await?
                    .into_inner();
                let mut running_seen = Vec::new();
                while let Some(ev) = stream.message().await? {
                    let verdict = is_verdict(&ev);
                    running_seen.push(ev);
                    if verdict {
                        break;
                    }
                }
                // Leak the server and the fakes into the dying runtime.
                std::mem::forget(agent);
                std::mem::forget(fakes);
                anyhow::Ok(BeforeCrash { failed_id, failed_events, running_id, running_seen })
            });
            rt.shutdown_background();
            result
        }
    });
    let before = crashed.join().map_err(|_| anyhow::anyhow!("the first agent's thread panicked"))??;

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async {
        let (mut config, _fakes) = with_fakes(Mode::Tick).await?;
        on_disk(&mut config, &dir);
        let agent = start_agent(config).await?;
        let mut client = agent.client();

        let failed = client.get_task(pb::GetTaskRequest { task_id: before.failed_id.clone() }).await?.into_inner();
        assert_eq!(state(&failed), pb::TaskState::Failed);
        let stored = watch_all(&mut client, &before.failed_id).await?;
        assert_eq!(stored, before.failed_events, "every event of the ended task");

        let running = client.get_task(pb::GetTaskRequest { task_id: before.running_id.clone() }).await?.into_inner();
        assert_eq!(state(&running), pb::TaskState::Interrupted, "{}", running.outcome);
        assert!(!running.plans.is_empty(), "its plan revision was kept");
        let stored = watch_all(&mut client, &before.running_id).await?;
        assert!(stored.len() > before.running_seen.len(), "the INTERRUPTED event was appended");
        assert_eq!(&stored[..before.running_seen.len()], &before.running_seen[..], "every event a watcher saw");
        assert_eq!(stored.last().map(|e| e.state), Some(pb::TaskState::Interrupted as i32));

        // The episode record of the ended task replays to the stored task.
        let record = dir.join("episodes").join(format!("{}.jsonl", before.failed_id));
        let replay = cybo_agent::record::replay(&record)?;
        assert_eq!(replay.task.state, failed.state);
        assert_eq!(replay.task.outcome, failed.outcome);
        assert_eq!(replay.events.len(), before.failed_events.len());

        // Resume over HTTP: the same id runs again, its events continue.
        let c = reqwest::Client::new();
        let r = c.post(agent.url(&format!("/v1/tasks/{}/resume", before.running_id))).send().await?;
        assert_eq!(r.status().as_u16(), 202);
        let ev =
            wait_for_event(&mut client, &before.running_id, |e| is_verdict(e) && e.seq > stored.len() as u64).await?;
        assert!(ev.seq > stored.len() as u64);
        let again = c.post(agent.url(&format!("/v1/tasks/{}/resume", before.failed_id))).send().await?;
        assert_eq!(again.status().as_u16(), 409, "only INTERRUPTED tasks resume");

        // A graceful stop interrupts the running task as well.
        agent.stop().await?;
        let (mut config, _fakes2) = with_fakes(Mode::Tick).await?;
        on_disk(&mut config, &dir);
        let agent = start_agent(config).await?;
        let mut client = agent.client();
        let task = client.get_task(pb::GetTaskRequest { task_id: before.running_id.clone() }).await?.into_inner();
        assert_eq!(state(&task), pb::TaskState::Interrupted);
        let plans = task.plans.iter().map(|p| p.revision).collect::<Vec<_>>();
        assert_eq!(plans, [1, 2], "the resumed run's plan is revision 2");
        agent.stop().await?;
        anyhow::Ok(())
    })?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
