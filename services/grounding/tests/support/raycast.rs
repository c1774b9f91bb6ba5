//! A tiny ray caster for synthetic RGB-D frames of known geometry: yawed
//! boxes and vertical cylinders seen by a pinhole camera, with the D435-like
//! noise model (σ_z = k·z², dropouts, flying pixels at depth edges), the
//! instance-id image and its labels. Shared by the tests, the lift bench and
//! the Open3D peer example (`#[path]`-included).

#![allow(dead_code, unreachable_pub)]

use cybo_proto::v1 as pb;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// A D435-like colour stream at 640×480.
pub const W: u32 = 640;
pub const H: u32 = 480;
pub const FX: f64 = 612.41;
pub const FY: f64 = 610.65;
pub const CX: f64 = 314.25;
pub const CY: f64 = 237.78;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Centre, half extents, yaw about world z.
    Box { center: Vector3<f64>, half: Vector3<f64>, yaw: f64 },
    /// Vertical cylinder: centre, radius, half height.
    Cylinder { center: Vector3<f64>, radius: f64, half_height: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub id: u16,
    pub shape: Shape,
    pub category: String,
    pub phrases: Vec<String>,
    pub colour: [u8; 3],
}

impl Object {
    pub fn boxed(id: u16, cat: &str, phrases: &[&str], colour: [u8; 3], center: [f64; 3], half: [f64; 3]) -> Self {
        Self {
            id,
            shape: Shape::Box { center: Vector3::from(center), half: Vector3::from(half), yaw: 0.0 },
            category: cat.to_owned(),
            phrases: phrases.iter().map(|s| (*s).to_owned()).collect(),
            colour,
        }
    }

    pub fn cylinder(id: u16, cat: &str, phrases: &[&str], colour: [u8; 3], center: [f64; 3], r: f64, hh: f64) -> Self {
        Self {
            id,
            shape: Shape::Cylinder { center: Vector3::from(center), radius: r, half_height: hh },
            category: cat.to_owned(),
            phrases: phrases.iter().map(|s| (*s).to_owned()).collect(),
            colour,
        }
    }

    /// The true centre and world AABB size.
    pub fn truth(&self) -> (Vector3<f64>, Vector3<f64>) {
        match self.shape {
            Shape::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let hx = (c * half.x).abs() + (s * half.y).abs();
                let hy = (s * half.x).abs() + (c * half.y).abs();
                (center, Vector3::new(2.0 * hx, 2.0 * hy, 2.0 * half.z))
            }
            Shape::Cylinder { center, radius, half_height } => {
                (center, Vector3::new(2.0 * radius, 2.0 * radius, 2.0 * half_height))
            }
        }
    }

    pub fn moved(&self, d: [f64; 3]) -> Self {
        let mut o = self.clone();
        let d = Vector3::from(d);
        match &mut o.shape {
            Shape::Box { center, .. } | Shape::Cylinder { center, .. } => *center += d,
        }
        o
    }

    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        match self.shape {
            Shape::Box { center, half, yaw } => {
                let r = Rotation3::from_axis_angle(&Vector3::z_axis(), -yaw);
                let (lo, ld) = (r * (o - center), r * d);
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for i in 0..3 {
                    if ld[i].abs() < 1e-12 {
                        if lo[i].abs() > half[i] {
                            return None;
                        }
                        continue;
                    }
                    let (a, b) = ((-half[i] - lo[i]) / ld[i], (half[i] - lo[i]) / ld[i]);
                    t0 = t0.max(a.min(b));
                    t1 = t1.min(a.max(b));
                }
                (t0 <= t1 && t0 > 0.0).then_some(t0)
            }
            Shape::Cylinder { center, radius, half_height } => {
                let (ox, oy) = (o.x - center.x, o.y - center.y);
                let mut best: Option<f64> = None;
                let a = d.x * d.x + d.y * d.y;
                if a > 1e-12 {
                    let b = 2.0 * (ox * d.x + oy * d.y);
                    let c = ox * ox + oy * oy - radius * radius;
                    let disc = b * b - 4.0 * a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / (2.0 * a);
                        let z = o.z + t * d.z;
                        if t > 0.0 && (z - center.z).abs() <= half_height {
                            best = Some(t);
                        }
                    }
                }
                if d.z.abs() > 1e-12 {
                    for zc in [center.z + half_height, center.z - half_height] {
                        let t = (zc - o.z) / d.z;
                        let (x, y) = (ox + t * d.x, oy + t * d.y);
                        if t > 0.0 && x * x + y * y <= radius * radius && best.is_none_or(|b| t < b) {
                            best = Some(t);
                        }
                    }
                }
                best
            }
        }
    }
}

/// A camera optical frame (z forward, x right, y down) looking from `eye` at `target`.
pub fn looking_at(eye: [f64; 3], target: [f64; 3]) -> Isometry3<f64> {
    let (eye, target) = (Vector3::from(eye), Vector3::from(target));
    let z = (target - eye).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(Translation3::from(eye), UnitQuaternion::from_rotation_matrix(&r))
}

/// Sensor noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    /// σ_z = k·z² (k in 1/m).
    pub k: f64,
    /// Chance a pixel reads 0.
    pub dropout: f64,
    /// Chance a depth-edge pixel reads a mix of both sides.
    pub flying: f64,
    pub seed: u64,
}

