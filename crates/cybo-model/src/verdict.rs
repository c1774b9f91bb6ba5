//! Verdicts, diagnostics and the feedback record F_t (§III-C, §III-D) as
//! domain types, with conversions to and from the wire types.
//!
//! A [`Verdict`] is what the supervisor says about one subtask at one
//! observation time: the status, the `uncertain` flag, whether to look
//! again, every predicate's eval/sat with its measure φ and margin, and the
//! diagnostics vector d_t. A [`Feedback`] is the record the planner's
//! `Replan` consumes: the subtask, the status, the failing predicates with
//! their grounded arguments, and d_t.
//!
//! Measures and margins may be infinite (e.g. `SUPPORTED_BY` when the object
//! is not over the support at all) but never NaN; diagnostics are finite.
//! (serde_json writes a non-finite number as `null`.)

use std::borrow::Cow;
use std::fmt;
use std::sync::Arc;

use cybo_proto::v1 as pb;
use serde::{Deserialize, Serialize};

use crate::convert::predicate_from_pb;
use crate::plan::Subtask;
use crate::predicate::Predicate;
use crate::validate::ValidationErrors;
use crate::workspace::{Errs, ObjectState, Stamp, object_from_pb};

type Res<T> = Result<T, ValidationErrors>;

/// The discrete subtask status of §III-C.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SubtaskStatus {
    InProgress,
    Done,
    Blocked,
    Failed,
}

impl SubtaskStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            SubtaskStatus::InProgress => "in_progress",
            SubtaskStatus::Done => "done",
            SubtaskStatus::Blocked => "blocked",
            SubtaskStatus::Failed => "failed",
        }
    }
}

impl fmt::Display for SubtaskStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Which set a predicate belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConditionKind {
    Precondition,
    Success,
    /// A safety/feasibility invariant, held throughout the subtask.
    Invariant,
}

/// eval and sat of one predicate at time t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredicateResult {
    /// Path in the subtask, e.g. `success_conditions[0]`.
    pub path: String,
    pub kind: ConditionKind,
    /// Shared with the subtask's history: results do not copy predicates.
    #[serde(with = "arc_predicate")]
    pub predicate: Arc<Predicate>,
    /// φ(k, a; W_t) in the key's unit; `None` when not evaluable.
    pub measure: Option<f64>,
    pub unit: Cow<'static, str>,
    /// eval(p, t).
    pub holds: bool,
    /// sat(p, t).
    pub satisfied: bool,
    /// Consecutive frames it has held, up to now.
    pub stable_count: u32,
    /// Signed distance of φ to the threshold, positive on the holding side.
    pub margin: Option<f64>,
    /// An argument is low-confidence, stale or inconsistent, or φ is not evaluable.
    pub uncertain: bool,
    /// Why it could not be evaluated or is uncertain.
    pub detail: String,
}

/// One named continuous measure of d_t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostic {
    pub name: String,
    pub value: f64,
    pub unit: Cow<'static, str>,
}

mod arc_predicate {
    use super::*;

    pub(super) fn serialize<S: serde::Serializer>(p: &Arc<Predicate>, s: S) -> Result<S::Ok, S::Error> {
        Serialize::serialize(&**p, s)
    }

    pub(super) fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Arc<Predicate>, D::Error> {
        Predicate::deserialize(d).map(Arc::new)
    }
}

/// The supervisor's verdict on one subtask at one observation time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    pub stamp: Stamp,
    pub subtask_id: u32,
    pub status: SubtaskStatus,
    pub uncertain: bool,
    /// Ask for another look before deciding.
    pub reobserve: bool,
    pub predicates: Vec<PredicateResult>,
    pub diagnostics: Vec<Diagnostic>,
    /// Observation time spent on this subtask, s.
    pub elapsed_sec: f64,
    /// Why blocked/failed (or why not done), in words.
    pub reason: String,
}

impl Verdict {
    /// The diagnostic with this name.
    pub fn diagnostic(&self, name: &str) -> Option<f64> {
        self.diagnostics.iter().find(|d| d.name == name).map(|d| d.value)
    }

    /// The result of the predicate at this path.
    pub fn predicate(&self, path: &str) -> Option<&PredicateResult> {
        self.predicates.iter().find(|p| p.path == path)
    }
}

/// An argument of a failing predicate with what it was grounded to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundedArg {
    pub role: String,
    pub r#ref: String,
    /// The object it was grounded to in W_t; `None` for hands and for
    /// entities not (yet) grounded.
    pub object: Option<ObjectState>,
}

