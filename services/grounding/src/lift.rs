//! The lifting hot path: one candidate mask and the aligned depth image
//! become a compact geometric state (centroid, world AABB, oriented box,
//! principal axis, dominant normal, confidence q).
//!
//! Steps, in order (each a parameter of [`LiftParams`]):
//!
//! 1. erode the mask by `erode_px` (flying pixels sit on edges); a mask too
//!    small to survive erosion is used as it is;
//! 2. touch only masked pixels (on a stride lattice when the mask holds more
//!    than `max_points` pixels); keep depths in `[min_depth_m, max_depth_m]`;
//! 3. gate around the median depth: `|z − median| ≤ max(median_gate_min_m,
//!    median_gate_mad_k · 1.4826 · MAD) + 3σ_z(median)`;
//! 4. back-project with the precomputed [`RayTable`];
//! 5. statistical outlier removal on the organised cloud: for every point the
//!    mean distance to its `sor_k` nearest of the 8 lattice neighbours (the
//!    nearest ones: a foreshortened face has one short lattice direction); a
//!    point is an outlier when that exceeds max(μ + `sor_std_ratio`·σ,
//!    `sor_min_ratio`·μ), or it has no neighbour; on a stride lattice, the
//!    rim: the outline's pixels between the lattice's, each kept when near
//!    the lattice points at its cell's corners ([`rim_points`]), for steps 7
//!    and 8 only (a lattice alone misses up to stride − 1 pixels at the
//!    outline, where the extents are read);
//! 6. centroid and covariance weighted by 1/σ_z² (σ_z = k·z²), in the camera
//!    frame, then rotated to the world once;
//! 7. axes: gravity-aligned (world z, yaw from the smallest rectangle
//!    around the footprint of the cloud's top layer, see `top_layer_yaw`,
//!    snapped to 0 when the whole footprint is isotropic) for tabletop
//!    objects, or full PCA;
//!    deterministic order (major first) and signs (right-handed, first axis
//!    with x ≥ 0);
//! 8. extents as `extent_percentile`…`1 − extent_percentile` percentiles along
//!    each axis, each bound then extended to the farthest inlier within a
//!    margin (`extent_margin_px` pixel pitches + `extent_margin_sigmas` σ_z) so
//!    a dense edge keeps its extreme, and the erosion added back
//!    (`erode_px`·z/f across the line of sight, foreshortened on horizontal
//!    faces); the same along the world axes gives the AABB, whose centre is the
//!    reported centroid (the mean of the visible surface sits in front of an
//!    object's centre);
//! 9. dominant normal when the cloud is flat (λ_min < `flat_ratio`·λ_mid),
//!    facing the camera;
//! 10. q = score × valid-depth fraction × min(1, inliers / `support_points_full`).

use cybo_geom::{Aabb, Obb};
use nalgebra::{Isometry3, Matrix3, Rotation3, SymmetricEigen, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::frame::{RayTable, U16Image};
use crate::mask::{Mask, first_nonzero};

/// Parameters of the lift (defaults in [`LiftParams::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LiftParams {
    /// Mask erosion before lifting, pixels (2: flying pixels are 1–2 px wide).
    pub erode_px: u32,
    /// Nearest valid depth, m (a D435 sees from ≈ 0.11–0.28 m).
    pub min_depth_m: f64,
    /// Farthest depth kept, m. A D435 ranges to ≈ 10 m; at 6 m σ_z ≈ 9 cm,
    /// coarse but enough to find a table across a room and walk to it.
    pub max_depth_m: f64,
    /// Smallest half-width of the median-depth gate, m.
    pub median_gate_min_m: f64,
    /// The gate's half-width in robust sigmas (1.4826·MAD).
    pub median_gate_mad_k: f64,
    /// Neighbours averaged by the outlier removal (of the 8 lattice neighbours).
    pub sor_k: usize,
    /// Outlier threshold: μ + `sor_std_ratio`·σ of the mean neighbour distance …
    pub sor_std_ratio: f64,
    /// … but never below `sor_min_ratio`·μ (a clean cloud has σ ≈ 0).
    pub sor_min_ratio: f64,
    /// Lower percentile of the extents (the upper one is 1 − this).
    pub extent_percentile: f64,
    /// Gravity-aligned boxes (z up, yaw only) for tabletop objects; else full PCA.
    pub gravity_aligned: bool,
    /// Below this footprint anisotropy (λ1−λ2)/(λ1+λ2) the yaw is 0.
    pub isotropy_ratio: f64,
    /// The cloud is flat, and gets a normal, when λ_min < `flat_ratio`·λ_mid.
    pub flat_ratio: f64,
    /// Fewest valid points for an estimate.
    pub min_points: usize,
    /// Point support at which q's support factor reaches 1.
    pub support_points_full: usize,
    /// Pixels are taken on a stride lattice above this many mask pixels (the
    /// outline still at full resolution, see [`rim_points`]). 2048: the
    /// lift's work grows with the points, and it was most of what grounding
    /// costs an agent tick; with 8192 the lifts of one seed of each paper
    /// task averaged 4600 points.
    pub max_points: usize,
    /// Stereo subpixel accuracy (D435: 0.08) of σ_z = z²·subpixel/(f·baseline).
    pub stereo_subpixel: f64,
    /// Stereo baseline, m (D435: 0.050).
    pub stereo_baseline_m: f64,
    /// Floor of the centroid's measurement sigma, m (partial views bias it).
    pub sigma_floor_m: f64,
    /// Each percentile bound extends to the farthest inlier within this many
    /// pixel pitches (z/f) of it …
    pub extent_margin_px: f64,
    /// … plus this many depth sigmas, so a dense edge keeps its true extreme
    /// while stragglers beyond stay out.
    pub extent_margin_sigmas: f64,
    /// Add the erosion back (`erode_px`·z/f a side) to the extents.
    pub compensate_erosion: bool,
    /// A mask whose bounding box comes this close to the image border
    /// (pixels) is truncated by the field of view.
    pub border_px: u32,
    /// Extra 1-σ of a truncated measurement's centroid, m (the part out of
    /// view is unknown; half a tabletop container).
    pub truncated_sigma_m: f64,
    /// A view is cut (as by the border) when more than this fraction of its
    /// boundary lies against something nearer: a desk seen between the
    /// things standing on it, a basket behind a bottle.
    pub occluded_truncates: f64,
    /// Something outside the mask is an occluder when it is nearer by more
    /// than this (or 3 σ_z, whichever is more), m.
    pub occluder_gap_m: f64,
}

impl Default for LiftParams {
    fn default() -> Self {
        Self {
            erode_px: 2,
            min_depth_m: 0.15,
            max_depth_m: 6.0,
            median_gate_min_m: 0.05,
            median_gate_mad_k: 4.0,
            sor_k: 2,
            sor_std_ratio: 2.0,
            sor_min_ratio: 2.0,
            extent_percentile: 0.02,
            gravity_aligned: true,
            isotropy_ratio: 0.1,
            flat_ratio: 0.05,
            min_points: 30,
            support_points_full: 400,
            max_points: 2048,
            stereo_subpixel: 0.08,
            stereo_baseline_m: 0.050,
            sigma_floor_m: 0.005,
            extent_margin_px: 5.0,
            extent_margin_sigmas: 3.0,
            compensate_erosion: true,
            border_px: 1,
            truncated_sigma_m: 0.08,
            occluded_truncates: 0.3,
            occluder_gap_m: 0.03,
        }
    }
}

impl LiftParams {
    /// Depth noise σ_z at depth `z` (m) for focal length `f` (px), m.
    pub fn depth_sigma(&self, z: f64, f: f64) -> f64 {
        z * z * self.stereo_subpixel / (f * self.stereo_baseline_m).max(1e-9)
    }
}

/// The geometric state of one lifted candidate (world frame, m).
#[derive(Debug, Clone, PartialEq)]
pub struct Lifted {
    /// Centre of the oriented box.
    pub centroid: Vector3<f64>,
    /// World-aligned box enclosing the oriented box.
    pub aabb: Aabb,
    /// Oriented box (gravity-aligned or PCA).
    pub obb: Obb,
    /// Major principal axis of the cloud (deterministic sign).
    pub principal_axis: Vector3<f64>,
    /// Dominant surface normal, for flat clouds (faces the camera).
    pub normal: Option<Vector3<f64>>,
    /// q in [0, 1].
    pub confidence: f64,
    /// The segmentation score the lift was given.
    pub score: f64,
    /// Valid depths among the (eroded) mask pixels looked at.
    pub valid_fraction: f64,
    /// Inlier points behind the estimate.
    pub support_points: usize,
    /// Points dropped by the median gate and the outlier removal.
    pub outliers_removed: usize,
    /// Median depth of the mask, m.
    pub median_depth_m: f64,
    /// Measurement covariance of the centroid, world frame, m².
    pub covariance: Matrix3<f64>,
    /// Part of the entity is hidden: the mask touches the image border, or
    /// more than `occluded_truncates` of its boundary lies against
    /// something nearer the camera.
    pub truncated: bool,
    /// Fraction of the mask's boundary (on the sampling lattice) whose
    /// outside neighbour is nearer the camera: an occluder's edge.
    pub occluded_fraction: f64,
}

impl Lifted {
    /// 1-σ position uncertainty, m (root of the mean variance).
    pub fn position_sigma(&self) -> f64 {
        (self.covariance.trace() / 3.0).max(0.0).sqrt()
    }
}

/// Why a mask could not be lifted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LiftError {
    /// The mask is empty.
    #[error("the mask is empty")]
    EmptyMask,
    /// The mask and the depth image differ in size.
    #[error("the mask is {0}x{1}, the depth image {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
    /// Too few valid depths (or inliers) for an estimate.
    #[error("{found} points, at least {needed} needed")]
    TooFewPoints {
        /// Points found.
        found: usize,
        /// Points needed.
        needed: usize,
    },
}

/// Reusable buffers of [`lift`]; keep one per thread to avoid allocation.
#[derive(Debug, Default)]
pub struct LiftScratch {
    gx: Vec<u16>,
    gy: Vec<u16>,
    zs: Vec<f32>,
    tmp: Vec<f32>,
    pts: Vec<[f32; 3]>,
    /// The organised cloud: per lattice cell (with a frame of empty cells
    /// around the lattice), its point, or zeros (all zeros between calls).
    grid: Vec<[f32; 3]>,
    /// Per point, its cell in `grid`.
    cell: Vec<u32>,
    md: Vec<f32>,
    /// The inlier points (`md ≤ thr`), in cloud order, then the rim's.
    inl: Vec<[f32; 3]>,
    /// On a stride lattice: the outline's pixels between the lattice's
    /// ([`rim_points`]).
    rim: Vec<[f32; 3]>,
    /// [`rim_points`]' outline flags of one row, and each column's lattice
    /// column.
    edge: Vec<u8>,
    col: Vec<u32>,
    /// [`occluded_boundary`]'s lattice of mask cells, framed like `grid`.
    inside: Vec<u8>,
    /// The eroded mask, and its horizontal pass.
    eroded: Option<Mask>,
    horiz: Vec<u8>,
    /// The values [`kth`] and [`ExtentBounds::along`] select from.
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// The top layer's footprint and its convex hull ([`top_layer_yaw`]).
    footprint: Footprint,
}

