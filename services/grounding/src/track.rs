//! Temporal tracking of one entity: a constant-position Kalman filter on the
//! centroid with Mahalanobis gating (the measurement covariance grows with
//! z², see [`crate::lift`]), rejection of abrupt jumps (a jump is accepted
//! only when `jump_confirm_frames` consecutive measurements agree on the new
//! place), persistence through occlusion with growing uncertainty and a
//! `stale_for` count, and re-identification of retired tracks.

use nalgebra::{Isometry3, Matrix3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::lift::Lifted;

/// Tracking parameters (defaults in [`TrackingParams::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingParams {
    /// Gate on the squared Mahalanobis distance (χ² with 3 dof; 16.27 = 99.9 %).
    pub gate_chi2: f64,
    /// Random-walk process noise, m/√s.
    pub process_sigma: f64,
    /// Extra σ added per frame without a measurement, m.
    pub stale_sigma_per_frame: f64,
    /// A track unseen for more frames is retired.
    pub max_stale_frames: u32,
    /// Consecutive agreeing out-of-gate measurements that move a track.
    pub jump_confirm_frames: u32,
    /// Out-of-gate measurements within this distance agree, m.
    pub jump_agree_m: f64,
    /// Re-identification: a retired track this close (m) comes back.
    pub reid_max_distance_m: f64,
    /// Re-identification: relative extent difference allowed.
    pub reid_extent_tolerance: f64,
    /// Retired tracks remembered per session.
    pub graveyard_size: usize,
    /// Weight of a new extent in the extent's running average.
    pub extent_alpha: f64,
    /// Confidence decay per stale frame.
    pub stale_confidence_decay: f64,
}

impl Default for TrackingParams {
    fn default() -> Self {
        Self {
            gate_chi2: 16.27,
            process_sigma: 0.02,
            stale_sigma_per_frame: 0.01,
            max_stale_frames: 30,
            jump_confirm_frames: 3,
            jump_agree_m: 0.05,
            reid_max_distance_m: 0.3,
            reid_extent_tolerance: 0.5,
            graveyard_size: 16,
            extent_alpha: 0.3,
            stale_confidence_decay: 0.9,
        }
    }
}

/// Where the last accepted mask came from.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MaskOrigin {
    /// Observation stamp, ns.
    pub stamp_nanos: i64,
    /// Phrase segmented.
    pub phrase: String,
    /// Candidate index.
    pub candidate: u32,
}

/// One measurement: a lifted candidate plus its origin and mean colour.
#[derive(Debug, Clone, PartialEq)]
pub struct Measurement {
    /// The lift.
    pub lifted: Lifted,
    /// The mask it came from.
    pub origin: MaskOrigin,
    /// Mean colour of the mask (0–255), when the frame had RGB8.
    pub colour: Option<[f64; 3]>,
    /// Where the camera was (world), when known.
    pub eye: Option<Vector3<f64>>,
}

/// The filtered state of one entity.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Stable id within the session.
    pub id: u64,
    /// Filtered centroid, world, m.
    pub x: Vector3<f64>,
    /// Its covariance, m².
    pub p: Matrix3<f64>,
    /// Running average of the half extents, m.
    pub half_extents: Vector3<f64>,
    /// The extents come from truncated views only (see `Lifted::truncated`).
    pub extents_truncated: bool,
    /// The last accepted measurement.
    pub last: Measurement,
    /// Frames since last accepted.
    pub stale_for: u32,
    /// Of those, frames in which the camera looked where the track is (its
    /// centre projected into the image): only these retire a track, so
    /// what is merely out of view (a table behind the robot) is kept.
    pub missed_in_view: u32,
    /// Whether this frame's measurement was rejected as inconsistent.
    pub inconsistent: bool,
    /// Stamp of the last update, ns.
    pub stamp_nanos: i64,
    /// Out-of-gate measurements that agree so far: (place, count).
    pending: Option<(Vector3<f64>, u32)>,
    /// Frames with an accepted measurement.
    pub hits: u32,
    /// Held by a hand: (hand index, the centroid in the grasp frame). The
    /// prediction follows the hand, so a carried object keeps its place in
    /// the hand while the camera looks elsewhere or the base walks.
    pub attached: Option<(usize, Vector3<f64>)>,
    /// Furniture: it does not move, so out-of-gate views never make it
    /// jump (a view of the other table is not this table moved); a wrong
    /// track is retired by misses in view instead.
    pub fixed: bool,
    /// Median depth (m) of the whole view the extents came from: a box
    /// seen whole from 4.5 m can be 0.2 m off, and a close view that cuts
    /// it is then worth more than the box.
    pub extents_depth_m: f64,
    /// The best confidence of the measurements accepted so far (never below
    /// the last one's): a held object keeps it (see
    /// [`Track::reported_confidence`]).
    pub best_confidence: f64,
}

