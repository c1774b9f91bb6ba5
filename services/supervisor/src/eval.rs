//! The pure, synchronous core of the supervisor (§III-C):
//! `evaluate(history, subtask, workspace, robot) -> Verdict`.
//!
//! Per predicate p = ⟨k, a, op, v, n⟩ at observation time t:
//! - φ(k, a; W_t) from [`crate::measure`], in the registry's unit;
//! - eval(p, t) = 1(φ op v); a boolean `v` compares φ with the key's default
//!   op and threshold (widened toward holding by `noise_sigmas`·σ of the
//!   arguments, so tolerances follow depth noise) and then with `v`;
//!   a φ that cannot be evaluated gives eval = 0 and marks p uncertain;
//! - sat(p, t) = ∏ eval(p, u) over the last n frames, kept as the count of
//!   consecutive frames it has held (sat ⇔ count ≥ n).
//!
//! Ready = ∧ sat over the preconditions, Done = ∧ sat over the success
//! conditions (keys flagged `invariant` in the registry are invariants
//! wherever they are listed and enter neither). Status, first rule that applies:
//! 1. `failed` when an invariant has been violated (evaluated and false) for
//!    its last n frames;
//! 2. `done` when Ready (or, with [`EvalConfig::latch_ready`], every
//!    precondition has been satisfied at some frame of the attempt; with
//!    [`EvalConfig::done_when_met`], whatever the preconditions) and Done
//!    and nothing is uncertain;
//! 3. `failed` when more than `timeout_sec` of observation time (stamps,
//!    never the wall clock) has passed since the subtask's first frame;
//! 4. `blocked` when not Ready and some precondition does not hold now (the
//!    failing ones are reported); preconditions that hold but not yet for n
//!    frames are settling, not failing;
//! 5. `in_progress` otherwise.
//!
//! Uncertainty: an entity argument whose confidence is below
//! [`EvalConfig::min_confidence`] (below `min_confidence −
//! confidence_hysteresis` when it was confident in the attempt's previous
//! frame), whose track is stale for more than
//! [`EvalConfig::max_stale_frames`], which the grounding marked
//! inconsistent, or whose centroid jumped faster than physics allows
//! between two frames, makes its predicate uncertain; so does a φ that
//! cannot be evaluated. While any counted predicate is uncertain the
//! verdict is `uncertain`, asks to re-observe, and is never `done`.

use cybo_model::{
    ConditionKind, Diagnostic, EffectorState, ObjectState, Op, Pose, Predicate, PredicateKey, PredicateResult,
    PredicateValue, RoleKind, Stamp, Subtask, SubtaskStatus, Vec3, Verdict, WorkspaceState,
};
use std::borrow::Cow;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::measure::{Scene, measure, v3};
use crate::robot::RobotView;

