//! Temporal tracking of one entity: a constant-position Kalman filter on the
//! centroid with Mahalanobis gating (the measurement covariance grows with
//! z², see [`crate::lift`]), rejection of abrupt jumps (a jump is accepted
//! only when `jump_confirm_frames` consecutive measurements agree on the new
//! place), persistence through occlusion with growing uncertainty and a
//! `stale_for` count, and re-identification of retired tracks.

use nalgebra::{Matrix3, Vector3};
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
    /// The last accepted measurement.
    pub last: Measurement,
    /// Frames since last accepted.
    pub stale_for: u32,
    /// Whether this frame's measurement was rejected as inconsistent.
    pub inconsistent: bool,
    /// Stamp of the last update, ns.
    pub stamp_nanos: i64,
    /// Out-of-gate measurements that agree so far: (place, count).
    pending: Option<(Vector3<f64>, u32)>,
    /// Frames with an accepted measurement.
    pub hits: u32,
}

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
    /// A new track at a measurement.
    pub fn new(id: u64, m: Measurement, stamp_nanos: i64) -> Self {
        Self {
            id,
            x: m.lifted.centroid,
            p: m.lifted.covariance,
            half_extents: m.lifted.obb.half_extents,
            last: m,
            stale_for: 0,
            inconsistent: false,
            stamp_nanos,
            pending: None,
            hits: 1,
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
        if d2 <= p.gate_chi2 {
            let s = self.p + m.lifted.covariance;
            let Some(si) = s.try_inverse() else {
                self.miss(p);
                return UpdateOutcome::Missed;
            };
            let k = self.p * si;
            self.x += k * (m.lifted.centroid - self.x);
            self.p = (Matrix3::identity() - k) * self.p;
            self.p = (self.p + self.p.transpose()) * 0.5;
            let a = p.extent_alpha.clamp(0.0, 1.0);
            self.half_extents = self.half_extents * (1.0 - a) + m.lifted.obb.half_extents * a;
            self.last = m;
            self.stale_for = 0;
            self.inconsistent = false;
            self.pending = None;
            self.hits += 1;
            return UpdateOutcome::Accepted;
        }
        let z = m.lifted.centroid;
        let count = match self.pending {
            Some((place, n)) if (place - z).norm() <= p.jump_agree_m => n + 1,
            _ => 1,
        };
        if count >= p.jump_confirm_frames.max(1) {
            *self = Track { id: self.id, hits: self.hits + 1, ..Track::new(self.id, m, stamp_nanos) };
            return UpdateOutcome::Jumped;
        }
        self.pending = Some((z, count));
        self.miss(p);
        self.inconsistent = true;
        UpdateOutcome::Rejected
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
    /// Mean colour.
    pub colour: Option<[f64; 3]>,
}

/// Whether `m` re-identifies `r` (same place within tolerance, similar size
/// and, when both are known, similar colour).
pub fn reidentifies(r: &Retired, m: &Measurement, p: &TrackingParams) -> bool {
    let close = (r.x - m.lifted.centroid).norm() <= p.reid_max_distance_m;
    let (a, b) = (r.half_extents.norm(), m.lifted.obb.half_extents.norm());
    let similar = (a - b).abs() <= p.reid_extent_tolerance * a.max(b).max(1e-6);
    let colour_ok = match (r.colour, m.colour) {
        (Some(c1), Some(c2)) => c1.iter().zip(&c2).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt() < 80.0,
        _ => true,
    };
    close && similar && colour_ok
}
