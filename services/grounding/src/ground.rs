//! The grounding pipeline of one request: validate, segment every phrase once,
//! lift every candidate, select one candidate per entity, update the
//! entity's track, and package the workspace state W_t with its pairwise
//! relations and the target handle.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex, PoisonError};

use cybo_geom::{
    Aabb, Obb, alignment_angle, containment_ratio, footprint_overlap, gap_distance, height_gap, point_aabb_distance,
};
use cybo_proto::v1 as pb;
use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

use crate::frame::{Colour, FieldError, Frame, RayTable, pose_from_proto, pose_to_proto, vec3};
use crate::lift::{LiftParams, LiftScratch, Lifted, lift};
use crate::mask::Mask;
use crate::segment::{PhraseCandidates, SegmentError, SegmentInput, Segmenter, SegmenterSettings, normalise_phrase};
use crate::select::{
    Context, RelKind, Scored, SelectionParams, attribute_factors, combine, geometry_score, relation_score,
};
use crate::track::{MaskOrigin, Measurement, Retired, Track, TrackingParams, UpdateOutcome, reidentifies};

/// Everything the grounding service can be tuned with. Every field has a
/// documented default; unknown fields are rejected.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundingSettings {
    /// The segmenter port's backend and its noise model.
    pub segmenter: SegmenterSettings,
    /// The 3D lift.
    pub lift: LiftParams,
    /// Candidate selection S_e(k).
    pub selection: SelectionParams,
    /// Temporal tracking.
    pub tracking: TrackingParams,
    /// Sessions kept (least recently used ones are dropped beyond this).
    pub max_sessions: usize,
}

impl GroundingSettings {
    /// Parses settings from TOML; `origin` names the source in errors.
    pub fn from_toml(origin: &str, text: &str) -> Result<Self, String> {
        let mut s: Self = toml::from_str(text).map_err(|e| format!("invalid grounding settings {origin}: {e}"))?;
        if s.max_sessions == 0 {
            s.max_sessions = DEFAULT_MAX_SESSIONS;
        }
        Ok(s)
    }
}

const DEFAULT_MAX_SESSIONS: usize = 256;

/// Why a request failed (before the service maps it to a status).
#[derive(Debug, thiserror::Error)]
pub enum GroundError {
    /// A bad request field.
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The segmenter failed.
    #[error(transparent)]
    Segment(#[from] SegmentError),
}

/// One entity to ground, validated.
#[derive(Debug, Clone, PartialEq)]
struct EntitySpec {
    /// The plan's ref, if any.
    plan_ref: Option<String>,
    /// Normalised phrase.
    phrase: String,
    category: Option<String>,
    attributes: Vec<String>,
    relations: Vec<(RelKind, Option<usize>)>,
    role: pb::EntityRole,
    /// Survey query: every matching instance becomes its own entity.
    all_instances: bool,
    /// A survey instance: only this candidate of the phrase may be chosen.
    only: Option<usize>,
}

impl EntitySpec {
    fn signature(&self) -> String {
        format!("{}|{}|{}", self.phrase, self.category.as_deref().unwrap_or(""), self.role.as_str_name())
    }