/// Scratch of [`top_layer_yaw`]: the top layer's footprint (xy), its convex
/// hull, and the subsample [`convex_hull`] filters with.
#[derive(Debug, Default)]
struct Footprint {
    xy: Vec<[f64; 2]>,
    hull: Vec<[f64; 2]>,
    sub: Vec<[f64; 2]>,
}

/// Lifts `mask` with segmentation score `score` from `depth` (mm) seen by a
/// camera at `camera_pose` (optical frame in the world).
pub fn lift(
    depth: &U16Image,
    rays: &RayTable,
    camera_pose: &Isometry3<f64>,
    mask: &Mask,
    score: f64,
    p: &LiftParams,
    s: &mut LiftScratch,
) -> Result<Lifted, LiftError> {
    if (mask.width(), mask.height()) != (depth.width, depth.height) {
        return Err(LiftError::SizeMismatch(mask.width(), mask.height(), depth.width, depth.height));
    }
    if rays.rx.len() != depth.width as usize || rays.ry.len() != depth.height as usize {
        return Err(LiftError::SizeMismatch(rays.rx.len() as u32, rays.ry.len() as u32, depth.width, depth.height));
    }
    let mut eroded = s.eroded.take().unwrap_or_else(|| Mask::empty(0, 0));
    let out = lift_eroded(depth, rays, camera_pose, mask, &mut eroded, score, p, s);
    s.eroded = Some(eroded);
    out
}

/// [`lift`] with the buffer of the eroded mask taken out of the scratch.
#[allow(clippy::too_many_arguments)]
fn lift_eroded(
    depth: &U16Image,
    rays: &RayTable,
    camera_pose: &Isometry3<f64>,
    mask: &Mask,
    eroded: &mut Mask,
    score: f64,
    p: &LiftParams,
    s: &mut LiftScratch,
) -> Result<Lifted, LiftError> {
    mask.erode_into(p.erode_px, &mut s.horiz, eroded);
    let eroded = &*eroded;
    let area = eroded.area();
    let used_erosion = area >= p.min_points.max(1) && p.erode_px > 0;
    let (m, area) = if used_erosion { (eroded, area) } else { (mask, mask.area()) };
    if area == 0 {
        return Err(LiftError::EmptyMask);
    }
    let (u0, v0, bw, bh, bits) = m.raw();
    let mut stride = 1usize;
    while area / (stride * stride) > p.max_points.max(1) {
        stride += 1;
    }
    let (gw, gh) = ((bw as usize).div_ceil(stride), (bh as usize).div_ceil(stride));
    let width = depth.width as usize;
    let (zmin, zmax) = (p.min_depth_m as f32, p.max_depth_m as f32);

    // 2. masked pixels with valid depth
    s.gx.clear();
    s.gy.clear();
    s.zs.clear();
    let mut looked = 0usize;
    for gy in 0..gh {
        let lv = gy * stride;
        let row = &bits[lv * bw as usize..][..bw as usize];
        let drow = &depth.data[(v0 as usize + lv) * width + u0 as usize..][..bw as usize];
        for gx in 0..gw {
            let lu = gx * stride;
            if row[lu] == 0 {
                continue;
            }
            looked += 1;
            let d = drow[lu];
            if d == 0 {
                continue;
            }
            let z = f32::from(d) * 0.001;
            if z < zmin || z > zmax {
                continue;
            }
            s.gx.push(gx as u16);
            s.gy.push(gy as u16);
            s.zs.push(z);
        }
    }
    let n_valid = s.zs.len();
    let needed = p.min_points.max(4);
    if n_valid < needed {
        return Err(LiftError::TooFewPoints { found: n_valid, needed });
    }
    let valid_fraction = n_valid as f64 / looked.max(1) as f64;

    // 3. median-depth gate (MAD-scaled)
    let zs = &s.zs;
    let med = kth(n_valid, n_valid / 2, |i| zs[i], &mut s.tmp);
    let mad = kth(n_valid, n_valid / 2, |i| (zs[i] - med).abs(), &mut s.tmp);
    let fx = rays.intrinsics().fx;
    let sigma_med = p.depth_sigma(f64::from(med), fx);
    let gate = (p.median_gate_min_m.max(p.median_gate_mad_k * 1.4826 * f64::from(mad)) + 3.0 * sigma_med) as f32;

    // 4. back-projection into the organised lattice (framed by empty cells:
    // every cell's 8 neighbours are in the grid; the grid is all empty
    // between calls, so only its growth is cleared)
    let gp = gw + 2;
    if s.grid.len() < gp * (gh + 2) {
        s.grid.resize(gp * (gh + 2), [0.0; 3]);
    }
    s.pts.clear();
    s.cell.clear();
    for i in 0..n_valid {
        let z = s.zs[i];
        if (z - med).abs() > gate {
            continue;
        }
        let (gx, gy) = (usize::from(s.gx[i]), usize::from(s.gy[i]));
        let u = u0 as usize + gx * stride;
        let v = v0 as usize + gy * stride;
        let cell = (gy + 1) * gp + gx + 1;
        let q = [rays.rx[u] * z, rays.ry[v] * z, z];
        s.grid[cell] = q;
        s.pts.push(q);
        s.cell.push(cell as u32);
    }

    // 5. statistical outlier removal over lattice neighbours
    let k = p.sor_k.clamp(1, 8);
    s.md.clear();
    let (mut sum, mut sum2, mut cnt) = (0f64, 0f64, 0usize);
    // the 8 neighbours, row by row
    let gpi = gp as isize;
    let around = [-gpi - 1, -gpi, -gpi + 1, -1, 1, gpi - 1, gpi, gpi + 1];
    for (&cell, &pi) in s.cell.iter().zip(&s.pts) {
        let mut d2s = [f32::INFINITY; 8];
        let mut found = 0usize;
        for off in around {
            let q = s.grid[(cell as usize).wrapping_add_signed(off)];
            // (z > 0 for every point: an empty cell)
            if q[2] == 0.0 {
                continue;
            }
            d2s[found] = (pi[0] - q[0]).powi(2) + (pi[1] - q[1]).powi(2) + (pi[2] - q[2]).powi(2);
            found += 1;
        }
        let best = if k == 2 { two_smallest(&d2s, found) } else { smallest_k(&d2s[..found], k) };
        let used = found.min(k);
        let m =
            if used == 0 { f32::INFINITY } else { best[..used].iter().map(|d| d.sqrt()).sum::<f32>() / used as f32 };
        if m.is_finite() {
            sum += f64::from(m);
            sum2 += f64::from(m) * f64::from(m);
            cnt += 1;
        }
        s.md.push(m);
    }
    let mean = sum / cnt.max(1) as f64;
    let std = (sum2 / cnt.max(1) as f64 - mean * mean).max(0.0).sqrt();
    let thr = (mean + p.sor_std_ratio * std).max(p.sor_min_ratio * mean) as f32;
    s.rim.clear();
    if stride > 1 {
        let lattice = Lattice { u0: u0 as usize, v0: v0 as usize, bw: bw as usize, bh: bh as usize, stride, gp };
        let rim = (&mut s.rim, &mut s.edge, &mut s.col);
        rim_points(depth, rays, bits, &lattice, (zmin, zmax, med, gate), k, thr, &s.grid, rim);
    }
    for &cell in &s.cell {
        s.grid[cell as usize] = [0.0; 3];
    }

    // 6. weighted mean and covariance in the camera frame (inliers only)
    let (mut w_sum, mut m1, mut m2) = (0f64, Vector3::<f64>::zeros(), Matrix3::<f64>::zeros());
    let origin = Vector3::new(0.0, 0.0, f64::from(med));
    let mut inliers = 0usize;
    let med2 = f64::from(med) * f64::from(med);
    for (i, pt) in s.pts.iter().enumerate() {
        if s.md[i] > thr {
            continue;
        }
        inliers += 1;
        let z = f64::from(pt[2]);
        let w = med2 * med2 / (z * z * z * z).max(1e-12);
        let d = Vector3::new(f64::from(pt[0]), f64::from(pt[1]), z) - origin;
        w_sum += w;
        m1 += w * d;
        m2 += w * d * d.transpose();
    }
    if inliers < needed {
        return Err(LiftError::TooFewPoints { found: inliers, needed });
    }
    let mean_c = m1 / w_sum;
    let cov_c = m2 / w_sum - mean_c * mean_c.transpose();
    let mean_c = mean_c + origin;
    let r = camera_pose.rotation.to_rotation_matrix();
    let rm = *r.matrix();
    let mean_w = camera_pose * nalgebra::Point3::from(mean_c);
    let mean_w = mean_w.coords;
    let cov_w = rm * cov_c * rm.transpose();

    // 7. axes
    s.inl.clear();
    s.inl.extend(s.pts.iter().zip(&s.md).filter(|(_, m)| **m <= thr).map(|(q, _)| *q));
    s.inl.extend_from_slice(&s.rim);
    let bounded = s.inl.len();
    let axes = if p.gravity_aligned {
        let band = TOP_BAND_MIN_M.max(sigma_med);
        gravity_axes(&cov_w, top_layer_yaw(&s.inl, &rm, band, &mut s.tmp, &mut s.footprint), p.isotropy_ratio)
    } else {
        pca_axes(&cov_w)
    };

    // 8. percentile extents along the box axes, and along the world axes for the AABB
    let t = camera_pose.translation.vector;
    let zf = f64::from(med);
    let pitch = zf / fx;
    let bounds = ExtentBounds {
        percentile: p.extent_percentile.clamp(0.0, 0.49),
        margin: (p.extent_margin_px * pitch + p.extent_margin_sigmas * sigma_med) as f32,
        erosion: if used_erosion && p.compensate_erosion { f64::from(p.erode_px) * pitch } else { 0.0 },
        gravity_aligned: p.gravity_aligned,
    };
    let (lo, hi) = bounds.along(&axes, &rm, &t, &mean_w, s, bounded);
    let obb_center = mean_w + axes * ((lo + hi) * 0.5);
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(axes));
    let obb = Obb::new(obb_center, (hi - lo) * 0.5, rotation);
    let (wlo, whi) = bounds.along(&Matrix3::identity(), &rm, &t, &mean_w, s, bounded);
    let aabb = Aabb::new(mean_w + wlo, mean_w + whi);
    let centroid = aabb.center();

    // 9. principal axis and normal from the full covariance
    let pca = pca_axes(&cov_w);
    let eig = sorted_eigenvalues(&cov_w);
    let principal_axis = pca.column(0).into_owned();
    let normal = (eig[2] < p.flat_ratio * eig[1]).then(|| {
        let n = pca.column(2).into_owned();
        let to_cam = t - centroid;
        if n.dot(&to_cam) < 0.0 { -n } else { n }
    });

    // 10. confidence and measurement covariance
    let support = (inliers as f64 / p.support_points_full.max(1) as f64).min(1.0);
    let confidence = (score.clamp(0.0, 1.0) * valid_fraction * support).clamp(0.0, 1.0);
    let sigma_z = p.sigma_floor_m + p.depth_sigma(zf, fx);
    let sigma_lat = p.sigma_floor_m + zf / fx;
    let at_border = mask.bbox().is_some_and(|(u0, v0, u1, v1)| {
        let b = p.border_px;
        u0 <= b || v0 <= b || u1 + b >= depth.width || v1 + b >= depth.height
    });
    let occluded_fraction = occluded_boundary(depth, m, stride, p, fx, &mut s.inside);
    let truncated = at_border || occluded_fraction > p.occluded_truncates;
    let cov_meas = rm
        * Matrix3::from_diagonal(&Vector3::new(sigma_lat.powi(2), sigma_lat.powi(2), sigma_z.powi(2)))
        * rm.transpose()
        + if truncated { Matrix3::identity() * p.truncated_sigma_m.powi(2) } else { Matrix3::zeros() };

    Ok(Lifted {
        centroid,
        aabb,
        obb,
        principal_axis,
        normal,
        confidence,
        score,
        valid_fraction,
        support_points: inliers,
        outliers_removed: n_valid - inliers,
        median_depth_m: zf,
        covariance: cov_meas,
        truncated,
        occluded_fraction,
    })
}