/// Settings of the evaluation. Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// An argument with a lower confidence q makes its predicate uncertain.
    pub min_confidence: f64,
    /// Hysteresis of that test: an argument found confident in the previous
    /// frame of the attempt turns weak only below `min_confidence` minus
    /// this. A confidence hovering at the threshold (a desk segmented by
    /// the head noun of the survey's "coffee table", 0.48–0.52) flipped the
    /// verdict between certain and uncertain frame by frame, and every
    /// uncertain frame holds the arm for a re-observation.
    pub confidence_hysteresis: f64,
    /// A track not seen for more frames than this is stale (uncertain).
    pub max_stale_frames: u32,
    /// Fastest plausible motion of an object between frames, m/s; a larger
    /// centroid jump (beyond `jump_sigmas`·σ) is inconsistent.
    pub max_speed: f64,
    /// Noise allowance of the jump gate, in σ of the two estimates.
    pub jump_sigmas: f64,
    /// Once a precondition has been satisfied it stops gating (it is still
    /// reported): the cup may be hidden by the hand that carries it, and
    /// HOLDING ends when PLACE lets go.
    pub latch_ready: bool,
    /// Every success condition satisfied, nothing uncertain: `done` even
    /// when a precondition fails now, since the subtask's purpose is met
    /// (a hand-over retried after the person took the drink: the hand no
    /// longer holds it, which HOLDING required).
    pub done_when_met: bool,
    /// Shoulder position in the pelvis frame (left; y mirrored for the
    /// right), m. G1: shoulder pitch joint via the waist (URDF).
    pub shoulder_offset: [f64; 3],
    /// Hand radius for NO_COLLISION, m.
    pub hand_radius: f64,
    /// Radius of the body column around the base for NO_COLLISION, m.
    pub base_radius: f64,
    /// Obstacles must reach above this height (m, world z) to hit the body.
    pub floor_clearance: f64,
    /// Obstacles must start below this height (m, world z) to hit the body.
    pub body_height: f64,
    /// The allowed hand workspace in the pelvis frame, m.
    pub arm_workspace_min: [f64; 3],
    pub arm_workspace_max: [f64; 3],
    /// Category of people (not counted by CLEARED).
    pub person_category: String,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            min_confidence: 0.5,
            confidence_hysteresis: 0.05,
            max_stale_frames: 3,
            max_speed: 2.0,
            jump_sigmas: 3.0,
            latch_ready: true,
            done_when_met: true,
            shoulder_offset: [0.004, 0.100, 0.292],
            hand_radius: 0.04,
            base_radius: 0.15,
            floor_clearance: 0.05,
            body_height: 1.3,
            arm_workspace_min: [-0.3, -0.8, -0.6],
            arm_workspace_max: [0.8, 0.8, 0.9],
            person_category: "person".to_owned(),
        }
    }
}

/// Why a frame cannot be evaluated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// Observation time went backwards.
    #[error("workspace.stamp: {got} ns is earlier than the previous frame of this subtask ({previous} ns)")]
    StampRegressed { previous: i64, got: i64 },
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Counter {
    /// Consecutive frames it held, up to now.
    holds: u32,
    /// Consecutive evaluated frames it did not hold (unevaluable frames
    /// neither extend nor break the run).
    fails: u32,
}

#[derive(Debug, PartialEq)]
struct Memo {
    r#ref: String,
    centroid: Vec3,
    sigma: f64,
    /// Weakly seen (confidence under the threshold) in that frame.
    weak: bool,
}

impl Clone for Memo {
    fn clone(&self) -> Self {
        Memo { r#ref: self.r#ref.clone(), centroid: self.centroid, sigma: self.sigma, weak: self.weak }
    }

    fn clone_from(&mut self, other: &Self) {
        self.r#ref.clone_from(&other.r#ref);
        self.centroid = other.centroid;
        self.sigma = other.sigma;
        self.weak = other.weak;
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
struct State {
    frames: u64,
    last: Option<Stamp>,
    ready_latched: bool,
    /// Per predicate: a precondition satisfied earlier in the attempt.
    pre_held: Vec<bool>,
    counters: Vec<Counter>,
    memos: Vec<Memo>,
}

/// The subtask's predicates, shared with the verdicts.
#[derive(Debug, Clone, Default, PartialEq)]
struct Shared {
    predicates: Vec<Arc<Predicate>>,
    paths: Vec<String>,
}

impl Shared {
    /// The path of predicate `i` (`preconditions[i]` or `success_conditions[i − pre_len]`).
    fn path(&mut self, i: usize, pre_len: usize) -> String {
        if self.paths.len() <= i {
            for j in self.paths.len()..=i {
                self.paths.push(if j < pre_len {
                    format!("preconditions[{j}]")
                } else {
                    format!("success_conditions[{}]", j - pre_len)
                });
            }
        }
        self.paths[i].clone()
    }

    /// The shared copy of predicate `i`, refreshed when `p` differs.
    fn get(&mut self, i: usize, p: &Predicate) -> Arc<Predicate> {
        if self.predicates.len() <= i {
            self.predicates.resize_with(i + 1, || Arc::new(p.clone()));
        }
        if *self.predicates[i] != *p {
            self.predicates[i] = Arc::new(p.clone());
        }
        self.predicates[i].clone()
    }
}

/// The per-subtask history the stable-frame rule needs: O(predicates), not
/// O(frames). A frame with the same stamp as the last replaces it (a retried
/// request does not count twice).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct History {
    first: Option<Stamp>,
    state: State,
    before_last: State,
    shared: Shared,
}

impl History {
    pub fn new() -> Self {
        History::default()
    }

    /// Frames evaluated so far.
    pub fn frames(&self) -> u64 {
        self.state.frames
    }

    /// Stamp of the subtask's first frame.
    pub fn first_stamp(&self) -> Option<Stamp> {
        self.first
    }

    /// Whether Ready has held at some frame.
    pub fn ready_reached(&self) -> bool {
        self.state.ready_latched
    }
}

/// What one frame needs per entity argument.
#[derive(Debug, Clone, Copy)]
struct ArgInfo<'a> {
    r#ref: &'a str,
    object: Option<&'a ObjectState>,
    jumped: bool,
    /// The confidence threshold in force for it (with the hysteresis).
    min_q: f64,
}

impl ArgInfo<'_> {
    /// Seen, with a confidence under `min_q`.
    fn weak(&self) -> bool {
        self.object.is_some_and(|o| o.confidence < self.min_q)
    }
}