    fn category_or_noun(&self) -> String {
        self.category.clone().unwrap_or_else(|| self.phrase.rsplit(' ').next().unwrap_or(&self.phrase).to_owned())
    }
}

fn field(path: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(path, reason)
}

/// `table_1` → `table`: the paper's groundable predicate references
/// (category plus index); generic handles such as `obj_1` name no category.
fn phrase_from_ref(r: &str) -> Option<String> {
    let (stem, idx) = r.rsplit_once('_')?;
    let generic = matches!(stem, "obj" | "object" | "target" | "entity" | "item" | "dest" | "destination");
    (!stem.is_empty()
        && !generic
        && !stem.starts_with('_')
        && !idx.is_empty()
        && idx.chars().all(|c| c.is_ascii_digit()))
    .then(|| stem.replace('_', " "))
}

fn relation_kind(v: i32, path: &str) -> Result<RelKind, FieldError> {
    use pb::RelationKind as K;
    match K::try_from(v) {
        Ok(K::On) => Ok(RelKind::On),
        Ok(K::In) => Ok(RelKind::In),
        Ok(K::Near) => Ok(RelKind::Near),
        Ok(K::LeftOf) => Ok(RelKind::LeftOf),
        Ok(K::RightOf) => Ok(RelKind::RightOf),
        Ok(K::InFrontOf) => Ok(RelKind::InFrontOf),
        Ok(K::Behind) => Ok(RelKind::Behind),
        Ok(K::ClosestToRobot) => Ok(RelKind::ClosestToRobot),
        Ok(K::Unspecified) => Err(field(path, "relation kind is unspecified")),
        Err(_) => Err(field(path, format!("unknown relation kind {v}"))),
    }
}

/// Validates the queries and resolves relation references (adding implicit
/// entities for references that name no query).
fn parse_queries(queries: &[pb::EntityQuery]) -> Result<Vec<EntitySpec>, FieldError> {
    if queries.is_empty() {
        return Err(field("queries", "at least one entity query is required"));
    }
    let mut specs: Vec<EntitySpec> = Vec::with_capacity(queries.len());
    for (i, q) in queries.iter().enumerate() {
        let path = format!("queries[{i}]");
        let plan_ref = (!q.r#ref.trim().is_empty()).then(|| q.r#ref.trim().to_owned());
        if let Some(r) = &plan_ref
            && specs.iter().any(|s| s.plan_ref.as_deref() == Some(r))
        {
            return Err(field(format!("{path}.ref"), format!("duplicate ref {r:?}")));
        }
        let category = q.category.as_deref().map(normalise_phrase).filter(|c| !c.is_empty());
        let phrase = Some(normalise_phrase(&q.phrase))
            .filter(|p| !p.is_empty())
            .or_else(|| category.clone())
            .or_else(|| plan_ref.as_deref().and_then(phrase_from_ref))
            .ok_or_else(|| {
                field(format!("{path}.phrase"), "is empty (and no category or indexed ref to take it from)")
            })?;
        let role = pb::EntityRole::try_from(q.role)
            .map_err(|_| field(format!("{path}.role"), format!("unknown entity role {}", q.role)))?;
        specs.push(EntitySpec {
            plan_ref,
            phrase,
            category,
            attributes: q.attributes.iter().map(|a| a.trim().to_lowercase()).filter(|a| !a.is_empty()).collect(),
            relations: Vec::new(),
            role,
            all_instances: q.all_instances,
            only: None,
        });
    }
    for (i, q) in queries.iter().enumerate() {
        for (j, r) in q.relations.iter().enumerate() {
            let path = format!("queries[{i}].relations[{j}]");
            let kind = relation_kind(r.relation, &format!("{path}.relation"))?;
            if kind == RelKind::ClosestToRobot {
                specs[i].relations.push((kind, None));
                continue;
            }
            let rref = r.r#ref.as_deref().map(str::trim).filter(|s| !s.is_empty());
            let rphrase = r.phrase.as_deref().map(normalise_phrase).filter(|s| !s.is_empty());
            let found = rref
                .and_then(|rr| specs.iter().position(|s| s.plan_ref.as_deref() == Some(rr)))
                .or_else(|| rphrase.as_ref().and_then(|p| specs.iter().position(|s| &s.phrase == p)));
            let idx = match found {
                Some(idx) if idx == i => return Err(field(format!("{path}.ref"), "an entity cannot relate to itself")),
                Some(idx) => idx,
                None => {
                    let phrase = rphrase.clone().or_else(|| rref.and_then(phrase_from_ref)).ok_or_else(|| {
                        field(format!("{path}.phrase"), "the reference needs a phrase or a known ref")
                    })?;
                    specs.push(EntitySpec {
                        plan_ref: rref.map(str::to_owned),
                        phrase,
                        category: None,
                        attributes: Vec::new(),
                        relations: Vec::new(),
                        role: pb::EntityRole::Relation,
                        all_instances: false,
                        only: None,
                    });
                    specs.len() - 1
                }
            };
            specs[i].relations.push((kind, Some(idx)));
        }
    }
    Ok(specs)
}

/// Per-session memory: tracks by entity key, internal ids, retired tracks.
#[derive(Debug, Default)]
struct Session {
    tracks: BTreeMap<String, Track>,
    internal_ids: BTreeMap<String, String>,
    graveyard: VecDeque<Retired>,
    next_track: u64,
    next_internal: u64,
    last_used: u64,
    /// Survey names handed out per phrase stem.
    survey_counts: BTreeMap<String, u32>,
    /// Other phrases each named object answered to.
    aliases: BTreeMap<String, Vec<String>>,
    /// Entities whose track was retired after their place was in clear
    /// view, undetected, for a run of frames: gone from there. Reported in
    /// `WorkspaceState.absent` while queried, until detected again.
    absent: std::collections::BTreeSet<String>,
}

impl Session {
    fn key_of(&mut self, spec: &EntitySpec) -> (String, bool) {
        if let Some(r) = &spec.plan_ref {
            let internal = self.internal_ids.values().any(|v| v == r);
            return (r.clone(), internal);
        }
        let sig = spec.signature();
        if let Some(id) = self.internal_ids.get(&sig) {
            return (id.clone(), true);
        }
        self.next_internal += 1;
        let id = format!("_e{}", self.next_internal);
        self.internal_ids.insert(sig, id.clone());
        (id, true)
    }
}

/// A lifted candidate of a phrase.
#[derive(Debug, Clone)]
struct LiftedCandidate {
    index: u32,
    lifted: Lifted,
    colour: Option<[f64; 3]>,
}

/// The grounding core: holds the settings, the segmenter and the sessions.
#[derive(Debug)]
pub struct Grounder {
    settings: GroundingSettings,
    segmenter: Arc<dyn Segmenter>,
    sessions: Mutex<BTreeMap<String, Session>>,
    rays: Mutex<Option<Arc<RayTable>>>,
    clock: std::sync::atomic::AtomicU64,
}

impl Grounder {
    /// A grounder with these settings and segmenter.
    pub fn new(settings: GroundingSettings, segmenter: Arc<dyn Segmenter>) -> Self {
        Self {
            settings,
            segmenter,
            sessions: Mutex::new(BTreeMap::new()),
            rays: Mutex::new(None),
            clock: std::sync::atomic::AtomicU64::new(0),
        }
    }

    /// The settings.
    pub fn settings(&self) -> &GroundingSettings {
        &self.settings
    }

    /// The segmenter.
    pub fn segmenter(&self) -> &Arc<dyn Segmenter> {
        &self.segmenter
    }

    fn rays_for(&self, frame: &Frame) -> Arc<RayTable> {
        let mut guard = self.rays.lock().unwrap_or_else(PoisonError::into_inner);
        match &*guard {
            Some(r) if r.intrinsics() == &frame.intrinsics => r.clone(),
            _ => {
                let r = Arc::new(RayTable::new(&frame.intrinsics));
                *guard = Some(r.clone());
                r
            }
        }
    }

    /// Resets a session's tracks (all of them when `refs` is empty); a
    /// track held by a hand is kept when named.
    pub fn reset(&self, session_id: &str, refs: &[String]) {
        let mut sessions = self.sessions.lock().unwrap_or_else(PoisonError::into_inner);
        if refs.is_empty() {
            sessions.remove(session_id);
        } else if let Some(s) = sessions.get_mut(session_id) {
            for r in refs {
                // a held object's track is the hand's to keep
                if s.tracks.get(r).is_some_and(|t| t.attached.is_some()) {
                    continue;
                }
                s.tracks.remove(r);
                s.graveyard.retain(|g| &g.key != r);
                s.absent.remove(r);
            }
        }
    }

    /// Grounds one observation.
    pub async fn ground(&self, req: &pb::GroundRequest) -> Result<pb::GroundResponse, GroundError> {
        let obs = req.observation.as_ref().ok_or_else(|| field("observation", "is required"))?;
        let frame_pb = obs.frame.as_ref().ok_or_else(|| field("observation.frame", "is required"))?;
        let frame = Frame::from_proto(frame_pb, "observation.frame")?;
        let stamp = obs.stamp.map_or(frame.stamp_nanos, |s| s.nanos);
        let robot = RobotView::from_proto(obs.robot.as_ref())?;
        let specs = parse_queries(&req.queries)?;

        let mut phrases: Vec<String> = Vec::new();
        for s in &specs {
            if !phrases.contains(&s.phrase) {
                phrases.push(s.phrase.clone());
            }
        }
        let colour = frame.colour_proto();
        let input = SegmentInput {
            size: (frame.intrinsics.width, frame.intrinsics.height),
            image: colour.as_ref(),
            phrases: &phrases,
            score_threshold: self.settings.segmenter.score_threshold,
            instance_ids: frame.instance_ids.as_ref(),
            labels: &frame.labels,
            stamp_nanos: stamp,
            depth: Some(&frame.depth),
        };
        let segments = self.segmenter.segment(&input).await?;
        let lifted = self.lift_all(&frame, &segments);
        let mut sessions = self.sessions.lock().unwrap_or_else(PoisonError::into_inner);
        let tick = self.clock.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        if !sessions.contains_key(&req.session_id) && sessions.len() >= self.max_sessions() {
            let oldest = sessions.iter().min_by_key(|(_, s)| s.last_used).map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                sessions.remove(&k);
            }
        }
        let session = sessions.entry(req.session_id.clone()).or_default();
        session.last_used = tick;
        Ok(self.ground_session(session, &frame, stamp, &robot, &specs, &phrases, &lifted))
    }

    fn max_sessions(&self) -> usize {
        if self.settings.max_sessions == 0 { DEFAULT_MAX_SESSIONS } else { self.settings.max_sessions }
    }

    fn lift_all(&self, frame: &Frame, segments: &[PhraseCandidates]) -> Vec<Vec<LiftedCandidate>> {
        let rays = self.rays_for(frame);
        let mut scratch = LiftScratch::default();
        segments
            .iter()
            .map(|pc| {
                pc.candidates
                    .iter()
                    .enumerate()
                    .filter_map(|(k, c)| {
                        let l = lift(
                            &frame.depth,
                            &rays,
                            &frame.camera_pose,
                            &c.mask,
                            c.score,
                            &self.settings.lift,
                            &mut scratch,
                        )
                        .inspect_err(|e| tracing::trace!(phrase = %pc.phrase, k, error = %e, "lift failed"))
                        .ok()?;
                        Some(LiftedCandidate { index: k as u32, lifted: l, colour: mean_colour(frame, &c.mask) })
                    })
                    .collect()
            })
            .collect()
    }

    #[allow(clippy::too_many_arguments)]
    fn ground_session(
        &self,
        session: &mut Session,
        frame: &Frame,
        stamp: i64,
        robot: &RobotView,
        specs: &[EntitySpec],
        phrases: &[String],
        lifted: &[Vec<LiftedCandidate>],
    ) -> pb::GroundResponse {
        let expanded;
        let specs = if specs.iter().any(|s| s.all_instances) {
            expanded = expand_survey(session, specs, phrases, lifted);
            &expanded[..]
        } else {
            specs
        };
        let keys: Vec<(String, bool)> = specs.iter().map(|s| session.key_of(s)).collect();
        let sel = &self.settings.selection;
        let trk = &self.settings.tracking;
        let ctx = Context {
            camera: &frame.camera_pose,
            robot: robot.base.map_or(frame.camera_pose.translation.vector, |b| b.translation.vector),
        };
        // Current estimate of every entity: its track (previous frames), then this frame's choice.
        let mut estimates: Vec<Option<Lifted>> =
            keys.iter().map(|(k, _)| session.tracks.get(k).map(track_estimate)).collect();
        let mut chosen: Vec<Option<usize>> = vec![None; specs.len()];
        let has_refs = |s: &EntitySpec| s.relations.iter().any(|(_, r)| r.is_some());
        let order: Vec<usize> = (0..specs.len())
            .filter(|&i| !has_refs(&specs[i]))
            .chain((0..specs.len()).filter(|&i| has_refs(&specs[i])))
            .chain((0..specs.len()).filter(|&i| has_refs(&specs[i])))
            .collect();
        for &i in &order {
            let spec = &specs[i];
            let Some(pi) = phrases.iter().position(|p| p == &spec.phrase) else { continue };
            let cands = &lifted[pi];
            if cands.is_empty() {
                tracing::trace!(phrase = %spec.phrase, "no candidates");
                chosen[i] = None;
                continue;
            }
            let views: Vec<Scored<'_>> = cands.iter().map(|c| Scored { lifted: &c.lifted, colour: c.colour }).collect();
            let attrs = attribute_factors(&spec.attributes, &views, sel.colour_sigma);
            let closest_min = cands
                .iter()
                .map(|c| crate::select::horizontal_distance(&c.lifted.centroid, &ctx.robot))
                .fold(f64::INFINITY, f64::min);
            let category = spec.category_or_noun();
            let track = session.tracks.get(&keys[i].0);
            let track_box = track.map(Track::world_box);
            // other tracked instances answering this phrase (the other
            // table; the other cup): a view of one is not this entity unless
            // it lies in this entity's own gate. Furniture answering the
            // phrase is always another instance; a movable object only when
            // both are survey names of the phrase (`cup_1` and `cup_2`), as
            // a movable object can be tracked under two names, its survey
            // name and the plan's. (The white cup's track, its cup out of
            // view, jumped onto the coffee cup tracked as `cup_1`, and the
            // coffee cup then counted as "another object" for the plan's
            // name of it.)
            let furniture = is_furniture_phrase(&spec.phrase);
            let stem = phrase_from_ref(&keys[i].0);
            let rivals: Vec<Aabb> = if track.is_some() {
                session
                    .tracks
                    .iter()
                    .filter(|(k, _)| **k != keys[i].0 && answers_phrase(session, k, &spec.phrase))
                    .filter(|(k, _)| furniture || (stem.is_some() && phrase_from_ref(k) == stem))
                    .map(|(_, t)| t.world_box())
                    .collect()
            } else {
                Vec::new()
            };
            // the boxes of the other tracked objects that do not answer this
            // phrase (not furniture; not this object under its survey name),
            // for the weak detections below
            let others: Vec<Aabb> = if cands.iter().any(|c| c.lifted.score < WEAK_DETECTION_SCORE) {
                session
                    .tracks
                    .iter()
                    .filter(|(k, t)| **k != keys[i].0 && !t.fixed && !answers_phrase(session, k, &spec.phrase))
                    .map(|(_, t)| t.world_box())
                    .collect()
            } else {
                Vec::new()
            };
            let mut best: Option<(usize, f64)> = None;
            for (k, c) in cands.iter().enumerate() {
                if spec.only.is_some_and(|only| only != k) {
                    continue;
                }
                // a weak detection where another tracked object stands is
                // that object answering a lookalike phrase, not this entity
                // (a can put where a knocked-over bottle had stood answered
                // "bottle" at 0.44 and kept the bottle's track there alive)
                // (the same box, not merely inside one: a tray's box holds
                // the bottle standing in it)
                if c.lifted.score < WEAK_DETECTION_SCORE
                    && others.iter().any(|b| aabb_iou(b, &c.lifted.aabb) >= SURVEY_SAME_BOX_IOU)
                {
                    tracing::trace!(phrase = %spec.phrase, k, "weak detection of another tracked object");
                    continue;
                }
                let sem = c.lifted.score * attrs[k];
                let rel = if spec.relations.is_empty() {
                    1.0
                } else {
                    let sum: f64 = spec
                        .relations
                        .iter()
                        .map(|(kind, r)| {
                            let reference = r.and_then(|j| estimates[j].as_ref());
                            relation_score(*kind, &c.lifted, reference, &ctx, closest_min, sel)
                        })
                        .sum();
                    sum / spec.relations.len() as f64
                };
                let geo = geometry_score(&c.lifted, Some(&category), sel);
                let temp =
                    track.map_or(0.5, |t| (-t.mahalanobis2(&c.lifted, stamp, trk) / trk.gate_chi2.max(1e-9)).exp());
                let s = combine(sem, rel, geo, temp, sel).total;
                tracing::trace!(phrase = %spec.phrase, k, sem, rel, geo, temp, total = s, at = ?c.lifted.centroid.as_slice(), "candidate");
                // the relations say which instance the entity is; once it is
                // tracked, a candidate well inside the track's gate is it
                // (the reference may be badly seen from here: the desk under
                // a bottle, from close up)
                // a detection below SAM3's own threshold may confirm a track
                // where its box is, never move it (a can answering "bottle"
                // at 0.34 took a bottle's track, whose gate had grown while
                // the bottle was hidden, 15 cm to the can)
                if c.lifted.score < WEAK_DETECTION_SCORE && track_box.is_some_and(|b| !is_view_of(&b, &c.lifted)) {
                    tracing::trace!(phrase = %spec.phrase, k, "weak detection away from the track");
                    continue;
                }
                let tracked = track.is_some() && temp >= TRACKED_TEMPORAL_SCORE;
                if !tracked && rivals.iter().any(|b| is_view_of(b, &c.lifted)) {
                    tracing::trace!(phrase = %spec.phrase, k, "candidate is another tracked instance");
                    continue;
                }
                if (rel >= sel.min_relation_score || tracked)
                    && geo >= sel.min_geometry_score
                    && s >= sel.min_score
                    && best.is_none_or(|(_, b)| s > b)
                {
                    best = Some((k, s));
                }
            }
            chosen[i] = best.map(|(k, _)| k);
            // relations to it use this view, unless the view is cut by the
            // image border and the track knows more (a sliver of a desk is
            // not the desk the bottle stands on)
            if let Some(k) = chosen[i]
                && (!cands[k].lifted.truncated || estimates[i].is_none())
            {
                estimates[i] = Some(cands[k].lifted.clone());
            }
        }

        let preferred: Vec<&str> = specs
            .iter()
            .zip(&keys)
            .filter(|(s, _)| s.role == pb::EntityRole::Target)
            .map(|(_, (k, _))| k.as_str())
            .collect();
        follow_hands(session, robot, &preferred);

        // Tracking.
        let mut missed_here: Vec<String> = Vec::new();
        for (i, spec) in specs.iter().enumerate() {
            let key = &keys[i].0;
            let m = chosen[i].and_then(|k| {
                let pi = phrases.iter().position(|p| p == &spec.phrase)?;
                let c = &lifted[pi][k];
                Some(Measurement {
                    lifted: c.lifted.clone(),
                    origin: MaskOrigin { stamp_nanos: stamp, phrase: spec.phrase.clone(), candidate: c.index },
                    colour: c.colour,
                    eye: Some(frame.camera_pose.translation.vector),
                })
            });
            // (this frame's measurement, for the trace: box, median depth,
            // occluded boundary fraction, cut)
            let seen = m.as_ref().filter(|_| tracing::enabled!(tracing::Level::TRACE)).map(|m| {
                let l = &m.lifted;
                (
                    <[f64; 3]>::from(l.aabb.min),
                    <[f64; 3]>::from(l.aabb.max),
                    l.median_depth_m,
                    l.occluded_fraction,
                    l.truncated,
                )
            });
            match session.tracks.get_mut(key) {
                Some(t) => {
                    let outcome = t.step(m, stamp, trk);
                    // missed where it would be seen: in view, and nothing
                    // nearer stands before its place (an apple behind a
                    // basket's wall is hidden, not missed)
                    let clear =
                        outcome != UpdateOutcome::Accepted && in_clear_view(frame, t, self.settings.lift.max_depth_m);
                    if clear {
                        t.missed_in_view = t.missed_in_view.saturating_add(1);
                        missed_here.push(key.clone());
                    }
                    if outcome != UpdateOutcome::Accepted {
                        tracing::debug!(
                            entity = %key,
                            outcome = ?outcome,
                            stale_for = t.stale_for,
                            in_clear_view = clear,
                            missed_in_view = t.missed_in_view,
                            at = ?t.x.as_slice(),
                            "track not updated"
                        );
                    }
                    tracing::trace!(
                        entity = %key,
                        min = ?t.world_box().min.as_slice(),
                        max = ?t.world_box().max.as_slice(),
                        truncated = t.extents_truncated,
                        seen_truncated = t.last.lifted.truncated,
                        half = ?t.half_extents.as_slice(),
                        yaw_deg = t.last.lifted.obb.rotation.euler_angles().2.to_degrees(),
                        outcome = ?outcome,
                        seen = ?seen,
                        "track box"
                    );
                    if t.missed_in_view > trk.max_stale_frames && t.attached.is_none() {
                        retire(session, key, trk);
                    }
                }
                None => {
                    if let Some(m) = m {
                        let reid = session.graveyard.iter().position(|g| &g.key == key && reidentifies(g, &m, trk));
                        let mut track = match reid.and_then(|p| session.graveyard.remove(p)) {
                            Some(g) => Track::revive(&g, m, stamp),
                            None => {
                                session.next_track += 1;
                                Track::new(session.next_track, m, stamp)
                            }
                        };
                        track.fixed =
                            is_furniture_phrase(&spec.phrase) || is_furniture_phrase(&spec.category_or_noun());
                        session.tracks.insert(key.clone(), track);
                        session.absent.remove(key);
                    }
                }
            }
        }

        // Where another object now stands, what was there is gone: two
        // solid things cannot share a place, though the newcomer hides it
        // from the clear-view test (a can put where the bottle it knocked
        // to the floor had stood, and the bottle's track kept it "in the
        // tray", hidden, for good).
        for key in displaced(session, &missed_here) {
            if let Some(t) = session.tracks.get_mut(&key) {
                t.missed_in_view = t.missed_in_view.saturating_add(1);
                tracing::debug!(entity = %key, missed_in_view = t.missed_in_view, "another object stands where it was");
                if t.missed_in_view > trk.max_stale_frames {
                    retire(session, &key, trk);
                }
            }
        }

        // Workspace state.
        let mut objects = Vec::new();
        let mut boxes: Vec<(String, Aabb, Vector3<f64>, Vector3<f64>)> = Vec::new();
        let mut target = None;
        for (i, spec) in specs.iter().enumerate() {
            let (key, internal) = &keys[i];
            let Some(t) = session.tracks.get(key) else { continue };
            let est = track_estimate(t);
            // A held object's place is the hand's: its estimate does not go
            // stale while the camera cannot see it (it is still reported
            // not visible).
            let stale_for = if t.attached.is_some() { 0 } else { t.stale_for };
            let confidence = t.reported_confidence(trk.stale_confidence_decay);
            let mask = pb::MaskRef {
                stamp: Some(pb::Stamp { nanos: t.last.origin.stamp_nanos }),
                phrase: t.last.origin.phrase.clone(),
                candidate: t.last.origin.candidate,
            };
            let extent = est.aabb.dims();
            let q = est.obb.rotation.quaternion();
            objects.push(pb::ObjectState {
                r#ref: key.clone(),
                internal: *internal,
                phrase: spec.phrase.clone(),
                category: spec.category_or_noun(),
                centroid: Some(vec3(&t.x)),
                extent: Some(vec3(&extent)),
                aabb: Some(pb::Aabb { min: Some(vec3(&est.aabb.min)), max: Some(vec3(&est.aabb.max)) }),
                obb: Some(pb::OrientedBox {
                    center: Some(vec3(&est.obb.center)),
                    half_extents: Some(vec3(&est.obb.half_extents)),
                    orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
                }),
                normal: est.normal.as_ref().map(vec3),
                confidence,
                mask: Some(mask.clone()),
                stale_for,
                visible: t.stale_for == 0,
                track_id: t.id,
                position_sigma: t.position_sigma(),
                inconsistent: t.inconsistent,
                support_points: t.last.lifted.support_points as u32,
                aliases: session.aliases.get(key).cloned().unwrap_or_default(),
            });
            let major = est.obb.rotation * Vector3::x();
            boxes.push((key.clone(), est.aabb, t.x, major));
            if spec.role == pb::EntityRole::Target && target.is_none() {
                target = Some(pb::TargetHandle {
                    r#ref: key.clone(),
                    mask: Some(mask),
                    centroid: Some(vec3(&t.x)),
                    extent: Some(vec3(&extent)),
                    confidence,
                });
            }
        }
        // queried, untracked, and gone from where they were last seen
        let mut absent: Vec<String> = Vec::new();
        for (key, _) in &keys {
            if !session.tracks.contains_key(key) && session.absent.contains(key) && !absent.contains(key) {
                absent.push(key.clone());
            }
        }
        let mut relations = Vec::new();
        for (a, ab, ac, aax) in &boxes {
            for (b, bb, bc, bax) in &boxes {
                if a == b {
                    continue;
                }
                relations.push(pb::PairRelation {
                    a: a.clone(),
                    b: b.clone(),
                    centroid_distance: (ac - bc).norm(),
                    gap_distance: gap_distance(ab, bb),
                    height_gap: height_gap(ab, bb),
                    footprint_overlap: footprint_overlap(ab, bb),
                    containment_ratio: containment_ratio(ab, bb),
                    alignment_angle: axis_angle(aax, bax),
                });
            }
        }
        let mut effectors = Vec::new();
        for h in &robot.hands {
            effectors.push(pb::EffectorState {
                side: h.side as i32,
                pose: Some(pose_to_proto(&h.pose)),
                closure: h.closure,
                has_object: h.has_object,
            });
            let name = match h.side {
                pb::HandSide::Left => "left_hand",
                pb::HandSide::Right => "right_hand",
                pb::HandSide::Unspecified => continue,
            };
            let g = h.pose.translation.vector;
            let approach = h.pose.rotation * Vector3::z();
            for (b, bb, bc, bax) in &boxes {
                let point = Aabb::new(g, g);
                relations.push(pb::PairRelation {
                    a: name.to_owned(),
                    b: b.clone(),
                    centroid_distance: (g - bc).norm(),
                    gap_distance: point_aabb_distance(&g, bb),
                    height_gap: height_gap(&point, bb),
                    footprint_overlap: footprint_overlap(&point, bb),
                    containment_ratio: containment_ratio(&point, bb),
                    alignment_angle: axis_angle(&approach, bax),
                });
            }
        }
        pb::GroundResponse {
            workspace: Some(pb::WorkspaceState {
                stamp: Some(pb::Stamp { nanos: stamp }),
                objects,
                relations,
                effectors,
                base_pose: robot.base.as_ref().map(pose_to_proto),
                absent,
            }),
            target,
        }
    }
}

/// Angle between two undirected axes, rad, in [0, π/2].
fn axis_angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let t = alignment_angle(a, b);
    t.min(std::f64::consts::PI - t)
}