/// A cut view at most this share of the box's source depth re-anchors the
/// box on the face it sees.
const REANCHOR_DEPTH_RATIO: f64 = 0.5;
/// Only a box seen whole from at least this far (m) is re-anchored: from
/// nearer, its faces are as good as a cut view's.
const REANCHOR_MIN_SOURCE_M: f64 = 2.5;
/// The most a cut view moves a box seen whole, m.
const REANCHOR_MAX_M: f64 = 0.3;
/// A face seen this much (m) behind the box's face moves the box.
const REANCHOR_TOL_M: f64 = 0.02;
/// The view direction must be this aligned (cosine) with an axis for the
/// view's near face along it to be the object's face (across the view, a
/// cut is the image border's).
const REANCHOR_AXIS_COS: f64 = 0.7;

/// A whole view replaces the extents of cut views when it spans at least
/// this share of their union along every world axis.
const CUT_VIEW_SLACK: f64 = 0.8;

/// A view spanning less than this share of a box seen whole, along some
/// world axis, shows a part of it.
const PART_VIEW_SHARE: f64 = 0.5;

/// What an update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateOutcome {
    /// Inside the gate: filtered in.
    Accepted,
    /// Outside the gate: ignored (a ghost or a lookalike), counted towards a jump.
    Rejected,
    /// Enough agreeing out-of-gate measurements: the track moved there.
    Jumped,
    /// No measurement this frame.
    Missed,
}

impl Track {
    /// A new track at a measurement. A cut view's box is kept in world axes:
    /// the yaw of a partial cloud is not the entity's, and the bounding box of
    /// a wrongly turned box overstates what was seen (a desk's cut view at a
    /// 0.2 rad yaw reached 12 cm in front of the desk).
    pub fn new(id: u64, mut m: Measurement, stamp_nanos: i64) -> Self {
        let m_depth = if m.lifted.truncated { 0.0 } else { m.lifted.median_depth_m };
        let (x, half_extents) = if m.lifted.truncated {
            m.lifted.obb.rotation = UnitQuaternion::identity();
            (m.lifted.aabb.center(), m.lifted.aabb.half_extents())
        } else {
            (m.lifted.centroid, m.lifted.obb.half_extents)
        };
        Self {
            id,
            x,
            p: m.lifted.covariance,
            half_extents,
            extents_truncated: m.lifted.truncated,
            stale_for: 0,
            missed_in_view: 0,
            inconsistent: false,
            stamp_nanos,
            pending: None,
            hits: 1,
            attached: None,
            fixed: false,
            extents_depth_m: m_depth,
            best_confidence: m.lifted.confidence,
            last: m,
        }
    }

    /// The prediction's covariance at `stamp_nanos` (without changing the track).
    pub fn predicted_cov(&self, stamp_nanos: i64, p: &TrackingParams) -> Matrix3<f64> {
        let dt = ((stamp_nanos - self.stamp_nanos).max(0) as f64) * 1e-9;
        self.p + Matrix3::identity() * (p.process_sigma * p.process_sigma * dt)
    }

    /// Squared Mahalanobis distance of a measurement from the prediction.
    pub fn mahalanobis2(&self, m: &Lifted, stamp_nanos: i64, p: &TrackingParams) -> f64 {
        let s = self.predicted_cov(stamp_nanos, p) + m.covariance;
        let y = m.centroid - self.x;
        match s.try_inverse() {
            Some(si) => (y.transpose() * si * y)[(0, 0)].max(0.0),
            None => f64::INFINITY,
        }
    }