/// How many of its position σ a faded object must lie beyond its place …
const FAR_SIGMAS: f64 = 3.0;
/// … plus this margin (m), for a placement about it to fail for certain.
const FAR_MARGIN_M: f64 = 0.1;

/// Why INSIDE or SUPPORTED_BY (expected true) fails for certain although
/// its object is stale or weakly seen (`faded`): the object's box was last
/// seen farther from the place's box than [`FAR_SIGMAS`] of its position σ
/// (which grows while it is stale) plus [`FAR_MARGIN_M`] — no plausible
/// move since puts it there. The place itself must not be faded. `None`
/// otherwise. (A bottle knocked out of a tray was seen on the floor 3.5 m
/// away, then went stale while the robot looked at the tray: its INSIDE was
/// left uncertain and the task declared done.)
fn far_from_its_place(p: &Predicate, scene: &Scene<'_>, faded: &[&str]) -> Option<String> {
    let role = match p.key {
        PredicateKey::Inside => "container",
        PredicateKey::SupportedBy => "support",
        _ => return None,
    };
    if p.op != Op::Eq || p.value != PredicateValue::Bool(true) {
        return None;
    }
    let (object, place) = (p.arg("object")?, p.arg(role)?);
    if faded.contains(&place) {
        return None;
    }
    let (o, c) = (scene.object(object)?, scene.object(place)?);
    let gap = cybo_geom::gap_distance(&crate::measure::gbox(&o.aabb), &crate::measure::gbox(&c.aabb));
    let reach = FAR_SIGMAS * o.position_sigma + FAR_MARGIN_M;
    (gap > reach).then(|| {
        format!("`{object}` was last seen {gap:.2} m from `{place}`, beyond {reach:.2} m ({FAR_SIGMAS}σ + {FAR_MARGIN_M} m): not there however stale")
    })
}

/// The first entity argument of `p` in `absent` when `p` asserts that
/// entity's presence somewhere (INSIDE, SUPPORTED_BY, UPRIGHT or VISIBLE
/// expected true); `None` otherwise (a negated or a numeric condition stays
/// unevaluable: absence tells where the entity is not, not where it is).
fn absent_argument<'a>(p: &'a Predicate, absent: &[String]) -> Option<&'a str> {
    let presence = matches!(
        p.key,
        PredicateKey::Inside | PredicateKey::SupportedBy | PredicateKey::Upright | PredicateKey::Visible
    );
    if !presence || p.op != Op::Eq || p.value != PredicateValue::Bool(true) || absent.is_empty() {
        return None;
    }
    let roles = p.key.spec().roles;
    p.args
        .iter()
        .filter(|(role, _)| roles.iter().any(|s| s.name == *role && s.kind == RoleKind::Entity))
        .map(|(_, r)| r.as_str())
        .find(|r| absent.iter().any(|a| a == r))
}