impl Noise {
    pub const NONE: Noise = Noise { k: 0.0, dropout: 0.0, flying: 0.0, seed: 0 };

    /// The D435 figures: k = subpixel / (f · baseline) = 0.08 / (612 · 0.05).
    pub fn d435(seed: u64) -> Noise {
        Noise { k: 0.08 / (FX * 0.050), dropout: 0.01, flying: 0.5, seed }
    }
}

#[derive(Debug, Clone)]
pub struct Render {
    pub depth: Vec<u16>,
    pub ids: Vec<u16>,
    pub rgb: Vec<u8>,
}

pub fn render(objects: &[Object], pose: &Isometry3<f64>, noise: Noise) -> Render {
    let n = (W * H) as usize;
    let mut z = vec![0f64; n];
    let mut ids = vec![0u16; n];
    let mut rgb = vec![0u8; 3 * n];
    let o = pose.translation.vector;
    let r = pose.rotation;
    for v in 0..H {
        for u in 0..W {
            let dc = Vector3::new((f64::from(u) - CX) / FX, (f64::from(v) - CY) / FY, 1.0);
            let d = r * dc; // camera z component 1: t is the optical depth
            let mut best: Option<(f64, &Object)> = None;
            for ob in objects {
                if let Some(t) = ob.hit(&o, &d)
                    && best.is_none_or(|(b, _)| t < b)
                {
                    best = Some((t, ob));
                }
            }
            let i = (v * W + u) as usize;
            if let Some((t, ob)) = best {
                z[i] = t;
                ids[i] = ob.id;
                rgb[3 * i..3 * i + 3].copy_from_slice(&ob.colour);
            } else {
                rgb[3 * i..3 * i + 3].copy_from_slice(&[90, 90, 90]);
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(noise.seed);
    let mut out = z.clone();
    if noise.flying > 0.0 {
        for v in 1..H - 1 {
            for u in 1..W - 1 {
                let i = (v * W + u) as usize;
                let here = z[i];
                let other = [i - 1, i + 1, i - W as usize, i + W as usize]
                    .into_iter()
                    .map(|j| z[j])
                    .find(|&zj| (zj - here).abs() > 0.05 && zj > 0.0 && here > 0.0);
                if let Some(zo) = other
                    && rng.random::<f64>() < noise.flying
                {
                    let a: f64 = rng.random_range(0.15..0.85);
                    out[i] = here + a * (zo - here);
                }
            }
        }
    }
    let depth = out
        .iter()
        .map(|&t| {
            if t <= 0.0 {
                return 0;
            }
            let mut t = t;
            if noise.k > 0.0
                && let Ok(nd) = Normal::new(0.0, noise.k * t * t)
            {
                t += nd.sample(&mut rng);
            }
            if noise.dropout > 0.0 && rng.random::<f64>() < noise.dropout {
                return 0;
            }
            (t * 1000.0).round().clamp(0.0, 65535.0) as u16
        })
        .collect();
    Render { depth, ids, rgb }
}

pub fn intrinsics() -> pb::CameraIntrinsics {
    pb::CameraIntrinsics { width: W, height: H, fx: FX, fy: FY, cx: CX, cy: CY }
}

pub fn pose_proto(p: &Isometry3<f64>) -> pb::Pose {
    let q = p.rotation.quaternion();
    let t = p.translation.vector;
    pb::Pose {
        position: Some(pb::Vec3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
    }
}

fn u16_bytes(v: &[u16]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The wire frame of a render.
pub fn frame(objects: &[Object], pose: &Isometry3<f64>, r: &Render, stamp_nanos: i64) -> pb::RgbdFrame {
    let img = |enc: pb::ImageEncoding, data: Vec<u8>| pb::Image {
        width: W,
        height: H,
        encoding: enc as i32,
        data: data.into(),
    };
    pb::RgbdFrame {
        stamp: Some(pb::Stamp { nanos: stamp_nanos }),
        intrinsics: Some(intrinsics()),
        camera_pose: Some(pose_proto(pose)),
        rgb: Some(img(pb::ImageEncoding::Rgb8, r.rgb.clone())),
        depth: Some(img(pb::ImageEncoding::DepthU16Mm, u16_bytes(&r.depth))),
        instance_ids: Some(img(pb::ImageEncoding::InstanceU16, u16_bytes(&r.ids))),
        labels: objects
            .iter()
            .map(|o| pb::InstanceLabel {
                id: u32::from(o.id),
                category: o.category.clone(),
                phrases: o.phrases.clone(),
            })
            .collect(),
    }
}

/// An observation around a frame.
pub fn observation(frame: pb::RgbdFrame) -> pb::Observation {
    pb::Observation { stamp: frame.stamp, frame: Some(frame), robot: None }
}

/// The standard tabletop: a table whose top is at z = 0.75 m, centred 1 m ahead.
pub fn table(id: u16) -> Object {
    Object::boxed(id, "table", &["table", "desk"], [150, 110, 70], [1.2, 0.0, 0.375], [0.5, 0.8, 0.375])
}

/// The head camera 1.3 m up at the origin looking at `target`.
pub fn head(target: [f64; 3]) -> Isometry3<f64> {
    looking_at([0.0, 0.0, 1.3], target)
}