/// The track's estimate as a lift: the last box moved to the filtered
/// centroid, with the averaged extents.
/// Survey naming: how close (m) a candidate's centroid must be to a known
/// track of the same phrase to be taken for it.
const SURVEY_SAME_OBJECT_M: f64 = 0.2;
/// Survey detections at least this confident are taken first.
const SURVEY_STRONG_SCORE: f64 = 0.8;
/// Survey detections below this score name no new object.
const SURVEY_MIN_SCORE: f64 = 0.5;
/// Boxes overlapping this much (IoU) are one object, whatever the phrase.
const SURVEY_SAME_BOX_IOU: f64 = 0.25;
/// Centroids this close (m) are one object, whatever the phrase.
const SURVEY_SAME_CENTROID_M: f64 = 0.06;
/// Head nouns of furniture: two of them whose boxes overlap by this share
/// of the smaller one are one piece (a desk that also answers "coffee table").
const SURVEY_FURNITURE_NOUNS: &[&str] =
    &["table", "desk", "counter", "shelf", "cabinet", "bench", "sofa", "bed", "dresser", "nightstand"];
const SURVEY_FURNITURE_OVERLAP: f64 = 0.3;

/// The last word of a phrase or ref (`coffee table` → `table`).
fn head_noun(p: &str) -> &str {
    p.rsplit([' ', '_']).next().unwrap_or(p)
}