/// One element of P_fail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailingPredicate {
    pub path: String,
    pub predicate: Predicate,
    pub args: Vec<GroundedArg>,
    pub measure: Option<f64>,
    pub margin: Option<f64>,
}

/// The feedback record F_t = ⟨τ_i, status, P_fail, d_t⟩.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feedback {
    pub subtask: Subtask,
    pub status: SubtaskStatus,
    pub failing: Vec<FailingPredicate>,
    pub diagnostics: Vec<Diagnostic>,
    pub uncertain: bool,
    pub stamp: Stamp,
    /// Retries spent on this subtask so far.
    pub retries: u32,
}

// ---------------------------------------------------------------------------
// proto -> domain
// ---------------------------------------------------------------------------

fn status_from_pb(raw: i32, path: &str, c: &mut Errs) -> SubtaskStatus {
    match pb::SubtaskStatus::try_from(raw) {
        Ok(pb::SubtaskStatus::InProgress) => SubtaskStatus::InProgress,
        Ok(pb::SubtaskStatus::Done) => SubtaskStatus::Done,
        Ok(pb::SubtaskStatus::Blocked) => SubtaskStatus::Blocked,
        Ok(pb::SubtaskStatus::Failed) => SubtaskStatus::Failed,
        Ok(pb::SubtaskStatus::Unspecified) => {
            c.push(path, "must be set");
            SubtaskStatus::InProgress
        }
        Err(_) => {
            c.push(path, format!("unknown enum value {raw}"));
            SubtaskStatus::InProgress
        }
    }
}

fn kind_from_pb(raw: i32, path: &str, c: &mut Errs) -> ConditionKind {
    match pb::ConditionKind::try_from(raw) {
        Ok(pb::ConditionKind::Precondition) => ConditionKind::Precondition,
        Ok(pb::ConditionKind::Success) => ConditionKind::Success,
        Ok(pb::ConditionKind::Invariant) => ConditionKind::Invariant,
        Ok(pb::ConditionKind::Unspecified) => {
            c.push(path, "must be set");
            ConditionKind::Precondition
        }
        Err(_) => {
            c.push(path, format!("unknown enum value {raw}"));
            ConditionKind::Precondition
        }
    }
}

fn predicate(p: Option<pb::Predicate>, path: &str, c: &mut Errs) -> Option<Predicate> {
    match p {
        None => {
            c.push(path, "must be set");
            None
        }
        Some(p) => match predicate_from_pb(p, path) {
            Ok(p) => Some(p),
            Err(e) => {
                c.0.errors.extend(e.errors);
                None
            }
        },
    }
}

fn opt_not_nan(v: Option<f64>, path: &str, c: &mut Errs) -> Option<f64> {
    v.map(|v| c.not_nan(v, path))
}

fn diagnostics_from_pb(list: Vec<pb::Diagnostic>, base: &str, c: &mut Errs) -> Vec<Diagnostic> {
    list.into_iter()
        .enumerate()
        .map(|(i, d)| {
            let path = format!("{base}[{i}]");
            if d.name.is_empty() {
                c.push(format!("{path}.name"), "must not be empty");
            }
            Diagnostic { value: c.finite(d.value, &format!("{path}.value")), name: d.name, unit: d.unit.into() }
        })
        .collect()
}

impl TryFrom<pb::PredicateResult> for PredicateResult {
    type Error = ValidationErrors;

    fn try_from(r: pb::PredicateResult) -> Res<Self> {
        let mut c = Errs::default();
        let out = result_from_pb(r, "", &mut c);
        c.done(())?;
        out.ok_or_else(ValidationErrors::default)
    }
}

fn join(base: &str, field: &str) -> String {
    if base.is_empty() { field.to_owned() } else { format!("{base}.{field}") }
}

fn result_from_pb(r: pb::PredicateResult, base: &str, c: &mut Errs) -> Option<PredicateResult> {
    if r.path.is_empty() {
        c.push(join(base, "path"), "must not be empty");
    }
    let kind = kind_from_pb(r.kind, &join(base, "kind"), c);
    let predicate = predicate(r.predicate, &join(base, "predicate"), c);
    let measure = opt_not_nan(r.measure, &join(base, "measure"), c);
    let margin = opt_not_nan(r.margin, &join(base, "margin"), c);
    Some(PredicateResult {
        path: r.path,
        kind,
        predicate: Arc::new(predicate?),
        measure,
        unit: r.unit.into(),
        holds: r.holds,
        satisfied: r.satisfied,
        stable_count: r.stable_count,
        margin,
        uncertain: r.uncertain,
        detail: r.detail,
    })
}