/// Where a mask's pixels are taken on a stride lattice: the mask's box
/// (`u0`, `v0`, `bw` × `bh` pixels), the stride, and the row pitch `gp` of
/// the framed point grid (cell of lattice point (gx, gy): (gy + 1)·gp + gx + 1).
struct Lattice {
    u0: usize,
    v0: usize,
    bw: usize,
    bh: usize,
    stride: usize,
    gp: usize,
}

/// The rim of a mask taken on a stride lattice: its outline pixels (in the
/// mask, with a 4-neighbour outside it) that are not lattice pixels, as
/// points, row-major. A lattice of stride s misses up to s − 1 pixels at the
/// outline, which on a foreshortened face are several millimetres (a box's
/// far corner came 9 mm short at stride 2), and the extents are read off the
/// outline. A rim pixel is kept when its depth passes the same range and
/// median gate as the lattice's and the mean distance to its `k` nearest of
/// the (up to 4) lattice points at the corners of its lattice cell, each
/// scaled to one lattice step ([`rim_scale`]), is within the outlier
/// threshold `thr`: a flying pixel on the edge is far from them.
/// The rim serves the extents and the top layer's footprint only, not the
/// centroid's weighted mean, the covariance or the point counts.
#[allow(clippy::too_many_arguments)]
fn rim_points(
    depth: &U16Image,
    rays: &RayTable,
    bits: &[u8],
    l: &Lattice,
    (zmin, zmax, med, gate): (f32, f32, f32, f32),
    k: usize,
    thr: f32,
    grid: &[[f32; 3]],
    (rim, edge, col): (&mut Vec<[f32; 3]>, &mut Vec<u8>, &mut Vec<u32>),
) {
    let (bw, bh, st) = (l.bw, l.bh, l.stride);
    let width = depth.width as usize;
    edge.clear();
    edge.resize(bw, 0);
    // (no division per outline pixel)
    col.clear();
    col.extend((0..bw).map(|lu| (lu / st) as u32));
    for lv in 0..bh {
        let row = &bits[lv * bw..][..bw];
        // in the mask, with a 4-neighbour outside it (or outside the box):
        // first the vertical neighbours, then the horizontal ones
        let up = if lv > 0 { &bits[(lv - 1) * bw..][..bw] } else { &bits[..0] };
        let down = if lv + 1 < bh { &bits[(lv + 1) * bw..][..bw] } else { &bits[..0] };
        if up.is_empty() || down.is_empty() {
            edge.copy_from_slice(row);
        } else {
            for (((e, &c), &a), &b) in edge.iter_mut().zip(row).zip(up).zip(down) {
                *e = u8::from(c != 0) & (u8::from(a == 0) | u8::from(b == 0));
            }
        }
        if bw > 2 {
            let (left, mid, right) = (&row[..bw - 2], &row[1..bw - 1], &row[2..]);
            for (((e, &c), &l), &r) in edge[1..bw - 1].iter_mut().zip(mid).zip(left).zip(right) {
                *e |= u8::from(c != 0) & (u8::from(l == 0) | u8::from(r == 0));
            }
        }
        edge[0] = u8::from(row[0] != 0);
        edge[bw - 1] = u8::from(row[bw - 1] != 0);
        let gy = lv / st;
        let lattice_row = gy * st == lv;
        let v = l.v0 + lv;
        let mut next = 0;
        while let Some(i) = first_nonzero(&edge[next..]) {
            let lu = next + i;
            next = lu + 1;
            let gx = col[lu] as usize;
            if lattice_row && gx * st == lu {
                continue;
            }
            let u = l.u0 + lu;
            let d = depth.data[v * width + u];
            if d == 0 {
                continue;
            }
            let z = f32::from(d) * 0.001;
            if z < zmin || z > zmax || (z - med).abs() > gate {
                continue;
            }
            let q = [rays.rx[u] * z, rays.ry[v] * z, z];
            let mut d2s = [f32::INFINITY; 8];
            let mut found = 0usize;
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let c = grid[(gy + dy + 1) * l.gp + gx + dx + 1];
                if c[2] == 0.0 {
                    continue;
                }
                let d2 = (q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2);
                d2s[found] = d2 * rim_scale(st, (gx + dx) * st, lu, (gy + dy) * st, lv);
                found += 1;
            }
            let used = found.min(k);
            if used == 0 {
                continue;
            }
            let best = smallest_k(&d2s[..found], k);
            let m = best[..used].iter().map(|d| d.sqrt()).sum::<f32>() / used as f32;
            if m <= thr {
                rim.push(q);
            }
        }
    }
}

/// The factor a rim pixel's squared distance to a lattice point `(cu, cv)`
/// pixels away from it `(u, v)` is scaled by to compare with neighbour
/// distances on the lattice: (stride / pixel distance)², so a point of the
/// same surface scores like a lattice neighbour, wherever it lies in its cell.
fn rim_scale(stride: usize, cu: usize, u: usize, cv: usize, v: usize) -> f32 {
    let (du, dv) = (cu.abs_diff(u), cv.abs_diff(v));
    (stride * stride) as f32 / (du * du + dv * dv) as f32
}

/// The fraction of `m`'s boundary cells (on its `stride` lattice, with a
/// valid depth) that have something nearer the camera just outside: the
/// pixel `erode_px + 3 + stride` beyond the cell, toward the outside, is
/// nearer by more than `max(occluder_gap_m, 3σ_z)`. Holes count like the
/// outline (a desk's boundary around the cup standing on it).
fn occluded_boundary(depth: &U16Image, m: &Mask, stride: usize, p: &LiftParams, fx: f64, inside: &mut Vec<u8>) -> f64 {
    let (u0, v0, bw, bh, bits) = m.raw();
    let (bw, bh) = (bw as usize, bh as usize);
    let (gw, gh) = (bw.div_ceil(stride), bh.div_ceil(stride));
    // the lattice's mask cells, with a frame of outside cells
    let gp = gw + 2;
    inside.clear();
    inside.resize(gp * (gh + 2), 0);
    for gy in 0..gh {
        let row = &bits[gy * stride * bw..][..bw];
        for (o, &b) in inside[(gy + 1) * gp + 1..][..gw].iter_mut().zip(row.iter().step_by(stride)) {
            *o = u8::from(b != 0);
        }
    }
    let (w, h) = (depth.width as i64, depth.height as i64);
    let reach = (p.erode_px as usize + 3 + stride) as i64;
    let (mut boundary, mut occluded) = (0usize, 0usize);
    for gy in 0..gh {
        let at = (gy + 1) * gp + 1;
        let (here, up, down) = (&inside[at..][..gw], &inside[at - gp..][..gw], &inside[at + gp..][..gw]);
        for gx in 0..gw {
            if here[gx] == 0 {
                continue;
            }
            // right, left, below, above
            let out = [inside[at + gx + 1] == 0, inside[at + gx - 1] == 0, down[gx] == 0, up[gx] == 0];
            if out == [false; 4] {
                continue;
            }
            let (u, v) = (i64::from(u0) + (gx * stride) as i64, i64::from(v0) + (gy * stride) as i64);
            let d = depth.data[(v * w + u) as usize];
            if d == 0 {
                continue;
            }
            let z = f64::from(d) * 0.001;
            let gap = p.occluder_gap_m.max(3.0 * p.depth_sigma(z, fx));
            let mut hidden = false;
            for ((dx, dy), _) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)].into_iter().zip(out).filter(|(_, o)| *o) {
                let (nu, nv) = (u + dx * reach, v + dy * reach);
                if nu < 0 || nv < 0 || nu >= w || nv >= h {
                    continue;
                }
                let dn = depth.data[(nv * w + nu) as usize];
                if dn == 0 {
                    continue;
                }
                if f64::from(dn) * 0.001 < z - gap {
                    hidden = true;
                }
            }
            boundary += 1;
            occluded += usize::from(hidden);
        }
    }
    if boundary == 0 { 0.0 } else { occluded as f64 / boundary as f64 }
}

/// The `k` smallest of `d2s`, ascending, in the first `min(k, len)` slots:
/// an insertion of each in turn (a NaN stops where it is put).
fn smallest_k(d2s: &[f32], k: usize) -> [f32; 8] {
    let mut best = [f32::INFINITY; 8];
    for (found, &d2) in d2s.iter().enumerate() {
        let mut pos = found.min(k);
        while pos > 0 && best[pos - 1] > d2 {
            if pos < k {
                best[pos] = best[pos - 1];
            }
            pos -= 1;
        }
        if pos < k {
            best[pos] = d2;
        }
    }
    best
}

/// [`smallest_k`] for k = 2, the default, with selects in place of the
/// insertion's data-dependent branches; equal to it for every input.
fn smallest_2(d2s: &[f32]) -> [f32; 8] {
    let mut best = [f32::INFINITY; 8];
    let Some((&first, rest)) = d2s.split_first() else { return best };
    let (mut b0, mut b1) = (first, f32::INFINITY);
    for (i, &d2) in rest.iter().enumerate() {
        // the insertion passes slot 1 (always, while it is free), then slot 0
        let past1 = i == 0 || b1 > d2;
        let past0 = b0 > d2;
        b1 = if past1 { if past0 { b0 } else { d2 } } else { b1 };
        b0 = if past1 && past0 { d2 } else { b0 };
    }
    best[0] = b0;
    best[1] = b1;
    best
}

/// [`smallest_2`] of the first `found` of `d2s` (the others +∞) by a
/// branch-free min/max tree: the same two values when none is NaN (sums of
/// squares, never −0: the two
/// smallest are then the same whatever the order), else [`smallest_2`].
fn two_smallest(d2s: &[f32; 8], found: usize) -> [f32; 8] {
    if d2s.iter().any(|d| d.is_nan()) {
        return smallest_2(&d2s[..found]);
    }
    // per pair (smallest, second), then pairs of pairs
    let pair = |a: f32, b: f32| (a.min(b), a.max(b));
    let merge = |(x0, x1): (f32, f32), (y0, y1): (f32, f32)| (x0.min(y0), x0.max(y0).min(x1.min(y1)));
    let (a, b) = (pair(d2s[0], d2s[1]), pair(d2s[2], d2s[3]));
    let (c, d) = (pair(d2s[4], d2s[5]), pair(d2s[6], d2s[7]));
    let (b0, b1) = merge(merge(a, b), merge(c, d));
    let mut best = [f32::INFINITY; 8];
    best[0] = b0;
    best[1] = b1;
    best
}

/// How the box bounds are taken from the inlier projections.
struct ExtentBounds {
    percentile: f64,
    margin: f32,
    erosion: f64,
    gravity_aligned: bool,
}

