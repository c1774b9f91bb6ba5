//! The task store across restarts: an agent killed with SIGKILL mid-task
//! (a child process: this test binary re-executed) loses no acknowledged
//! task or event; the running task comes back INTERRUPTED and can be resumed;
//! a graceful stop marks running tasks INTERRUPTED too. Episode records are
//! written per task and replay to the stored task. A resumed task runs on
//! its stored options: one that kept the bridge's scene keeps it again.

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

/// What the first agent acknowledged before it was killed.
struct BeforeCrash {
    failed_id: String,
    failed_events: Vec<pb::TaskEvent>,
    running_id: String,
    running_seen: Vec<pb::TaskEvent>,
}

const CHILD_ENV: &str = "CYBO_CONTRACT_CRASH_CHILD";

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> anyhow::Result<Vec<u8>> {
    (0..s.len()).step_by(2).map(|i| Ok(u8::from_str_radix(s.get(i..i + 2).unwrap_or("zz"), 16)?)).collect()
}

/// The agent that gets `kill -9`ed: run as a child process by the test
/// below (it re-executes this test binary); without its environment
/// variable it does nothing. Prints what it was acknowledged, then waits.
#[test]
#[ignore = "the child process of a_crash_loses_nothing_acknowledged_..."]
fn crash_child() -> anyhow::Result<()> {
    let Ok(spec) = std::env::var(CHILD_ENV) else { return Ok(()) };
    let mut parts = spec.splitn(3, ',');
    let (dir, failing, ticking) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async {
        let print = |name: &str, events: &[pb::TaskEvent]| {
            for e in events {
                println!("{name} {}", hex(&prost_encode(e)));
            }
        };
        let mut config = crate::support::test_config();
        crate::agent_fakes::point_at(&mut config, failing.parse()?);
        on_disk(&mut config, std::path::Path::new(dir));
        let agent = start_agent(config).await?;
        let mut client = agent.client();
        let failed_id = client.submit_task(submit("tidy", "r-fail")).await?.into_inner().task_id;
        let failed_events = watch_all(&mut client, &failed_id).await?;
        agent.stop().await?;
        let mut config = crate::support::test_config();
        crate::agent_fakes::point_at(&mut config, ticking.parse()?);
        on_disk(&mut config, std::path::Path::new(dir));
        let agent: AgentServer = start_agent(config).await?;
        let mut client = agent.client();
        let running_id = client.submit_task(submit("Help me tidy up the desk.", "r-run")).await?.into_inner().task_id;
        let mut stream =
            client.watch_task(pb::WatchTaskRequest { task_id: running_id.clone(), after_seq: 0 }).await?.into_inner();
        let mut running_seen = Vec::new();
        while let Some(ev) = stream.message().await? {
            let verdict = is_verdict(&ev);
            running_seen.push(ev);
            if verdict {
                break;
            }
        }
        println!("crash-child:failed_id {failed_id}");
        println!("crash-child:running_id {running_id}");
        print("crash-child:failed", &failed_events);
        print("crash-child:running", &running_seen);
        println!("crash-child:ready");
        std::future::pending::<()>().await;
        drop(agent);
        anyhow::Ok(())
    })
}

fn prost_encode(e: &pb::TaskEvent) -> Vec<u8> {
    prost::Message::encode_to_vec(e)
}

#[test]
fn a_crash_loses_nothing_acknowledged_and_the_running_task_is_interrupted() -> anyhow::Result<()> {
    use std::io::BufRead;
    let dir = temp_dir("crash")?;
    let fakes_rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let failing = fakes_rt.block_on(crate::agent_fakes::start(Mode::PlannerUnimplemented))?;
    let ticking = fakes_rt.block_on(crate::agent_fakes::start(Mode::Tick))?;
    let mut child = std::process::Command::new(std::env::current_exe()?)
        .args(["--exact", "agent_store::crash_child", "--ignored", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, format!("{},{},{}", dir.display(), failing.addr, ticking.addr))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()?;
    let stdout = child.stdout.take().ok_or_else(|| anyhow::anyhow!("child stdout"))?;
    let mut before = BeforeCrash {
        failed_id: String::new(),
        failed_events: vec![],
        running_id: String::new(),
        running_seen: vec![],
    };
    for line in std::io::BufReader::new(stdout).lines() {
        let line = line?;
        // The harness may print `test ... ` on the same line first.
        let Some(at) = line.find("crash-child:") else { continue };
        let line = &line[at..];
        let (key, value) = line.split_once(' ').unwrap_or((line, ""));
        let decode = |v: &str| -> anyhow::Result<pb::TaskEvent> {
            Ok(<pb::TaskEvent as prost::Message>::decode(unhex(v)?.as_slice())?)
        };
        match key {
            "crash-child:failed_id" => before.failed_id = value.to_owned(),
            "crash-child:running_id" => before.running_id = value.to_owned(),
            "crash-child:failed" => before.failed_events.push(decode(value)?),
            "crash-child:running" => before.running_seen.push(decode(value)?),
            "crash-child:ready" => break,
            _ => {}
        }
    }
    // SIGKILL: no shutdown, no drain, no destructor.
    child.kill()?;
    child.wait()?;
    anyhow::ensure!(!before.running_id.is_empty(), "the child agent reported nothing");

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async {
        let mut config = crate::support::test_config();
        crate::agent_fakes::point_at(&mut config, ticking.addr);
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
        // It continued the stored plan instead of planning afresh.
        assert!(task.plans[1].reason.starts_with("resumed with"), "{}", task.plans[1].reason);
        assert_eq!(task.plans[1].plan, task.plans[0].plan, "the same plan, continued");
        agent.stop().await?;
        anyhow::Ok(())
    })?;
    drop((failing, ticking));
    fakes_rt.shutdown_timeout(std::time::Duration::from_secs(1));
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

#[tokio::test]
async fn a_resumed_keep_scene_task_resets_nothing_either() -> anyhow::Result<()> {
    let dir = temp_dir("keep-scene")?;
    let (mut config, fakes) = with_fakes(Mode::Tick).await?;
    on_disk(&mut config, &dir);
    let agent = start_agent(config.clone()).await?;
    let mut client = agent.client();
    let keep = pb::SubmitTaskRequest {
        options: Some(pb::TaskOptions { keep_scene: true, ..Default::default() }),
        ..submit("Help me tidy up the desk.", "r-keep")
    };
    let id = client.submit_task(keep).await?.into_inner().task_id;
    wait_for_event(&mut client, &id, is_verdict).await?;
    // A graceful stop interrupts it; the next agent resumes it.
    agent.stop().await?;
    let agent = start_agent(config).await?;
    let mut client = agent.client();
    let stored = watch_all(&mut client, &id).await?;
    assert_eq!(stored.last().map(|e| e.state), Some(pb::TaskState::Interrupted as i32));
    let r = reqwest::Client::new().post(agent.url(&format!("/v1/tasks/{id}/resume"))).send().await?;
    assert_eq!(r.status().as_u16(), 202);
    let n = stored.len() as u64;
    wait_for_event(&mut client, &id, |e| is_verdict(e) && e.seq > n).await?;
    let task = client.get_task(pb::GetTaskRequest { task_id: id.clone() }).await?.into_inner();
    let options = task.options.unwrap_or_default();
    assert!(options.keep_scene, "{options:?}");
    assert_eq!(options.scene, None, "no scene was picked on resume");
    assert_eq!(fakes.seen.resets(), Vec::<String>::new(), "neither run reset the body");
    client.cancel_task(pb::CancelTaskRequest { task_id: id }).await?;
    agent.stop().await?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
