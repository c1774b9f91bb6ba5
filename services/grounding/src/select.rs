//! Candidate selection: S_e(k) = w_s·S_sem + w_r·S_rel + w_g·S_geo + w_t·S_temp
//! (§III-B), k* = argmax_k S_e(k).
//!
//! - S_sem: segmentation score × attribute match (colour words against the
//!   mask's mean colour; size words against the other candidates);
//! - S_rel: mean over the entity's relations (on, in, near, left/right of,
//!   in front of/behind, closest to me) measured with `cybo-geom` against the
//!   reference entity's current estimate; 1 without relations;
//! - S_geo: category size prior × valid-depth fraction × point support;
//! - S_temp: exp(−d²/gate) of the Mahalanobis distance to the entity's track
//!   (0.5 without a track).

use std::collections::BTreeMap;

use cybo_geom::{Aabb, containment_ratio, footprint_overlap, gap_distance, height_gap, near_threshold};
use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

use crate::lift::Lifted;

/// A category's plausible size: the largest box side, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CategoryPrior {
    /// Smallest plausible largest side, m.
    pub min_size_m: f64,
    /// Largest plausible largest side, m.
    pub max_size_m: f64,
}

/// Selection weights and scales (defaults in [`SelectionParams::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectionParams {
    /// w_s.
    pub w_sem: f64,
    /// w_r.
    pub w_rel: f64,
    /// w_g.
    pub w_geo: f64,
    /// w_t.
    pub w_temp: f64,
    /// A best S_e below this selects nothing (the entity is not seen).
    pub min_score: f64,
    /// A candidate whose S_rel is below this is not the entity the relations
    /// describe (e.g. the cup right of the bottle for "left of the bottle").
    pub min_relation_score: f64,
    /// A candidate whose S_geo is below this is not the entity at all,
    /// whatever else it scores: a ghost mask on a desk top lifts to a flat
    /// patch no bottle could be (S_geo 0.01 was selected for a long-unseen
    /// bottle, whose wide gate gave it a fair temporal score).
    pub min_geometry_score: f64,
    /// Vertical tolerance of "on", m (plus 2σ of the estimates).
    pub on_eps_z_m: f64,
    /// Scale of the left/right/front/behind sigmoid, m.
    pub direction_scale_m: f64,
    /// Scale of "closest to me": S = exp(−(d − d_min)/scale), m.
    pub closest_scale_m: f64,
    /// Colour attribute σ in RGB units (0–255).
    pub colour_sigma: f64,
    /// Size priors per category.
    pub priors: BTreeMap<String, CategoryPrior>,
}

impl Default for SelectionParams {
    fn default() -> Self {
        let priors: [(&str, f64, f64); 14] = [
            ("cup", 0.04, 0.20),
            ("mug", 0.05, 0.20),
            ("glass", 0.04, 0.25),
            ("bottle", 0.08, 0.40),
            ("can", 0.05, 0.20),
            ("bowl", 0.08, 0.35),
            ("plate", 0.12, 0.35),
            ("apple", 0.04, 0.12),
            ("book", 0.10, 0.40),
            ("tray", 0.20, 0.70),
            ("basket", 0.20, 0.80),
            ("box", 0.05, 1.00),
            ("table", 0.40, 3.00),
            ("person", 0.30, 2.20),
        ];
        Self {
            w_sem: 0.4,
            w_rel: 0.35,
            w_geo: 0.1,
            w_temp: 0.15,
            min_score: 0.3,
            min_relation_score: 0.25,
            min_geometry_score: 0.1,
            on_eps_z_m: 0.03,
            direction_scale_m: 0.05,
            closest_scale_m: 0.15,
            colour_sigma: 70.0,
            priors: priors
                .iter()
                .map(|&(c, lo, hi)| (c.to_owned(), CategoryPrior { min_size_m: lo, max_size_m: hi }))
                .collect(),
        }
    }
}