impl ExtentBounds {
    /// Bounds `(lo, hi)` along the columns of `axes`, relative to `mean_w`,
    /// from the `inliers` points of `s.inl`.
    #[allow(clippy::too_many_arguments)]
    fn along(
        &self,
        axes: &Matrix3<f64>,
        rm: &Matrix3<f64>,
        t: &Vector3<f64>,
        mean_w: &Vector3<f64>,
        s: &mut LiftScratch,
        inliers: usize,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let i_lo = (self.percentile * (inliers - 1) as f64).floor() as usize;
        let i_hi = (((1.0 - self.percentile) * (inliers - 1) as f64).ceil() as usize).min(inliers - 1);
        let grow = erosion_growth(axes, &(mean_w - t), self.erosion, self.gravity_aligned);
        let (mut lo, mut hi) = (Vector3::zeros(), Vector3::zeros());
        for kax in 0..3 {
            // proj = (Rᵀ a)·p_c + a·(t − mean_w): no per-point world transform
            let a = axes.column(kax).into_owned();
            let b = rm.transpose() * a;
            let c = a.dot(&(t - mean_w));
            let (bx, by, bz, c) = (b.x as f32, b.y as f32, b.z as f32, c as f32);
            let inl = &s.inl;
            let proj = |i: usize| {
                let q = inl[i];
                bx * q[0] + by * q[1] + bz * q[2] + c
            };
            let (elo, ehi) = self
                .bounds_by_sample(inliers, i_lo, i_hi, proj, &mut s.lo, &mut s.hi)
                .unwrap_or_else(|| self.bounds_of_all(i_lo, i_hi, proj, inliers, &mut s.lo));
            lo[kax] = f64::from(elo) - grow[kax].0;
            hi[kax] = f64::from(ehi) + grow[kax].1;
        }
        (lo, hi)
    }

    /// The bounds along one axis from all `n` projections `proj(i)`: the
    /// `i_lo`-th and `i_hi`-th smallest, each extended to the farthest value
    /// within the margin; the first of equal farthest ones (+0 and −0) in the
    /// order two selects leave `buf` in.
    fn bounds_of_all(
        &self,
        i_lo: usize,
        i_hi: usize,
        proj: impl Fn(usize) -> f32,
        n: usize,
        buf: &mut Vec<f32>,
    ) -> (f32, f32) {
        buf.clear();
        buf.extend((0..n).map(proj));
        let plo = select(buf, i_lo);
        let phi = select(buf, i_hi);
        let (mut elo, mut ehi) = (plo, phi);
        for &x in buf.iter() {
            if x < elo && x >= plo - self.margin {
                elo = x;
            }
            if x > ehi && x <= phi + self.margin {
                ehi = x;
            }
        }
        (elo, ehi)
    }

    /// [`ExtentBounds::bounds_of_all`] from the two tails only: pivots from
    /// an evenly spaced sample split off the values at or below one just
    /// above the `i_lo`-th (into `lo`) and at or above one just below the
    /// `i_hi`-th (into `hi`); both order statistics and everything within the
    /// margin beyond them lie in those. None where a pivot missed, or where
    /// the farthest value is a zero (+0 and −0 compare equal, and which one
    /// comes first depends on the order the selects leave): the caller takes
    /// them all then.
    fn bounds_by_sample(
        &self,
        n: usize,
        i_lo: usize,
        i_hi: usize,
        proj: impl Fn(usize) -> f32,
        lo: &mut Vec<f32>,
        hi: &mut Vec<f32>,
    ) -> Option<(f32, f32)> {
        if n < SAMPLE_MIN_N {
            return None;
        }
        let mut sample = sample_of(n, &proj);
        let (_, b_lo) = pivots(&mut sample, n, i_lo);
        let (a_hi, _) = pivots(&mut sample, n, i_hi);
        let (b_lo, a_hi) = (total_key(b_lo?), total_key(a_hi?));
        lo.clear();
        hi.clear();
        for i in 0..n {
            let x = proj(i);
            let key = total_key(x);
            if key <= b_lo {
                lo.push(x);
            }
            if key >= a_hi {
                hi.push(x);
            }
        }
        let below_hi = n - hi.len();
        if lo.len() <= i_lo || below_hi > i_hi {
            return None;
        }
        let plo = select(lo, i_lo);
        let phi = select(hi, i_hi - below_hi);
        // every value below plo is in lo, every one above phi in hi
        let mut elo = plo;
        for &x in lo.iter() {
            if x < elo && x >= plo - self.margin {
                elo = x;
            }
        }
        let mut ehi = phi;
        for &x in hi.iter() {
            if x > ehi && x <= phi + self.margin {
                ehi = x;
            }
        }
        let zero_tie = |e: f32, p: f32| e == 0.0 && p != 0.0;
        (!zero_tie(elo, plo) && !zero_tie(ehi, phi)).then_some((elo, ehi))
    }
}

/// Sample size of [`kth`] and [`ExtentBounds::bounds_by_sample`].
const SAMPLE: usize = 256;
/// Fewer values than this are selected from as they are.
const SAMPLE_MIN_N: usize = 8 * SAMPLE;

/// The key `f32::total_cmp` orders by, as an integer.
fn total_key(x: f32) -> i32 {
    let k = x.to_bits() as i32;
    k ^ (((k >> 31) as u32) >> 1) as i32
}

/// `SAMPLE` of the `n` values `at(i)`, evenly spaced.
fn sample_of(n: usize, at: impl Fn(usize) -> f32) -> [f32; SAMPLE] {
    let mut sample = [0f32; SAMPLE];
    for (j, x) in sample.iter_mut().enumerate() {
        *x = at(j * n / SAMPLE);
    }
    sample
}

/// Sample values bracketing the `k`-th smallest of `n` (by rank in the
/// sample, ±3.5 binomial σ + 2; the sample is reordered): None at an end
/// the sample does not reach.
fn pivots(sample: &mut [f32; SAMPLE], n: usize, k: usize) -> (Option<f32>, Option<f32>) {
    let m = SAMPLE as f64;
    let p = (k as f64 + 0.5) / n as f64;
    let e = p * m;
    let d = 3.5 * (m * p * (1.0 - p)).sqrt() + 2.0;
    let (r0, r1) = ((e - d).floor(), (e + d).ceil());
    // the upper one first: the lower one is then selected below it
    let b = (r1 < m).then(|| select(sample, r1 as usize));
    let a = (r0 >= 0.0).then(|| {
        let r0 = r0 as usize;
        if r1 < m { select(&mut sample[..r1 as usize], r0) } else { select(sample, r0) }
    });
    (a, b)
}

/// The `k`-th smallest (by `f32::total_cmp`, as [`select`]) of the `n`
/// values `at(i)`: those between two pivots from an evenly spaced sample
/// are gathered into `buf` and selected from, the ones below counted; all of
/// them where the pivots missed (or there are few).
fn kth(n: usize, k: usize, at: impl Fn(usize) -> f32, buf: &mut Vec<f32>) -> f32 {
    let k = k.min(n.saturating_sub(1));
    buf.clear();
    if n >= SAMPLE_MIN_N {
        let mut sample = sample_of(n, &at);
        let (a, b) = pivots(&mut sample, n, k);
        let (a, b) = (a.map_or(i32::MIN, total_key), b.map_or(i32::MAX, total_key));
        let mut below = 0usize;
        for i in 0..n {
            let x = at(i);
            let key = total_key(x);
            below += usize::from(key < a);
            if key >= a && key <= b {
                buf.push(x);
            }
        }
        if below <= k && k < below + buf.len() {
            return select(buf, k - below);
        }
        buf.clear();
    }
    buf.extend((0..n).map(at));
    select(buf, k)
}

/// How much the erosion (a band `w` m wide across the line of sight) took
/// off each end `(lo, hi)` of each axis. For gravity-aligned boxes seen from
/// above: a horizontal axis loses `w` laterally at both ends, plus `w / sin α`
/// (α the depression of the line of sight) at its far end, where the top
/// face's back edge is foreshortened; the vertical axis loses `w / cos α` at
/// the bottom (a vertical face's lower edge; at most 1.5·w) and nothing at the top (the top
/// face's edge lies at the top's height). Otherwise `w` at every end.
fn erosion_growth(axes: &Matrix3<f64>, view: &Vector3<f64>, w: f64, gravity_aligned: bool) -> [(f64, f64); 3] {
    if w <= 0.0 {
        return [(0.0, 0.0); 3];
    }
    let d = view.try_normalize(1e-9).unwrap_or_else(Vector3::z);
    if !gravity_aligned {
        return [(w, w); 3];
    }
    let sin_a = (-d.z).clamp(0.25, 1.0);
    let cos_a = (1.0 - sin_a * sin_a).sqrt().max(0.25);
    let h = Vector3::new(d.x, d.y, 0.0).try_normalize(1e-9).unwrap_or_else(Vector3::x);
    let mut out = [(w, w); 3];
    for (k, o) in out.iter_mut().enumerate().take(2) {
        let a = axes.column(k).into_owned();
        let c = a.dot(&h);
        let lateral = (1.0 - c * c).max(0.0).sqrt() * w;
        let far = c.abs() * w / sin_a + lateral;
        *o = if c >= 0.0 { (lateral, far) } else { (far, lateral) };
    }
    // capped: looking steeply down, no vertical face is seen at all
    out[2] = ((w / cos_a).min(1.5 * w), 0.0);
    out
}

/// The `k`-th smallest value (reorders `v`).
fn select(v: &mut [f32], k: usize) -> f32 {
    let k = k.min(v.len().saturating_sub(1));
    let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    *x
}

/// The top layer of a cloud is the points within this much (m) of its top
/// level, at least (σ_z at the median depth when that is more).
const TOP_BAND_MIN_M: f64 = 0.02;
/// Fewer top-layer points than this give no yaw of their own.
const TOP_LAYER_MIN_POINTS: usize = 16;
/// The top level: this percentile of the points' heights (the highest one
/// may be an outlier).
const TOP_PERCENTILE: f64 = 0.95;

/// The yaw of the cloud's top layer (the points of `inl`, camera frame,
/// within `band` of the top level): that of the smallest-area rectangle
/// around its footprint in the world's xy (see [`min_area_yaw`]), or None
/// when the layer holds too few points. `xy` and `hull` are scratch.
///
/// The yaw of a gravity-aligned box comes from this rather than from the
/// whole cloud: the side faces seen with a table's top fall, in xy, on its
/// near edges, and that L of edge lines turned the covariance's axes (a
/// 0.6 × 1.0 m coffee table at yaw 0, seen from 3 m across a corner, came out
/// 16–20° off, its near corner 14 cm beyond the true one, and a cup put down
/// there fell to the floor). The top layer of a table, a box or a tray is its
/// whole footprint. The rectangle rather than the layer's covariance: the
/// top layer of a tray or a basket is its rim, a ring whose covariance is
/// nearly isotropic (a 0.26 × 0.22 m basket's: λ ratio 1.3), and the things
/// standing in it hide parts of the ring; the covariance's axes then came
/// out 12–16° off from one view to the next, and the box around the turned
/// axes was 3–4 cm too wide each side (a can put down beside the basket was
/// judged inside it). The smallest rectangle is set by the footprint's
/// outline, whatever hides its inside or how densely each part is sampled.
fn top_layer_yaw(
    inl: &[[f32; 3]],
    rm: &Matrix3<f64>,
    band: f64,
    heights: &mut Vec<f32>,
    footprint: &mut Footprint,
) -> Option<f64> {
    if inl.is_empty() {
        return None;
    }
    let row = |i: usize| (rm[(i, 0)] as f32, rm[(i, 1)] as f32, rm[(i, 2)] as f32);
    let (rx, ry, rz) = (row(0), row(1), row(2));
    let dot = |r: (f32, f32, f32), q: &[f32; 3]| r.0 * q[0] + r.1 * q[1] + r.2 * q[2];
    let k = ((inl.len() - 1) as f64 * TOP_PERCENTILE) as usize;
    let top = kth(inl.len(), k, |i| dot(rz, &inl[i]), heights);
    top_layer_footprint_yaw(inl, top, band, (rx, ry, rz), footprint)
}

