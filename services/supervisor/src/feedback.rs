//! The feedback record F_t = ⟨τ_i, status, P_fail, d_t⟩ (§III-D).
//!
//! P_fail is the unsatisfied preconditions when the status is `blocked`, and
//! the unsatisfied success conditions (plus any invariant that does not hold)
//! when it is `failed`. Every failing predicate carries its arguments with the
//! object each was grounded to in W_t.

use cybo_model::{
    ConditionKind, FailingPredicate, Feedback, GroundedArg, PredicateResult, Subtask, SubtaskStatus, Verdict,
    WorkspaceState,
};

fn failing(r: &PredicateResult, status: SubtaskStatus) -> bool {
    match (status, r.kind) {
        (SubtaskStatus::Blocked, ConditionKind::Precondition) => !r.satisfied,
        (SubtaskStatus::Failed, ConditionKind::Success) => !r.satisfied,
        (SubtaskStatus::Failed, ConditionKind::Invariant) => !r.holds,
        _ => false,
    }
}

/// F_t for a `blocked` or `failed` verdict; `None` otherwise.
pub fn feedback(subtask: &Subtask, verdict: &Verdict, workspace: &WorkspaceState, retries: u32) -> Option<Feedback> {
    if !matches!(verdict.status, SubtaskStatus::Blocked | SubtaskStatus::Failed) {
        return None;
    }
    let failing = verdict
        .predicates
        .iter()
        .filter(|r| failing(r, verdict.status))
        .map(|r| FailingPredicate {
            path: r.path.clone(),
            predicate: (*r.predicate).clone(),
            args: r
                .predicate
                .args
                .iter()
                .map(|(role, rf)| GroundedArg {
                    role: role.clone(),
                    r#ref: rf.clone(),
                    object: workspace.object(rf).cloned(),
                })
                .collect(),
            measure: r.measure,
            margin: r.margin,
        })
        .collect();
    Some(Feedback {
        subtask: subtask.clone(),
        status: verdict.status,
        failing,
        diagnostics: verdict.diagnostics.clone(),
        uncertain: verdict.uncertain,
        stamp: verdict.stamp,
        retries,
    })
}