/// Whether a phrase names furniture (its head noun is one of
/// `SURVEY_FURNITURE_NOUNS`).
fn is_furniture_phrase(p: &str) -> bool {
    SURVEY_FURNITURE_NOUNS.contains(&head_noun(p))
}

/// Boxes whose volumes differ by more than this factor are not one object
/// by their centroids alone (an apple at the centre of the basket it is in).
const SURVEY_SAME_SIZE_RATIO: f64 = 4.0;

fn similar_size(a: &Aabb, b: &Aabb) -> bool {
    let (va, vb) = (a.volume(), b.volume());
    va.min(vb) * SURVEY_SAME_SIZE_RATIO >= va.max(vb)
}

/// Volume of the intersection of two boxes, m³.
fn overlap_volume(a: &Aabb, b: &Aabb) -> f64 {
    let lo = a.min.sup(&b.min);
    let hi = a.max.inf(&b.max);
    let e = hi - lo;
    e.x.max(0.0) * e.y.max(0.0) * e.z.max(0.0)
}

fn aabb_iou(a: &Aabb, b: &Aabb) -> f64 {
    let inter = overlap_volume(a, b);
    let vol = |x: &Aabb| {
        let e = x.max - x.min;
        e.x.max(0.0) * e.y.max(0.0) * e.z.max(0.0)
    };
    let union = vol(a) + vol(b) - inter;
    if union <= 0.0 { 0.0 } else { inter / union }
}

/// Segmentation scores below this (SAM3's default confidence threshold) are
/// weak detections: lookalikes and ghosts score there. One that is not a
/// view of its entity's tracked box ([`is_view_of`]) does not update it.
const WEAK_DETECTION_SCORE: f64 = 0.5;

/// A candidate whose temporal score against the entity's track is at least
/// this (its squared Mahalanobis distance within ~70 % of the gate) is the
/// tracked entity whatever its relations score.
const TRACKED_TEMPORAL_SCORE: f64 = 0.5;