/// A row of the camera-to-world rotation, f32.
type Row = (f32, f32, f32);

/// [`top_layer_yaw`] from the top level `top`: the layer's points (their xy
/// in the camera-centred world frame: a shift turns no rectangle) into `xy`,
/// then [`min_area_yaw`].
fn top_layer_footprint_yaw(
    inl: &[[f32; 3]],
    top: f32,
    band: f64,
    (rx, ry, rz): (Row, Row, Row),
    Footprint { xy, hull, sub }: &mut Footprint,
) -> Option<f64> {
    let dot = |r: Row, q: &[f32; 3]| r.0 * q[0] + r.1 * q[1] + r.2 * q[2];
    let (lo, hi) = (top - band as f32, top + band as f32);
    xy.clear();
    xy.extend(
        inl.iter().filter(|q| (lo..=hi).contains(&dot(rz, q))).map(|q| [f64::from(dot(rx, q)), f64::from(dot(ry, q))]),
    );
    if xy.len() < TOP_LAYER_MIN_POINTS {
        return None;
    }
    min_area_yaw(xy, hull, sub)
}

/// z of the cross product (a − o) × (b − o): > 0 when o → a → b turns left.
fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Above this many points [`convex_hull`] first drops those strictly inside
/// the hull of an even subsample of them.
const HULL_PREFILTER_MIN: usize = 256;
/// About how many points that subsample holds.
const HULL_SUBSAMPLE: usize = 128;

/// The convex hull of `pts` into `hull`, counter-clockwise from the point
/// of least x (then y), without collinear points (Andrew's monotone chain).
/// Points strictly inside the hull of an even subsample of them cannot be
/// on it and are dropped first, so only the few outside it are sorted: the
/// top layer of a tray or a basket is its rim, a ring whose points all lie
/// near its outline, and the octagon of the extreme points (Akl–Toussaint)
/// used before kept about half of them (`top_layer_yaw` was then about
/// 6 % of a desk-scene tick, perf on tidy-desk seed 3). The hull is the
/// same either way. `sub` is scratch; reorders `pts`.
fn convex_hull(pts: &mut Vec<[f64; 2]>, hull: &mut Vec<[f64; 2]>, sub: &mut Vec<[f64; 2]>) {
    hull.clear();
    if pts.len() < 3 {
        hull.extend_from_slice(pts);
        return;
    }
    if pts.len() > HULL_PREFILTER_MIN {
        sub.clear();
        sub.extend(pts.iter().step_by(pts.len() / HULL_SUBSAMPLE).copied());
        monotone_chain(sub, hull);
        if hull.len() >= 3 {
            let inner = &*hull;
            // (its vertices are on it, so they stay: at least 3)
            pts.retain(|&q| !strictly_inside(inner, q));
        }
        hull.clear();
    }
    monotone_chain(pts, hull);
}

/// Andrew's monotone chain over `pts` (at least 3), sorted in place, into
/// the empty `hull`.
fn monotone_chain(pts: &mut [[f64; 2]], hull: &mut Vec<[f64; 2]>) {
    pts.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    for pass in 0..2 {
        let start = hull.len();
        let push = |q: [f64; 2], hull: &mut Vec<[f64; 2]>| {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
                hull.pop();
            }
            hull.push(q);
        };
        if pass == 0 {
            pts.iter().for_each(|&q| push(q, hull));
        } else {
            pts.iter().rev().for_each(|&q| push(q, hull));
        }
        // the chain's last point is the next chain's first
        hull.pop();
    }
}