    /// One frame: predict to `stamp_nanos`, then update with `m` if any.
    pub fn step(&mut self, m: Option<Measurement>, stamp_nanos: i64, p: &TrackingParams) -> UpdateOutcome {
        let predicted = self.predicted_cov(stamp_nanos, p);
        self.stamp_nanos = self.stamp_nanos.max(stamp_nanos);
        self.p = predicted;
        let Some(m) = m else {
            self.miss(p);
            self.pending = None;
            return UpdateOutcome::Missed;
        };
        let d2 = self.mahalanobis2(&m.lifted, stamp_nanos, p);
        let cut = m.lifted.truncated && !self.extents_truncated;
        let known = self.world_box();
        let gap = cybo_geom::gap_distance(&known, &m.lifted.aabb);
        let near = d2 <= p.gate_chi2 || gap <= p.jump_agree_m;
        // a view much smaller than the box is a part of it, cut by something
        // the lift could not tell (a desk seen between the things on it)
        let partial = m.lifted.truncated || !self.covers(&known, &m.lifted);
        let reanchors = m.eye.is_some()
            && self.extents_depth_m >= REANCHOR_MIN_SOURCE_M
            && m.lifted.median_depth_m < REANCHOR_DEPTH_RATIO * self.extents_depth_m;
        // Parts add up only where they touch what is known: a cut view of
        // the next cup along is not more of this one (the gate of a cut
        // view is wide). A part of a box seen whole is more of it where it
        // lies within `jump_agree_m` of the box, or, seen from much nearer
        // than the box was, where the gate puts it (a far box is that far
        // off): the gate of a track unseen for a while grows to tens of
        // centimetres, and a sliver of something else 17 cm from a bottle
        // standing in a tray moved the bottle's box onto the sliver; the next
        // thing put into the tray was lowered onto the bottle.
        let joins = if self.extents_truncated {
            near && gap <= 0.0
        } else {
            gap <= p.jump_agree_m || (d2 <= p.gate_chi2 && reanchors)
        };
        if partial && joins {
            if self.extents_truncated {
                // Seen in part again (furniture wider than the view, say):
                // each view bounds the entity from below, so the box grows to
                // the union of what has been seen, in world axes.
                let seen = m.lifted.aabb;
                let u = cybo_geom::Aabb::new(known.min.inf(&seen.min), known.max.sup(&seen.max));
                self.x = u.center();
                self.half_extents = u.half_extents();
                self.accept(m, UnitQuaternion::identity());
            } else {
                // A view cut by the image border shows part of a box already
                // seen whole: its centroid is biased towards the image
                // centre, so it is not filtered in; the known box moves just
                // enough to contain what is seen (a partial view bounds it),
                // and a much closer one puts the face it sees where it sees it.
                if let Some(eye) = m.eye
                    && reanchors
                {
                    self.reanchor(&m.lifted.aabb, &eye);
                    // once per halving of the distance: a close view cut by
                    // the bottom of the image does not end at a face, and
                    // re-anchoring on it every frame walked a desk away
                    self.extents_depth_m = m.lifted.median_depth_m;
                }
                self.contain(&m.lifted.aabb);
                let rotation = self.last.lifted.obb.rotation;
                self.accept(m, rotation);
            }
            return UpdateOutcome::Accepted;
        }
        // (a part that does not join the box is something else)
        let apart = partial;
        if d2 <= p.gate_chi2 && !apart {
            let s = self.p + m.lifted.covariance;
            let Some(si) = s.try_inverse() else {
                self.miss(p);
                return UpdateOutcome::Missed;
            };
            let k = self.p * si;
            self.x += k * (m.lifted.centroid - self.x);
            self.p = (Matrix3::identity() - k) * self.p;
            self.p = (self.p + self.p.transpose()) * 0.5;
            self.extents_depth_m = m.lifted.median_depth_m;
            // a whole view: it replaces extents that came from cut views only
            if self.extents_truncated {
                self.half_extents = m.lifted.obb.half_extents;
                self.extents_truncated = false;
            } else {
                let a = p.extent_alpha.clamp(0.0, 1.0);
                self.half_extents = self.half_extents * (1.0 - a) + m.lifted.obb.half_extents * a;
            }
            let rotation = m.lifted.obb.rotation;
            self.accept(m, rotation);
            return UpdateOutcome::Accepted;
        }
        if self.fixed {
            self.pending = None;
            self.miss(p);
            self.inconsistent = true;
            return UpdateOutcome::Rejected;
        }
        let z = m.lifted.centroid;
        let count = match self.pending {
            Some((place, n)) if (place - z).norm() <= p.jump_agree_m => n + 1,
            _ => 1,
        };
        if count >= p.jump_confirm_frames.max(1) {
            let keep = cut.then_some(self.half_extents);
            *self = Track { id: self.id, hits: self.hits + 1, ..Track::new(self.id, m, stamp_nanos) };
            if let Some(half) = keep {
                // moved, seen in part: the size is still the whole view's
                let seen = self.last.lifted.aabb;
                self.half_extents = half;
                self.extents_truncated = false;
                self.contain(&seen);
            }
            return UpdateOutcome::Jumped;
        }
        self.pending = Some((z, count));
        self.miss(p);
        self.inconsistent = true;
        UpdateOutcome::Rejected
    }