/// Replaces every survey query (`all_instances`) by one entity per
/// instance found, each named by a groundable reference `<phrase>_<n>`
/// (`cup_1`, `coffee_table_1`) that the planner can use and later queries
/// bind to.
///
/// One physical object often answers several prompts (an alias, a
/// lookalike): candidates are taken in order of segmentation score, and one
/// whose box overlaps an object already named (in this frame or by a
/// track) is the same object — it keeps that name (a new phrase becomes an
/// alias; a second view of it in one frame is dropped). So looking again from another pitch, or
/// prompting "cup" and "mug", does not duplicate objects.
fn expand_survey(
    session: &mut Session,
    specs: &[EntitySpec],
    phrases: &[String],
    lifted: &[Vec<LiftedCandidate>],
) -> Vec<EntitySpec> {
    // Non-survey entities keep their indices (relations refer to them); a
    // survey entity becomes its best instance in place (or one that can
    // match nothing), and further instances are appended.
    let mut out: Vec<EntitySpec> = specs.to_vec();
    let mut cands: Vec<(usize, usize, f64)> = Vec::new();
    for (i, spec) in specs.iter().enumerate() {
        if !spec.all_instances {
            continue;
        }
        out[i].all_instances = false;
        out[i].only = Some(usize::MAX);
        let Some(pi) = phrases.iter().position(|p| p == &spec.phrase) else { continue };
        for (k, c) in lifted[pi].iter().enumerate() {
            cands.push((i, k, c.lifted.score));
        }
    }
    // Confident detections first, in the order the phrases were asked
    // (callers put specific names before general ones), then the plain
    // ones; weak ones (lookalikes, ghosts) are not taken for new objects.
    let tier = |score: f64| if score >= SURVEY_STRONG_SCORE { 0 } else { 1 };
    cands.retain(|c| c.2 >= SURVEY_MIN_SCORE);
    cands.sort_by(|a, b| tier(a.2).cmp(&tier(b.2)).then(a.0.cmp(&b.0)).then(b.2.total_cmp(&a.2)));
    // two views cut by the image border show different parts of one big
    // thing (a table turned past): overlapping boxes named by the same noun,
    // or by a phrase the named object has answered before (its alias), are
    // the same object (a tray on the table is not the table: a cup cut by
    // the border answered only "mug", IoU 0.19 with the cup's track and
    // centres 2 cm apart, became a second object, and the robot went back
    // for it in the tray it had put the cup in: tidy-desk seed 35)
    // and two pieces of furniture do not stand inside each other: a desk
    // answering "coffee table" too is one desk
    let same_place = |a: &Lifted, a_name: &str, b: &Lifted, b_phrase: &str, aliases: &BTreeMap<String, Vec<String>>| {
        let a_phrase = phrase_from_ref(a_name);
        let same_noun = a_phrase.as_deref().is_some_and(|p| head_noun(p) == head_noun(b_phrase))
            || aliases.get(a_name).is_some_and(|l| l.iter().any(|p| p == b_phrase));
        let furniture = is_furniture_phrase;
        let overlap = overlap_volume(&a.aabb, &b.aabb);
        aabb_iou(&a.aabb, &b.aabb) >= SURVEY_SAME_BOX_IOU
            || ((a.centroid - b.centroid).norm() <= SURVEY_SAME_CENTROID_M && similar_size(&a.aabb, &b.aabb))
            || (same_noun && (a.truncated || b.truncated) && overlap > 0.0)
            || (a_phrase.as_deref().is_some_and(furniture)
                && furniture(b_phrase)
                && overlap >= SURVEY_FURNITURE_OVERLAP * a.aabb.volume().min(b.aabb.volume()))
    };
    let mut named: Vec<(String, Lifted)> = Vec::new();
    let mut placed_in_spec = vec![false; specs.len()];
    for (i, k, _) in cands {
        let spec = &specs[i];
        let Some(pi) = phrases.iter().position(|p| p == &spec.phrase) else { continue };
        let c = &lifted[pi][k].lifted;
        if let Some((n, _)) = named.iter().find(|(n, l)| same_place(l, n, c, &spec.phrase, &session.aliases)) {
            add_alias(&mut session.aliases, n, &spec.phrase);
            continue;
        }
        let known =
            session.tracks.iter().find(|(k, t)| same_place(&track_estimate(t), k, c, &spec.phrase, &session.aliases));
        let name = match known {
            Some((key, _)) if phrase_from_ref(key).is_some_and(|p| p == spec.phrase) => key.clone(),
            // known under another phrase: this view is of it too (the near
            // table answering "table" in a frame where "coffee table" missed
            // it), so it is reported under its name — else what rests on it
            // has no support in this frame
            Some((key, _)) => {
                let key = key.clone();
                add_alias(&mut session.aliases, &key, &spec.phrase);
                if named.iter().any(|(n, _)| *n == key) {
                    continue;
                }
                key
            }
            None => {
                let near = session.tracks.iter().find(|(key, t)| {
                    phrase_from_ref(key).is_some_and(|p| p == spec.phrase)
                        && (track_estimate(t).centroid - c.centroid).norm() <= SURVEY_SAME_OBJECT_M
                        && !named.iter().any(|(n, _)| n == *key)
                });
                match near {
                    Some((key, _)) => key.clone(),
                    None => {
                        let stem = spec.phrase.replace(' ', "_");
                        let n = session.survey_counts.entry(stem.clone()).or_insert(0);
                        *n += 1;
                        format!("{stem}_{n}")
                    }
                }
            }
        };
        tracing::debug!(phrase = %spec.phrase, score = c.score, name = %name, "survey instance");
        named.push((name.clone(), c.clone()));
        let mut one = spec.clone();
        one.plan_ref = Some(name);
        one.all_instances = false;
        one.only = Some(k);
        if placed_in_spec[i] {
            out.push(one);
        } else {
            out[i] = one;
            placed_in_spec[i] = true;
        }
    }
    out
}

/// Whether the object tracked as `key` answers `phrase`: by its name
/// (`table_1` answers "table") or as an alias the survey recorded.
fn answers_phrase(session: &Session, key: &str, phrase: &str) -> bool {
    phrase_from_ref(key).is_some_and(|p| p == phrase)
        || session.aliases.get(key).is_some_and(|a| a.iter().any(|p| p == phrase))
}

/// Margin (m) around a tracked box within which a view's centroid is a view of it.
const VIEW_OF_MARGIN_M: f64 = 0.02;

/// Whether view `l` shows the object whose box is `b`: its centroid lies
/// in the box (with a small margin) or the boxes overlap as one object's do.
fn is_view_of(b: &Aabb, l: &Lifted) -> bool {
    let m = Vector3::repeat(VIEW_OF_MARGIN_M);
    Aabb::new(b.min - m, b.max + m).contains_point(&l.centroid) || aabb_iou(b, &l.aabb) >= SURVEY_SAME_BOX_IOU
}

fn add_alias(aliases: &mut BTreeMap<String, Vec<String>>, name: &str, phrase: &str) {
    if phrase_from_ref(name).is_some_and(|p| p == phrase) {
        return;
    }
    let list = aliases.entry(name.to_owned()).or_default();
    if !list.iter().any(|p| p == phrase) {
        list.push(phrase.to_owned());
    }
}

/// Where `p` (world) projects in `frame`, with its depth along the optical
/// axis (m), when the camera looks at it: in front within `max_depth` m,
/// inside the image.
fn project(frame: &Frame, p: &Vector3<f64>, max_depth: f64) -> Option<(u32, u32, f64)> {
    let c = frame.camera_pose.inverse_transform_point(&(*p).into());
    let k = &frame.intrinsics;
    if !(c.z > 0.1 && c.z < max_depth) {
        return None;
    }
    let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
    ((0.0..f64::from(k.width)).contains(&u) && (0.0..f64::from(k.height)).contains(&v))
        .then_some((u as u32, v as u32, c.z))
}

/// Half-width of the depth window sampled around a track's projection, px.
const CLEAR_VIEW_WINDOW_PX: u32 = 2;
/// A fresh box taking a stale track's place displaces it only when it is
/// at most this many times the stale one's volume (an apple stays in the
/// basket whose box holds its centre).
const DISPLACING_MAX_VOLUME_RATIO: f64 = 4.0;

/// The stale, unattached, movable tracks (not already counted missed this
/// frame, `counted`) whose centre lies inside the box of another movable
/// track updated this frame and not much larger than it.
fn displaced(session: &Session, counted: &[String]) -> Vec<String> {
    let volume = |t: &Track| t.half_extents.iter().product::<f64>();
    let fresh: Vec<(&String, &Track)> =
        session.tracks.iter().filter(|(_, t)| t.stale_for == 0 && !t.fixed && t.attached.is_none()).collect();
    session
        .tracks
        .iter()
        .filter(|(k, t)| t.stale_for > 0 && !t.fixed && t.attached.is_none() && !counted.contains(k))
        .filter(|(k, t)| {
            fresh.iter().any(|(fk, f)| {
                fk != k
                    && !maybe_one_object(session, k, t, fk, f)
                    && volume(f) <= DISPLACING_MAX_VOLUME_RATIO * volume(t)
                    && f.world_box().contains_point(&t.x)
            })
        })
        .map(|(k, _)| k.clone())
        .collect()
}

