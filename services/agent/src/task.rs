//! The task record and how events change it: one reducer, used by the task
//! runner, by the store's startup recovery and by episode-record replay, so
//! the three can never disagree.

use cybo_proto::v1 as pb;

/// Whether a task in `state` has ended for good.
pub fn is_terminal(state: pb::TaskState) -> bool {
    matches!(state, pb::TaskState::Succeeded | pb::TaskState::Failed | pb::TaskState::Cancelled)
}

/// Whether a task in `state` still runs (or waits to run).
pub fn is_active(state: pb::TaskState) -> bool {
    matches!(state, pb::TaskState::Queued | pb::TaskState::Planning | pb::TaskState::Running)
}

/// The state of `task`, unknown values read as unspecified.
pub fn state_of(task: &pb::Task) -> pb::TaskState {
    pb::TaskState::try_from(task.state).unwrap_or(pb::TaskState::Unspecified)
}

/// `RUNNING` for `TASK_STATE_RUNNING`.
pub fn state_name(state: pb::TaskState) -> &'static str {
    state.as_str_name().trim_start_matches("TASK_STATE_")
}

/// `VERDICT` for `TASK_EVENT_KIND_VERDICT`.
pub fn kind_name(kind: i32) -> &'static str {
    pb::TaskEventKind::try_from(kind)
        .unwrap_or(pb::TaskEventKind::Unspecified)
        .as_str_name()
        .trim_start_matches("TASK_EVENT_KIND_")
}

/// `DONE` for `SUBTASK_STATUS_DONE`.
pub fn subtask_status_name(status: i32) -> &'static str {
    pb::SubtaskStatus::try_from(status)
        .unwrap_or(pb::SubtaskStatus::Unspecified)
        .as_str_name()
        .trim_start_matches("SUBTASK_STATUS_")
}

/// Applies one event to the task record: the state (and, when it ends the
/// task, the outcome), plan revisions, per-subtask progress, the last verdict.
pub fn apply_event(task: &mut pb::Task, event: &pb::TaskEvent, now_ms: i64) {
    let kind = pb::TaskEventKind::try_from(event.kind).unwrap_or(pb::TaskEventKind::Unspecified);
    match kind {
        pb::TaskEventKind::State => {
            let state = pb::TaskState::try_from(event.state).unwrap_or(pb::TaskState::Unspecified);
            if state != pb::TaskState::Unspecified {
                task.state = state as i32;
                if is_terminal(state) || state == pb::TaskState::Interrupted {
                    task.outcome = event.message.clone();
                }
            }
        }
        pb::TaskEventKind::Plan => {
            if let Some(rev) = &event.plan {
                match task.plans.iter_mut().find(|p| p.revision == rev.revision) {
                    Some(p) => *p = rev.clone(),
                    None => task.plans.push(rev.clone()),
                }
            }
        }
        pb::TaskEventKind::Subtask => {
            if let Some(s) = &event.subtask {
                match task.subtasks.iter_mut().find(|p| p.subtask_id == s.subtask_id) {
                    Some(p) => *p = s.clone(),
                    None => task.subtasks.push(s.clone()),
                }
            }
        }
        pb::TaskEventKind::Verdict => {
            if event.verdict.is_some() {
                task.last_verdict = event.verdict.clone();
            }
        }
        pb::TaskEventKind::Recovery | pb::TaskEventKind::Log | pb::TaskEventKind::Unspecified => {}
    }
    task.updated_unix_ms = now_ms;
}

/// Unix milliseconds now (bookkeeping only; the loop never reads it).
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// A state event (seq is assigned by the store).
pub fn state_event(task_id: &str, state: pb::TaskState, message: impl Into<String>) -> pb::TaskEvent {
    pb::TaskEvent {
        task_id: task_id.to_owned(),
        kind: pb::TaskEventKind::State as i32,
        state: state as i32,
        message: message.into(),
        ..Default::default()
    }
}

/// A log event (seq is assigned by the store).
pub fn log_event(task_id: &str, message: impl Into<String>) -> pb::TaskEvent {
    pb::TaskEvent {
        task_id: task_id.to_owned(),
        kind: pb::TaskEventKind::Log as i32,
        message: message.into(),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reducer_tracks_state_plans_subtasks_and_verdicts() {
        let mut t = pb::Task { task_id: "t".into(), state: pb::TaskState::Queued as i32, ..Default::default() };
        apply_event(&mut t, &state_event("t", pb::TaskState::Running, "running"), 5);
        assert_eq!(state_of(&t), pb::TaskState::Running);
        assert_eq!(t.outcome, "");
        let plan = pb::TaskEvent {
            kind: pb::TaskEventKind::Plan as i32,
            plan: Some(pb::PlanRevision { revision: 1, plan: None, reason: "initial".into() }),
            ..Default::default()
        };
        apply_event(&mut t, &plan, 6);
        apply_event(&mut t, &plan, 6);
        assert_eq!(t.plans.len(), 1);
        for status in [pb::SubtaskStatus::InProgress, pb::SubtaskStatus::Done] {
            let ev = pb::TaskEvent {
                kind: pb::TaskEventKind::Subtask as i32,
                subtask: Some(pb::SubtaskProgress { subtask_id: 3, status: status as i32, ..Default::default() }),
                ..Default::default()
            };
            apply_event(&mut t, &ev, 7);
        }
        assert_eq!(t.subtasks.len(), 1);
        assert_eq!(subtask_status_name(t.subtasks[0].status), "DONE");
        let v = pb::TaskEvent {
            kind: pb::TaskEventKind::Verdict as i32,
            verdict: Some(pb::Verdict { subtask_id: 3, ..Default::default() }),
            ..Default::default()
        };
        apply_event(&mut t, &v, 8);
        assert_eq!(t.last_verdict.as_ref().map(|v| v.subtask_id), Some(3));
        apply_event(&mut t, &state_event("t", pb::TaskState::Failed, "planner down"), 9);
        assert_eq!(t.outcome, "planner down");
        assert_eq!(t.updated_unix_ms, 9);
        assert!(is_terminal(state_of(&t)));
        assert_eq!(state_name(pb::TaskState::Interrupted), "INTERRUPTED");
        assert_eq!(kind_name(pb::TaskEventKind::Verdict as i32), "VERDICT");
    }
}
