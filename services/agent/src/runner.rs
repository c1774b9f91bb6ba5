//! The task runner: one active task per robot, each task's loop on its own
//! tokio task, every event durable before anyone sees it.
//!
//! `submit` persists the task (QUEUED, event 1) and registers it as the
//! robot's active task before it answers, then spawns the runner, which
//! connects to the five services and calls [`episode::run_episode`] with a
//! sink that, per event: folds it into the task record
//! ([`task::apply_event`]), stores event and record in one transaction
//! (the store assigns `seq`), appends it to the episode record, and only
//! then publishes it to watchers.
//!
//! A task submitted without `options.scene` to the simulated body (the
//! config's `bridge.backend`) gets the built-in scene that fits its
//! instruction ([`scene_pick`]), recorded in its stored options so that
//! reads and a resume see the scene it ran on. One submitted with
//! `options.keep_scene` gets none: the bridge's current scene runs as it is,
//! and a resume (which reruns the stored options) keeps it too.
//!
//! Cancel sets the loop's cancel flag (checked every tick); the loop then
//! holds the body and ends CANCELLED. A loop that does not return within
//! [`CANCEL_GRACE`] (stuck in an RPC) is dropped and the runner itself
//! halts the body. On shutdown, running tasks are stopped the same way and
//! marked INTERRUPTED; at startup, tasks a crash left queued or running are
//! marked INTERRUPTED by the store. An interrupted task can be resumed
//! ([`Manager::resume`]).

use crate::episode::{self, Clients, Endpoints, EpisodeOptions};
use crate::error::AgentError;
use crate::record::Recorder;
use crate::scene_pick::{self, SceneChoice};
use crate::store::{ResumePoint, Store};
use crate::task;
use cybo_proto::v1 as pb;
use cybo_runtime::config::{AgentConfig, BridgeBackend};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::{Notify, broadcast, mpsc, watch};

/// How long a cancelled loop may take to stop by itself.
pub const CANCEL_GRACE: Duration = Duration::from_secs(2);
/// Events read from the store per batch when a watcher catches up.
const REPLAY_BATCH: usize = 256;
/// Live events buffered per watcher before it must catch up from the store.
const LIVE_BUFFER: usize = 1024;
/// The message of a task the agent stopped while it ran.
pub const INTERRUPTED_MESSAGE: &str = "interrupted: the agent stopped while the task ran";

/// A task being run.
#[derive(Debug)]
struct Active {
    task_id: String,
    cancel: Arc<AtomicBool>,
    cancel_now: Arc<Notify>,
    events: broadcast::Sender<pb::TaskEvent>,
    done: watch::Receiver<bool>,
}

/// The running task's record and its outputs; one per runner.
#[derive(Debug)]
struct Publisher {
    store: Arc<Store>,
    task: pb::Task,
    recorder: Option<Recorder>,
    events: broadcast::Sender<pb::TaskEvent>,
    /// Added to the loop's plan revision numbers (a resumed task continues them).
    revision_offset: u32,
}

impl Publisher {
    /// Folds `ev` into the record, stores both, records and then publishes it.
    fn publish(&mut self, mut ev: pb::TaskEvent) {
        if let Some(rev) = ev.plan.as_mut() {
            rev.revision += self.revision_offset;
        }
        if let Some(s) = ev.subtask.as_mut() {
            s.revision += self.revision_offset;
        }
        ev.task_id = self.task.task_id.clone();
        let mut next = self.task.clone();
        task::apply_event(&mut next, &ev, task::now_ms());
        match self.store.append(&next, &mut ev) {
            Ok(_) => self.task = next,
            Err(error) => {
                // Not durable, so never shown to anyone.
                tracing::error!(task_id = %self.task.task_id, %error, "cannot store a task event; dropped");
                return;
            }
        }
        if let Some(rec) = self.recorder.as_mut()
            && let Err(error) = rec.event(&ev)
        {
            tracing::warn!(task_id = %self.task.task_id, %error, "cannot write the episode record; it stops here");
            self.recorder = None;
        }
        // No receiver is fine: nobody watches.
        let _ = self.events.send(ev);
    }