/// Whether two tracks may follow one object under two names (its survey
/// name and the plan's: `cup_1` answering "coffee" too, and the plan's
/// `obj_1` last seen as "coffee"): either answers the phrase the other was
/// last seen under.
fn maybe_one_object(session: &Session, a: &str, ta: &Track, b: &str, tb: &Track) -> bool {
    answers_phrase(session, a, &tb.last.origin.phrase) || answers_phrase(session, b, &ta.last.origin.phrase)
}

/// Retires `key`'s track: gone from where it was last seen (reported
/// absent), kept in the graveyard for re-identification.
fn retire(session: &mut Session, key: &str, trk: &TrackingParams) {
    let Some(t) = session.tracks.remove(key) else { return };
    session.graveyard.push_back(Retired {
        key: key.to_owned(),
        id: t.id,
        x: t.x,
        half_extents: t.half_extents,
        extents_truncated: t.extents_truncated,
        colour: t.last.colour,
    });
    session.absent.insert(key.to_owned());
    tracing::debug!(entity = %key, "gone from where it was last seen");
    while session.graveyard.len() > trk.graveyard_size {
        session.graveyard.pop_front();
    }
}

/// Fewest valid depth readings in that window to tell anything.
const CLEAR_VIEW_MIN_READINGS: usize = 5;
/// How much nearer than the track's near side (m) the median depth may be
/// and the place still count as in clear view (depth noise, a centroid a
/// centimetre or two off).
const CLEAR_VIEW_SLACK_M: f64 = 0.03;

/// Whether `t`'s place is in clear view in `frame`: its centroid is in view
/// and the median depth around its projection is not nearer than its near
/// side (its smaller horizontal half extent before its centroid, less
/// [`CLEAR_VIEW_SLACK_M`]). Something nearer there hides it; no depth there
/// tells nothing (both: not in clear view). Had it been there, the depth
/// would read its near side; reading what lies behind it, it is gone.
fn in_clear_view(frame: &Frame, t: &Track, max_depth: f64) -> bool {
    let Some((u, v, z)) = project(frame, &t.x, max_depth) else { return false };
    let r = CLEAR_VIEW_WINDOW_PX;
    const N: usize = ((2 * CLEAR_VIEW_WINDOW_PX + 1) * (2 * CLEAR_VIEW_WINDOW_PX + 1)) as usize;
    let (mut window, mut n) = ([0u16; N], 0usize);
    for y in v.saturating_sub(r)..=(v + r).min(frame.depth.height.saturating_sub(1)) {
        for x in u.saturating_sub(r)..=(u + r).min(frame.depth.width.saturating_sub(1)) {
            let d = frame.depth.get(x, y);
            if d > 0 {
                window[n] = d;
                n += 1;
            }
        }
    }
    if n < CLEAR_VIEW_MIN_READINGS {
        return false;
    }
    let readings = &mut window[..n];
    let (_, median, _) = readings.select_nth_unstable(n / 2);
    let near_side = z - t.half_extents.x.min(t.half_extents.y);
    f64::from(*median) * 1e-3 >= near_side - CLEAR_VIEW_SLACK_M
}

fn track_estimate(t: &Track) -> Lifted {
    let mut l = t.last.lifted.clone();
    l.obb = Obb::new(t.x, t.half_extents, l.obb.rotation);
    l.aabb = l.obb.aabb();
    l.centroid = t.x;
    l.covariance = t.p;
    l
}

/// Mean colour of a mask (sampled), when the frame has RGB8.
fn mean_colour(frame: &Frame, mask: &Mask) -> Option<[f64; 3]> {
    let Colour::Rgb8(img) = &frame.colour else { return None };
    let (u0, v0, u1, v1) = mask.bbox()?;
    let step = ((((u1 - u0) * (v1 - v0)) as f64 / 1024.0).sqrt().max(1.0)) as usize;
    let (mut sum, mut n) = ([0f64; 3], 0usize);
    for v in (v0..v1).step_by(step) {
        for u in (u0..u1).step_by(step) {
            if mask.get(u, v) {
                let c = img.get(u, v);
                for (s, x) in sum.iter_mut().zip(c) {
                    *s += f64::from(x);
                }
                n += 1;
            }
        }
    }
    (n > 0).then(|| sum.map(|s| s / n as f64))
}

/// A closed hand this close to a track's centroid holds it, m (HOLDING's
/// default threshold is 5 cm; the grounded centroid of a grasped object is a
/// few cm off).
const ATTACH_RADIUS_M: f64 = 0.08;
/// Closure from which a hand can be holding (0 open .. 1 closed).
const HOLD_CLOSURE: f64 = 0.6;

/// Held objects follow the hands: a hand that opens (and reports nothing
/// held) lets go of its tracks; a closed hand (or one reporting an object)
/// takes a track within [`ATTACH_RADIUS_M`] of its grasp point — the
/// subtask's target (`preferred`) when it is one of them, else the nearest
/// (an apple in a basket can be nearer the grasp point than the basket),
/// together with every other track of the same object (the survey's name
/// and the plan's for one basket: same phrase, overlapping boxes); every held
/// track's prediction then moves with its hand.
fn follow_hands(session: &mut Session, robot: &RobotView, preferred: &[&str]) {
    let holding = |h: &HandView| h.has_object || h.closure >= HOLD_CLOSURE;
    for t in session.tracks.values_mut() {
        if let Some((i, _)) = t.attached
            && robot.hands.get(i).is_none_or(|h| !holding(h))
        {
            t.attached = None;
        }
    }
    for (i, h) in robot.hands.iter().enumerate() {
        if !holding(h) || session.tracks.values().any(|t| t.attached.is_some_and(|(j, _)| j == i)) {
            continue;
        }
        let g = h.pose.translation.vector;
        tracing::trace!(
            hand = i,
            grasp = ?g.as_slice(),
            tracks = ?session.tracks.iter().map(|(k, t)| (k, (t.x - g).norm())).collect::<Vec<_>>(),
            "closed hand"
        );
        let within: Vec<(&String, f64)> = session
            .tracks
            .iter()
            .filter(|(_, t)| t.attached.is_none())
            .map(|(k, t)| (k, (t.x - g).norm()))
            .filter(|(_, d)| *d <= ATTACH_RADIUS_M)
            .collect();
        let chosen = within
            .iter()
            .find(|(k, _)| preferred.contains(&k.as_str()))
            .or_else(|| within.iter().min_by(|a, b| a.1.total_cmp(&b.1)))
            .map(|(k, _)| (*k).clone());
        let Some(chosen) = chosen else { continue };
        let (phrase, held_box) = match session.tracks.get(&chosen) {
            Some(t) => (t.last.origin.phrase.clone(), t.world_box()),
            None => continue,
        };
        let same: Vec<String> = within
            .iter()
            .filter(|(k, _)| **k != chosen)
            .filter(|(k, _)| {
                session.tracks.get(*k).is_some_and(|t| {
                    t.last.origin.phrase == phrase && aabb_iou(&t.world_box(), &held_box) >= SURVEY_SAME_BOX_IOU
                })
            })
            .map(|(k, _)| (*k).clone())
            .collect();
        for k in std::iter::once(&chosen).chain(same.iter()) {
            if let Some(t) = session.tracks.get_mut(k) {
                t.attach(i, &h.pose);
            }
        }
    }
    for t in session.tracks.values_mut() {
        if let Some(h) = t.attached.and_then(|(i, _)| robot.hands.get(i)) {
            t.follow(&h.pose);
        }
    }
}

/// The robot part of an observation, validated.
#[derive(Debug, Clone, Default)]
struct RobotView {
    base: Option<Isometry3<f64>>,
    hands: Vec<HandView>,
}

#[derive(Debug, Clone)]
struct HandView {
    side: pb::HandSide,
    pose: Isometry3<f64>,
    closure: f64,
    has_object: bool,
}