/// A spatial relation of an entity, resolved against the entity list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelKind {
    /// Supported by the reference.
    On,
    /// Inside the reference.
    In,
    /// Next to the reference.
    Near,
    /// Left of the reference, as the robot sees it.
    LeftOf,
    /// Right of the reference, as the robot sees it.
    RightOf,
    /// Closer to the robot than the reference.
    InFrontOf,
    /// Farther from the robot than the reference.
    Behind,
    /// Closest to the robot among the candidates.
    ClosestToRobot,
}

/// One candidate as the scorer sees it.
#[derive(Debug, Clone, Copy)]
pub struct Scored<'a> {
    /// Its lift.
    pub lifted: &'a Lifted,
    /// Mean colour (0–255), when known.
    pub colour: Option<[f64; 3]>,
}

/// What the scorer knows about the scene.
#[derive(Debug, Clone, Copy)]
pub struct Context<'a> {
    /// The camera (for left/right, front/behind).
    pub camera: &'a Isometry3<f64>,
    /// The robot's position (for "closest to me"), m.
    pub robot: Vector3<f64>,
}

/// The terms of S_e(k), for diagnostics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreTerms {
    /// S_sem.
    pub sem: f64,
    /// S_rel.
    pub rel: f64,
    /// S_geo.
    pub geo: f64,
    /// S_temp.
    pub temp: f64,
    /// The weighted sum.
    pub total: f64,
}

const COLOURS: [(&str, [f64; 3]); 13] = [
    ("red", [200.0, 30.0, 30.0]),
    ("green", [40.0, 160.0, 60.0]),
    ("blue", [30.0, 60.0, 200.0]),
    ("yellow", [220.0, 200.0, 40.0]),
    ("orange", [240.0, 130.0, 30.0]),
    ("purple", [130.0, 50.0, 160.0]),
    ("pink", [240.0, 150.0, 180.0]),
    ("brown", [120.0, 80.0, 40.0]),
    ("white", [235.0, 235.0, 235.0]),
    ("black", [25.0, 25.0, 25.0]),
    ("grey", [128.0, 128.0, 128.0]),
    ("gray", [128.0, 128.0, 128.0]),
    ("silver", [190.0, 190.0, 195.0]),
];

/// The attribute words of a query that the scorer understands.
pub fn known_attribute(word: &str) -> bool {
    COLOURS.iter().any(|(c, _)| *c == word) || matches!(word, "small" | "large" | "big" | "tall" | "short")
}

/// Attribute factor per candidate, in [0, 1] (1 when no attribute applies).
pub fn attribute_factors(attributes: &[String], cands: &[Scored<'_>], colour_sigma: f64) -> Vec<f64> {
    let mut f = vec![1.0; cands.len()];
    for a in attributes {
        let a = a.trim().to_lowercase();
        if let Some((_, proto)) = COLOURS.iter().find(|(c, _)| *c == a) {
            let sims: Vec<Option<f64>> = cands
                .iter()
                .map(|c| {
                    c.colour.map(|col| {
                        let d2: f64 = col.iter().zip(proto).map(|(x, y)| (x - y).powi(2)).sum();
                        (-d2 / (2.0 * colour_sigma * colour_sigma)).exp()
                    })
                })
                .collect();
            let best = sims.iter().flatten().copied().fold(0.0f64, f64::max);
            for (fi, s) in f.iter_mut().zip(&sims) {
                if let Some(s) = s
                    && best > 0.0
                {
                    *fi *= 0.25 + 0.75 * (s / best);
                }
            }
        } else if matches!(a.as_str(), "small" | "large" | "big" | "tall" | "short") && cands.len() > 1 {
            let key = |c: &Scored<'_>| {
                let d = c.lifted.aabb.dims();
                if a == "tall" || a == "short" { d.z } else { d.x * d.y * d.z }
            };
            let vals: Vec<f64> = cands.iter().map(key).collect();
            let (lo, hi) = vals.iter().fold((f64::INFINITY, 0.0f64), |(l, h), &v| (l.min(v), h.max(v)));
            let span = (hi - lo).max(1e-12);
            for (fi, v) in f.iter_mut().zip(&vals) {
                let t = (v - lo) / span; // 0 smallest, 1 largest
                let want_large = matches!(a.as_str(), "large" | "big" | "tall");
                *fi *= 0.4 + 0.6 * if want_large { t } else { 1.0 - t };
            }
        }
    }
    f
}