fn kind_of(p: &Predicate, pre: bool) -> ConditionKind {
    if p.key.spec().invariant {
        ConditionKind::Invariant
    } else if pre {
        ConditionKind::Precondition
    } else {
        ConditionKind::Success
    }
}

/// The threshold the boolean form compares φ with: the default, widened by
/// `noise_sigmas`·σ toward holding.
pub fn effective_threshold(key: PredicateKey, sigma: f64) -> f64 {
    let s = key.spec();
    let widen = s.noise_sigmas * sigma;
    match s.default_op {
        Op::Le | Op::Lt => s.default_threshold + widen,
        Op::Ge | Op::Gt => s.default_threshold - widen,
        Op::Eq | Op::Ne => s.default_threshold,
    }
}

/// Signed distance of `phi` to `thr`, positive where `phi op thr` holds.
fn signed(op: Op, phi: f64, thr: f64) -> f64 {
    match op {
        Op::Le | Op::Lt => thr - phi,
        Op::Ge | Op::Gt => phi - thr,
        Op::Eq => -(phi - thr).abs(),
        Op::Ne => (phi - thr).abs(),
    }
}

/// eval(p, t) = 1(φ op v) and the margin, for an evaluable φ; `None` for a
/// value type the key cannot compare (validation rejects those).
pub fn compare(p: &Predicate, phi: f64, sigma: f64) -> Option<(bool, f64, f64)> {
    let spec = p.key.spec();
    match &p.value {
        PredicateValue::Bool(want) => {
            let thr = effective_threshold(p.key, sigma);
            let base = spec.default_op.compare(phi, thr);
            let m0 = signed(spec.default_op, phi, thr);
            let want = match p.op {
                Op::Ne => !want,
                _ => *want,
            };
            Some(if want { (base, m0, thr) } else { (!base, -m0, thr) })
        }
        PredicateValue::Number(v) => Some((p.op.compare(phi, *v), signed(p.op, phi, *v), *v)),
        PredicateValue::Text(_) => None,
    }
}

/// The supervisor's evaluator: a configuration and [`Evaluator::evaluate`].
#[derive(Debug, Clone, Default)]
pub struct Evaluator {
    pub config: EvalConfig,
}

/// [`Evaluator::evaluate`] with the default configuration.
pub fn evaluate(
    history: &mut History,
    subtask: &Subtask,
    workspace: &WorkspaceState,
    robot: Option<&RobotView>,
) -> Result<Verdict, EvalError> {
    Evaluator::default().evaluate(history, subtask, workspace, robot)
}

/// Pushes `<base>.<suffix>` when `value` is finite (no `format!`: this runs
/// about a hundred times a frame).
fn push_diag(out: &mut Vec<Diagnostic>, base: &str, suffix: &str, value: f64, unit: &'static str) {
    if value.is_finite() {
        let mut name = String::with_capacity(base.len() + 1 + suffix.len());
        name.push_str(base);
        if !suffix.is_empty() {
            name.push('.');
            name.push_str(suffix);
        }
        out.push(Diagnostic { name, value, unit: Cow::Borrowed(unit) });
    }
}

impl Evaluator {
    pub fn new(config: EvalConfig) -> Self {
        Evaluator { config }
    }

