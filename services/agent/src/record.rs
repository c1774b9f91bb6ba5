//! The episode record: one JSONL file per task, `<episodes_dir>/<task_id>.jsonl`.
//!
//! The first line is the header (`"type": "task"`): task id, instruction,
//! robot, options (ablations, scene, seed) — everything needed to run the
//! same episode again from its seed. Each further line is one event
//! (`"type": "event"`): seq, observation stamp, kind, state, message, the
//! subtask and its status, the failing predicates (path, key, measure,
//! margin) and the verdict's status, and the plan revision for PLAN events.
//! `command_digest` is the chained digest of every body command the loop had
//! sent when the event was emitted (see `TaskEvent.command_digest`), `null`
//! before the first command: two records of the same scene and seed can be
//! compared command stream against command stream.
//!
//! [`replay`] folds a record back into the task it describes with the same
//! reducer the runner uses, so a record can be checked against the store or
//! inspected without the agent.

use crate::task;
use cybo_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

/// The header line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Always `"task"`.
    pub r#type: String,
    /// The task.
    pub task_id: String,
    /// What the person said.
    pub instruction: String,
    /// The robot.
    pub robot: String,
    /// Ablations, scene and seed.
    pub options: crate::json::OptionsBody,
    /// Wall-clock bookkeeping.
    pub created_unix_ms: i64,
}

/// A failing predicate in an event line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Failing {
    /// Its path in the subtask.
    pub path: String,
    /// The predicate key.
    pub key: String,
    /// φ, in the key's unit.
    pub measure: Option<f64>,
    /// Signed distance to the threshold.
    pub margin: Option<f64>,
}

/// One event line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Line {
    /// Always `"event"`.
    pub r#type: String,
    /// The event's seq.
    pub seq: u64,
    /// Observation time, seconds.
    pub stamp_sec: Option<f64>,
    /// `STATE`, `PLAN`, `SUBTASK`, `VERDICT`, `RECOVERY`, `LOG`.
    pub kind: String,
    /// The task state (STATE events).
    pub state: Option<String>,
    /// The event's message.
    pub message: String,
    /// The subtask concerned.
    pub subtask_id: Option<u32>,
    /// Its status (SUBTASK and VERDICT events).
    pub status: Option<String>,
    /// Retries used (SUBTASK events).
    pub retries: Option<u32>,
    /// Whether the verdict was uncertain.
    pub uncertain: Option<bool>,
    /// The predicates not satisfied (VERDICT events).
    pub failing: Vec<Failing>,
    /// Chained digest of the body commands sent before this event.
    pub command_digest: Option<String>,
    /// The full event, protobuf-encoded as base-16, so replay is lossless.
    pub raw: String,
}

/// Writes one task's record.
#[derive(Debug)]
pub struct Recorder {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| s.get(i..i + 2).and_then(|h| u8::from_str_radix(h, 16).ok())).collect()
}

/// The record's path of `task_id` in `dir`.
pub fn path_of(dir: &Path, task_id: &str) -> PathBuf {
    dir.join(format!("{task_id}.jsonl"))
}

impl Recorder {
    /// Opens (appending: a resumed task continues its record) the record of
    /// `task` in `dir`; writes the header when the file is new.
    pub fn open(dir: &Path, task: &pb::Task) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let path = path_of(dir, &task.task_id);
        let fresh = !path.exists();
        let file = std::fs::OpenOptions::new().create(true).append(true).open(&path)?;
        let mut rec = Recorder { path, file: std::io::BufWriter::new(file) };
        if fresh {
            let header = Header {
                r#type: "task".to_owned(),
                task_id: task.task_id.clone(),
                instruction: task.instruction.clone(),
                robot: task.robot.clone(),
                options: crate::json::OptionsBody::from(&task.options.clone().unwrap_or_default()),
                created_unix_ms: task.created_unix_ms,
            };
            rec.write_json(&header)?;
        }
        Ok(rec)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_json<T: Serialize>(&mut self, value: &T) -> std::io::Result<()> {
        serde_json::to_writer(&mut self.file, value)?;
        self.file.write_all(b"\n")?;
        self.file.flush()
    }

    /// Appends one event.
    pub fn event(&mut self, e: &pb::TaskEvent) -> std::io::Result<()> {
        self.write_json(&line_of(e))
    }
}

/// The record line of an event.
pub fn line_of(e: &pb::TaskEvent) -> Line {
    let state = pb::TaskState::try_from(e.state).ok().filter(|s| *s != pb::TaskState::Unspecified);
    let (subtask_id, status, retries) = match (&e.subtask, &e.verdict) {
        (Some(s), _) => (Some(s.subtask_id), Some(task::subtask_status_name(s.status).to_owned()), Some(s.retries)),
        (None, Some(v)) => (Some(v.subtask_id), Some(task::subtask_status_name(v.status).to_owned()), None),
        (None, None) => (None, None, None),
    };
    let failing = e
        .verdict
        .iter()
        .flat_map(|v| v.predicates.iter().filter(|p| !p.satisfied))
        .map(|p| Failing {
            path: p.path.clone(),
            key: p.predicate.as_ref().map(|k| k.key.clone()).unwrap_or_default(),
            measure: p.measure,
            margin: p.margin,
        })
        .collect();
    Line {
        r#type: "event".to_owned(),
        seq: e.seq,
        stamp_sec: e.stamp.map(|s| s.nanos as f64 * 1e-9),
        kind: task::kind_name(e.kind).to_owned(),
        state: state.map(|s| task::state_name(s).to_owned()),
        message: e.message.clone(),
        subtask_id,
        status,
        retries,
        uncertain: e.verdict.as_ref().map(|v| v.uncertain),
        failing,
        command_digest: (!e.command_digest.is_empty()).then(|| e.command_digest.clone()),
        raw: hex(&prost::Message::encode_to_vec(e)),
    }
}