/// S_rel of one relation, in [0, 1]. `reference` is the reference entity's
/// estimate (`None`: unresolved, 0.5); `closest_min` is the smallest robot
/// distance among this entity's candidates.
pub fn relation_score(
    kind: RelKind,
    c: &Lifted,
    reference: Option<&Lifted>,
    ctx: &Context<'_>,
    closest_min: f64,
    params: &SelectionParams,
) -> f64 {
    let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
    if kind == RelKind::ClosestToRobot {
        let d = horizontal_distance(&c.centroid, &ctx.robot);
        return (-(d - closest_min).max(0.0) / params.closest_scale_m.max(1e-6)).exp();
    }
    let Some(r) = reference else { return 0.5 };
    let (a, b): (&Aabb, &Aabb) = (&c.aabb, &r.aabb);
    let cam_x = ctx.camera.rotation * Vector3::x();
    let scale = params.direction_scale_m.max(1e-6);
    match kind {
        RelKind::On => {
            let eps = params.on_eps_z_m + 2.0 * (c.position_sigma() + r.position_sigma());
            let gap = height_gap(a, b);
            footprint_overlap(a, b) * (-0.5 * (gap / eps).powi(2)).exp()
        }
        RelKind::In => {
            let ratio = containment_ratio(a, b);
            let cc = a.center();
            let over = cc.x >= b.min.x && cc.x <= b.max.x && cc.y >= b.min.y && cc.y <= b.max.y;
            let floor = a.min.z >= b.min.z - params.on_eps_z_m;
            ratio.max(if over && floor { 0.6 } else { 0.0 })
        }
        RelKind::Near => {
            let g = gap_distance(a, b);
            let th = near_threshold(a, b).max(0.02);
            if g <= th { 1.0 } else { (-(g - th) / th).exp() }
        }
        RelKind::LeftOf => sigmoid((r.centroid - c.centroid).dot(&cam_x) / scale),
        RelKind::RightOf => sigmoid((c.centroid - r.centroid).dot(&cam_x) / scale),
        RelKind::InFrontOf | RelKind::Behind => {
            let cam = ctx.camera.translation.vector;
            let dc = horizontal_distance(&c.centroid, &cam);
            let dr = horizontal_distance(&r.centroid, &cam);
            let x = if kind == RelKind::InFrontOf { dr - dc } else { dc - dr };
            sigmoid(x / scale)
        }
        RelKind::ClosestToRobot => 1.0,
    }
}

/// Distance in the xy plane, m.
pub fn horizontal_distance(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt()
}

/// S_geo: size prior × valid-depth fraction × support (q / score).
pub fn geometry_score(c: &Lifted, category: Option<&str>, params: &SelectionParams) -> f64 {
    let quality = if c.score > 1e-9 { (c.confidence / c.score).clamp(0.0, 1.0) } else { c.valid_fraction };
    let prior = category.and_then(|cat| params.priors.get(cat)).map_or(1.0, |p| {
        let d = c.aabb.dims();
        let size = d.x.max(d.y).max(d.z).max(1e-6);
        if size < p.min_size_m {
            (-(p.min_size_m / size).ln() / 0.5).exp()
        } else if size > p.max_size_m {
            (-(size / p.max_size_m).ln() / 0.5).exp()
        } else {
            1.0
        }
    });
    prior * quality
}

/// The weighted sum.
pub fn combine(sem: f64, rel: f64, geo: f64, temp: f64, p: &SelectionParams) -> ScoreTerms {
    let wsum = (p.w_sem + p.w_rel + p.w_geo + p.w_temp).max(1e-12);
    let total = (p.w_sem * sem + p.w_rel * rel + p.w_geo * geo + p.w_temp * temp) / wsum;
    ScoreTerms { sem, rel, geo, temp, total }
}
