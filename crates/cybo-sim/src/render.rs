//! The ray-casting renderer: RGB, depth (u16 mm) and instance ids.
//!
//! Design for speed (≤ 10 ms for 640×480 on one core): every primitive is
//! moved into the camera's optical frame once per frame; a coarse screen
//! rectangle (the projection of its bounding box corners) limits the pixels
//! it is tested against; per pixel the ray is (a_u, b_v, 1) with the column
//! and row tables precomputed, so the ray parameter *is* the depth z. The
//! room (floor, walls, ceiling) is one inside-out box tested everywhere.
//! A z-buffer pass finds the nearest primitive per pixel, then one shading
//! pass and one noise pass write the outputs. No allocation per pixel; the
//! buffers live in the renderer and are reused.
//!
//! Simplifications: flat colours with Lambert shading from one fixed light
//! plus a head-light term; no shadows, textures, reflections or lens
//! distortion; the robot's own body is not drawn (held objects are).

use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::camera::Intrinsics;
use crate::scene::Rgb;

const NEAR: f32 = 0.01;
/// Face code of a curved surface (normal computed per pixel).
const CURVED: u8 = 255;
const NOISE_TABLE: usize = 4096;

/// What a primitive is, in its own frame.
#[derive(Debug, Clone, Copy)]
pub(crate) enum PrimShape {
    /// Half extents.
    Box(Vector3<f32>),
    /// Radius, half height (axis z).
    Cylinder(f32, f32),
    /// Radius.
    Sphere(f32),
    /// The room seen from inside (half extents); faces get floor/wall ids.
    Room(Vector3<f32>),
}

/// One primitive in world terms (built by the simulator each frame).
#[derive(Debug, Clone, Copy)]
pub(crate) struct WorldPrim {
    pub shape: PrimShape,
    /// Local → world rotation.
    pub rot: Matrix3<f64>,
    /// Centre in the world.
    pub center: Vector3<f64>,
    /// Instance id (for `Room`: the floor's; walls get `room_wall_id`).
    pub id: u16,
    pub color: Rgb,
    /// Colour of the room's walls and ceiling (unused otherwise).
    pub alt_color: Rgb,
}

#[derive(Debug, Clone, Copy)]
struct Prim {
    shape: PrimShape,
    /// Camera → local rotation columns (R_local←cam e_x, e_y, e_z).
    c0: Vector3<f32>,
    c1: Vector3<f32>,
    c2: Vector3<f32>,
    /// Camera origin in the local frame.
    o: Vector3<f32>,
    /// Local → world rotation (for normals).
    rot: Matrix3<f32>,
    id: u16,
    color: [f32; 3],
    alt_color: [f32; 3],
    /// Shade factor per flat face (2·axis + (1 if the +half face)).
    face_shade: [f32; 6],
    rect: [usize; 4],
}

/// Noise parameters of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseParams {
    /// Noise on.
    pub enabled: bool,
    /// σ_z = k·z².
    pub depth_k: f64,
    /// Dropout probability.
    pub dropout: f64,
    /// Flying-pixel probability at an edge.
    pub flying_pixel: f64,
    /// Edge threshold, m.
    pub edge_threshold: f64,
    /// Valid depth range, m.
    pub min_range: f64,
    /// Valid depth range, m.
    pub max_range: f64,
}

/// One rendered frame: row-major, `width × height`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// RGB, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Depth in millimetres (z along the optical axis); 0 = invalid.
    pub depth: Vec<u16>,
    /// Instance id per pixel (see the label table); 0 = nothing.
    pub ids: Vec<u16>,
}

impl Frame {
    /// A 64-bit FNV-1a digest of the three images (for determinism checks).
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |b: u8| {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        };
        self.rgb.iter().for_each(|b| eat(*b));
        self.depth.iter().for_each(|d| d.to_le_bytes().iter().for_each(|b| eat(*b)));
        self.ids.iter().for_each(|d| d.to_le_bytes().iter().for_each(|b| eat(*b)));
        h
    }
}