    /// Whether view `l` spans the track's world box `b` along every world
    /// axis: at least `CUT_VIEW_SLACK` of a union of cut views (which bound
    /// the entity from below), or `PART_VIEW_SHARE` of a box seen whole.
    fn covers(&self, b: &cybo_geom::Aabb, l: &Lifted) -> bool {
        let share = if self.extents_truncated { CUT_VIEW_SLACK } else { PART_VIEW_SHARE };
        (0..3).all(|i| l.aabb.max[i] - l.aabb.min[i] >= share * (b.max[i] - b.min[i]))
    }

    /// `m` is the last accepted measurement, its box at `rotation`.
    fn accept(&mut self, m: Measurement, rotation: UnitQuaternion<f64>) {
        self.best_confidence = self.best_confidence.max(m.lifted.confidence);
        self.last = m;
        self.last.lifted.obb.rotation = rotation;
        self.stale_for = 0;
        self.missed_in_view = 0;
        self.inconsistent = false;
        self.pending = None;
        self.hits += 1;
    }

    /// The track's box in world axes (centre `x`, `half_extents` at the last
    /// measurement's rotation).
    pub fn world_box(&self) -> cybo_geom::Aabb {
        cybo_geom::Obb::new(self.x, self.half_extents, self.last.lifted.obb.rotation).aabb()
    }

    /// Moves the box so its face toward the camera is where a close cut
    /// view `seen` (from `eye`) shows it: the space between the camera and a
    /// seen surface is empty. Only along the horizontal axis the camera looks
    /// along (across it a cut view ends at the image border, not at a face),
    /// by at most [`REANCHOR_MAX_M`].
    pub fn reanchor(&mut self, seen: &cybo_geom::Aabb, eye: &Vector3<f64>) {
        let b = self.world_box();
        let dir = seen.center() - eye;
        let horizontal = (dir.x * dir.x + dir.y * dir.y).sqrt();
        if horizontal < 1e-6 {
            return;
        }
        for i in 0..2 {
            if dir[i].abs() / horizontal < REANCHOR_AXIS_COS {
                continue;
            }
            let shift = if eye[i] < seen.min[i] && seen.min[i] > b.min[i] + REANCHOR_TOL_M {
                (seen.min[i] - b.min[i]).min(REANCHOR_MAX_M)
            } else if eye[i] > seen.max[i] && seen.max[i] < b.max[i] - REANCHOR_TOL_M {
                -(b.max[i] - seen.max[i]).min(REANCHOR_MAX_M)
            } else {
                0.0
            };
            self.x[i] += shift;
        }
    }

    /// Moves the box (centre `x`, `half_extents` at the last rotation) the
    /// least distance, axis by axis in the world, so that it contains
    /// `seen`; along an axis where `seen` is the longer, the box is centred
    /// on it.
    pub fn contain(&mut self, seen: &cybo_geom::Aabb) {
        let b = self.world_box();
        for i in 0..3 {
            let (lo, hi) = (b.min[i], b.max[i]);
            let (slo, shi) = (seen.min[i], seen.max[i]);
            let shift = if shi - slo >= hi - lo {
                (slo + shi - lo - hi) * 0.5
            } else if shi > hi {
                shi - hi
            } else if slo < lo {
                slo - lo
            } else {
                0.0
            };
            self.x[i] += shift;
        }
    }

    /// Attaches the track to hand `hand` (grasp frame `grasp` in the world)
    /// at its current offset.
    pub fn attach(&mut self, hand: usize, grasp: &Isometry3<f64>) {
        self.attached = Some((hand, grasp.inverse_transform_point(&self.x.into()).coords));
    }