impl TryFrom<pb::Verdict> for Verdict {
    type Error = ValidationErrors;

    fn try_from(v: pb::Verdict) -> Res<Self> {
        let mut c = Errs::default();
        let stamp = c.stamp(v.stamp, "stamp");
        let status = status_from_pb(v.status, "status", &mut c);
        let predicates: Vec<_> = v
            .predicates
            .into_iter()
            .enumerate()
            .filter_map(|(i, r)| result_from_pb(r, &format!("predicates[{i}]"), &mut c))
            .collect();
        let diagnostics = diagnostics_from_pb(v.diagnostics, "diagnostics", &mut c);
        let elapsed_sec = c.non_negative(v.elapsed_sec, "elapsed_sec");
        c.done(Verdict {
            stamp,
            subtask_id: v.subtask_id,
            status,
            uncertain: v.uncertain,
            reobserve: v.reobserve,
            predicates,
            diagnostics,
            elapsed_sec,
            reason: v.reason,
        })
    }
}

impl TryFrom<pb::Feedback> for Feedback {
    type Error = ValidationErrors;

    fn try_from(f: pb::Feedback) -> Res<Self> {
        let mut c = Errs::default();
        let subtask = match f.subtask.map(Subtask::try_from) {
            Some(Ok(s)) => Some(s),
            Some(Err(e)) => {
                c.0.errors.extend(e.prefixed("subtask").errors);
                None
            }
            None => {
                c.push("subtask", "must be set");
                None
            }
        };
        let status = status_from_pb(f.status, "status", &mut c);
        let mut failing = Vec::with_capacity(f.failing.len());
        for (i, p) in f.failing.into_iter().enumerate() {
            let base = format!("failing[{i}]");
            if p.path.is_empty() {
                c.push(format!("{base}.path"), "must not be empty");
            }
            let pred = predicate(p.predicate, &format!("{base}.predicate"), &mut c);
            let args = p
                .args
                .into_iter()
                .enumerate()
                .map(|(j, a)| {
                    let path = format!("{base}.args[{j}]");
                    if a.role.is_empty() {
                        c.push(format!("{path}.role"), "must not be empty");
                    }
                    let object = a.object.map(|o| object_from_pb(o, &format!("{path}.object"), &mut c));
                    GroundedArg { role: a.role, r#ref: a.r#ref, object }
                })
                .collect();
            let measure = opt_not_nan(p.measure, &format!("{base}.measure"), &mut c);
            let margin = opt_not_nan(p.margin, &format!("{base}.margin"), &mut c);
            if let Some(predicate) = pred {
                failing.push(FailingPredicate { path: p.path, predicate, args, measure, margin });
            }
        }
        let diagnostics = diagnostics_from_pb(f.diagnostics, "diagnostics", &mut c);
        let stamp = c.stamp(f.stamp, "stamp");
        match subtask {
            Some(subtask) => c.done(Feedback {
                subtask,
                status,
                failing,
                diagnostics,
                uncertain: f.uncertain,
                stamp,
                retries: f.retries,
            }),
            None => Err(c.0),
        }
    }
}

// ---------------------------------------------------------------------------
// domain -> proto
// ---------------------------------------------------------------------------

impl From<SubtaskStatus> for pb::SubtaskStatus {
    fn from(s: SubtaskStatus) -> Self {
        match s {
            SubtaskStatus::InProgress => pb::SubtaskStatus::InProgress,
            SubtaskStatus::Done => pb::SubtaskStatus::Done,
            SubtaskStatus::Blocked => pb::SubtaskStatus::Blocked,
            SubtaskStatus::Failed => pb::SubtaskStatus::Failed,
        }
    }
}

impl From<ConditionKind> for pb::ConditionKind {
    fn from(k: ConditionKind) -> Self {
        match k {
            ConditionKind::Precondition => pb::ConditionKind::Precondition,
            ConditionKind::Success => pb::ConditionKind::Success,
            ConditionKind::Invariant => pb::ConditionKind::Invariant,
        }
    }
}

impl From<&PredicateResult> for pb::PredicateResult {
    fn from(r: &PredicateResult) -> Self {
        pb::PredicateResult {
            path: r.path.clone(),
            kind: pb::ConditionKind::from(r.kind) as i32,
            predicate: Some((&*r.predicate).into()),
            measure: r.measure,
            unit: r.unit.to_string(),
            holds: r.holds,
            satisfied: r.satisfied,
            stable_count: r.stable_count,
            margin: r.margin,
            uncertain: r.uncertain,
            detail: r.detail.clone(),
        }
    }
}

impl From<&Diagnostic> for pb::Diagnostic {
    fn from(d: &Diagnostic) -> Self {
        pb::Diagnostic { name: d.name.clone(), value: d.value, unit: d.unit.to_string() }
    }
}

impl From<&Verdict> for pb::Verdict {
    fn from(v: &Verdict) -> Self {
        pb::Verdict {
            stamp: Some(v.stamp.into()),
            subtask_id: v.subtask_id,
            status: pb::SubtaskStatus::from(v.status) as i32,
            uncertain: v.uncertain,
            reobserve: v.reobserve,
            predicates: v.predicates.iter().map(Into::into).collect(),
            diagnostics: v.diagnostics.iter().map(Into::into).collect(),
            elapsed_sec: v.elapsed_sec,
            reason: v.reason.clone(),
        }
    }
}

impl From<&Feedback> for pb::Feedback {
    fn from(f: &Feedback) -> Self {
        pb::Feedback {
            subtask: Some((&f.subtask).into()),
            status: pb::SubtaskStatus::from(f.status) as i32,
            failing: f
                .failing
                .iter()
                .map(|p| pb::FailingPredicate {
                    path: p.path.clone(),
                    predicate: Some((&p.predicate).into()),
                    args: p
                        .args
                        .iter()
                        .map(|a| pb::GroundedArg {
                            role: a.role.clone(),
                            r#ref: a.r#ref.clone(),
                            object: a.object.as_ref().map(Into::into),
                        })
                        .collect(),
                    measure: p.measure,
                    margin: p.margin,
                })
                .collect(),
            diagnostics: f.diagnostics.iter().map(Into::into).collect(),
            uncertain: f.uncertain,
            stamp: Some(f.stamp.into()),
            retries: f.retries,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predicate::{Op, PredicateKey, PredicateValue};
    use indexmap::IndexMap;
    use proptest::prelude::*;

    fn predicate_strategy() -> impl Strategy<Value = Predicate> {
        (
            prop::sample::select(PredicateKey::all().collect::<Vec<_>>()),
            prop::sample::select(Op::ALL.to_vec()),
            prop_oneof![any::<bool>().prop_map(PredicateValue::Bool), (-5.0f64..5.0).prop_map(PredicateValue::Number)],
            1u32..20,
            proptest::collection::vec(("[a-z]{1,6}", "[a-z]{1,4}_[0-9]"), 0..3),
        )
            .prop_map(|(key, op, value, stable_frames, args)| Predicate {
                key,
                args: args.into_iter().collect::<IndexMap<_, _>>(),
                op,
                value,
                stable_frames,
                categories: vec![],
            })
    }

    fn measure() -> impl Strategy<Value = Option<f64>> {
        prop_oneof![Just(None), Just(Some(f64::INFINITY)), (-10.0f64..10.0).prop_map(Some)]
    }

    fn result_strategy() -> impl Strategy<Value = PredicateResult> {
        (
            "[a-z_]{1,10}\\[[0-9]\\]",
            prop::sample::select(vec![ConditionKind::Precondition, ConditionKind::Success, ConditionKind::Invariant]),
            predicate_strategy(),
            (measure(), "[a-z ]{0,5}", any::<bool>(), any::<bool>(), any::<u32>(), measure(), any::<bool>()),
            "[a-z ]{0,12}",
        )
            .prop_map(|(path, kind, predicate, m, detail)| {
                let (measure, unit, holds, satisfied, stable_count, margin, uncertain) = m;
                PredicateResult {
                    path,
                    kind,
                    predicate: Arc::new(predicate),
                    measure,
                    unit: unit.into(),
                    holds,
                    satisfied,
                    stable_count,
                    margin,
                    uncertain,
                    detail,
                }
            })
    }

    fn diag() -> impl Strategy<Value = Diagnostic> {
        ("[a-z_.]{1,12}", -100.0f64..100.0, "[a-z]{0,4}").prop_map(|(name, value, unit)| Diagnostic {
            name,
            value,
            unit: unit.into(),
        })
    }

    fn status() -> impl Strategy<Value = SubtaskStatus> {
        prop::sample::select(vec![
            SubtaskStatus::InProgress,
            SubtaskStatus::Done,
            SubtaskStatus::Blocked,
            SubtaskStatus::Failed,
        ])
    }

    fn verdict() -> impl Strategy<Value = Verdict> {
        (
            0i64..i64::MAX / 2,
            any::<u32>(),
            status(),
            any::<bool>(),
            any::<bool>(),
            proptest::collection::vec(result_strategy(), 0..4),
            proptest::collection::vec(diag(), 0..5),
            0.0f64..1000.0,
            "[a-z ]{0,20}",
        )
            .prop_map(
                |(n, subtask_id, status, uncertain, reobserve, predicates, diagnostics, elapsed_sec, reason)| Verdict {
                    stamp: Stamp::from_nanos(n),
                    subtask_id,
                    status,
                    uncertain,
                    reobserve,
                    predicates,
                    diagnostics,
                    elapsed_sec,
                    reason,
                },
            )
    }

    fn appendix_subtask() -> Subtask {
        let plan = crate::parse_plan_json(include_str!("../tests/fixtures/appendix.json"));
        match plan {
            Ok(mut p) => p.subtasks.remove(0),
            Err(e) => panic!("appendix fixture: {e}"),
        }
    }

    fn feedback() -> impl Strategy<Value = Feedback> {
        let ws = crate::workspace::tests::workspace();
        (
            status(),
            proptest::collection::vec((predicate_strategy(), measure(), measure()), 0..3),
            ws,
            proptest::collection::vec(diag(), 0..3),
            any::<bool>(),
            0i64..1_000_000_000,
            0u32..5,
        )
            .prop_map(move |(status, fails, ws, diagnostics, uncertain, n, retries)| {
                let failing = fails
                    .into_iter()
                    .enumerate()
                    .map(|(i, (predicate, measure, margin))| {
                        let args = predicate
                            .args
                            .iter()
                            .map(|(role, r)| GroundedArg {
                                role: role.clone(),
                                r#ref: r.clone(),
                                object: ws.objects.get(i).cloned(),
                            })
                            .collect();
                        FailingPredicate { path: format!("success_conditions[{i}]"), predicate, args, measure, margin }
                    })
                    .collect();
                Feedback {
                    subtask: appendix_subtask(),
                    status,
                    failing,
                    diagnostics,
                    uncertain,
                    stamp: Stamp::from_nanos(n),
                    retries,
                }
            })
    }

    fn wire_trip<P: prost::Message + Default>(p: &P) -> Result<P, TestCaseError> {
        let bytes = p.encode_to_vec();
        P::decode(bytes.as_slice()).map_err(|e| TestCaseError::fail(e.to_string()))
    }

    proptest! {
        #[test]
        fn verdict_round_trip(v in verdict()) {
            let wire = wire_trip(&pb::Verdict::from(&v))?;
            let back = Verdict::try_from(wire).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(back, v);
        }

        #[test]
        fn feedback_round_trip(f in feedback()) {
            let wire = wire_trip(&pb::Feedback::from(&f))?;
            let back = Feedback::try_from(wire).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(back, f);
        }
    }

    #[test]
    fn bad_verdicts_name_the_field() {
        let mut v = pb::Verdict { stamp: Some(pb::Stamp { nanos: 1 }), status: 0, ..Default::default() };
        v.predicates.push(pb::PredicateResult {
            path: "preconditions[0]".into(),
            kind: pb::ConditionKind::Precondition as i32,
            predicate: None,
            measure: Some(f64::NAN),
            ..Default::default()
        });
        v.diagnostics.push(pb::Diagnostic { name: "x".into(), value: f64::INFINITY, unit: "m".into() });
        v.elapsed_sec = -1.0;
        let paths = Verdict::try_from(v).err().map(|e| e.paths().join(",")).unwrap_or_default();
        assert_eq!(paths, "status,predicates[0].predicate,predicates[0].measure,diagnostics[0].value,elapsed_sec");
    }

    #[test]
    fn feedback_subtask_errors_are_prefixed() {
        let mut st = pb::Subtask::from(&appendix_subtask());
        st.preconditions[0].key = "FLYING".into();
        let f = pb::Feedback { subtask: Some(st), status: pb::SubtaskStatus::Failed as i32, ..Default::default() };
        let paths = Feedback::try_from(f).err().map(|e| e.paths().join(",")).unwrap_or_default();
        assert_eq!(paths, "subtask.preconditions[0].key,stamp");
    }
}