/// The renderer and its reusable buffers.
#[derive(Debug, Clone)]
pub(crate) struct Renderer {
    intr: Intrinsics,
    ray_a: Vec<f32>,
    ray_b: Vec<f32>,
    zbuf: Vec<f32>,
    win: Vec<u16>,
    /// Face of the winning primitive (boxes and the room), `CURVED` otherwise.
    face: Vec<u8>,
    prims: Vec<Prim>,
    noise: Vec<f32>,
    wall_id: u16,
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

impl Renderer {
    pub(crate) fn new(intr: Intrinsics, noise_seed: u64, wall_id: u16) -> Self {
        let ray_a = (0..intr.width).map(|u| ((u as f64 - intr.cx) / intr.fx) as f32).collect();
        let ray_b = (0..intr.height).map(|v| ((v as f64 - intr.cy) / intr.fy) as f32).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
        let noise = (0..NOISE_TABLE)
            .map(|_| {
                let n: f64 = StandardNormal.sample(&mut rng);
                n as f32
            })
            .collect();
        let n = intr.pixels();
        Self {
            intr,
            ray_a,
            ray_b,
            zbuf: vec![f32::INFINITY; n],
            win: vec![u16::MAX; n],
            face: vec![CURVED; n],
            prims: Vec::new(),
            noise,
            wall_id,
        }
    }

    pub(crate) fn intrinsics(&self) -> Intrinsics {
        self.intr
    }

    fn prepare(&mut self, cam_rot: &Matrix3<f64>, cam_pos: &Vector3<f64>, world: &[WorldPrim]) {
        self.prims.clear();
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let cam_rot_t = cam_rot.transpose();
        for p in world {
            // local → camera: R_cam^T · R_local
            let r_lc = cam_rot_t * p.rot; // local → cam
            let c_cam = cam_rot_t * (p.center - cam_pos);
            let r_cl = r_lc.transpose(); // cam → local
            let o = -(r_cl * c_cam);
            let half = match p.shape {
                PrimShape::Box(h) | PrimShape::Room(h) => h.cast::<f64>(),
                PrimShape::Cylinder(r, hh) => Vector3::new(r as f64, r as f64, hh as f64),
                PrimShape::Sphere(r) => Vector3::repeat(r as f64),
            };
            let rect = if matches!(p.shape, PrimShape::Room(_)) {
                [0, 0, w, h]
            } else {
                // Project the bounding box's corners; corners behind the
                // near plane are replaced by the box edges' crossings of it.
                const ZN: f64 = 0.02;
                let mut q = [Vector3::zeros(); 8];
                for (i, qi) in q.iter_mut().enumerate() {
                    let s = Vector3::new(
                        if i & 1 == 0 { -half.x } else { half.x },
                        if i & 2 == 0 { -half.y } else { half.y },
                        if i & 4 == 0 { -half.z } else { half.z },
                    );
                    *qi = c_cam + r_lc * s;
                }
                if q.iter().all(|p| p.z < ZN) {
                    continue;
                }
                let mut lo = [f64::INFINITY; 2];
                let mut hi = [f64::NEG_INFINITY; 2];
                let mut add = |p: &Vector3<f64>| {
                    let u = self.intr.fx * p.x / p.z + self.intr.cx;
                    let v = self.intr.fy * p.y / p.z + self.intr.cy;
                    lo = [lo[0].min(u), lo[1].min(v)];
                    hi = [hi[0].max(u), hi[1].max(v)];
                };
                for p in q.iter().filter(|p| p.z >= ZN) {
                    add(p);
                }
                for i in 0..8usize {
                    for bit in [1usize, 2, 4] {
                        let j = i | bit;
                        if j == i {
                            continue;
                        }
                        let (a, b) = (q[i], q[j]);
                        if (a.z < ZN) != (b.z < ZN) {
                            let t = (ZN - a.z) / (b.z - a.z);
                            add(&(a + (b - a) * t));
                        }
                    }
                }
                let clampu = |x: f64| x.clamp(0.0, w as f64) as usize;
                let clampv = |x: f64| x.clamp(0.0, h as f64) as usize;
                [
                    clampu(lo[0].floor() - 1.0),
                    clampv(lo[1].floor() - 1.0),
                    clampu(hi[0].ceil() + 2.0),
                    clampv(hi[1].ceil() + 2.0),
                ]
            };
            if rect[0] >= rect[2] || rect[1] >= rect[3] {
                continue;
            }
            let c = |i: usize| -> Vector3<f32> { r_cl.column(i).into_owned().cast::<f32>() };
            let mut face_shade = [1.0f32; 6];
            let light = Vector3::new(0.3, 0.2, 1.0).normalize();
            let inward = matches!(p.shape, PrimShape::Room(_));
            for (f, fs) in face_shade.iter_mut().enumerate() {
                let axis = f / 2;
                let sign = if f % 2 == 1 { 1.0 } else { -1.0 };
                let mut nl = Vector3::zeros();
                nl[axis] = if inward { -sign } else { sign };
                let mut fc = Vector3::zeros();
                fc[axis] = sign * half[axis];
                let v = o - fc;
                let head = if v.norm() > 1e-9 { (v[axis] / v.norm()).abs() } else { 1.0 };
                *fs = shade_of(&(p.rot * nl), head, &light) as f32;
            }
            self.prims.push(Prim {
                shape: p.shape,
                c0: c(0),
                c1: c(1),
                c2: c(2),
                o: o.cast::<f32>(),
                rot: p.rot.cast::<f32>(),
                id: p.id,
                color: [p.color[0] as f32, p.color[1] as f32, p.color[2] as f32],
                alt_color: [p.alt_color[0] as f32, p.alt_color[1] as f32, p.alt_color[2] as f32],
                face_shade,
                rect,
            });
        }
    }