    /// Evaluates one frame of `subtask` and updates `history`.
    pub fn evaluate(
        &self,
        history: &mut History,
        subtask: &Subtask,
        workspace: &WorkspaceState,
        robot: Option<&RobotView>,
    ) -> Result<Verdict, EvalError> {
        let cfg = &self.config;
        let stamp = workspace.stamp;
        let n_pred = subtask.preconditions.len() + subtask.success_conditions.len();
        if history.state.counters.len() != n_pred {
            *history = History::default();
            history.state.counters = vec![Counter::default(); n_pred];
        }
        match history.state.last {
            Some(last) if stamp < last => {
                return Err(EvalError::StampRegressed { previous: last.nanos, got: stamp.nanos });
            }
            Some(last) if stamp == last => history.state.clone_from(&history.before_last),
            _ => history.before_last.clone_from(&history.state),
        }
        let first = *history.first.get_or_insert(stamp);
        let elapsed = stamp.secs_since(first).max(0.0);

        // Sources: the robot state first, the workspace's copy otherwise.
        let hands: &[EffectorState] = match robot {
            Some(r) if !r.hands.is_empty() => &r.hands,
            _ => &workspace.effectors,
        };
        let base: Option<&Pose> = robot.and_then(|r| r.base_pose.as_ref()).or(workspace.base_pose.as_ref());
        let needs_named = subtask.predicates().any(|(_, p)| p.key == PredicateKey::NoCollision);
        let named = if needs_named { subtask.entity_refs() } else { Vec::new() };
        let scene = Scene { objects: &workspace.objects, hands, base, named: &named };

        // Entity arguments, with the jump gate against the previous frame.
        let mut args: Vec<ArgInfo<'_>> = Vec::with_capacity(8);
        let all = subtask.preconditions.iter().chain(&subtask.success_conditions);
        for p in all.clone() {
            let roles = p.key.spec().roles;
            for (role, r) in &p.args {
                if !roles.iter().any(|s| s.name == role && s.kind == RoleKind::Entity) {
                    continue;
                }
                let r = r.as_str();
                if args.iter().any(|a| a.r#ref == r) {
                    continue;
                }
                let object = scene.object(r);
                let memo = history.state.memos.iter().find(|m| m.r#ref == r);
                let min_q = match memo {
                    Some(m) if !m.weak => cfg.min_confidence - cfg.confidence_hysteresis,
                    _ => cfg.min_confidence,
                };
                let jumped = match (object, history.state.last, memo) {
                    (Some(o), Some(last), Some(m)) => {
                        let dt = stamp.secs_since(last).max(0.0);
                        let allowed =
                            cfg.max_speed * dt + cfg.jump_sigmas * (o.position_sigma.powi(2) + m.sigma.powi(2)).sqrt();
                        (v3(o.centroid) - v3(m.centroid)).norm() > allowed
                    }
                    _ => false,
                };
                args.push(ArgInfo { r#ref: r, object, jumped, min_q });
            }
        }

        let mut predicates = Vec::with_capacity(n_pred);
        let mut diagnostics = Vec::with_capacity(n_pred * 5 + args.len() * 3 + 1);
        let mut next_counters = std::mem::take(&mut history.state.counters);
        let pre_len = subtask.preconditions.len();
        for (i, p) in all.enumerate() {
            let pre = i < pre_len;
            let path = history.shared.path(i, pre_len);
            let kind = kind_of(p, pre);
            let spec = p.key.spec();

            // Uncertainty of the arguments.
            let mut uncertain = false;
            let mut detail = String::new();
            let mut sig2 = 0.0;
            // arguments uncertain only for being stale or weakly seen, and
            // whether any is inconsistent or jumped
            let mut faded: Vec<&str> = Vec::new();
            let mut doubtful = false;
            for (role, r) in &p.args {
                if !spec.roles.iter().any(|s| s.name == role && s.kind == RoleKind::Entity) {
                    continue;
                }
                let r = r.as_str();
                let Some(info) = args.iter().find(|a| a.r#ref == r) else { continue };
                let Some(o) = info.object else { continue };
                sig2 += o.position_sigma * o.position_sigma;
                let mut note = |why: String| {
                    uncertain = true;
                    if !detail.is_empty() {
                        detail.push_str("; ");
                    }
                    detail.push_str(&why);
                };
                // VISIBLE measures confidence and staleness itself.
                if p.key != PredicateKey::Visible {
                    let weak = info.weak();
                    if weak {
                        note(format!("`{r}` confidence {:.2} < {:.2}", o.confidence, info.min_q));
                    }
                    let stale = o.stale_for > cfg.max_stale_frames;
                    if stale {
                        note(format!("`{r}` stale for {} frames", o.stale_for));
                    }
                    if weak || stale {
                        faded.push(r);
                    }
                }
                if o.inconsistent {
                    note(format!("`{r}` estimate marked inconsistent"));
                    doubtful = true;
                } else if info.jumped {
                    note(format!("`{r}` centroid jumped implausibly since the last frame"));
                    doubtful = true;
                }
            }
            let sigma = sig2.sqrt();

            let m = measure(p, &scene, sigma, cfg);
            if let Some(why) = &m.missing {
                uncertain = true;
                if !detail.is_empty() {
                    detail.push_str("; ");
                }
                detail.push_str(why);
            }
            // An entity the grounding looked for where it was last seen, in
            // clear view, and did not find is not there: a condition that
            // it be somewhere (or be seen) fails for certain, not for want
            // of a measurement (a bottle knocked out of a tray is missing,
            // not hidden, and its INSIDE must reopen the placement).
            if let Some(gone) = absent_argument(p, &workspace.absent) {
                uncertain = false;
                detail = format!("`{gone}` is gone from where it was last seen (its place was in clear view)");
            } else if uncertain
                && !doubtful
                && m.missing.is_none()
                && let Some(why) = far_from_its_place(p, &scene, &faded)
            {
                uncertain = false;
                detail = why;
            }
            let evaluated = m.phi.and_then(|phi| compare(p, phi, sigma).map(|c| (phi, c)));
            let (holds, margin, threshold) = match evaluated {
                Some((_, (h, margin, thr))) => (h, Some(margin), Some(thr)),
                None => (false, None, None),
            };
            let c = &mut next_counters[i];
            c.holds = if holds { c.holds.saturating_add(1) } else { 0 };
            if evaluated.is_some() {
                c.fails = if holds { 0 } else { c.fails.saturating_add(1) };
            }
            let n = p.stable_frames.max(1);
            let satisfied = c.holds >= n;

            for comp in m.components.iter() {
                push_diag(&mut diagnostics, &path, comp.name, comp.value, comp.unit);
            }
            if let Some(t) = threshold {
                push_diag(&mut diagnostics, &path, "threshold", t, spec.unit);
            }
            if let Some(mg) = margin {
                push_diag(&mut diagnostics, &path, "margin", mg, spec.unit);
            }
            push_diag(&mut diagnostics, &path, "stable_count", c.holds as f64, "frames");

            predicates.push(PredicateResult {
                path,
                kind,
                predicate: history.shared.get(i, p),
                measure: m.phi,
                unit: Cow::Borrowed(spec.unit),
                holds,
                satisfied,
                stable_count: c.holds,
                margin,
                uncertain,
                detail,
            });
        }

        // Memos for the next frame's jump gate.
        let mut memos = std::mem::take(&mut history.state.memos);
        let mut k = 0;
        for a in &args {
            if let Some(o) = a.object {
                match memos.get_mut(k) {
                    Some(m) => {
                        if m.r#ref != a.r#ref {
                            a.r#ref.clone_into(&mut m.r#ref);
                        }
                        m.centroid = o.centroid;
                        m.sigma = o.position_sigma;
                        m.weak = a.weak();
                    }
                    None => memos.push(Memo {
                        r#ref: a.r#ref.to_owned(),
                        centroid: o.centroid,
                        sigma: o.position_sigma,
                        weak: a.weak(),
                    }),
                }
                k += 1;
            }
        }
        memos.truncate(k);
        for a in &args {
            if let Some(o) = a.object {
                push_diag(&mut diagnostics, a.r#ref, "confidence", o.confidence, "score");
                push_diag(&mut diagnostics, a.r#ref, "stale_for", o.stale_for as f64, "frames");
                push_diag(&mut diagnostics, a.r#ref, "position_sigma", o.position_sigma, "m");
            }
        }
        push_diag(&mut diagnostics, "elapsed_sec", "", elapsed, "s");

        // Ready, Done, invariants. With `latch_ready`, a precondition that
        // has been satisfied (over its stable frames) in this attempt stays
        // satisfied: HOLDING was verified while carrying and no longer holds
        // once the object is put down; REACHABLE holds only after the
        // primitive's own approach.
        let mut held = std::mem::take(&mut history.state.pre_held);
        held.resize(predicates.len(), false);
        for (h, r) in held.iter_mut().zip(&predicates) {
            *h |= cfg.latch_ready && r.kind == ConditionKind::Precondition && r.satisfied;
        }
        let mut ready = true;
        let mut done = true;
        let mut violated: Option<usize> = None;
        for (i, r) in predicates.iter().enumerate() {
            match r.kind {
                ConditionKind::Precondition => ready &= r.satisfied || held[i],
                ConditionKind::Success => done &= r.satisfied,
                ConditionKind::Invariant => {
                    if violated.is_none() && next_counters[i].fails >= r.predicate.stable_frames.max(1) {
                        violated = Some(i);
                    }
                }
            }
        }
        let was_latched = history.state.ready_latched;
        let ready_now = ready || (cfg.latch_ready && was_latched);
        let latched = |i: usize| cfg.latch_ready && (was_latched || held[i]);
        let counts = |i: usize, r: &PredicateResult| r.kind != ConditionKind::Precondition || !latched(i);
        let uncertain = predicates.iter().enumerate().any(|(i, r)| counts(i, r) && r.uncertain);
        let failing_pre: Vec<&PredicateResult> = predicates
            .iter()
            .enumerate()
            .filter(|(i, r)| r.kind == ConditionKind::Precondition && !r.holds && !latched(*i))
            .map(|(_, r)| r)
            .collect();

        let (status, reason) = if let Some(i) = violated {
            let r = &predicates[i];
            (
                SubtaskStatus::Failed,
                format!("invariant {} ({}) violated for {} frames", r.predicate.key, r.path, next_counters[i].fails),
            )
        } else if (ready_now || cfg.done_when_met) && done && !uncertain {
            (SubtaskStatus::Done, String::new())
        } else if elapsed > subtask.timeout_sec {
            (
                SubtaskStatus::Failed,
                format!("not done after {elapsed:.2} s of observation time (timeout {} s)", subtask.timeout_sec),
            )
        } else if !ready_now && !failing_pre.is_empty() {
            let list: Vec<String> = failing_pre.iter().map(|r| format!("{} ({})", r.predicate.key, r.path)).collect();
            (SubtaskStatus::Blocked, format!("preconditions do not hold: {}", list.join(", ")))
        } else if ready_now && done {
            (SubtaskStatus::InProgress, "success conditions hold but estimates are uncertain: re-observe".to_owned())
        } else if !ready_now {
            (SubtaskStatus::InProgress, "preconditions hold, waiting for them to be stable".to_owned())
        } else {
            (SubtaskStatus::InProgress, String::new())
        };

        history.state.counters = next_counters;
        history.state.memos = memos;
        history.state.frames += 1;
        history.state.last = Some(stamp);
        history.state.ready_latched = was_latched || ready;
        history.state.pre_held = held;

        Ok(Verdict {
            stamp,
            subtask_id: subtask.subtask_id,
            status,
            uncertain,
            reobserve: uncertain,
            predicates,
            diagnostics,
            elapsed_sec: elapsed,
            reason,
        })
    }
}