    /// The confidence reported for the track, `decay` per stale frame. A
    /// held object's place is the hand's and its identity was settled
    /// before the hand closed: it reports the best confidence it was seen
    /// with and does not decay (the hand hides most of an apple, and a
    /// view of what little shows says little about what is held).
    pub fn reported_confidence(&self, decay: f64) -> f64 {
        if self.attached.is_some() {
            self.best_confidence
        } else {
            self.last.lifted.confidence * decay.powi(self.stale_for as i32)
        }
    }

    /// The prediction of a held track: where the hand has taken it.
    pub fn follow(&mut self, grasp: &Isometry3<f64>) {
        if let Some((_, offset)) = self.attached {
            self.x = grasp.transform_point(&offset.into()).coords;
        }
    }

    /// A track re-identified from `r` on measurement `m`: a view cut by the
    /// image border keeps the retired box (moved to contain what is seen)
    /// when that box was seen whole.
    pub fn revive(r: &Retired, m: Measurement, stamp_nanos: i64) -> Self {
        let cut = m.lifted.truncated && !r.extents_truncated;
        let seen = m.lifted.aabb;
        let mut t = Track::new(r.id, m, stamp_nanos);
        if cut {
            t.x = r.x;
            t.half_extents = r.half_extents;
            t.extents_truncated = false;
            t.contain(&seen);
        }
        t
    }

    fn miss(&mut self, p: &TrackingParams) {
        self.stale_for = self.stale_for.saturating_add(1);
        self.inconsistent = false;
        self.p += Matrix3::identity() * p.stale_sigma_per_frame.powi(2);
    }

    /// 1-σ position uncertainty, m.
    pub fn position_sigma(&self) -> f64 {
        (self.p.trace() / 3.0).max(0.0).sqrt()
    }
}

/// A retired track, kept for re-identification.
#[derive(Debug, Clone, PartialEq)]
pub struct Retired {
    /// The entity key it belonged to.
    pub key: String,
    /// Its id.
    pub id: u64,
    /// Last position, m.
    pub x: Vector3<f64>,
    /// Half extents, m.
    pub half_extents: Vector3<f64>,
    /// The extents came from views cut by the image border only.
    pub extents_truncated: bool,
    /// Mean colour.
    pub colour: Option<[f64; 3]>,
}

/// Whether `m` re-identifies `r` (same place within tolerance, similar size
/// and, when both are known, similar colour).
pub fn reidentifies(r: &Retired, m: &Measurement, p: &TrackingParams) -> bool {
    // a view cut by the image border shows some part of the box
    let reach = if m.lifted.truncated { r.half_extents.norm() } else { 0.0 };
    let close = (r.x - m.lifted.centroid).norm() <= p.reid_max_distance_m + reach;
    let (a, b) = (r.half_extents.norm(), m.lifted.obb.half_extents.norm());
    // a view cut by the image border says little about the size
    let similar = (a - b).abs() <= p.reid_extent_tolerance * a.max(b).max(1e-6) || m.lifted.truncated;
    let colour_ok = match (r.colour, m.colour) {
        (Some(c1), Some(c2)) => c1.iter().zip(&c2).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt() < 80.0,
        _ => true,
    };
    close && similar && colour_ok
}

#[cfg(test)]
pub(crate) mod tests {
    use cybo_geom::{Aabb, Obb};
    use nalgebra::{Matrix3, UnitQuaternion, Vector3};

    use super::*;

    pub(crate) fn measurement(c: [f64; 3], half: [f64; 3], truncated: bool) -> Measurement {
        let (c, half) = (Vector3::from(c), Vector3::from(half));
        let sigma: f64 = if truncated { 0.08 } else { 0.005 };
        Measurement {
            lifted: Lifted {
                centroid: c,
                aabb: Aabb::new(c - half, c + half),
                obb: Obb::new(c, half, UnitQuaternion::identity()),
                principal_axis: Vector3::x(),
                normal: None,
                confidence: 0.9,
                score: 0.9,
                valid_fraction: 1.0,
                support_points: 1000,
                outliers_removed: 0,
                median_depth_m: 1.0,
                covariance: Matrix3::identity() * sigma.powi(2),
                truncated,
                occluded_fraction: 0.0,
            },
            origin: MaskOrigin::default(),
            colour: None,
            eye: None,
        }
    }