    /// Render into `out` (resized as needed). `frame_key` seeds this frame's noise.
    pub(crate) fn render(
        &mut self,
        cam_rot: &Matrix3<f64>,
        cam_pos: &Vector3<f64>,
        world: &[WorldPrim],
        noise: &NoiseParams,
        frame_key: u64,
        out: &mut Frame,
    ) {
        self.prepare(cam_rot, cam_pos, world);
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let n = w * h;
        self.zbuf.iter_mut().for_each(|z| *z = f32::INFINITY);
        self.win.iter_mut().for_each(|x| *x = u16::MAX);
        for pi in 0..self.prims.len() {
            let p = self.prims[pi];
            // One monomorphic loop per shape (the match stays out of the pixel loop).
            match p.shape {
                PrimShape::Box(h) => self.raster(pi, &p, |o, d| intersect_box(&h, o, d)),
                PrimShape::Room(h) => self.raster(pi, &p, |o, d| intersect_room(&h, o, d)),
                shape => self.raster(pi, &p, |o, d| intersect(&shape, o, d)),
            }
        }
        out.width = self.intr.width;
        out.height = self.intr.height;
        out.rgb.resize(n * 3, 0);
        out.depth.resize(n, 0);
        out.ids.resize(n, 0);
        // Light from above, slightly from the front-left (world frame).
        let light = Vector3::new(0.3f32, 0.2, 1.0).normalize();
        for v in 0..h {
            let b = self.ray_b[v];
            for u in 0..w {
                let idx = v * w + u;
                let pi = self.win[idx];
                let Some(p) = self.prims.get(pi as usize) else {
                    out.rgb[idx * 3..idx * 3 + 3].copy_from_slice(&[0, 0, 0]);
                    out.ids[idx] = 0;
                    continue;
                };
                let f = self.face[idx];
                let (shade, wall) = if f == CURVED {
                    let t = self.zbuf[idx];
                    let d = p.c0 * self.ray_a[u] + p.c1 * b + p.c2;
                    let hit = p.o + d * t;
                    let nl = curved_normal(&p.shape, &hit);
                    let head = d.normalize().dot(&nl).abs();
                    (0.35 + 0.45 * (p.rot * nl).dot(&light).max(0.0) + 0.2 * head, false)
                } else {
                    // Room: every face but the floor (z−, code 4) is wall.
                    (p.face_shade[f as usize], matches!(p.shape, PrimShape::Room(_)) && f != 4)
                };
                let (id, col) = if wall { (self.wall_id, p.alt_color) } else { (p.id, p.color) };
                let px = &mut out.rgb[idx * 3..idx * 3 + 3];
                px[0] = (col[0] * shade).clamp(0.0, 255.0) as u8;
                px[1] = (col[1] * shade).clamp(0.0, 255.0) as u8;
                px[2] = (col[2] * shade).clamp(0.0, 255.0) as u8;
                out.ids[idx] = id;
            }
        }
        self.depth_pass(noise, frame_key, out);
    }