/// Whether `q` is strictly inside the strictly convex, counter-clockwise
/// polygon `h` (at least 3 vertices): in the fan from `h[0]`, the wedge
/// holding `q` found by bisection, then its outer edge. A point on the
/// boundary is not inside.
fn strictly_inside(h: &[[f64; 2]], q: [f64; 2]) -> bool {
    let n = h.len();
    if cross(h[0], h[1], q) <= 0.0 || cross(h[0], h[n - 1], q) >= 0.0 {
        return false;
    }
    let (mut lo, mut hi) = (1, n - 1);
    while hi - lo > 1 {
        let mid = (lo + hi) / 2;
        if cross(h[0], h[mid], q) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    cross(h[lo], h[hi], q) > 0.0
}

/// The yaw (in (−π/2, π/2]) of the long side of the smallest-area
/// rectangle containing `pts` (xy), or None when they span no area. One of
/// its sides lies on an edge of the convex hull (Freeman and Shapira, 1975),
/// so each hull edge is tried. Reorders `pts`.
fn min_area_yaw(pts: &mut Vec<[f64; 2]>, hull: &mut Vec<[f64; 2]>, sub: &mut Vec<[f64; 2]>) -> Option<f64> {
    convex_hull(pts, hull, sub);
    if hull.len() < 3 {
        return None;
    }
    let mut best: Option<(f64, f64)> = None;
    for i in 0..hull.len() {
        let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = dx.hypot(dy);
        if len <= 0.0 {
            continue;
        }
        let (ex, ey) = (dx / len, dy / len);
        let (mut lo_e, mut hi_e, mut lo_n, mut hi_n) = (0f64, 0f64, 0f64, 0f64);
        for q in hull.iter() {
            let (rx, ry) = (q[0] - a[0], q[1] - a[1]);
            let (pe, pn) = (rx * ex + ry * ey, ry * ex - rx * ey);
            lo_e = lo_e.min(pe);
            hi_e = hi_e.max(pe);
            lo_n = lo_n.min(pn);
            hi_n = hi_n.max(pn);
        }
        let (we, wn) = (hi_e - lo_e, hi_n - lo_n);
        let area = we * wn;
        if best.is_none_or(|(a, _)| area < a) {
            let theta = if we >= wn { ey.atan2(ex) } else { ex.atan2(-ey) };
            best = Some((area, theta));
        }
    }
    let (area, theta) = best?;
    if area <= 0.0 {
        return None;
    }
    // the same line, pointing to x ≥ 0
    let half = std::f64::consts::FRAC_PI_2;
    let theta = if theta > half {
        theta - std::f64::consts::PI
    } else if theta <= -half {
        theta + std::f64::consts::PI
    } else {
        theta
    };
    Some(theta)
}

/// Gravity-aligned axes: yaw from the top layer when there is one (see
/// [`top_layer_yaw`]), else from the xy covariance of the whole cloud, z up.
/// The whole cloud's footprint decides whether there is a yaw at all.
fn gravity_axes(cov: &Matrix3<f64>, top_yaw: Option<f64>, isotropy_ratio: f64) -> Matrix3<f64> {
    let (cxx, cyy, cxy) = (cov[(0, 0)], cov[(1, 1)], cov[(0, 1)]);
    let spread = ((cxx - cyy).powi(2) + 4.0 * cxy * cxy).sqrt();
    let anisotropy = spread / (cxx + cyy).max(1e-18);
    // θ ∈ (−π/2, π/2]: the major axis with x ≥ 0
    let theta =
        if anisotropy < isotropy_ratio { 0.0 } else { top_yaw.unwrap_or_else(|| 0.5 * (2.0 * cxy).atan2(cxx - cyy)) };
    let (s, c) = theta.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Eigenvalues, largest first.
fn sorted_eigenvalues(cov: &Matrix3<f64>) -> [f64; 3] {
    let e = SymmetricEigen::new(*cov);
    let mut v = [e.eigenvalues[0], e.eigenvalues[1], e.eigenvalues[2]];
    v.sort_by(|a, b| b.total_cmp(a));
    v
}

/// PCA axes as columns, major first, right-handed, each of the first two
/// with its largest component positive.
fn pca_axes(cov: &Matrix3<f64>) -> Matrix3<f64> {
    let e = SymmetricEigen::new(*cov);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
    let fix = |v: Vector3<f64>| {
        let i = v.iamax();
        if v[i] < 0.0 { -v } else { v }
    };
    let a0 = fix(e.eigenvectors.column(idx[0]).into_owned());
    let a1 = fix(e.eigenvectors.column(idx[1]).into_owned());
    let a2 = a0.cross(&a1);
    let a2 = if a2.norm() > 1e-12 { a2.normalize() } else { Vector3::z() };
    Matrix3::from_columns(&[a0, a1, a2])
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::frame::Intrinsics;
    use crate::mask::tests::random_mask_of;

    /// The lift before the framed lattices, the inliers gathered once, the
    /// erosion into the scratch, the point grid and the sampled selects
    /// ([`kth`], [`ExtentBounds::bounds_by_sample`]), kept to check that
    /// those give bit-identical results.
    mod old {
        use super::super::*;
        use crate::mask::tests::reference;

        /// The buffers of the old lift.
        #[derive(Default)]
        pub(super) struct Scratch {
            gx: Vec<u16>,
            gy: Vec<u16>,
            zs: Vec<f32>,
            tmp: Vec<f32>,
            pts: Vec<[f32; 3]>,
            grid: Vec<i32>,
            md: Vec<f32>,
            proj: [Vec<f32>; 3],
        }

        /// Lifts `mask` with segmentation score `score` from `depth` (mm) seen by a
        /// camera at `camera_pose` (optical frame in the world).
        pub(super) fn lift(
            depth: &U16Image,
            rays: &RayTable,
            camera_pose: &Isometry3<f64>,
            mask: &Mask,
            score: f64,
            p: &LiftParams,
            s: &mut Scratch,
        ) -> Result<Lifted, LiftError> {
            if (mask.width(), mask.height()) != (depth.width, depth.height) {
                return Err(LiftError::SizeMismatch(mask.width(), mask.height(), depth.width, depth.height));
            }
            if rays.rx.len() != depth.width as usize || rays.ry.len() != depth.height as usize {
                return Err(LiftError::SizeMismatch(
                    rays.rx.len() as u32,
                    rays.ry.len() as u32,
                    depth.width,
                    depth.height,
                ));
            }
            let eroded = reference::eroded(mask, p.erode_px);
            let area = eroded.area();
            let used_erosion = area >= p.min_points.max(1) && p.erode_px > 0;
            let (m, area) = if used_erosion { (&eroded, area) } else { (mask, mask.area()) };
            if area == 0 {
                return Err(LiftError::EmptyMask);
            }
            let (u0, v0, bw, bh, bits) = m.raw();
            let mut stride = 1usize;
            while area / (stride * stride) > p.max_points.max(1) {
                stride += 1;
            }
            let (gw, gh) = ((bw as usize).div_ceil(stride), (bh as usize).div_ceil(stride));
            let width = depth.width as usize;
            let (zmin, zmax) = (p.min_depth_m as f32, p.max_depth_m as f32);

            // 2. masked pixels with valid depth
            s.gx.clear();
            s.gy.clear();
            s.zs.clear();
            let mut looked = 0usize;
            for gy in 0..gh {
                let lv = gy * stride;
                let row = &bits[lv * bw as usize..][..bw as usize];
                let drow = &depth.data[(v0 as usize + lv) * width + u0 as usize..][..bw as usize];
                for gx in 0..gw {
                    let lu = gx * stride;
                    if row[lu] == 0 {
                        continue;
                    }
                    looked += 1;
                    let d = drow[lu];
                    if d == 0 {
                        continue;
                    }
                    let z = f32::from(d) * 0.001;
                    if z < zmin || z > zmax {
                        continue;
                    }
                    s.gx.push(gx as u16);
                    s.gy.push(gy as u16);
                    s.zs.push(z);
                }
            }
            let n_valid = s.zs.len();
            let needed = p.min_points.max(4);
            if n_valid < needed {
                return Err(LiftError::TooFewPoints { found: n_valid, needed });
            }
            let valid_fraction = n_valid as f64 / looked.max(1) as f64;

            // 3. median-depth gate (MAD-scaled)
            s.tmp.clear();
            s.tmp.extend_from_slice(&s.zs);
            let med = select(&mut s.tmp, n_valid / 2);
            for (t, z) in s.tmp.iter_mut().zip(&s.zs) {
                *t = (z - med).abs();
            }
            let mad = select(&mut s.tmp, n_valid / 2);
            let fx = rays.intrinsics().fx;
            let sigma_med = p.depth_sigma(f64::from(med), fx);
            let gate =
                (p.median_gate_min_m.max(p.median_gate_mad_k * 1.4826 * f64::from(mad)) + 3.0 * sigma_med) as f32;

            // 4. back-projection into the organised lattice
            s.grid.clear();
            s.grid.resize(gw * gh, -1);
            s.pts.clear();
            let mut lattice: Vec<(u16, u16)> = Vec::with_capacity(n_valid);
            for i in 0..n_valid {
                let z = s.zs[i];
                if (z - med).abs() > gate {
                    continue;
                }
                let (gx, gy) = (usize::from(s.gx[i]), usize::from(s.gy[i]));
                let u = u0 as usize + gx * stride;
                let v = v0 as usize + gy * stride;
                s.grid[gy * gw + gx] = s.pts.len() as i32;
                s.pts.push([rays.rx[u] * z, rays.ry[v] * z, z]);
                lattice.push((s.gx[i], s.gy[i]));
            }

            // 5. statistical outlier removal over lattice neighbours
            let k = p.sor_k.clamp(1, 8);
            s.md.clear();
            let (mut sum, mut sum2, mut cnt) = (0f64, 0f64, 0usize);
            for (i, &(gx, gy)) in lattice.iter().enumerate() {
                let (gx, gy) = (i64::from(gx), i64::from(gy));
                let pi = s.pts[i];
                let mut best = [f32::INFINITY; 8];
                let mut found = 0usize;
                for dy in -1i64..=1 {
                    let ny = gy + dy;
                    if ny < 0 || ny >= gh as i64 {
                        continue;
                    }
                    for dx in -1i64..=1 {
                        let nx = gx + dx;
                        if (dx == 0 && dy == 0) || nx < 0 || nx >= gw as i64 {
                            continue;
                        }
                        let j = s.grid[ny as usize * gw + nx as usize];
                        if j < 0 {
                            continue;
                        }
                        let q = s.pts[j as usize];
                        let d2 = (pi[0] - q[0]).powi(2) + (pi[1] - q[1]).powi(2) + (pi[2] - q[2]).powi(2);
                        // insertion into the sorted k smallest
                        let mut pos = found.min(k);
                        while pos > 0 && best[pos - 1] > d2 {
                            if pos < k {
                                best[pos] = best[pos - 1];
                            }
                            pos -= 1;
                        }
                        if pos < k {
                            best[pos] = d2;
                        }
                        found += 1;
                    }
                }
                let used = found.min(k);
                let m = if used == 0 {
                    f32::INFINITY
                } else {
                    best[..used].iter().map(|d| d.sqrt()).sum::<f32>() / used as f32
                };
                if m.is_finite() {
                    sum += f64::from(m);
                    sum2 += f64::from(m) * f64::from(m);
                    cnt += 1;
                }
                s.md.push(m);
            }
            let mean = sum / cnt.max(1) as f64;
            let std = (sum2 / cnt.max(1) as f64 - mean * mean).max(0.0).sqrt();
            let thr = (mean + p.sor_std_ratio * std).max(p.sor_min_ratio * mean) as f32;

            // 5b. on a lattice: the outline's other pixels, each near the
            // lattice points at its cell's corners
            let mut rim: Vec<[f32; 3]> = Vec::new();
            if stride > 1 {
                let (bw, bh) = (bw as usize, bh as usize);
                let at = |lu: i64, lv: i64| {
                    lu >= 0 && lv >= 0 && (lu as usize) < bw && (lv as usize) < bh && {
                        bits[lv as usize * bw + lu as usize] != 0
                    }
                };
                for lv in 0..bh {
                    for lu in 0..bw {
                        let (iu, iv) = (lu as i64, lv as i64);
                        if !at(iu, iv) || (lu % stride == 0 && lv % stride == 0) {
                            continue;
                        }
                        if at(iu - 1, iv) && at(iu + 1, iv) && at(iu, iv - 1) && at(iu, iv + 1) {
                            continue;
                        }
                        let (u, v) = (u0 as usize + lu, v0 as usize + lv);
                        let d = depth.data[v * width + u];
                        let z = f32::from(d) * 0.001;
                        if d == 0 || z < zmin || z > zmax || (z - med).abs() > gate {
                            continue;
                        }
                        let q = [rays.rx[u] * z, rays.ry[v] * z, z];
                        let mut d2s = Vec::new();
                        for (gx, gy) in [(lu / stride, lv / stride), (lu / stride + 1, lv / stride)] {
                            for gy in [gy, gy + 1] {
                                if gx >= gw || gy >= gh {
                                    continue;
                                }
                                let j = s.grid[gy * gw + gx];
                                if j >= 0 {
                                    let c = s.pts[j as usize];
                                    let d2 = (q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2);
                                    // scaled to one lattice step
                                    let (du, dv) = ((gx * stride).abs_diff(lu), (gy * stride).abs_diff(lv));
                                    d2s.push(d2 * (stride * stride) as f32 / (du * du + dv * dv) as f32);
                                }
                            }
                        }
                        if d2s.is_empty() {
                            continue;
                        }
                        let used = d2s.len().min(k);
                        // the k smallest, summed in increasing order
                        d2s.sort_by(f32::total_cmp);
                        let m = d2s[..used].iter().map(|d| d.sqrt()).sum::<f32>() / used as f32;
                        if m <= thr {
                            rim.push(q);
                        }
                    }
                }
            }

            // 6. weighted mean and covariance in the camera frame (inliers only)
            let (mut w_sum, mut m1, mut m2) = (0f64, Vector3::<f64>::zeros(), Matrix3::<f64>::zeros());
            let origin = Vector3::new(0.0, 0.0, f64::from(med));
            let mut inliers = 0usize;
            let med2 = f64::from(med) * f64::from(med);
            for (i, pt) in s.pts.iter().enumerate() {
                if s.md[i] > thr {
                    continue;
                }
                inliers += 1;
                let z = f64::from(pt[2]);
                let w = med2 * med2 / (z * z * z * z).max(1e-12);
                let d = Vector3::new(f64::from(pt[0]), f64::from(pt[1]), z) - origin;
                w_sum += w;
                m1 += w * d;
                m2 += w * d * d.transpose();
            }
            if inliers < needed {
                return Err(LiftError::TooFewPoints { found: inliers, needed });
            }
            let mean_c = m1 / w_sum;
            let cov_c = m2 / w_sum - mean_c * mean_c.transpose();
            let mean_c = mean_c + origin;
            let r = camera_pose.rotation.to_rotation_matrix();
            let rm = *r.matrix();
            let mean_w = camera_pose * nalgebra::Point3::from(mean_c);
            let mean_w = mean_w.coords;
            let cov_w = rm * cov_c * rm.transpose();

            // 7. axes
            let axes = if p.gravity_aligned {
                let inl: Vec<[f32; 3]> = s
                    .pts
                    .iter()
                    .zip(&s.md)
                    .filter(|(_, m)| **m <= thr)
                    .map(|(q, _)| *q)
                    .chain(rim.iter().copied())
                    .collect();
                let band = TOP_BAND_MIN_M.max(sigma_med);
                gravity_axes(&cov_w, top_layer_yaw(&inl, &rm, band), p.isotropy_ratio)
            } else {
                pca_axes(&cov_w)
            };

            // 8. percentile extents along the box axes, and along the world axes for the AABB
            let t = camera_pose.translation.vector;
            let zf = f64::from(med);
            let pitch = zf / fx;
            let bounds = ExtentBounds {
                percentile: p.extent_percentile.clamp(0.0, 0.49),
                margin: (p.extent_margin_px * pitch + p.extent_margin_sigmas * sigma_med) as f32,
                erosion: if used_erosion && p.compensate_erosion { f64::from(p.erode_px) * pitch } else { 0.0 },
                gravity_aligned: p.gravity_aligned,
            };
            let (lo, hi) = along(&bounds, &axes, &rm, &t, &mean_w, s, thr, &rim);
            let obb_center = mean_w + axes * ((lo + hi) * 0.5);
            let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(axes));
            let obb = Obb::new(obb_center, (hi - lo) * 0.5, rotation);
            let (wlo, whi) = along(&bounds, &Matrix3::identity(), &rm, &t, &mean_w, s, thr, &rim);
            let aabb = Aabb::new(mean_w + wlo, mean_w + whi);
            let centroid = aabb.center();

            // 9. principal axis and normal from the full covariance
            let pca = pca_axes(&cov_w);
            let eig = sorted_eigenvalues(&cov_w);
            let principal_axis = pca.column(0).into_owned();
            let normal = (eig[2] < p.flat_ratio * eig[1]).then(|| {
                let n = pca.column(2).into_owned();
                let to_cam = t - centroid;
                if n.dot(&to_cam) < 0.0 { -n } else { n }
            });

            // 10. confidence and measurement covariance
            let support = (inliers as f64 / p.support_points_full.max(1) as f64).min(1.0);
            let confidence = (score.clamp(0.0, 1.0) * valid_fraction * support).clamp(0.0, 1.0);
            let sigma_z = p.sigma_floor_m + p.depth_sigma(zf, fx);
            let sigma_lat = p.sigma_floor_m + zf / fx;
            let at_border = mask.bbox().is_some_and(|(u0, v0, u1, v1)| {
                let b = p.border_px;
                u0 <= b || v0 <= b || u1 + b >= depth.width || v1 + b >= depth.height
            });
            let occluded_fraction = occluded_boundary(depth, m, stride, p, fx);
            let truncated = at_border || occluded_fraction > p.occluded_truncates;
            let cov_meas = rm
                * Matrix3::from_diagonal(&Vector3::new(sigma_lat.powi(2), sigma_lat.powi(2), sigma_z.powi(2)))
                * rm.transpose()
                + if truncated { Matrix3::identity() * p.truncated_sigma_m.powi(2) } else { Matrix3::zeros() };

            Ok(Lifted {
                centroid,
                aabb,
                obb,
                principal_axis,
                normal,
                confidence,
                score,
                valid_fraction,
                support_points: inliers,
                outliers_removed: n_valid - inliers,
                median_depth_m: zf,
                covariance: cov_meas,
                truncated,
                occluded_fraction,
            })
        }

        /// The top layer's yaw by a full select of the heights.
        fn top_layer_yaw(inl: &[[f32; 3]], rm: &Matrix3<f64>, band: f64) -> Option<f64> {
            if inl.is_empty() {
                return None;
            }
            let row = |i: usize| (rm[(i, 0)] as f32, rm[(i, 1)] as f32, rm[(i, 2)] as f32);
            let (rx, ry, rz) = (row(0), row(1), row(2));
            let dot = |r: (f32, f32, f32), q: &[f32; 3]| r.0 * q[0] + r.1 * q[1] + r.2 * q[2];
            let mut heights: Vec<f32> = inl.iter().map(|q| dot(rz, q)).collect();
            let k = ((inl.len() - 1) as f64 * TOP_PERCENTILE) as usize;
            let top = select(&mut heights, k);
            top_layer_footprint_yaw(inl, top, band, (rx, ry, rz), &mut Footprint::default())
        }

        /// The fraction of `m`'s boundary cells (on its `stride` lattice, with a
        /// valid depth) that have something nearer the camera just outside: the
        /// pixel `erode_px + 3 + stride` beyond the cell, toward the outside, is
        /// nearer by more than `max(occluder_gap_m, 3σ_z)`. Holes count like the
        /// outline (a desk's boundary around the cup standing on it).
        fn occluded_boundary(depth: &U16Image, m: &Mask, stride: usize, p: &LiftParams, fx: f64) -> f64 {
            let (u0, v0, bw, bh, bits) = m.raw();
            let (bw, bh) = (bw as usize, bh as usize);
            let (gw, gh) = (bw.div_ceil(stride), bh.div_ceil(stride));
            let inside = |gx: i64, gy: i64| {
                gx >= 0 && gy >= 0 && (gx as usize) < gw && (gy as usize) < gh && {
                    bits[gy as usize * stride * bw + gx as usize * stride] != 0
                }
            };
            let (w, h) = (depth.width as i64, depth.height as i64);
            let reach = (p.erode_px as usize + 3 + stride) as i64;
            let (mut boundary, mut occluded) = (0usize, 0usize);
            for gy in 0..gh as i64 {
                for gx in 0..gw as i64 {
                    if !inside(gx, gy) {
                        continue;
                    }
                    let (u, v) = (i64::from(u0) + gx * stride as i64, i64::from(v0) + gy * stride as i64);
                    let d = depth.data[(v * w + u) as usize];
                    if d == 0 {
                        continue;
                    }
                    let mut edge = false;
                    let mut hidden = false;
                    for (dx, dy) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
                        if inside(gx + dx, gy + dy) {
                            continue;
                        }
                        edge = true;
                        let (nu, nv) = (u + dx * reach, v + dy * reach);
                        if nu < 0 || nv < 0 || nu >= w || nv >= h {
                            continue;
                        }
                        let dn = depth.data[(nv * w + nu) as usize];
                        if dn == 0 {
                            continue;
                        }
                        let z = f64::from(d) * 0.001;
                        let gap = p.occluder_gap_m.max(3.0 * p.depth_sigma(z, fx));
                        if f64::from(dn) * 0.001 < z - gap {
                            hidden = true;
                        }
                    }
                    boundary += usize::from(edge);
                    occluded += usize::from(edge && hidden);
                }
            }
            if boundary == 0 { 0.0 } else { occluded as f64 / boundary as f64 }
        }

        /// Bounds `(lo, hi)` along the columns of `axes`, relative to `mean_w`.
        #[allow(clippy::too_many_arguments)]
        fn along(
            b: &ExtentBounds,
            axes: &Matrix3<f64>,
            rm: &Matrix3<f64>,
            t: &Vector3<f64>,
            mean_w: &Vector3<f64>,
            s: &mut Scratch,
            thr: f32,
            rim: &[[f32; 3]],
        ) -> (Vector3<f64>, Vector3<f64>) {
            // proj_k = (Rᵀ a_k)·p_c + a_k·(t − mean_w): no per-point world transform
            for (kax, proj) in s.proj.iter_mut().enumerate() {
                let a = axes.column(kax).into_owned();
                let b = rm.transpose() * a;
                let c = a.dot(&(t - mean_w));
                let (bx, by, bz, c) = (b.x as f32, b.y as f32, b.z as f32, c as f32);
                proj.clear();
                proj.extend(
                    s.pts
                        .iter()
                        .zip(&s.md)
                        .filter(|(_, m)| **m <= thr)
                        .map(|(q, _)| q)
                        .chain(rim)
                        .map(|q| bx * q[0] + by * q[1] + bz * q[2] + c),
                );
            }
            let inliers = s.proj[0].len();
            let i_lo = (b.percentile * (inliers - 1) as f64).floor() as usize;
            let i_hi = (((1.0 - b.percentile) * (inliers - 1) as f64).ceil() as usize).min(inliers - 1);
            let grow = erosion_growth(axes, &(mean_w - t), b.erosion, b.gravity_aligned);
            let (mut lo, mut hi) = (Vector3::zeros(), Vector3::zeros());
            for kax in 0..3 {
                let proj = &mut s.proj[kax];
                let plo = select(proj, i_lo);
                let phi = select(proj, i_hi);
                let (mut elo, mut ehi) = (plo, phi);
                for &x in proj.iter() {
                    if x < elo && x >= plo - b.margin {
                        elo = x;
                    }
                    if x > ehi && x <= phi + b.margin {
                        ehi = x;
                    }
                }
                lo[kax] = f64::from(elo) - grow[kax].0;
                hi[kax] = f64::from(ehi) + grow[kax].1;
            }
            (lo, hi)
        }
    }

    /// A random depth scene: a tilted background plane and nearer boxes
    /// (noise, flying pixels, dropouts), the box masks (some occluded by
    /// nearer ones, some cut by the border), and random masks.
    fn random_case(rng: &mut ChaCha8Rng, w: u32, h: u32) -> (U16Image, Vec<Mask>) {
        let (n, wu) = ((w * h) as usize, w as usize);
        let z0 = rng.random_range(0.3..5.0f64);
        let (gu, gv) = (rng.random_range(-0.01..0.01f64), rng.random_range(-0.01..0.01f64));
        let mut z: Vec<f64> = (0..n).map(|i| z0 + gu * (i % wu) as f64 + gv * (i / wu) as f64).collect();
        let mut ids = vec![0usize; n];
        let boxes = rng.random_range(1..5usize);
        for k in 1..=boxes {
            let (u0, v0) = (rng.random_range(0..w), rng.random_range(0..h));
            let (u1, v1) = (rng.random_range(u0..w + 10).min(w), rng.random_range(v0..h + 10).min(h));
            let zb = rng.random_range(0.2..z0.max(0.3));
            let tilt = rng.random_range(-0.02..0.02f64);
            for v in v0..v1 {
                for u in u0..u1 {
                    let i = (v * w + u) as usize;
                    z[i] = zb + tilt * f64::from(u - u0);
                    ids[i] = k;
                }
            }
        }
        let (sigma, dropout, flying) =
            (rng.random_range(0.0..0.01f64), rng.random_range(0.0..0.1f64), rng.random_range(0.0..0.5f64));
        let depth: Vec<u16> = (0..n)
            .map(|i| {
                if rng.random_bool(dropout) {
                    return 0;
                }
                let mut d = z[i] * (1.0 + sigma * rng.random_range(-1.0..1.0f64));
                if i + 1 < n && ids[i + 1] != ids[i] && rng.random_bool(flying) {
                    d = 0.5 * (d + z[i + 1]);
                }
                (d * 1000.0).round().clamp(0.0, 65535.0) as u16
            })
            .collect();
        let mut masks: Vec<Mask> =
            (1..=boxes).map(|k| Mask::from_fn(w, h, (0, 0, w, h), |u, v| ids[(v * w + u) as usize] == k)).collect();
        masks.push(Mask::from_fn(w, h, (0, 0, w, h), |u, v| ids[(v * w + u) as usize] == 0));
        masks.push(random_mask_of(rng, w, h));
        (U16Image { width: w, height: h, data: depth.into() }, masks)
    }

    fn random_params(rng: &mut ChaCha8Rng, case: usize) -> LiftParams {
        let mut p = LiftParams::default();
        match case % 5 {
            0 => {}
            1 => {
                p.erode_px = rng.random_range(0..4);
                p.max_points = rng.random_range(20..600);
                p.min_points = rng.random_range(1..40);
            }
            2 => {
                p.sor_k = rng.random_range(0..10);
                p.gravity_aligned = false;
                p.extent_percentile = rng.random_range(0.0..0.6);
            }
            3 => {
                p.compensate_erosion = false;
                p.border_px = rng.random_range(0..5);
                p.occluder_gap_m = rng.random_range(0.0..0.1);
                p.max_points = rng.random_range(100..2000);
            }
            _ => {
                p.erode_px = 1;
                p.max_depth_m = rng.random_range(0.5..6.0);
                p.sor_std_ratio = rng.random_range(0.0..3.0);
                p.sor_min_ratio = rng.random_range(0.0..3.0);
            }
        }
        p
    }

    /// Random values for the selects: spread, clustered, sorted, constant,
    /// with many ties, zeros of both signs, infinities and NaNs.
    fn random_values(rng: &mut ChaCha8Rng, case: usize) -> Vec<f32> {
        let n = [rng.random_range(0..SAMPLE_MIN_N), rng.random_range(SAMPLE_MIN_N..12_000)][case % 2].max(1);
        let special = [f32::NAN, -f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, 0.0, f32::MIN_POSITIVE];
        let mut v: Vec<f32> = (0..n)
            .map(|i| match case % 6 {
                0 => rng.random_range(-1.0..1.0),
                1 => f32::from(rng.random_range(0..5u8)) - 2.0,
                2 => [-0.0, 0.0, 0.5, -0.5][rng.random_range(0..4)],
                3 => i as f32 * 0.01,
                4 => 0.25,
                _ => {
                    if rng.random_bool(0.05) {
                        special[rng.random_range(0..special.len())]
                    } else {
                        rng.random_range(-1.0..1.0f32).powi(3)
                    }
                }
            })
            .collect();
        if case.is_multiple_of(7) {
            v.reverse();
        }
        v
    }

    #[test]
    fn kth_is_select() {
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let mut buf = Vec::new();
        for case in 0..600 {
            let v = random_values(&mut rng, case);
            let n = v.len();
            for k in [0, n / 2, n - 1, rng.random_range(0..n), (n as f64 * 0.95) as usize, n + 3] {
                let got = kth(n, k, |i| v[i], &mut buf);
                let want = select(&mut v.clone(), k);
                assert_eq!(got.to_bits(), want.to_bits(), "case {case}, n {n}, k {k}");
            }
        }
    }

    #[test]
    fn sampled_bounds_are_the_bounds_of_all() {
        let mut rng = ChaCha8Rng::seed_from_u64(34);
        let (mut lo, mut hi, mut all) = (Vec::new(), Vec::new(), Vec::new());
        let mut sampled = 0usize;
        for case in 0..600 {
            let v = random_values(&mut rng, case);
            let n = v.len();
            let b = ExtentBounds {
                percentile: [0.0, 0.02, rng.random_range(0.0..0.49)][case % 3],
                margin: [0.0, 0.01, rng.random_range(0.0..0.5), f32::NAN][case % 4],
                erosion: 0.0,
                gravity_aligned: true,
            };
            let i_lo = (b.percentile * (n - 1) as f64).floor() as usize;
            let i_hi = (((1.0 - b.percentile) * (n - 1) as f64).ceil() as usize).min(n - 1);
            let want = b.bounds_of_all(i_lo, i_hi, |i| v[i], n, &mut all);
            if let Some(got) = b.bounds_by_sample(n, i_lo, i_hi, |i| v[i], &mut lo, &mut hi) {
                sampled += 1;
                assert_eq!((got.0.to_bits(), got.1.to_bits()), (want.0.to_bits(), want.1.to_bits()), "case {case}");
            }
        }
        assert!(sampled > 200, "only {sampled} sampled");
    }

    #[test]
    fn two_smallest_is_smallest_2() {
        let mut rng = ChaCha8Rng::seed_from_u64(35);
        let special = [f32::NAN, f32::INFINITY, 0.0, 1.0, f32::MIN_POSITIVE];
        for case in 0..20000usize {
            let found = rng.random_range(0..=8usize);
            let mut d2s = [f32::INFINITY; 8];
            for d in &mut d2s[..found] {
                *d = match rng.random_range(0..5) {
                    0 if case.is_multiple_of(3) => special[rng.random_range(0..special.len())],
                    1 => f32::from(rng.random_range(0..4u8)),
                    _ => rng.random_range(0.0..1.0),
                };
            }
            let (a, b) = (two_smallest(&d2s, found), smallest_2(&d2s[..found]));
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "case {case}: {d2s:?}");
        }
    }

    #[test]
    fn smallest_2_is_smallest_k() {
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let special = [f32::NAN, f32::INFINITY, -0.0, 0.0, 1.0, f32::MIN_POSITIVE];
        for case in 0..20000 {
            let n = rng.random_range(0..=8usize);
            let d2s: Vec<f32> = (0..n)
                .map(|_| match rng.random_range(0..4) {
                    0 => special[rng.random_range(0..special.len())],
                    1 => f32::from(rng.random_range(0..4u8)),
                    _ => rng.random_range(0.0..1.0),
                })
                .collect();
            let (a, b) = (smallest_2(&d2s), smallest_k(&d2s, 2));
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "case {case}: {d2s:?}");
        }
    }

    /// A rectangle's rim (`a` × `b` m, 1 cm wide) at `yaw`, sampled with
    /// density falling off along x (a perspective view), jittered by `noise`
    /// m, with the part of the ring behind `gap` (an angular sector, rad,
    /// from its centre) hidden.
    fn rim(rng: &mut ChaCha8Rng, a: f64, b: f64, yaw: f64, noise: f64, gap: (f64, f64)) -> Vec<[f64; 2]> {
        let (s, c) = yaw.sin_cos();
        let mut out = Vec::new();
        while out.len() < 1500 {
            let (x, y) = (rng.random_range(-a / 2.0..a / 2.0), rng.random_range(-b / 2.0..b / 2.0));
            let on_rim = x.abs() > a / 2.0 - 0.01 || y.abs() > b / 2.0 - 0.01;
            let angle = y.atan2(x);
            // twice as many samples on the near (−x) side as on the far one
            let keep = rng.random_range(0.0..1.0) < 0.75 - 0.5 * x / a;
            if !on_rim || !keep || (gap.0..gap.1).contains(&angle) {
                continue;
            }
            let (jx, jy) = (rng.random_range(-noise..=noise), rng.random_range(-noise..=noise));
            out.push([c * x - s * y + 3.0 + jx, s * x + c * y - 1.0 + jy]);
        }
        out
    }

    fn yaw_error(found: f64, truth: f64) -> f64 {
        // a rectangle's yaw is defined modulo π/2 when its sides are compared
        let d = (found - truth).rem_euclid(std::f64::consts::FRAC_PI_2);
        d.min(std::f64::consts::FRAC_PI_2 - d)
    }

    #[test]
    fn the_smallest_rectangle_finds_the_yaw_of_a_partly_hidden_rim() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut worst_rect, mut worst_cov) = (0f64, 0f64);
        for case in 0..40 {
            let yaw = rng.random_range(-1.5..1.5);
            let gap = if case % 2 == 0 { (0.3, 1.4) } else { (-2.8, -2.0) };
            let mut pts = rim(&mut rng, 0.26, 0.22, yaw, 0.003, gap);
            // the covariance's major axis, as the lift took it before
            let n = pts.len() as f64;
            let (mx, my) = (pts.iter().map(|p| p[0]).sum::<f64>() / n, pts.iter().map(|p| p[1]).sum::<f64>() / n);
            let (mut cxx, mut cyy, mut cxy) = (0.0, 0.0, 0.0);
            for p in &pts {
                cxx += (p[0] - mx).powi(2);
                cyy += (p[1] - my).powi(2);
                cxy += (p[0] - mx) * (p[1] - my);
            }
            let cov_yaw = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
            let found = min_area_yaw(&mut pts, &mut Vec::new(), &mut Vec::new()).expect("a rim spans an area");
            assert!(found > -std::f64::consts::FRAC_PI_2 && found <= std::f64::consts::FRAC_PI_2, "yaw {found}");
            worst_rect = worst_rect.max(yaw_error(found, yaw));
            worst_cov = worst_cov.max(yaw_error(cov_yaw, yaw));
        }
        assert!(worst_rect.to_degrees() < 2.0, "rectangle yaw off by up to {:.1}°", worst_rect.to_degrees());
        // what the covariance of the same points gave
        assert!(worst_cov.to_degrees() > 8.0, "covariance yaw off by up to {:.1}°", worst_cov.to_degrees());
    }

    #[test]
    fn the_long_side_sets_the_yaw() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        for yaw in [0.0, 0.4, -0.4, 1.2, -1.2] {
            let mut pts = rim(&mut rng, 0.40, 0.20, yaw, 0.0, (0.0, 0.0));
            let found = min_area_yaw(&mut pts, &mut Vec::new(), &mut Vec::new()).expect("a rim spans an area");
            assert!((found - yaw).abs() < 0.02, "yaw {yaw}: found {found}");
        }
        // points on a line span no area
        let mut line: Vec<[f64; 2]> = (0..50).map(|i| [f64::from(i) * 0.01, f64::from(i) * 0.02]).collect();
        assert_eq!(min_area_yaw(&mut line, &mut Vec::new(), &mut Vec::new()), None);
        assert_eq!(min_area_yaw(&mut vec![[0.0, 0.0], [1.0, 0.0]], &mut Vec::new(), &mut Vec::new()), None);
    }

    #[test]
    fn the_subsample_filter_keeps_the_hull_of_a_rim() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for case in 0..40 {
            let yaw = rng.random_range(-1.5..1.5);
            let gap = (rng.random_range(-3.0..2.0), rng.random_range(2.0..3.2));
            let pts = rim(&mut rng, 0.26, 0.22, yaw, 0.004 * f64::from(case % 4), gap);
            let (mut work, mut hull, mut sub) = (pts.clone(), Vec::new(), Vec::new());
            convex_hull(&mut work, &mut hull, &mut sub);
            assert!(work.len() < pts.len() / 4, "case {case}: {} of {} points left to sort", work.len(), pts.len());
            let (mut all, mut plain) = (pts, Vec::new());
            monotone_chain(&mut all, &mut plain);
            assert_eq!(hull, plain, "case {case}");
        }
    }

    #[test]
    fn convex_hull_is_convex_and_holds_every_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..300 {
            // (above HULL_PREFILTER_MIN points the subsample's hull filters)
            let n = if case % 2 == 0 { rng.random_range(0..200) } else { rng.random_range(200..3000) };
            // some on a coarse grid (repeats and collinear runs), some anywhere
            let pts: Vec<[f64; 2]> = (0..n)
                .map(|_| {
                    if case % 3 == 0 {
                        [f64::from(rng.random_range(0..5u8)), f64::from(rng.random_range(0..4u8))]
                    } else {
                        [rng.random_range(-1.0..1.0), rng.random_range(-0.3..0.3)]
                    }
                })
                .collect();
            let mut work = pts.clone();
            let mut hull = Vec::new();
            convex_hull(&mut work, &mut hull, &mut Vec::new());
            if n >= 3 {
                // the same hull as the chain over every point
                let (mut all, mut plain) = (pts.clone(), Vec::new());
                monotone_chain(&mut all, &mut plain);
                assert_eq!(hull, plain, "case {case}");
            }
            if n < 3 {
                assert_eq!(hull.len(), n);
                continue;
            }
            let h = hull.len();
            for v in &hull {
                assert!(pts.contains(v), "case {case}: hull vertex {v:?} is not an input point");
            }
            if h < 3 {
                // every point on the segment's line
                assert!(pts.iter().all(|&q| cross(hull[0], hull[h - 1], q).abs() < 1e-12), "case {case}");
                continue;
            }
            for i in 0..h {
                let (a, b) = (hull[i], hull[(i + 1) % h]);
                assert!(cross(a, b, hull[(i + 2) % h]) > 0.0, "case {case}: not strictly convex at {i}");
                for &q in &pts {
                    assert!(cross(a, b, q) >= -1e-12, "case {case}: {q:?} outside edge {i}");
                }
            }
        }
    }

    #[test]
    fn lift_matches_the_reference_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let (mut s_new, mut s_old) = (LiftScratch::default(), old::Scratch::default());
        let (mut lifted, mut truncated, mut strided) = (0usize, 0usize, 0usize);
        for case in 0..600 {
            let (w, h) = if case % 20 == 0 { (640, 480) } else { (rng.random_range(8..160), rng.random_range(8..120)) };
            let (depth, masks) = random_case(&mut rng, w, h);
            let f = rng.random_range(0.5..1.5) * f64::from(w);
            let k = Intrinsics {
                width: w,
                height: h,
                fx: f,
                fy: f * rng.random_range(0.98..1.02),
                cx: f64::from(w) * rng.random_range(0.4..0.6),
                cy: f64::from(h) * rng.random_range(0.4..0.6),
            };
            let rays = RayTable::new(&k);
            let axis =
                Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let pose = Isometry3::from_parts(
                Translation3::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(0.0..2.0)),
                UnitQuaternion::from_scaled_axis(axis * rng.random_range(0.0..3.0)),
            );
            let p = random_params(&mut rng, case);
            for mask in &masks {
                let score = rng.random_range(0.0..1.0);
                let new = lift(&depth, &rays, &pose, mask, score, &p, &mut s_new);
                let old = old::lift(&depth, &rays, &pose, mask, score, &p, &mut s_old);
                assert_eq!(format!("{new:?}"), format!("{old:?}"), "case {case}, params {p:?}");
                assert_eq!(new, old, "case {case}");
                if let Ok(l) = &new {
                    lifted += 1;
                    truncated += usize::from(l.occluded_fraction > 0.0);
                    strided += usize::from(mask.area() > p.max_points);
                }
            }
        }
        assert!(
            lifted > 500 && truncated > 100 && strided > 100,
            "{lifted} lifted, {truncated} occluded, {strided} strided"
        );
    }
}