    #[test]
    fn a_whole_view_replaces_cut_extents_and_a_cut_view_leaves_whole_ones_alone() {
        let p = TrackingParams::default();
        // first seen cut by the border: small and off-centre
        let mut t = Track::new(1, measurement([0.30, 0.34, 0.8], [0.08, 0.06, 0.06], true), 0);
        assert!(t.extents_truncated);
        // then whole: the box and (nearly) the centre are the whole view's
        let whole = measurement([0.35, 0.41, 0.8], [0.13, 0.11, 0.06], false);
        assert_eq!(t.step(Some(whole), 100_000_000, &p), UpdateOutcome::Accepted);
        assert!(!t.extents_truncated);
        assert!((t.half_extents - Vector3::new(0.13, 0.11, 0.06)).norm() < 1e-12, "{:?}", t.half_extents);
        assert!((t.x - Vector3::new(0.35, 0.41, 0.8)).norm() < 0.005, "{:?}", t.x);
        let before = t.x;
        // a cut view inside the box: nothing moves
        let inside = measurement([0.30, 0.40, 0.8], [0.06, 0.06, 0.05], true);
        assert_eq!(t.step(Some(inside), 150_000_000, &p), UpdateOutcome::Accepted);
        assert!((t.x - before).norm() < 1e-12, "{:?} vs {before:?}", t.x);
        // a cut view sticking out 2 cm in -y: the box moves 2 cm, keeps its size
        let cut = measurement([0.30, 0.34 + (t.x.y - 0.41), 0.8], [0.08, 0.06, 0.06], true);
        assert_eq!(t.step(Some(cut), 200_000_000, &p), UpdateOutcome::Accepted);
        assert!((t.half_extents - Vector3::new(0.13, 0.11, 0.06)).norm() < 1e-12, "{:?}", t.half_extents);
        assert!((t.x - before - Vector3::new(0.0, -0.02, 0.0)).norm() < 1e-9, "{:?} vs {before:?}", t.x);
    }

    #[test]
    fn a_sliver_away_from_a_stale_box_does_not_move_it() {
        let p = TrackingParams::default();
        // a bottle seen whole, then not seen for 76 frames: its gate is wide
        let mut t = Track::new(1, measurement([0.433, -0.391, 0.857], [0.032, 0.032, 0.10], false), 0);
        let mut stamp = 0i64;
        for _ in 0..76 {
            stamp += 100_000_000;
            assert_eq!(t.step(None, stamp, &p), UpdateOutcome::Missed);
        }
        let before = t.world_box();
        // a sliver of something else, seen whole, 17 cm from its box
        let sliver = measurement([0.218, -0.323, 0.778], [0.007, 0.014, 0.032], false);
        assert!(t.mahalanobis2(&sliver.lifted, stamp + 100_000_000, &p) <= p.gate_chi2, "the gate takes it in");
        stamp += 100_000_000;
        assert_ne!(t.step(Some(sliver.clone()), stamp, &p), UpdateOutcome::Accepted);
        let after = t.world_box();
        assert!((after.min - before.min).norm() < 1e-12 && (after.max - before.max).norm() < 1e-12, "{after:?}");
        // a sliver of the bottle itself, sticking out 2 cm: the box moves to it
        let part = measurement([0.47, -0.391, 0.80], [0.005, 0.01, 0.03], false);
        stamp += 100_000_000;
        assert_eq!(t.step(Some(part), stamp, &p), UpdateOutcome::Accepted);
        assert!((t.world_box().max.x - 0.475).abs() < 1e-9, "{:?}", t.world_box());
    }