    #[inline(always)]
    fn raster<F: Fn(&Vector3<f32>, &Vector3<f32>) -> (f32, u8)>(&mut self, pi: usize, p: &Prim, hit: F) {
        let w = self.intr.width as usize;
        let [u0, v0, u1, v1] = p.rect;
        for v in v0..v1 {
            let b = self.ray_b[v];
            let base = p.c1 * b + p.c2;
            let row = v * w;
            let zrow = &mut self.zbuf[row + u0..row + u1];
            let wrow = &mut self.win[row + u0..row + u1];
            let frow = &mut self.face[row + u0..row + u1];
            let arow = &self.ray_a[u0..u1];
            for k in 0..arow.len() {
                let d = p.c0 * arow[k] + base;
                let (t, f) = hit(&p.o, &d);
                if t < zrow[k] {
                    zrow[k] = t;
                    wrow[k] = pi as u16;
                    frow[k] = f;
                }
            }
        }
    }

    fn depth_pass(&self, noise: &NoiseParams, frame_key: u64, out: &mut Frame) {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let (zmin, zmax) = (noise.min_range as f32, noise.max_range as f32);
        let k = noise.depth_k as f32;
        let drop = (noise.dropout * (1u64 << 24) as f64) as u64;
        let fly = (noise.flying_pixel * (1u64 << 24) as f64) as u64;
        let edge = noise.edge_threshold as f32;
        let key = splitmix(frame_key);
        for v in 0..h {
            for u in 0..w {
                let idx = v * w + u;
                let mut z = self.zbuf[idx];
                if !z.is_finite() {
                    out.depth[idx] = 0;
                    continue;
                }
                if noise.enabled {
                    let r = splitmix(key ^ (idx as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93));
                    if (r & 0xFF_FFFF) < drop {
                        out.depth[idx] = 0;
                        continue;
                    }
                    // Flying pixel: on a depth step to the right or below,
                    // the reading lands somewhere between the two sides.
                    let right = if u + 1 < w { self.zbuf[idx + 1] } else { z };
                    let below = if v + 1 < h { self.zbuf[idx + w] } else { z };
                    let other = if (right - z).abs() > edge {
                        right
                    } else if (below - z).abs() > edge {
                        below
                    } else {
                        z
                    };
                    if other != z && other.is_finite() && ((r >> 24) & 0xFF_FFFF) < fly {
                        let f = ((r >> 48) & 0xFFFF) as f32 / 65536.0;
                        z += (other - z) * f;
                    }
                    let g = self.noise[((r >> 12) as usize) & (NOISE_TABLE - 1)];
                    z += g * k * z * z;
                }
                out.depth[idx] = if z < zmin || z > zmax { 0 } else { (z * 1000.0 + 0.5).clamp(1.0, 65535.0) as u16 };
            }
        }
    }
}

/// Ray (origin `o`, direction `d`, both local) against a shape: the ray
/// parameter of the first hit beyond NEAR (or +∞) and the face code.
#[inline(always)]
fn intersect(shape: &PrimShape, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
    match *shape {
        PrimShape::Box(h) => intersect_box(&h, o, d),
        PrimShape::Room(h) => intersect_room(&h, o, d),
        PrimShape::Sphere(r) => {
            let b = o.dot(d);
            let a = d.dot(d);
            let c = o.dot(o) - r * r;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return MISS;
            }
            let t = (-b - disc.sqrt()) / a;
            if t > NEAR { (t, CURVED) } else { MISS }
        }
        PrimShape::Cylinder(r, hh) => intersect_cylinder(r, hh, o, d),
    }
}