/// Why a record could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A line is not what the format says.
    #[error("{path}:{line}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}

/// A replayed record: its header, every event, and the task they add up to.
#[derive(Debug, Clone)]
pub struct Replay {
    /// The header line.
    pub header: Header,
    /// The events, in file order.
    pub events: Vec<pb::TaskEvent>,
    /// The task as the events leave it.
    pub task: pb::Task,
}

/// Reads a record and folds its events into the task they describe.
pub fn replay(path: &Path) -> Result<Replay, RecordError> {
    let io = |source| RecordError::Io { path: path.to_owned(), source };
    let file = std::fs::File::open(path).map_err(io)?;
    let fmt = |line: usize, reason: String| RecordError::Format { path: path.to_owned(), line, reason };
    let mut header: Option<Header> = None;
    let mut events = Vec::new();
    for (i, text) in std::io::BufReader::new(file).lines().enumerate() {
        let text = text.map_err(io)?;
        if text.trim().is_empty() {
            continue;
        }
        if header.is_none() {
            header = Some(serde_json::from_str(&text).map_err(|e| fmt(i + 1, format!("bad header: {e}")))?);
            continue;
        }
        let line: Line = serde_json::from_str(&text).map_err(|e| fmt(i + 1, format!("bad event line: {e}")))?;
        let bytes = unhex(&line.raw).ok_or_else(|| fmt(i + 1, "`raw` is not base-16".to_owned()))?;
        let ev = <pb::TaskEvent as prost::Message>::decode(bytes.as_slice())
            .map_err(|e| fmt(i + 1, format!("`raw` is not a TaskEvent: {e}")))?;
        events.push(ev);
    }
    let header = header.ok_or_else(|| fmt(1, "empty record".to_owned()))?;
    let mut t = pb::Task {
        task_id: header.task_id.clone(),
        instruction: header.instruction.clone(),
        robot: header.robot.clone(),
        created_unix_ms: header.created_unix_ms,
        options: Some(header.options.clone().into()),
        ..Default::default()
    };
    for e in &events {
        let at = t.updated_unix_ms;
        task::apply_event(&mut t, e, at);
    }
    Ok(Replay { header, events, task: t })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_replays_to_the_same_task() -> Result<(), Box<dyn std::error::Error>> {
        let dir = std::env::temp_dir().join(format!("cybo-agent-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let task =
            pb::Task { task_id: "t7".into(), instruction: "tidy".into(), robot: "g1".into(), ..Default::default() };
        let mut rec = Recorder::open(&dir, &task)?;
        let verdict = pb::TaskEvent {
            seq: 2,
            kind: pb::TaskEventKind::Verdict as i32,
            stamp: Some(pb::Stamp { nanos: 1_500_000_000 }),
            verdict: Some(pb::Verdict {
                subtask_id: 1,
                status: pb::SubtaskStatus::InProgress as i32,
                predicates: vec![pb::PredicateResult {
                    path: "success_conditions[0]".into(),
                    predicate: Some(pb::Predicate { key: "SUPPORTED_BY".into(), ..Default::default() }),
                    measure: Some(0.25),
                    ..Default::default()
                }],
                ..Default::default()
            }),
            ..Default::default()
        };
        rec.event(&task::state_event("t7", pb::TaskState::Running, "running"))?;
        rec.event(&verdict)?;
        rec.event(&task::state_event("t7", pb::TaskState::Failed, "subtask 1 failed"))?;
        let path = rec.path().to_owned();
        drop(rec);
        let text = std::fs::read_to_string(&path)?;
        let second: Line = serde_json::from_str(text.lines().nth(2).unwrap_or_default())?;
        assert_eq!(second.kind, "VERDICT");
        assert_eq!(second.failing[0].key, "SUPPORTED_BY");
        assert_eq!(second.stamp_sec, Some(1.5));
        let r = replay(&path)?;
        assert_eq!(r.events.len(), 3);
        assert_eq!(task::state_of(&r.task), pb::TaskState::Failed);
        assert_eq!(r.task.outcome, "subtask 1 failed");
        assert_eq!(r.task.last_verdict.map(|v| v.subtask_id), Some(1));
        std::fs::write(&path, "{\"type\":\"task\"}\n")?;
        assert!(matches!(replay(&path), Err(RecordError::Format { line: 1, .. })));
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }
}