    fn state(&self) -> pb::TaskState {
        task::state_of(&self.task)
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A validated submit request.
#[derive(Debug, Clone, PartialEq)]
pub struct Submit {
    /// What the person said (trimmed).
    pub instruction: String,
    /// The robot ("": the default robot).
    pub robot: String,
    /// Ablations and simulation settings.
    pub options: pb::TaskOptions,
}

/// Runs tasks and answers the API's questions about them.
#[derive(Debug)]
pub struct Manager {
    store: Arc<Store>,
    config: AgentConfig,
    /// The bridge's backend, from the config (`sim`: scenes are picked).
    backend: BridgeBackend,
    endpoints: Endpoints,
    episodes_dir: Option<PathBuf>,
    active: Mutex<HashMap<String, Active>>,
    closing: AtomicBool,
    shutdown: watch::Sender<bool>,
}

/// How a runner's loop ended (one value per task, on the stack briefly).
#[allow(clippy::large_enum_variant)]
enum End {
    Finished(Result<episode::EpisodeReport, episode::EpisodeError>),
    Shutdown,
    ForcedCancel,
}

impl Manager {
    /// A manager over `store` for a bridge with `backend`; marks tasks a
    /// previous run left queued or running as INTERRUPTED.
    pub fn new(config: &AgentConfig, backend: BridgeBackend, store: Store) -> Result<Arc<Self>, AgentError> {
        let interrupted = store.mark_interrupted(INTERRUPTED_MESSAGE)?;
        if !interrupted.is_empty() {
            tracing::warn!(tasks = ?interrupted, "marked tasks of a previous run as interrupted");
        }
        let endpoints = Endpoints {
            planner: config.planner.clone(),
            grounding: config.grounding.clone(),
            supervisor: config.supervisor.clone(),
            execution: config.execution.clone(),
            bridge: config.bridge.clone(),
        };
        let episodes_dir = Some(PathBuf::from(&config.episodes_dir)).filter(|p| !p.as_os_str().is_empty());
        let (shutdown, _) = watch::channel(false);
        Ok(Arc::new(Self {
            store: Arc::new(store),
            config: config.clone(),
            backend,
            endpoints,
            episodes_dir,
            active: Mutex::new(HashMap::new()),
            closing: AtomicBool::new(false),
            shutdown,
        }))
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Whether the manager accepts work (store reachable, not shutting down).
    pub fn ready(&self) -> Result<(), AgentError> {
        if self.closing.load(Ordering::Relaxed) {
            return Err(AgentError::ShuttingDown);
        }
        self.store.ping()
    }

    /// Checks a submit request against the limits.
    pub fn validate(&self, instruction: &str, robot: &str, options: pb::TaskOptions) -> Result<Submit, AgentError> {
        let instruction = instruction.trim();
        if instruction.is_empty() {
            return Err(AgentError::InvalidArgument("instruction: must not be empty".to_owned()));
        }
        let len = instruction.chars().count();
        if len > self.config.max_instruction_chars {
            return Err(AgentError::InstructionTooLong { len, max: self.config.max_instruction_chars });
        }
        let robot = robot.trim();
        let robot = if robot.is_empty() { self.config.default_robot.as_str() } else { robot };
        if robot.len() > 64 || !robot.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')) {
            return Err(AgentError::InvalidArgument(
                "robot: at most 64 characters of A-Z, a-z, 0-9, '-', '_' and '.'".to_owned(),
            ));
        }
        if options.stable_frames == Some(0) {
            return Err(AgentError::InvalidArgument("options.stable_frames: must be at least 1".to_owned()));
        }
        if let Some(scene) = &options.scene
            && (scene.is_empty() || scene.len() > 128)
        {
            return Err(AgentError::InvalidArgument("options.scene: 1 to 128 characters".to_owned()));
        }
        if options.keep_scene {
            let with = match (options.scene.is_some(), options.seed.is_some()) {
                (true, true) => Some("options.scene and options.seed"),
                (true, false) => Some("options.scene"),
                (false, true) => Some("options.seed"),
                (false, false) => None,
            };
            if let Some(with) = with {
                return Err(AgentError::InvalidArgument(format!(
                    "options.keep_scene: not together with {with} (keep_scene runs the bridge's current scene \
                     without a reset; scene and seed only apply to a reset)"
                )));
            }
        }
        Ok(Submit { instruction: instruction.to_owned(), robot: robot.to_owned(), options })
    }

    /// Persists a task, makes it its robot's active task and starts it.
    /// Without `options.scene` on the simulated body, the built-in scene
    /// that fits the instruction is stored in its options, unless
    /// `options.keep_scene` asks for the bridge's current scene.
    /// Fails with [`AgentError::RobotBusy`] naming the active task.
    pub fn submit(self: &Arc<Self>, req: Submit) -> Result<pb::Task, AgentError> {
        if self.closing.load(Ordering::Relaxed) {
            return Err(AgentError::ShuttingDown);
        }
        let mut active = lock(&self.active);
        if let Some(a) = active.get(&req.robot) {
            return Err(AgentError::RobotBusy { robot: req.robot, active_task_id: a.task_id.clone() });
        }
        let mut options = req.options;
        let scene = scene_pick::choose(self.backend, &req.instruction, options.scene.as_deref(), options.keep_scene);
        if let SceneChoice::Picked(name) = &scene {
            options.scene = Some(name.clone());
        }
        let now = task::now_ms();
        let record = pb::Task {
            instruction: req.instruction,
            robot: req.robot.clone(),
            options: Some(options),
            created_unix_ms: now,
            updated_unix_ms: now,
            ..Default::default()
        };
        let (task, queued) = self.store.create(record, |n| format!("{now:x}-{n}"))?;
        self.start(&mut active, &task, 0, None, |p| {
            // Already stored with the task: only the episode record lacks it.
            if let Some(rec) = p.recorder.as_mut()
                && let Err(error) = rec.event(&queued)
            {
                tracing::warn!(task_id = %queued.task_id, %error, "cannot write the episode record");
            }
        });
        drop(active);
        tracing::info!(task_id = %task.task_id, robot = %task.robot, "task accepted");
        match scene {
            SceneChoice::Picked(name) => {
                tracing::info!(task_id = %task.task_id, scene = %name, "no scene given: picked the built-in scene that fits the instruction");
            }
            SceneChoice::NoneFits => {
                tracing::info!(task_id = %task.task_id, "no scene given and no built-in scene fits the instruction: the bridge's current scene runs");
            }
            SceneChoice::Kept => {
                tracing::info!(task_id = %task.task_id, "keep_scene: no scene picked, no reset; the bridge's current scene runs as it is");
            }
            SceneChoice::Given | SceneChoice::RealBody => {}
        }
        Ok(task)
    }

    /// Registers `task` as its robot's active task, lets `before` publish
    /// first events, and spawns its runner. Returns the task as `before` left it.
    fn start(
        self: &Arc<Self>,
        active: &mut HashMap<String, Active>,
        task: &pb::Task,
        revision_offset: u32,
        resume: Option<episode::Resume>,
        before: impl FnOnce(&mut Publisher),
    ) -> pb::Task {
        let (events, _) = broadcast::channel(LIVE_BUFFER);
        let (done_tx, done) = watch::channel(false);
        let cancel = Arc::new(AtomicBool::new(false));
        let cancel_now = Arc::new(Notify::new());
        let recorder = self.episodes_dir.as_ref().and_then(|dir| match Recorder::open(dir, task) {
            Ok(r) => Some(r),
            Err(error) => {
                tracing::warn!(task_id = %task.task_id, %error, "cannot open the episode record");
                None
            }
        });
        let mut first = Publisher {
            store: self.store.clone(),
            task: task.clone(),
            recorder,
            events: events.clone(),
            revision_offset,
        };
        before(&mut first);
        let current = first.task.clone();
        let publisher = Arc::new(Mutex::new(first));
        active.insert(
            task.robot.clone(),
            Active {
                task_id: task.task_id.clone(),
                cancel: cancel.clone(),
                cancel_now: cancel_now.clone(),
                events,
                done,
            },
        );
        let manager = self.clone();
        let p = publisher.clone();
        let robot = task.robot.clone();
        let task_id = task.task_id.clone();
        // One trace per task: its root span, made here, linked to the request's.
        let span = cybo_runtime::telemetry::task_span(&task.task_id, &task.robot);
        tokio::spawn(async move {
            tracing::Instrument::instrument(manager.run_task(p, cancel, cancel_now, resume), span).await;
            let mut active = lock(&manager.active);
            if active.get(&robot).is_some_and(|a| a.task_id == task_id) {
                active.remove(&robot);
            }
            drop(active);
            let _ = done_tx.send(true);
        });
        current
    }

    fn episode_options(options: &pb::TaskOptions) -> EpisodeOptions {
        EpisodeOptions {
            no_supervisor: options.no_supervisor,
            stable_frames: options.stable_frames,
            no_replan: options.no_replan,
            scene: options.scene.clone(),
            seed: options.seed.unwrap_or(0),
            ..EpisodeOptions::default()
        }
    }

    async fn run_task(
        &self,
        publisher: Arc<Mutex<Publisher>>,
        cancel: Arc<AtomicBool>,
        cancel_now: Arc<Notify>,
        resume: Option<episode::Resume>,
    ) {
        let (task_id, instruction, options) = {
            let p = lock(&publisher);
            (p.task.task_id.clone(), p.task.instruction.clone(), p.task.options.clone().unwrap_or_default())
        };
        let mut opts = Self::episode_options(&options);
        opts.resume = resume;
        let mut shutdown = self.shutdown.subscribe();
        let connected = tokio::select! {
            c = Clients::connect(&self.endpoints) => Some(c),
            () = fired(&mut shutdown) => None,
            () = cancel_now.notified() => {
                lock(&publisher).publish(task::state_event(&task_id, pb::TaskState::Cancelled, "cancelled"));
                return;
            }
        };
        let clients = match connected {
            None => {
                lock(&publisher).publish(task::state_event(&task_id, pb::TaskState::Interrupted, INTERRUPTED_MESSAGE));
                return;
            }
            Some(Err(e)) => {
                tracing::warn!(task_id = %task_id, error = %e, "task failed");
                lock(&publisher).publish(task::state_event(&task_id, pb::TaskState::Failed, e.to_string()));
                return;
            }
            Some(Ok(c)) => c,
        };
        let end = {
            let sink_publisher = publisher.clone();
            let mut sink = move |ev: pb::TaskEvent| lock(&sink_publisher).publish(ev);
            let mut ep_clients = clients.clone();
            let run = episode::run_episode(&mut ep_clients, &task_id, &instruction, &opts, &mut sink, cancel.as_ref());
            tokio::pin!(run);
            tokio::select! {
                r = &mut run => End::Finished(r),
                () = fired(&mut shutdown) => End::Shutdown,
                () = cancel_now.notified() => match tokio::time::timeout(CANCEL_GRACE, &mut run).await {
                    Ok(r) => End::Finished(r),
                    Err(_) => End::ForcedCancel,
                },
            }
        };
        match end {
            End::Finished(Ok(report)) => {
                let mut p = lock(&publisher);
                if !task::is_terminal(p.state()) {
                    // The loop always ends with a state event; if that one
                    // could not be stored, say how it ended here.
                    let state = if report.cancelled {
                        pb::TaskState::Cancelled
                    } else if report.agent_success {
                        pb::TaskState::Succeeded
                    } else {
                        pb::TaskState::Failed
                    };
                    p.publish(task::state_event(&task_id, state, report.outcome.clone()));
                }
                tracing::info!(task_id = %task_id, outcome = %report.outcome, "task ended");
            }
            End::Finished(Err(e)) => {
                let (state, message) = if cancel.load(Ordering::Relaxed) {
                    (pb::TaskState::Cancelled, format!("cancelled ({e})"))
                } else {
                    (pb::TaskState::Failed, e.to_string())
                };
                tracing::warn!(task_id = %task_id, error = %e, "task failed");
                lock(&publisher).publish(task::state_event(&task_id, state, message));
            }
            End::Shutdown => {
                halt(&clients, &task_id, opts.tick_sec, "agent shutting down").await;
                lock(&publisher).publish(task::state_event(&task_id, pb::TaskState::Interrupted, INTERRUPTED_MESSAGE));
            }
            End::ForcedCancel => {
                halt(&clients, &task_id, opts.tick_sec, "task cancelled").await;
                let msg = format!("cancelled (the loop did not stop within {CANCEL_GRACE:?}; the body was halted)");
                lock(&publisher).publish(task::state_event(&task_id, pb::TaskState::Cancelled, msg));
            }
        }
    }

    /// The task with `task_id`.
    pub fn get(&self, task_id: &str) -> Result<pb::Task, AgentError> {
        self.store.get(task_id)?.ok_or_else(|| AgentError::TaskNotFound(task_id.to_owned()))
    }

    /// One page of tasks, newest first.
    pub fn list(&self, page_size: u32, page_token: &str) -> Result<(Vec<pb::Task>, String), AgentError> {
        let size = if page_size == 0 { self.config.default_page_size } else { page_size };
        self.store.list(size, page_token)
    }

    fn find_active(&self, task_id: &str) -> Option<(Arc<AtomicBool>, Arc<Notify>, watch::Receiver<bool>)> {
        lock(&self.active)
            .values()
            .find(|a| a.task_id == task_id)
            .map(|a| (a.cancel.clone(), a.cancel_now.clone(), a.done.clone()))
    }

    /// Cancels a task: the loop stops at its next tick and holds the body.
    /// Waits (boundedly) until the task has ended, then returns it.
    pub async fn cancel(&self, task_id: &str) -> Result<pb::Task, AgentError> {
        let t = self.get(task_id)?;
        if let Some((flag, now, mut done)) = self.find_active(task_id) {
            flag.store(true, Ordering::Relaxed);
            now.notify_one();
            let _ = tokio::time::timeout(CANCEL_GRACE + Duration::from_secs(3), done.wait_for(|d| *d)).await;
            return self.get(task_id);
        }
        let state = task::state_of(&t);
        if state == pb::TaskState::Interrupted {
            let mut next = t.clone();
            let mut ev = task::state_event(task_id, pb::TaskState::Cancelled, "cancelled while interrupted");
            task::apply_event(&mut next, &ev, task::now_ms());
            self.store.append(&next, &mut ev)?;
            return Ok(next);
        }
        Err(AgentError::TaskEnded { task_id: task_id.to_owned(), state: task::state_name(state) })
    }

    /// Runs an INTERRUPTED task again, keeping its id, events and plan
    /// revisions. Returns the task and where it resumes.
    pub fn resume(self: &Arc<Self>, task_id: &str) -> Result<(pb::Task, ResumePoint), AgentError> {
        if self.closing.load(Ordering::Relaxed) {
            return Err(AgentError::ShuttingDown);
        }
        let mut active = lock(&self.active);
        let t = self.get(task_id)?;
        let state = task::state_of(&t);
        if state != pb::TaskState::Interrupted {
            return Err(AgentError::NotResumable { task_id: task_id.to_owned(), state: task::state_name(state) });
        }
        if let Some(a) = active.get(&t.robot) {
            return Err(AgentError::RobotBusy { robot: t.robot.clone(), active_task_id: a.task_id.clone() });
        }
        let point = self.store.resume_point(task_id)?;
        let offset = t.plans.iter().map(|p| p.revision).max().unwrap_or(0);
        // The loop continues the stored plan past its completed subtasks;
        // a task interrupted before its first plan plans afresh.
        let plan = point.revision.as_ref().and_then(|r| r.plan.clone()).map(cybo_model::Plan::try_from).transpose();
        let resume = match plan {
            Ok(Some(plan)) => Some(episode::Resume {
                plan,
                // the loop's own revision numbers restart at 1, after `offset`
                revision: 1,
                completed_subtask_ids: point.completed_subtask_ids.iter().copied().collect(),
                retries: point.retries.iter().copied().collect(),
            }),
            Ok(None) => None,
            Err(e) => {
                return Err(AgentError::Internal(format!("the stored plan of task {task_id} does not convert: {e}")));
            }
        };
        let note = match &resume {
            Some(r) => format!(
                "resume point: revision {}, completed subtasks {:?}; continuing that plan",
                point.revision.as_ref().map(|r| r.revision).unwrap_or(0),
                r.completed_subtask_ids
            ),
            None => "resume point: no plan yet; planning afresh".to_owned(),
        };
        let task = self.start(&mut active, &t, offset, resume, |p| {
            p.publish(task::state_event(task_id, pb::TaskState::Queued, "resumed"));
            p.publish(task::log_event(task_id, note));
        });
        drop(active);
        Ok((task, point))
    }

    /// Streams the events of `task_id` after `after_seq`: the stored ones,
    /// then live ones until the task ends (or the receiver is dropped).
    pub fn watch(&self, task_id: &str, after_seq: u64) -> Result<mpsc::Receiver<pb::TaskEvent>, AgentError> {
        // Subscribe before reading the store: an event is stored before it is
        // published, so nothing falls between the two.
        let live = lock(&self.active).values().find(|a| a.task_id == task_id).map(|a| a.events.subscribe());
        self.get(task_id)?;
        let (tx, rx) = mpsc::channel(64);
        let store = self.store.clone();
        let id = task_id.to_owned();
        tokio::spawn(async move {
            let mut last = after_seq;
            if !catch_up(&store, &id, &mut last, &tx).await {
                return;
            }
            let Some(mut live) = live else { return };
            loop {
                match live.recv().await {
                    Ok(ev) if ev.seq > last => {
                        last = ev.seq;
                        if tx.send(ev).await.is_err() {
                            return;
                        }
                    }
                    Ok(_) => {}
                    Err(broadcast::error::RecvError::Lagged(_)) => {
                        if !catch_up(&store, &id, &mut last, &tx).await {
                            return;
                        }
                    }
                    Err(broadcast::error::RecvError::Closed) => {
                        let _ = catch_up(&store, &id, &mut last, &tx).await;
                        return;
                    }
                }
            }
        });
        Ok(rx)
    }

    /// Stops accepting tasks, stops the running ones (INTERRUPTED, body
    /// halted) and waits for them, at most `timeout`.
    pub async fn shutdown(&self, timeout: Duration) {
        self.closing.store(true, Ordering::Relaxed);
        self.shutdown.send_replace(true);
        let waits: Vec<watch::Receiver<bool>> = lock(&self.active).values().map(|a| a.done.clone()).collect();
        let all = async {
            for mut d in waits {
                let _ = d.wait_for(|d| *d).await;
            }
        };
        if tokio::time::timeout(timeout, all).await.is_err() {
            tracing::warn!("running tasks did not stop within the drain timeout");
        }
    }
}

/// Resolves once `rx` turns true (or its sender is gone).
async fn fired(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}

/// Sends the stored events after `last`; false when the receiver is gone.
async fn catch_up(store: &Store, task_id: &str, last: &mut u64, tx: &mpsc::Sender<pb::TaskEvent>) -> bool {
    loop {
        let batch = match store.events_after(task_id, *last, REPLAY_BATCH) {
            Ok(b) => b,
            Err(error) => {
                tracing::error!(task_id, %error, "cannot read task events");
                return false;
            }
        };
        let n = batch.len();
        for ev in batch {
            *last = ev.seq;
            if tx.send(ev).await.is_err() {
                return false;
            }
        }
        if n < REPLAY_BATCH {
            return true;
        }
    }
}

/// Holds the body still: execution's halt command, one bridge step.
async fn halt(clients: &Clients, task_id: &str, dt: f64, reason: &str) {
    let mut c = clients.clone();
    let limit = Duration::from_secs(2);
    let req = pb::HaltRequest { session_id: task_id.to_owned(), reason: reason.to_owned() };
    let command = match tokio::time::timeout(limit, c.execution.halt(req)).await {
        Ok(Ok(r)) => r.into_inner().command.unwrap_or_default(),
        Ok(Err(status)) => {
            tracing::warn!(task_id, %status, "execution.Halt failed; stepping the body with an empty command");
            pb::BodyCommand::default()
        }
        Err(_) => {
            tracing::warn!(task_id, "execution.Halt timed out; stepping the body with an empty command");
            pb::BodyCommand::default()
        }
    };
    let step = pb::StepBodyRequest { command: Some(command), dt };
    match tokio::time::timeout(limit, c.bridge.step(step)).await {
        Ok(Ok(_)) => {}
        Ok(Err(status)) => tracing::warn!(task_id, %status, "bridge.Step failed while halting"),
        Err(_) => tracing::warn!(task_id, "bridge.Step timed out while halting"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manager() -> Result<Arc<Manager>, AgentError> {
        Manager::new(&AgentConfig::default(), BridgeBackend::Sim, Store::open(crate::store::MEMORY)?)
    }

    #[test]
    fn keep_scene_is_refused_with_a_scene_or_a_seed() -> Result<(), AgentError> {
        let m = manager()?;
        let tidy = "Help me tidy up the desk";
        let keep = pb::TaskOptions { keep_scene: true, ..Default::default() };
        assert_eq!(m.validate(tidy, "", keep.clone())?.options, keep);
        for (options, names) in [
            (pb::TaskOptions { scene: Some("tidy-desk".to_owned()), ..keep.clone() }, "options.scene"),
            (pb::TaskOptions { seed: Some(1), ..keep.clone() }, "options.seed"),
            (
                pb::TaskOptions { scene: Some("tidy-desk".to_owned()), seed: Some(1), ..keep.clone() },
                "options.scene and options.seed",
            ),
        ] {
            match m.validate(tidy, "", options.clone()) {
                Err(AgentError::InvalidArgument(msg)) => {
                    assert!(msg.starts_with("options.keep_scene: "), "{msg}");
                    assert!(msg.contains(names), "{msg}");
                }
                other => panic!("{options:?}: {other:?}"),
            }
        }
        // Without keep_scene, scene and seed are fine.
        let reset = pb::TaskOptions { scene: Some("tidy-desk".to_owned()), seed: Some(1), ..Default::default() };
        assert_eq!(m.validate(tidy, "", reset.clone())?.options, reset);
        Ok(())
    }
}