const MISS: (f32, u8) = (f32::INFINITY, CURVED);

#[inline(always)]
fn intersect_box(h: &Vector3<f32>, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
    {
        {
            let mut tn = f32::NEG_INFINITY;
            let mut tf = f32::INFINITY;
            let mut face = 0u8;
            for i in 0..3 {
                let inv = 1.0 / d[i];
                let t1 = (-h[i] - o[i]) * inv;
                let t2 = (h[i] - o[i]) * inv;
                let (lo, hi, f) = if t1 < t2 { (t1, t2, 2 * i as u8) } else { (t2, t1, 2 * i as u8 + 1) };
                if lo > tn {
                    tn = lo;
                    face = f;
                }
                tf = tf.min(hi);
            }
            if tn <= tf && tn > NEAR { (tn, face) } else { MISS }
        }
    }
}

#[inline(always)]
fn intersect_room(h: &Vector3<f32>, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
    {
        {
            let mut tf = f32::INFINITY;
            let mut face = 0u8;
            for i in 0..3 {
                let inv = 1.0 / d[i];
                let t1 = (-h[i] - o[i]) * inv;
                let t2 = (h[i] - o[i]) * inv;
                let (hi, f) = if t1 > t2 { (t1, 2 * i as u8) } else { (t2, 2 * i as u8 + 1) };
                if hi < tf {
                    tf = hi;
                    face = f;
                }
            }
            if tf > NEAR { (tf, face) } else { MISS }
        }
    }
}

#[inline(always)]
fn intersect_cylinder(r: f32, hh: f32, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
    {
        {
            let mut best = f32::INFINITY;
            let a = d.x * d.x + d.y * d.y;
            if a > 1e-12 {
                let b = o.x * d.x + o.y * d.y;
                let c = o.x * o.x + o.y * o.y - r * r;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    if t > NEAR && (o.z + t * d.z).abs() <= hh {
                        best = t;
                    }
                }
            }
            if d.z.abs() > 1e-12 {
                let cap = if o.z > 0.0 { hh } else { -hh };
                let t = (cap - o.z) / d.z;
                if t > NEAR && t < best {
                    let x = o.x + t * d.x;
                    let y = o.y + t * d.y;
                    if x * x + y * y <= r * r {
                        best = t;
                    }
                }
            }
            (best, CURVED)
        }
    }
}

fn shade_of(n_world: &Vector3<f64>, head: f64, light: &Vector3<f64>) -> f64 {
    0.35 + 0.45 * n_world.dot(light).max(0.0) + 0.2 * head
}

/// Outward normal (local) of a curved surface at a hit point.
#[inline(always)]
fn curved_normal(shape: &PrimShape, p: &Vector3<f32>) -> Vector3<f32> {
    match *shape {
        PrimShape::Sphere(r) => p / r,
        PrimShape::Cylinder(r, hh) => {
            if (p.z.abs() - hh).abs() < 1e-3 && p.x * p.x + p.y * p.y < r * r * 0.999 {
                Vector3::new(0.0, 0.0, p.z.signum())
            } else {
                let n = Vector3::new(p.x, p.y, 0.0);
                let l = n.norm();
                if l > 0.0 { n / l } else { Vector3::z() }
            }
        }
        PrimShape::Box(_) | PrimShape::Room(_) => Vector3::z(),
    }
}