impl RobotView {
    fn from_proto(r: Option<&pb::RobotState>) -> Result<Self, FieldError> {
        let Some(r) = r else { return Ok(Self::default()) };
        let base = match &r.base_pose {
            Some(p) => Some(pose_from_proto(Some(p), "observation.robot.base_pose")?),
            None => None,
        };
        let mut hands = Vec::with_capacity(r.hands.len());
        for (i, h) in r.hands.iter().enumerate() {
            let path = format!("observation.robot.hands[{i}]");
            let side = pb::HandSide::try_from(h.side)
                .map_err(|_| field(format!("{path}.side"), format!("unknown hand side {}", h.side)))?;
            let pose = pose_from_proto(h.pose.as_ref(), &format!("{path}.pose"))?;
            if !h.closure.is_finite() {
                return Err(field(format!("{path}.closure"), "must be finite"));
            }
            hands.push(HandView { side, pose, closure: h.closure, has_object: h.has_object });
        }
        Ok(Self { base, hands })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(r: &str, phrase: &str) -> pb::EntityQuery {
        pb::EntityQuery { r#ref: r.to_owned(), phrase: phrase.to_owned(), ..Default::default() }
    }

    /// A survey query for `phrase` (every instance).
    fn survey_spec(phrase: &str) -> EntitySpec {
        EntitySpec {
            plan_ref: None,
            phrase: phrase.to_owned(),
            category: None,
            attributes: vec![],
            relations: vec![],
            role: pb::EntityRole::Target,
            all_instances: true,
            only: None,
        }
    }

    fn survey_candidate(c: [f64; 3], half: [f64; 3], truncated: bool) -> LiftedCandidate {
        LiftedCandidate { index: 0, lifted: crate::track::tests::measurement(c, half, truncated).lifted, colour: None }
    }

    #[test]
    fn a_desk_that_also_answers_coffee_table_is_one_desk_and_a_tray_on_it_is_not() {
        let cand = |c: [f64; 3], half: [f64; 3]| survey_candidate(c, half, true);
        let specs = [survey_spec("desk"), survey_spec("coffee table"), survey_spec("tray")];
        let phrases: Vec<String> = specs.iter().map(|s| s.phrase.clone()).collect();
        // two cut views of one desk under two phrases: its top, and its
        // front face with the top's near part (IoU 0.05, centres 0.4 m
        // apart, but over half the top's box inside the other), and a tray
        // standing on it
        let lifted = vec![
            vec![cand([0.55, 0.1, 0.72], [0.25, 0.45, 0.03])],
            vec![cand([0.45, -0.1, 0.375], [0.2, 0.5, 0.375])],
            vec![cand([0.40, -0.45, 0.78], [0.15, 0.1, 0.03])],
        ];
        let mut session = Session::default();
        let out = expand_survey(&mut session, &specs, &phrases, &lifted);
        let named: Vec<&str> = out.iter().filter_map(|s| s.plan_ref.as_deref()).collect();
        assert_eq!(named, ["desk_1", "tray_1"], "{out:?}");
        assert_eq!(session.aliases.get("desk_1").map(Vec::as_slice), Some(&["coffee table".to_owned()][..]));
    }

    #[test]
    fn an_apple_in_a_basket_is_two_objects_and_a_table_seen_under_its_alias_keeps_its_name() {
        let cand = |c: [f64; 3], half: [f64; 3]| survey_candidate(c, half, false);
        let specs = [survey_spec("apple"), survey_spec("coffee table"), survey_spec("table"), survey_spec("basket")];
        let phrases: Vec<String> = specs.iter().map(|s| s.phrase.clone()).collect();
        let table = cand([-1.7, 0.0, 0.375], [0.3, 0.6, 0.375]);
        let basket = cand([-1.75, 0.2, 0.815], [0.13, 0.10, 0.06]);
        // the apple's centre 1 cm from the basket's
        let apple = cand([-1.75, 0.2, 0.805], [0.0375, 0.0375, 0.0375]);
        let mut session = Session::default();
        let first = vec![vec![apple.clone()], vec![table.clone()], vec![], vec![basket.clone()]];
        let out = expand_survey(&mut session, &specs, &phrases, &first);
        let named: Vec<&str> = out.iter().filter_map(|s| s.plan_ref.as_deref()).collect();
        assert_eq!(named, ["apple_1", "coffee_table_1", "basket_1"], "{out:?}");
        for (k, l) in [("apple_1", &apple), ("coffee_table_1", &table), ("basket_1", &basket)] {
            let m = Measurement { lifted: l.lifted.clone(), origin: MaskOrigin::default(), colour: None, eye: None };
            session.tracks.insert(k.into(), Track::new(1, m, 0));
        }
        // next frame "coffee table" misses the table and "table" sees it:
        // it is the coffee table, reported under its name (what rests on it
        // needs it in the frame)
        let second = vec![vec![apple], vec![], vec![table], vec![basket]];
        let out = expand_survey(&mut session, &specs, &phrases, &second);
        let named: Vec<&str> = out.iter().filter_map(|s| s.plan_ref.as_deref()).collect();
        assert_eq!(named, ["apple_1", "coffee_table_1", "basket_1"], "{out:?}");
        assert_eq!(session.aliases.get("coffee_table_1").map(Vec::as_slice), Some(&["table".to_owned()][..]));
    }

    #[test]
    fn a_cut_view_under_an_alias_is_the_tracked_object() {
        let specs = [survey_spec("cup"), survey_spec("mug"), survey_spec("bottle")];
        let phrases: Vec<String> = specs.iter().map(|s| s.phrase.clone()).collect();
        let cup = survey_candidate([0.32, 0.02, 0.80], [0.04, 0.04, 0.05], false);
        let bottle = survey_candidate([0.32, -0.08, 0.86], [0.0325, 0.0325, 0.11], false);
        let mut session = Session::default();
        // the cup answers "cup" and "mug" in one frame: one object, "mug" its alias
        let first = vec![vec![cup.clone()], vec![cup.clone()], vec![bottle.clone()]];
        let out = expand_survey(&mut session, &specs, &phrases, &first);
        let named: Vec<&str> = out.iter().filter_map(|s| s.plan_ref.as_deref()).collect();
        assert_eq!(named, ["cup_1", "bottle_1"], "{out:?}");
        assert_eq!(session.aliases.get("cup_1").map(Vec::as_slice), Some(&["mug".to_owned()][..]));
        for (k, l) in [("cup_1", &cup), ("bottle_1", &bottle)] {
            let m = Measurement { lifted: l.lifted.clone(), origin: MaskOrigin::default(), colour: None, eye: None };
            session.tracks.insert(k.into(), Track::new(1, m, 0));
        }
        // next frame the image border cuts the cup, and only "mug" answers:
        // a box a sixth its size, 3 cm off (IoU 0.18, below the same-box test)
        let cut = survey_candidate([0.34, 0.04, 0.785], [0.02, 0.02, 0.035], true);
        let second = vec![vec![], vec![cut.clone()], vec![bottle.clone()]];
        let out = expand_survey(&mut session, &specs, &phrases, &second);
        let named: Vec<&str> = out.iter().filter_map(|s| s.plan_ref.as_deref()).collect();
        assert_eq!(named, ["cup_1", "bottle_1"], "{out:?}");
        // a whole view under the alias, beside the cup, is another object
        let other = survey_candidate([0.32, 0.14, 0.80], [0.04, 0.04, 0.05], false);
        let third = vec![vec![cup], vec![other], vec![bottle]];
        let out = expand_survey(&mut session, &specs, &phrases, &third);
        let named: Vec<&str> = out.iter().filter_map(|s| s.plan_ref.as_deref()).collect();
        assert_eq!(named, ["cup_1", "mug_1", "bottle_1"], "{out:?}");
    }

    #[test]
    fn only_what_the_camera_looks_at_can_be_missed() {
        // camera at 1.2 m looking along world +x (optical z = world x,
        // optical x = world -y, optical y = world -z)
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, //
            -1.0, 0.0, 0.0, //
            0.0, -1.0, 0.0,
        ));
        let frame = Frame {
            stamp_nanos: 0,
            intrinsics: crate::frame::Intrinsics {
                width: 640,
                height: 480,
                fx: 600.0,
                fy: 600.0,
                cx: 320.0,
                cy: 240.0,
            },
            camera_pose: Isometry3::from_parts(
                nalgebra::Translation3::new(0.0, 0.0, 1.2),
                nalgebra::UnitQuaternion::from_rotation_matrix(&r),
            ),
            colour: crate::frame::Colour::None,
            depth: crate::frame::U16Image { width: 640, height: 480, data: vec![0; 640 * 480].into() },
            instance_ids: None,
            labels: vec![],
        };
        assert!(project(&frame, &Vector3::new(1.0, 0.0, 1.0), 6.0).is_some(), "ahead");
        assert!(project(&frame, &Vector3::new(-1.0, 0.0, 1.0), 6.0).is_none(), "behind");
        assert!(project(&frame, &Vector3::new(1.0, 2.0, 1.0), 6.0).is_none(), "far to the left, outside ±28°");
        assert!(project(&frame, &Vector3::new(7.0, 0.0, 1.0), 6.0).is_none(), "beyond the depth range");

        // a bottle's track 1 m ahead (optical z 1.0), 3.3 cm in radius
        let m = crate::track::tests::measurement([1.0, 0.0, 1.0], [0.033, 0.033, 0.11], false);
        let track = Track::new(1, m, 0);
        let with_depth = |mm: u16| {
            let mut f = frame.clone();
            f.depth.data.iter_mut().for_each(|d| *d = mm);
            f
        };
        assert!(!in_clear_view(&frame, &track, 6.0), "no depth: cannot tell");
        assert!(in_clear_view(&with_depth(967), &track, 6.0), "its own near side");
        assert!(in_clear_view(&with_depth(1400), &track, 6.0), "what lies behind it: it is gone");
        assert!(!in_clear_view(&with_depth(700), &track, 6.0), "something nearer hides it");
        let behind = Track::new(2, crate::track::tests::measurement([-1.0, 0.0, 1.0], [0.03; 3], false), 0);
        assert!(!in_clear_view(&with_depth(1400), &behind, 6.0), "out of view");
    }

