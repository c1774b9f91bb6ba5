//! The task store: SQLite, embedded (compiled in), in WAL mode with
//! `synchronous = FULL`, so a commit that returned is on disk and survives a
//! `kill -9` of the process (and a power cut).
//!
//! Tables:
//! - `tasks`: one row per task (indexed columns plus the whole `Task` record,
//!   protobuf-encoded), in submission order;
//! - `events`: every task event, keyed by `(task_id, seq)`;
//! - `plan_revisions`: every plan revision of every task;
//! - `verdicts`: a summary of every verdict event (status, uncertain, the
//!   failing predicate paths, the reason).
//!
//! An event and the task record it changes are written in one transaction;
//! the store assigns the event's `seq` (1, 2, ... per task), so a resumed
//! task keeps numbering where it stopped. Callers publish an event to
//! watchers only after [`Store::append`] returned: what a watcher saw is
//! durable.

use crate::error::AgentError;
use crate::task;
use cybo_proto::v1 as pb;
use prost::Message;
use rusqlite::{Connection, OptionalExtension, params};
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

/// The in-memory store's path.
pub const MEMORY: &str = ":memory:";

/// Most tasks one `list` page returns.
pub const MAX_PAGE_SIZE: u32 = 100;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS tasks (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    task_id     TEXT NOT NULL UNIQUE,
    robot       TEXT NOT NULL,
    state       INTEGER NOT NULL,
    created_ms  INTEGER NOT NULL,
    updated_ms  INTEGER NOT NULL,
    record      BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS tasks_by_state ON tasks(state);
CREATE TABLE IF NOT EXISTS events (
    task_id     TEXT NOT NULL,
    seq         INTEGER NOT NULL,
    kind        INTEGER NOT NULL,
    record      BLOB NOT NULL,
    PRIMARY KEY (task_id, seq)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS plan_revisions (
    task_id     TEXT NOT NULL,
    revision    INTEGER NOT NULL,
    reason      TEXT NOT NULL,
    plan        BLOB NOT NULL,
    PRIMARY KEY (task_id, revision)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS verdicts (
    task_id     TEXT NOT NULL,
    seq         INTEGER NOT NULL,
    subtask_id  INTEGER NOT NULL,
    status      TEXT NOT NULL,
    uncertain   INTEGER NOT NULL,
    failing     TEXT NOT NULL,
    reason      TEXT NOT NULL,
    PRIMARY KEY (task_id, seq)
) WITHOUT ROWID;
";

/// Where an interrupted task can pick up: its latest plan revision and the
/// subtasks already done (in that revision's order).
#[derive(Debug, Clone, PartialEq)]
pub struct ResumePoint {
    /// The latest plan revision.
    pub revision: Option<pb::PlanRevision>,
    /// Subtasks whose last status was DONE.
    pub completed_subtask_ids: Vec<u32>,
    /// Retries used so far, per subtask.
    pub retries: Vec<(u32, u32)>,
}

/// One verdict summary row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VerdictSummary {
    /// The event it came with.
    pub seq: u64,
    /// The subtask judged.
    pub subtask_id: u32,
    /// `IN_PROGRESS`, `DONE`, ...
    pub status: String,
    /// The supervisor was unsure.
    pub uncertain: bool,
    /// Paths of the predicates not satisfied, comma-separated.
    pub failing: String,
    /// Why blocked or failed.
    pub reason: String,
}

/// The SQLite task store.
#[derive(Debug)]
pub struct Store {
    conn: Mutex<Connection>,
}

fn corrupt(what: &str, e: impl std::fmt::Display) -> AgentError {
    AgentError::Corrupt(format!("{what}: {e}"))
}

fn i64_of(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

impl Store {
    /// Opens (creating if needed) the store at `path`; [`MEMORY`] keeps it in memory.
    pub fn open(path: &str) -> Result<Self, AgentError> {
        let conn = if path == MEMORY {
            Connection::open_in_memory()?
        } else {
            if let Some(dir) = Path::new(path).parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .map_err(|e| AgentError::Internal(format!("cannot create {}: {e}", dir.display())))?;
            }
            Connection::open(path)?
        };
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        if path != MEMORY {
            let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
            if !mode.eq_ignore_ascii_case("wal") {
                return Err(AgentError::Internal(format!("the task store refused WAL mode (got {mode})")));
            }
        }
        conn.execute_batch("PRAGMA synchronous = FULL;")?;
        conn.execute_batch(SCHEMA)?;
        Ok(Self { conn: Mutex::new(conn) })
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock leaves SQLite consistent (every
        // write is a transaction), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Whether the database answers.
    pub fn ping(&self) -> Result<(), AgentError> {
        self.conn().query_row("SELECT 1", [], |_| Ok(()))?;
        Ok(())
    }

    /// Stores a new task with its first event (QUEUED), in one transaction,
    /// and returns the task with its id. `make_id` gets the task's number
    /// (1, 2, ... in this store).
    pub fn create(
        &self,
        mut task: pb::Task,
        make_id: impl FnOnce(u64) -> String,
    ) -> Result<(pb::Task, pb::TaskEvent), AgentError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let next: i64 = tx.query_row("SELECT COALESCE(MAX(id), 0) + 1 FROM tasks", [], |r| r.get(0))?;
        task.task_id = make_id(u64::try_from(next).unwrap_or(0));
        let mut event = task::state_event(&task.task_id, pb::TaskState::Queued, "queued");
        event.seq = 1;
        task.state = pb::TaskState::Queued as i32;
        tx.execute(
            "INSERT INTO tasks (id, task_id, robot, state, created_ms, updated_ms, record) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                next,
                task.task_id,
                task.robot,
                task.state,
                task.created_unix_ms,
                task.updated_unix_ms,
                task.encode_to_vec()
            ],
        )?;
        insert_event(&tx, &event)?;
        tx.commit()?;
        Ok((task, event))
    }

    /// Appends `event` to its task and stores `task` (already updated by the
    /// event) in one transaction. Assigns and returns the event's `seq`.
    pub fn append(&self, task: &pb::Task, event: &mut pb::TaskEvent) -> Result<u64, AgentError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let last: i64 =
            tx.query_row("SELECT COALESCE(MAX(seq), 0) FROM events WHERE task_id = ?1", [&task.task_id], |r| r.get(0))?;
        event.seq = u64::try_from(last).unwrap_or(0) + 1;
        event.task_id = task.task_id.clone();
        insert_event(&tx, event)?;
        let updated = tx.execute(
            "UPDATE tasks SET state = ?2, updated_ms = ?3, record = ?4 WHERE task_id = ?1",
            params![task.task_id, task.state, task.updated_unix_ms, task.encode_to_vec()],
        )?;
        if updated != 1 {
            return Err(AgentError::TaskNotFound(task.task_id.clone()));
        }
        tx.commit()?;
        Ok(event.seq)
    }

    /// The task with `task_id`.
    pub fn get(&self, task_id: &str) -> Result<Option<pb::Task>, AgentError> {
        let blob: Option<Vec<u8>> =
            self.conn().query_row("SELECT record FROM tasks WHERE task_id = ?1", [task_id], |r| r.get(0)).optional()?;
        blob.map(|b| pb::Task::decode(b.as_slice()).map_err(|e| corrupt("task record", e))).transpose()
    }

    /// Up to `limit` events of `task_id` with `seq > after_seq`, in order.
    pub fn events_after(&self, task_id: &str, after_seq: u64, limit: usize) -> Result<Vec<pb::TaskEvent>, AgentError> {
        let conn = self.conn();
        let mut stmt =
            conn.prepare_cached("SELECT record FROM events WHERE task_id = ?1 AND seq > ?2 ORDER BY seq LIMIT ?3")?;
        let rows =
            stmt.query_map(params![task_id, i64_of(after_seq), i64_of(limit as u64)], |r| r.get::<_, Vec<u8>>(0))?;
        let mut out = Vec::new();
        for blob in rows {
            out.push(pb::TaskEvent::decode(blob?.as_slice()).map_err(|e| corrupt("event record", e))?);
        }
        Ok(out)
    }

    /// The highest event seq of `task_id` (0: none).
    pub fn last_seq(&self, task_id: &str) -> Result<u64, AgentError> {
        let last: i64 =
            self.conn()
                .query_row("SELECT COALESCE(MAX(seq), 0) FROM events WHERE task_id = ?1", [task_id], |r| r.get(0))?;
        Ok(u64::try_from(last).unwrap_or(0))
    }

    /// One page of tasks, newest first. `page_token` is the `next_page_token`
    /// of the previous page ("" for the first).
    pub fn list(&self, page_size: u32, page_token: &str) -> Result<(Vec<pb::Task>, String), AgentError> {
        let size = page_size.clamp(1, MAX_PAGE_SIZE);
        let before: i64 = if page_token.is_empty() {
            i64::MAX
        } else {
            page_token.parse::<i64>().ok().filter(|n| *n > 0).ok_or_else(|| {
                AgentError::InvalidArgument(format!("page_token {page_token:?} is not a token this agent issued"))
            })?
        };
        let conn = self.conn();
        let mut stmt = conn.prepare_cached("SELECT id, record FROM tasks WHERE id < ?1 ORDER BY id DESC LIMIT ?2")?;
        let rows = stmt
            .query_map(params![before, i64::from(size) + 1], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, Vec<u8>>(1)?)))?;
        let mut tasks = Vec::new();
        let mut ids = Vec::new();
        for row in rows {
            let (id, blob) = row?;
            ids.push(id);
            tasks.push(pb::Task::decode(blob.as_slice()).map_err(|e| corrupt("task record", e))?);
        }
        let next = if tasks.len() > size as usize {
            tasks.truncate(size as usize);
            ids.get(size as usize - 1).map(i64::to_string).unwrap_or_default()
        } else {
            String::new()
        };
        Ok((tasks, next))
    }

    /// Marks every task that was queued or running as INTERRUPTED (the agent
    /// stopped while it ran), with a state event each. Returns their ids.
    pub fn mark_interrupted(&self, message: &str) -> Result<Vec<String>, AgentError> {
        let active: Vec<i32> = [pb::TaskState::Queued, pb::TaskState::Planning, pb::TaskState::Running]
            .into_iter()
            .map(|s| s as i32)
            .collect();
        let ids: Vec<String> = {
            let conn = self.conn();
            let mut stmt = conn.prepare("SELECT task_id FROM tasks WHERE state IN (?1, ?2, ?3) ORDER BY id")?;
            let rows = stmt.query_map(params![active[0], active[1], active[2]], |r| r.get::<_, String>(0))?;
            rows.collect::<Result<_, _>>()?
        };
        for id in &ids {
            if let Some(mut t) = self.get(id)? {
                let mut ev = task::state_event(id, pb::TaskState::Interrupted, message);
                task::apply_event(&mut t, &ev, task::now_ms());
                self.append(&t, &mut ev)?;
            }
        }
        Ok(ids)
    }

    /// Where an interrupted task can pick up.
    pub fn resume_point(&self, task_id: &str) -> Result<ResumePoint, AgentError> {
        let t = self.get(task_id)?.ok_or_else(|| AgentError::TaskNotFound(task_id.to_owned()))?;
        let revision = t.plans.iter().max_by_key(|p| p.revision).cloned();
        let order: Vec<u32> = revision
            .as_ref()
            .and_then(|r| r.plan.as_ref())
            .map(|p| p.subtasks.iter().map(|s| s.subtask_id).collect())
            .unwrap_or_default();
        let done =
            |id: u32| t.subtasks.iter().any(|s| s.subtask_id == id && s.status == pb::SubtaskStatus::Done as i32);
        let completed_subtask_ids = order.iter().copied().filter(|id| done(*id)).collect();
        let retries = t.subtasks.iter().filter(|s| s.retries > 0).map(|s| (s.subtask_id, s.retries)).collect();
        Ok(ResumePoint { revision, completed_subtask_ids, retries })
    }

    /// Every plan revision of `task_id`, in order.
    pub fn plan_revisions(&self, task_id: &str) -> Result<Vec<pb::PlanRevision>, AgentError> {
        let conn = self.conn();
        let mut stmt = conn
            .prepare_cached("SELECT revision, reason, plan FROM plan_revisions WHERE task_id = ?1 ORDER BY revision")?;
        let rows =
            stmt.query_map([task_id], |r| Ok((r.get::<_, u32>(0)?, r.get::<_, String>(1)?, r.get::<_, Vec<u8>>(2)?)))?;
        let mut out = Vec::new();
        for row in rows {
            let (revision, reason, blob) = row?;
            let plan = if blob.is_empty() {
                None
            } else {
                Some(pb::Plan::decode(blob.as_slice()).map_err(|e| corrupt("plan revision", e))?)
            };
            out.push(pb::PlanRevision { revision, plan, reason });
        }
        Ok(out)
    }

    /// Every verdict summary of `task_id`, in order.
    pub fn verdicts(&self, task_id: &str) -> Result<Vec<VerdictSummary>, AgentError> {
        let conn = self.conn();
        let mut stmt = conn.prepare_cached(
            "SELECT seq, subtask_id, status, uncertain, failing, reason FROM verdicts WHERE task_id = ?1 ORDER BY seq",
        )?;
        let rows = stmt.query_map([task_id], |r| {
            Ok(VerdictSummary {
                seq: u64::try_from(r.get::<_, i64>(0)?).unwrap_or(0),
                subtask_id: r.get(1)?,
                status: r.get(2)?,
                uncertain: r.get::<_, i64>(3)? != 0,
                failing: r.get(4)?,
                reason: r.get(5)?,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }
}

fn insert_event(tx: &rusqlite::Transaction<'_>, event: &pb::TaskEvent) -> Result<(), AgentError> {
    tx.execute(
        "INSERT INTO events (task_id, seq, kind, record) VALUES (?1, ?2, ?3, ?4)",
        params![event.task_id, i64_of(event.seq), event.kind, event.encode_to_vec()],
    )?;
    if let Some(rev) = &event.plan {
        tx.execute(
            "INSERT OR REPLACE INTO plan_revisions (task_id, revision, reason, plan) VALUES (?1, ?2, ?3, ?4)",
            params![
                event.task_id,
                rev.revision,
                rev.reason,
                rev.plan.as_ref().map(Message::encode_to_vec).unwrap_or_default()
            ],
        )?;
    }
    if let Some(v) = &event.verdict {
        let failing: Vec<&str> = v.predicates.iter().filter(|p| !p.satisfied).map(|p| p.path.as_str()).collect();
        tx.execute(
            "INSERT INTO verdicts (task_id, seq, subtask_id, status, uncertain, failing, reason) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                event.task_id,
                i64_of(event.seq),
                v.subtask_id,
                task::subtask_status_name(v.status),
                i64::from(v.uncertain),
                failing.join(","),
                v.reason
            ],
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_path(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("cybo-agent-store-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir.join("agent.sqlite3")
    }

    fn new_task(store: &Store, robot: &str) -> Result<pb::Task, AgentError> {
        let t = pb::Task { instruction: "tidy".into(), robot: robot.into(), ..Default::default() };
        Ok(store.create(t, |n| format!("t{n}"))?.0)
    }

    #[test]
    fn tasks_events_plans_and_verdicts_survive_reopening() -> Result<(), AgentError> {
        let path = temp_path("reopen");
        let path_s = path.display().to_string();
        {
            let store = Store::open(&path_s)?;
            let mut t = new_task(&store, "g1")?;
            assert_eq!(t.task_id, "t1");
            let mut ev = task::state_event("t1", pb::TaskState::Running, "running");
            task::apply_event(&mut t, &ev, 1);
            assert_eq!(store.append(&t, &mut ev)?, 2);
            let mut plan = pb::TaskEvent {
                kind: pb::TaskEventKind::Plan as i32,
                plan: Some(pb::PlanRevision {
                    revision: 1,
                    plan: Some(pb::Plan {
                        subtasks: vec![
                            pb::Subtask { subtask_id: 1, ..Default::default() },
                            pb::Subtask { subtask_id: 2, ..Default::default() },
                        ],
                        ..Default::default()
                    }),
                    reason: "initial".into(),
                }),
                ..Default::default()
            };
            task::apply_event(&mut t, &plan, 2);
            store.append(&t, &mut plan)?;
            let mut sub = pb::TaskEvent {
                kind: pb::TaskEventKind::Subtask as i32,
                subtask: Some(pb::SubtaskProgress {
                    subtask_id: 1,
                    status: pb::SubtaskStatus::Done as i32,
                    ..Default::default()
                }),
                ..Default::default()
            };
            task::apply_event(&mut t, &sub, 3);
            store.append(&t, &mut sub)?;
            let mut verdict = pb::TaskEvent {
                kind: pb::TaskEventKind::Verdict as i32,
                verdict: Some(pb::Verdict {
                    subtask_id: 2,
                    status: pb::SubtaskStatus::InProgress as i32,
                    predicates: vec![pb::PredicateResult {
                        path: "success_conditions[0]".into(),
                        ..Default::default()
                    }],
                    ..Default::default()
                }),
                ..Default::default()
            };
            task::apply_event(&mut t, &verdict, 4);
            store.append(&t, &mut verdict)?;
            // The store is dropped without any shutdown, as a crash would.
        }
        let store = Store::open(&path_s)?;
        let interrupted = store.mark_interrupted("the agent stopped while the task ran")?;
        assert_eq!(interrupted, vec!["t1".to_owned()]);
        let t = store.get("t1")?.ok_or_else(|| AgentError::TaskNotFound("t1".into()))?;
        assert_eq!(task::state_of(&t), pb::TaskState::Interrupted);
        assert_eq!(t.outcome, "the agent stopped while the task ran");
        let events = store.events_after("t1", 0, 100)?;
        let seqs: Vec<u64> = events.iter().map(|e| e.seq).collect();
        assert_eq!(seqs, vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(store.events_after("t1", 4, 100)?.len(), 2);
        assert_eq!(store.plan_revisions("t1")?.len(), 1);
        let v = store.verdicts("t1")?;
        assert_eq!(v.len(), 1);
        assert_eq!(v[0].status, "IN_PROGRESS");
        assert_eq!(v[0].failing, "success_conditions[0]");
        let rp = store.resume_point("t1")?;
        assert_eq!(rp.revision.map(|r| r.revision), Some(1));
        assert_eq!(rp.completed_subtask_ids, vec![1]);
        // A second start finds nothing left to interrupt.
        assert!(store.mark_interrupted("again")?.is_empty());
        if let Some(dir) = path.parent() {
            let _ = std::fs::remove_dir_all(dir);
        }
        Ok(())
    }

    #[test]
    fn list_pages_newest_first_and_rejects_foreign_tokens() -> Result<(), AgentError> {
        let store = Store::open(MEMORY)?;
        for _ in 0..5 {
            new_task(&store, "g1")?;
        }
        let (page, next) = store.list(2, "")?;
        let ids: Vec<&str> = page.iter().map(|t| t.task_id.as_str()).collect();
        assert_eq!(ids, ["t5", "t4"]);
        let (page, next) = store.list(2, &next)?;
        assert_eq!(page.iter().map(|t| t.task_id.as_str()).collect::<Vec<_>>(), ["t3", "t2"]);
        let (page, next) = store.list(2, &next)?;
        assert_eq!(page.len(), 1);
        assert!(next.is_empty());
        assert!(matches!(store.list(2, "nope"), Err(AgentError::InvalidArgument(_))));
        assert!(store.get("t9")?.is_none());
        Ok(())
    }
}