    #[test]
    fn a_cut_first_view_keeps_its_world_box_and_a_smaller_whole_view_does_not_shrink_it() {
        let p = TrackingParams::default();
        // a desk's cut view whose partial cloud got a 0.2 rad yaw
        let mut m = measurement([0.58, 0.0, 0.72], [0.29, 0.52, 0.03], true);
        m.lifted.obb.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2);
        let mut t = Track::new(1, m, 0);
        let b = t.world_box();
        assert!((b.min - Vector3::new(0.29, -0.52, 0.69)).norm() < 1e-9, "{b:?}");
        // a sliver of it seen between the things on it, clear of the border
        let sliver = measurement([0.30, -0.38, 0.70], [0.01, 0.013, 0.01], false);
        assert_eq!(t.step(Some(sliver), 100_000_000, &p), UpdateOutcome::Accepted);
        assert!(t.extents_truncated);
        let after = t.world_box();
        assert!((after.min - b.min).norm() < 1e-9 && (after.max - b.max).norm() < 1e-9, "{after:?} vs {b:?}");
    }

    #[test]
    fn a_close_cut_view_puts_a_far_box_where_its_face_is_seen() {
        let p = TrackingParams::default();
        // a table seen whole from 4.5 m, 18 cm nearer than it is (its near
        // face is at x = 2.23, the far view put it at 2.05)
        let mut far = measurement([2.345, 0.15, 0.37], [0.295, 0.6, 0.38], false);
        far.lifted.median_depth_m = 4.5;
        far.lifted.covariance = Matrix3::identity() * 0.05f64.powi(2);
        let mut t = Track::new(1, far, 0);
        // from 1 m: its front face and legs, cut by the image border
        let mut close = measurement([2.26, 0.25, 0.19], [0.03, 0.35, 0.19], true);
        close.lifted.median_depth_m = 1.0;
        close.eye = Some(Vector3::new(1.25, 0.2, 1.2));
        let same_depth = close.clone();
        assert_eq!(t.step(Some(close), 100_000_000, &p), UpdateOutcome::Accepted);
        let b = t.world_box();
        assert!((b.min.x - 2.23).abs() < 1e-9, "the near face is where it was seen: {b:?}");
        assert!((t.half_extents - Vector3::new(0.295, 0.6, 0.38)).norm() < 1e-12, "the size is kept");
        assert!((b.center().y - 0.15).abs() < 1e-9, "across the view nothing moves: {b:?}");
        // a view from as near whose face looks 7 cm farther (the image
        // bottom cut it) does not move it again: once per halving
        let mut cut_low = same_depth.clone();
        cut_low.lifted.aabb = Aabb::new(Vector3::new(2.30, -0.1, 0.0), Vector3::new(2.36, 0.6, 0.38));
        cut_low.lifted.centroid = cut_low.lifted.aabb.center();
        assert_eq!(t.step(Some(cut_low), 150_000_000, &p), UpdateOutcome::Accepted);
        let again = t.world_box();
        assert!((again.min - b.min).norm() < 1e-9, "{again:?} vs {b:?}");
        // not re-anchored: a far box seen from not much nearer (3 m, then
        // 2 m), and a box seen whole from nearer than 2.5 m (2 m, then 0.5 m)
        for (source, view) in [(3.0, 2.0), (2.0, 0.5)] {
            let mut u = Track::new(2, measurement([2.345, 0.15, 0.37], [0.295, 0.6, 0.38], false), 0);
            u.extents_depth_m = source;
            let mut v = same_depth.clone();
            v.lifted.median_depth_m = view;
            assert_eq!(u.step(Some(v), 100_000_000, &p), UpdateOutcome::Accepted);
            assert!((u.world_box().min.x - 2.05).abs() < 1e-9, "{source} {view}: {:?}", u.world_box());
        }
    }

    #[test]
    fn furniture_does_not_jump_to_the_other_table() {
        let p = TrackingParams::default();
        let mut t = Track::new(1, measurement([2.3, 0.0, 0.37], [0.3, 0.6, 0.38], false), 0);
        t.fixed = true;
        for k in 1..=5 {
            let other = measurement([-1.7, 0.0, 0.37], [0.3, 0.6, 0.38], false);
            assert_eq!(t.step(Some(other), k * 100_000_000, &p), UpdateOutcome::Rejected);
        }
        assert!((t.x - Vector3::new(2.3, 0.0, 0.37)).norm() < 1e-9, "{:?}", t.x);
        // a movable object does jump
        t.fixed = false;
        let outcomes: Vec<_> = (6..=8)
            .map(|k| t.step(Some(measurement([-1.7, 0.0, 0.37], [0.3, 0.6, 0.38], false)), k * 100_000_000, &p))
            .collect();
        assert_eq!(outcomes.last(), Some(&UpdateOutcome::Jumped), "{outcomes:?}");
    }

    #[test]
    fn a_cut_view_of_the_next_cup_along_is_not_more_of_this_one() {
        let p = TrackingParams::default();
        // a cup at the image's bottom border, seen cut
        let mut t = Track::new(1, measurement([-0.47, -0.03, 0.85], [0.04, 0.04, 0.05], true), 0);
        let before = t.world_box();
        // the coffee cup 15 cm along, also cut: within the wide gate of a
        // cut view, but not touching this cup's box
        let next = measurement([-0.45, -0.18, 0.85], [0.04, 0.04, 0.05], true);
        assert_ne!(t.step(Some(next), 100_000_000, &p), UpdateOutcome::Accepted);
        let after = t.world_box();
        assert!((after.min - before.min).norm() < 1e-9 && (after.max - before.max).norm() < 1e-9, "{after:?}");
    }

    #[test]
    fn a_held_object_keeps_the_confidence_it_was_seen_with() {
        let p = TrackingParams::default();
        let mut t = Track::new(1, measurement([0.4, 0.1, 0.8], [0.04, 0.04, 0.04], false), 0);
        // the hand closes round it and hides most of it: a poor view
        let grasp = Isometry3::translation(0.4, 0.1, 0.82);
        t.attach(0, &grasp);
        let mut hidden = measurement([0.4, 0.1, 0.8], [0.03, 0.03, 0.03], false);
        hidden.lifted.confidence = 0.26;
        assert_eq!(t.step(Some(hidden.clone()), 100_000_000, &p), UpdateOutcome::Accepted);
        assert!((t.reported_confidence(p.stale_confidence_decay) - 0.9).abs() < 1e-12);
        // unseen while held: no decay
        t.step(None, 200_000_000, &p);
        assert!((t.reported_confidence(p.stale_confidence_decay) - 0.9).abs() < 1e-12);
        // let go: the poor view is what it is, and it decays unseen
        t.attached = None;
        assert!((t.reported_confidence(p.stale_confidence_decay) - 0.26 * 0.9).abs() < 1e-12);
        // never held: a poor view is reported as poor
        let mut u = Track::new(2, measurement([0.4, 0.1, 0.8], [0.04, 0.04, 0.04], false), 0);
        u.step(Some(hidden), 100_000_000, &p);
        assert!((u.reported_confidence(p.stale_confidence_decay) - 0.26).abs() < 1e-12);
    }

    #[test]
    fn cut_views_of_something_never_seen_whole_add_up() {
        let p = TrackingParams::default();
        // a desk's front face, cut at both sides; then its top, cut at the bottom
        let mut t = Track::new(1, measurement([0.25, 0.0, 0.37], [0.05, 0.6, 0.37], true), 0);
        let top = measurement([0.45, 0.1, 0.73], [0.25, 0.4, 0.02], true);
        assert_eq!(t.step(Some(top), 100_000_000, &p), UpdateOutcome::Accepted);
        assert!(t.extents_truncated);
        let b = cybo_geom::Obb::new(t.x, t.half_extents, t.last.lifted.obb.rotation).aabb();
        assert!((b.min - Vector3::new(0.2, -0.6, 0.0)).norm() < 1e-9, "{b:?}");
        assert!((b.max - Vector3::new(0.7, 0.6, 0.75)).norm() < 1e-9, "{b:?}");
    }

    #[test]
    fn a_cut_view_revives_a_retired_whole_box() {
        let p = TrackingParams::default();
        let r = Retired {
            key: "desk_1".into(),
            id: 7,
            x: Vector3::new(0.5, 0.0, 0.375),
            half_extents: Vector3::new(0.3, 0.7, 0.375),
            extents_truncated: false,
            colour: None,
        };
        // from close up only a slab of the top shows
        let slab = measurement([0.35, 0.1, 0.7], [0.15, 0.3, 0.05], true);
        assert!(reidentifies(&r, &slab, &p));
        let t = Track::revive(&r, slab, 0);
        assert_eq!(t.id, 7);
        assert!(!t.extents_truncated);
        assert_eq!(t.half_extents, r.half_extents);
        assert!((t.x - r.x).norm() < 1e-12, "{:?}", t.x);
        // a whole view of something else the size of a slab is not the desk
        let other = measurement([0.35, 0.1, 0.7], [0.15, 0.3, 0.05], false);
        assert!(!reidentifies(&r, &other, &p));
    }
}