    #[test]
    fn an_object_standing_where_a_stale_one_was_displaces_it() {
        let m = crate::track::tests::measurement;
        let mut session = Session::default();
        // the bottle's track, stale: where it last stood, the can now stands
        let mut bottle = Track::new(1, m([0.42, -0.47, 0.87], [0.033, 0.033, 0.11], false), 0);
        bottle.stale_for = 30;
        session.tracks.insert("bottle_1".into(), bottle);
        session.tracks.insert("can_1".into(), Track::new(2, m([0.43, -0.46, 0.84], [0.033, 0.033, 0.06], false), 0));
        // the tray under them, fresh and far larger: displaces nothing
        session.tracks.insert("tray_1".into(), Track::new(3, m([0.50, -0.48, 0.78], [0.18, 0.13, 0.15], false), 0));
        assert_eq!(displaced(&session, &[]), vec!["bottle_1".to_owned()]);
        // counted missed already this frame: not twice
        assert!(displaced(&session, &["bottle_1".to_owned()]).is_empty());
        // the can 10 cm away: the bottle may be hidden behind it, not gone
        session.tracks.insert("can_1".into(), Track::new(2, m([0.52, -0.47, 0.84], [0.033, 0.033, 0.06], false), 0));
        assert!(displaced(&session, &[]).is_empty());
        // an apple in the basket that holds its centre: the basket is no
        // rival of the apple's
        let mut apple = Track::new(4, m([0.45, 0.45, 0.80], [0.04, 0.04, 0.04], false), 0);
        apple.stale_for = 30;
        session.tracks.insert("apple_1".into(), apple);
        session.tracks.insert("basket_1".into(), Track::new(5, m([0.45, 0.45, 0.81], [0.15, 0.10, 0.06], false), 0));
        assert!(displaced(&session, &[]).is_empty());
        // a held track is where the hand is, not displaced
        let mut held = Track::new(6, m([0.43, -0.46, 0.84], [0.033, 0.033, 0.11], false), 0);
        held.stale_for = 5;
        held.attached = Some((1, Vector3::zeros()));
        session.tracks.insert("can_1".into(), Track::new(2, m([0.43, -0.46, 0.84], [0.033, 0.033, 0.06], false), 0));
        session.tracks.insert("cup_1".into(), held);
        assert_eq!(displaced(&session, &[]), vec!["bottle_1".to_owned()]);
        // the plan's name of a coffee cup, stale, where its survey name
        // (answering "coffee" too) is fresh: one object, not displaced
        session.tracks.clear();
        let mut seen_as_coffee = m([1.61, 1.71, 0.70], [0.04, 0.04, 0.05], false);
        seen_as_coffee.origin.phrase = "coffee".into();
        let mut coffee = Track::new(7, seen_as_coffee, 0);
        coffee.stale_for = 2;
        session.tracks.insert("obj_1".into(), coffee);
        session.tracks.insert("cup_1".into(), Track::new(8, m([1.61, 1.71, 0.70], [0.04, 0.04, 0.05], false), 0));
        assert_eq!(displaced(&session, &[]), vec!["obj_1".to_owned()], "no alias recorded: two objects");
        add_alias(&mut session.aliases, "cup_1", "coffee");
        assert!(displaced(&session, &[]).is_empty());
    }

    #[test]
    fn a_held_object_follows_the_hand_until_it_opens() {
        let mut session = Session::default();
        let cup = crate::track::tests::measurement([0.30, 0.0, 0.80], [0.04, 0.04, 0.05], false);
        let desk = crate::track::tests::measurement([0.50, 0.0, 0.37], [0.30, 0.70, 0.37], false);
        session.tracks.insert("cup_1".into(), Track::new(1, cup, 0));
        session.tracks.insert("desk_1".into(), Track::new(2, desk, 0));
        let hand = |x: f64, closure: f64| HandView {
            side: pb::HandSide::Right,
            pose: Isometry3::translation(x, 0.0, 0.82),
            closure,
            has_object: false,
        };
        // an open hand at the cup holds nothing
        follow_hands(&mut session, &RobotView { base: None, hands: vec![hand(0.31, 0.0)] }, &[]);
        assert!(session.tracks.values().all(|t| t.attached.is_none()));
        // closed: the cup (not the desk) is held, and moves with the hand
        follow_hands(&mut session, &RobotView { base: None, hands: vec![hand(0.31, 1.0)] }, &[]);
        follow_hands(&mut session, &RobotView { base: None, hands: vec![hand(-0.19, 1.0)] }, &[]);
        let x = session.tracks["cup_1"].x;
        assert!((x - Vector3::new(-0.20, 0.0, 0.80)).norm() < 1e-9, "{x:?}");
        assert!(session.tracks["desk_1"].attached.is_none());
        assert_eq!(session.tracks["desk_1"].x, Vector3::new(0.50, 0.0, 0.37));
        // opened: let go, and stays where it was left
        follow_hands(&mut session, &RobotView { base: None, hands: vec![hand(0.5, 0.0)] }, &[]);
        assert!(session.tracks["cup_1"].attached.is_none());
        assert!((session.tracks["cup_1"].x - x).norm() < 1e-12);
    }

    #[test]
    fn a_hand_holds_its_target_under_every_name_and_not_the_apple_inside() {
        let mut session = Session::default();
        let named = |c: [f64; 3], half: [f64; 3], phrase: &str| {
            let mut m = crate::track::tests::measurement(c, half, false);
            m.origin.phrase = phrase.into();
            m
        };
        // a basket known under the survey's name and the plan's, with an
        // apple at its centre (the grasp point is nearest the apple)
        session
            .tracks
            .insert("basket_1".into(), Track::new(1, named([0.32, 0.0, 0.80], [0.13, 0.10, 0.06], "basket"), 0));
        session.tracks.insert("obj_1".into(), Track::new(2, named([0.33, 0.0, 0.80], [0.13, 0.10, 0.06], "basket"), 0));
        session
            .tracks
            .insert("apple_1".into(), Track::new(3, named([0.30, 0.0, 0.79], [0.04, 0.04, 0.04], "apple"), 0));
        let hand = |x: f64| HandView {
            side: pb::HandSide::Right,
            pose: Isometry3::translation(x, 0.0, 0.80),
            closure: 1.0,
            has_object: true,
        };
        follow_hands(&mut session, &RobotView { base: None, hands: vec![hand(0.30)] }, &["obj_1"]);
        assert!(session.tracks["obj_1"].attached.is_some(), "the target is held");
        assert!(session.tracks["basket_1"].attached.is_some(), "so is its other name");
        assert!(session.tracks["apple_1"].attached.is_none(), "the apple is another object");
        // without a target the nearest is taken (the old behaviour)
        for t in session.tracks.values_mut() {
            t.attached = None;
        }
        follow_hands(&mut session, &RobotView { base: None, hands: vec![hand(0.30)] }, &[]);
        assert!(session.tracks["apple_1"].attached.is_some());
    }

    #[test]
    fn queries_are_validated_with_paths() {
        assert_eq!(parse_queries(&[]).err().map(|e| e.field), Some("queries".to_owned()));
        let e = parse_queries(&[q("", "  ")]).err().map(|e| e.field);
        assert_eq!(e, Some("queries[0].phrase".to_owned()));
        let e = parse_queries(&[q("a", "cup"), q("a", "mug")]).err().map(|e| e.field);
        assert_eq!(e, Some("queries[1].ref".to_owned()));
        let mut bad = q("a", "cup");
        bad.relations.push(pb::Relation { relation: 0, r#ref: None, phrase: Some("table".into()) });
        let e = parse_queries(&[bad]).err().map(|e| e.field);
        assert_eq!(e, Some("queries[0].relations[0].relation".to_owned()));
    }

    #[test]
    fn indexed_refs_give_phrases_and_relations_add_entities() -> Result<(), FieldError> {
        let specs = parse_queries(&[q("table_1", "")])?;
        assert_eq!(specs[0].phrase, "table");
        let mut cup = q("obj_1", "cup");
        cup.relations.push(pb::Relation {
            relation: pb::RelationKind::On as i32,
            r#ref: None,
            phrase: Some("the tray".into()),
        });
        let specs = parse_queries(&[cup])?;
        assert_eq!(specs.len(), 2);
        assert_eq!(specs[1].phrase, "tray");
        assert_eq!(specs[0].relations, vec![(RelKind::On, Some(1))]);
        Ok(())
    }
}
