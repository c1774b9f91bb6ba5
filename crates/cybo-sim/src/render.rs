//! The ray-casting renderer: RGB, depth (u16 mm) and instance ids.
//!
//! Design for speed (≤ 10 ms for 640×480 on one core): every primitive is
//! moved into the camera's optical frame once per frame; a coarse screen
//! rectangle (the projection of its bounding box corners) limits the pixels
//! it is tested against; per pixel the ray is (a_u, b_v, 1) with the column
//! and row tables precomputed, so the ray parameter *is* the depth z. The
//! room (floor, walls, ceiling) is one inside-out box tested everywhere.
//! A z-buffer pass finds the nearest primitive per pixel (one branch-free,
//! auto-vectorised loop per shape over a row of its rectangle), then one
//! shading pass (every pixel's colour and id from a per-frame table of the
//! flat faces, read once per run of pixels with the same winner and stored
//! 16 pixels at a time, then the pixels curved surfaces won, shaded one by
//! one within those primitives' rectangles) and one noise pass write the
//! outputs. No allocation per pixel; the buffers live in the renderer and
//! are reused.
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
/// Face codes per primitive: 0..6 the flat faces (2·axis + (1 if the +half
/// face)), 7 a curved surface (normal computed per pixel).
const FACES: usize = 8;
/// Face code of a curved surface.
const CURVED: u32 = 7;
/// Pixel tag of "no primitive hit".
const NOTHING: u32 = 0;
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
    /// Colour (curved surfaces; flat faces use the renderer's table).
    color: [f32; 3],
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

/// What one frame is rendered from: the camera's rotation and position,
/// the scene's primitives, the noise model and the frame's noise key.
#[derive(Debug, Clone, Copy)]
struct View<'a> {
    cam_rot: &'a Matrix3<f64>,
    cam_pos: &'a Vector3<f64>,
    world: &'a [WorldPrim],
    noise: &'a NoiseParams,
    frame_key: u64,
}

/// The renderer and its reusable buffers.
#[derive(Debug, Clone)]
pub(crate) struct Renderer {
    intr: Intrinsics,
    ray_a: Vec<f32>,
    ray_b: Vec<f32>,
    zbuf: Vec<f32>,
    /// Winner per pixel: `(primitive index + 1) · 8 + face` (`NOTHING` where
    /// no primitive was hit).
    tag: Vec<u32>,
    prims: Vec<Prim>,
    /// Colour and id per tag for flat faces (boxes and the room); entry 0 is
    /// "nothing" (black, id 0), curved tags' entries are unused.
    flat: Vec<Flat>,
    /// The z-buffer pass's scratch: a copy of the row of `zbuf` and `tag`
    /// a primitive is tested against (see [`Self::raster`]).
    old_z: Vec<f32>,
    old_tag: Vec<u32>,
    /// Standard normal samples, indexed by noise bits.
    noise: Box<[f32; NOISE_TABLE]>,
    row_noise: RowNoise,
    wall_id: u16,
}

/// One row's noise draws (the depth pass's scratch).
#[derive(Debug, Clone)]
struct RowNoise {
    /// Each pixel's two 32-bit draws (low and high half of its r).
    lo: Vec<u32>,
    hi: Vec<u32>,
    /// Standard normal sample per pixel (table entry picked by the draw).
    g: Vec<f32>,
}

/// The shaded colour and id of one flat face of one primitive.
#[derive(Debug, Clone, Copy)]
struct Flat {
    rgb: [u8; 3],
    id: u16,
    /// `rgb` for 16 pixels in a row (what [`fill_run`] stores).
    rgb16: [u8; 48],
}

impl Flat {
    /// Black, id 0: "nothing" (and the curved tags' placeholder).
    const NOTHING: Flat = Flat::new([0; 3], 0);

    const fn new(rgb: [u8; 3], id: u16) -> Self {
        let mut rgb16 = [0; 48];
        let mut i = 0;
        while i < 48 {
            rgb16[i] = rgb[i % 3];
            i += 1;
        }
        Self { rgb, id, rgb16 }
    }
}

#[inline(always)]
fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// 2³²/φ, odd: spreads consecutive pixel indices over the 32 bits.
const PHI32: u32 = 0x9E37_79B9;

/// A 32-bit integer hash (the "lowbias32" of Chris Wellons' hash-prospector:
/// two multiply-xorshift rounds): each output bit flips with probability
/// ≈ ½ when any input bit does.
#[inline(always)]
fn mix32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7FEB_352D);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846C_A68B);
    x ^ (x >> 16)
}

/// A colour channel times a shade factor, as a byte.
#[inline(always)]
fn channel(c: f32, shade: f32) -> u8 {
    (c * shade).clamp(0.0, 255.0) as u8
}

impl Renderer {
    pub(crate) fn new(intr: Intrinsics, noise_seed: u64, wall_id: u16) -> Self {
        let ray_a = (0..intr.width).map(|u| ((u as f64 - intr.cx) / intr.fx) as f32).collect();
        let ray_b = (0..intr.height).map(|v| ((v as f64 - intr.cy) / intr.fy) as f32).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
        let mut noise = Box::new([0.0; NOISE_TABLE]);
        for g in noise.iter_mut() {
            let n: f64 = StandardNormal.sample(&mut rng);
            *g = n as f32;
        }
        let n = intr.pixels();
        let w = intr.width as usize;
        Self {
            intr,
            ray_a,
            ray_b,
            zbuf: vec![f32::INFINITY; n],
            tag: vec![NOTHING; n],
            prims: Vec::new(),
            flat: Vec::new(),
            old_z: vec![0.0; w],
            old_tag: vec![0; w],
            noise,
            row_noise: RowNoise { lo: vec![0; w], hi: vec![0; w], g: vec![0.0; w] },
            wall_id,
        }
    }

    pub(crate) fn intrinsics(&self) -> Intrinsics {
        self.intr
    }

    fn prepare(&mut self, cam_rot: &Matrix3<f64>, cam_pos: &Vector3<f64>, world: &[WorldPrim]) {
        self.prims.clear();
        self.flat.clear();
        self.flat.resize(FACES, Flat::NOTHING);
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
            let light = Vector3::new(0.3, 0.2, 1.0).normalize();
            let inward = matches!(p.shape, PrimShape::Room(_));
            let color = [p.color[0] as f32, p.color[1] as f32, p.color[2] as f32];
            let alt_color = [p.alt_color[0] as f32, p.alt_color[1] as f32, p.alt_color[2] as f32];
            // Each flat face's shade, colour and id (the same for all its pixels).
            let mut faces = [Flat::NOTHING; FACES];
            for (f, flat) in faces.iter_mut().enumerate().take(6) {
                let axis = f / 2;
                let sign = if f % 2 == 1 { 1.0 } else { -1.0 };
                let mut nl = Vector3::zeros();
                nl[axis] = if inward { -sign } else { sign };
                let mut fc = Vector3::zeros();
                fc[axis] = sign * half[axis];
                let v = o - fc;
                let head = if v.norm() > 1e-9 { (v[axis] / v.norm()).abs() } else { 1.0 };
                let shade = shade_of(&(p.rot * nl), head, &light) as f32;
                // Room: every face but the floor (z−, code 4) is wall.
                let wall = inward && f != 4;
                let (id, col) = if wall { (self.wall_id, alt_color) } else { (p.id, color) };
                *flat = Flat::new([channel(col[0], shade), channel(col[1], shade), channel(col[2], shade)], id);
            }
            self.flat.extend_from_slice(&faces);
            self.prims.push(Prim {
                shape: p.shape,
                c0: c(0),
                c1: c(1),
                c2: c(2),
                o: o.cast::<f32>(),
                rot: p.rot.cast::<f32>(),
                id: p.id,
                color,
                rect,
            });
        }
    }

    /// Renders one frame into `out` (resized as needed); `frame_key` seeds
    /// its noise. On x86-64 CPUs with AVX2 the passes run in a copy
    /// compiled for AVX2 (their loops vectorise 8 lanes wide instead of
    /// SSE2's 4); the results are the same bits, since the code is the same
    /// and no floating-point operation is fused or reordered
    /// (`frames_match_reference_renderer` checks both copies on the CPU it
    /// runs on).
    pub(crate) fn render(
        &mut self,
        cam_rot: &Matrix3<f64>,
        cam_pos: &Vector3<f64>,
        world: &[WorldPrim],
        noise: &NoiseParams,
        frame_key: u64,
        out: &mut Frame,
    ) {
        let view = View { cam_rot, cam_pos, world, noise, frame_key };
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: `render_avx2` only needs AVX2, which the CPU was
            // just found to have.
            #[allow(unsafe_code)]
            unsafe {
                self.render_avx2(&view, out)
            };
            return;
        }
        self.render_passes(&view, out);
    }

    /// [`Self::render_passes`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn render_avx2(&mut self, view: &View<'_>, out: &mut Frame) {
        self.render_passes(view, out);
    }

    /// The passes, inlined (with everything they call in their loops) into
    /// each copy of [`Self::render`].
    #[inline(always)]
    fn render_passes(&mut self, view: &View<'_>, out: &mut Frame) {
        let View { cam_rot, cam_pos, world, noise, frame_key } = *view;
        self.prepare(cam_rot, cam_pos, world);
        self.zbuffer_pass();
        let n = self.intr.pixels();
        out.width = self.intr.width;
        out.height = self.intr.height;
        out.rgb.resize(n * 3, 0);
        out.depth.resize(n, 0);
        out.ids.resize(n, 0);
        // the z-buffer pass's row scratch serves the shading pass too
        let mut shade_row = std::mem::take(&mut self.old_z);
        self.shading_pass(&mut shade_row, out);
        self.old_z = shade_row;
        self.depth_pass(noise, frame_key, out);
    }

    /// The nearest primitive per pixel: `zbuf` and `tag`.
    #[inline(always)]
    fn zbuffer_pass(&mut self) {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        // A first primitive over the whole screen (the room) writes the
        // buffers instead of testing against cleared ones.
        let first_full = self.prims.first().is_some_and(|p| p.rect == [0, 0, w, h]);
        if !first_full {
            self.zbuf.fill(f32::INFINITY);
            self.tag.fill(NOTHING);
        }
        for pi in 0..self.prims.len() {
            if pi == 0 && first_full {
                self.raster_prim::<true>(pi);
            } else {
                self.raster_prim::<false>(pi);
            }
        }
    }

    /// One monomorphic, branch-free loop per shape; the per-primitive
    /// constants of the hit tests are computed here, once.
    #[inline(always)]
    fn raster_prim<const FIRST: bool>(&mut self, pi: usize) {
        let p = self.prims[pi];
        let o = p.o;
        match p.shape {
            PrimShape::Box(h) => {
                let lo = [-h.x - o.x, -h.y - o.y, -h.z - o.z];
                let hi = [h.x - o.x, h.y - o.y, h.z - o.z];
                self.raster::<FIRST, _>(pi, &p, |d| hit_box(&lo, &hi, d));
            }
            PrimShape::Room(h) => {
                let lo = [-h.x - o.x, -h.y - o.y, -h.z - o.z];
                let hi = [h.x - o.x, h.y - o.y, h.z - o.z];
                if lo.iter().all(|&l| l < 0.0) && hi.iter().all(|&h| h > 0.0) {
                    self.raster::<FIRST, _>(pi, &p, |d| hit_room_inside(&lo, &hi, d));
                } else {
                    self.raster::<FIRST, _>(pi, &p, |d| hit_room(&lo, &hi, d));
                }
            }
            PrimShape::Sphere(r) => {
                let c = o.dot(&o) - r * r;
                self.raster::<FIRST, _>(pi, &p, |d| hit_sphere(&o, c, d));
            }
            PrimShape::Cylinder(r, hh) => {
                let cyl = Cyl {
                    c: o.x * o.x + o.y * o.y - r * r,
                    rr: r * r,
                    hh,
                    cap_dz: (if o.z > 0.0 { hh } else { -hh }) - o.z,
                };
                self.raster::<FIRST, _>(pi, &p, |d| hit_cylinder(&o, &cyl, d));
            }
        }
    }

    /// Test primitive `pi` against the pixels of its rectangle and keep the
    /// nearer hit per pixel (ties go to the earlier primitive); `FIRST`:
    /// the first primitive, over the whole screen, writes every pixel. `hit`
    /// takes the ray direction in the primitive's frame. The inner loop is
    /// plain `f32`/`u32` lanes with selects and no early exit, so it
    /// vectorises. Its stores are unconditional: storing a select between a
    /// new value and the one just loaded from the same address is turned
    /// into a per-lane masked store (`vmaskmovps`, which made a box's loop
    /// take about twice as long in a micro-benchmark on an AMD Zen 3), so
    /// the old values are read from a copy of the row instead.
    #[inline(always)]
    fn raster<const FIRST: bool, F: Fn([f32; 3]) -> (f32, u32)>(&mut self, pi: usize, p: &Prim, hit: F) {
        let w = self.intr.width as usize;
        let [u0, v0, u1, v1] = p.rect;
        let tag0 = (pi as u32 + 1) * FACES as u32;
        let arow = &self.ray_a[u0..u1];
        let c0 = p.c0;
        for v in v0..v1 {
            let b = self.ray_b[v];
            let base = p.c1 * b + p.c2;
            let row = v * w;
            let zrow = &mut self.zbuf[row + u0..row + u1];
            let trow = &mut self.tag[row + u0..row + u1];
            // d = c0·a + base, component by component.
            let dir = |a: f32| [c0.x * a + base.x, c0.y * a + base.y, c0.z * a + base.z];
            if FIRST {
                for ((z, tag), &a) in zrow.iter_mut().zip(trow.iter_mut()).zip(arow) {
                    let (t, f) = hit(dir(a));
                    // As against a cleared buffer: a hit is finite.
                    *z = t;
                    *tag = (tag0 | f) & u32::from(t < f32::INFINITY).wrapping_neg();
                }
            } else {
                let old_z = &mut self.old_z[..zrow.len()];
                let old_tag = &mut self.old_tag[..trow.len()];
                old_z.copy_from_slice(zrow);
                old_tag.copy_from_slice(trow);
                let old = old_z.iter().zip(old_tag.iter());
                for (((z, tag), &a), (&z_old, &tag_old)) in zrow.iter_mut().zip(trow.iter_mut()).zip(arow).zip(old) {
                    let (t, f) = hit(dir(a));
                    let nearer = t < z_old;
                    *z = if nearer { t } else { z_old };
                    *tag = if nearer { tag0 | f } else { tag_old };
                }
            }
        }
    }

    /// Colour and id per pixel from the winners: every pixel from the flat
    /// faces' table first (a curved tag's entry is a placeholder), then the
    /// pixels curved surfaces won, shaded one by one within their
    /// primitives' rectangles. The table is read once per run of equal tags
    /// (rows are long runs of one face; [`run_end`], which `Sim::render`'s
    /// id counts use too) and the run is filled with wide stores
    /// ([`fill_run`]).
    #[inline(always)]
    fn shading_pass(&self, shade_row: &mut [f32], out: &mut Frame) {
        let w = self.intr.width as usize;
        if w == 0 {
            return;
        }
        let flat = &self.flat[..];
        let tags = &self.tag[..];
        let mut i = 0;
        while let Some(&cur) = tags.get(i) {
            let j = run_end(tags, i);
            let f = &flat[cur as usize];
            fill_run(&mut out.rgb[i * 3..j * 3], &mut out.ids[i..j], f);
            i = j;
        }
        // Light from above, slightly from the front-left (world frame).
        let light = Vector3::new(0.3f32, 0.2, 1.0).normalize();
        for (pi, p) in self.prims.iter().enumerate() {
            let curved = (pi as u32 + 1) * FACES as u32 + CURVED;
            match p.shape {
                PrimShape::Sphere(r) => self.shade_curved(p, curved, &light, shade_row, out, |q| q / r),
                PrimShape::Cylinder(r, hh) => self.shade_curved(p, curved, &light, shade_row, out, |q| {
                    // the outward normal, side or cap, without branches (both computed,
                    // one selected), so the row's loop vectorises
                    let cap = ((q.z.abs() - hh).abs() < 1e-3) & (q.x * q.x + q.y * q.y < r * r * 0.999);
                    let n = Vector3::new(q.x, q.y, 0.0);
                    let l = n.norm();
                    let side = if l > 0.0 { n / l } else { Vector3::z() };
                    if cap { Vector3::new(0.0, 0.0, q.z.signum()) } else { side }
                }),
                PrimShape::Box(_) | PrimShape::Room(_) => {}
            }
        }
    }

    /// The pixels curved primitive `p` won (tag `curved`), shaded: per row
    /// of its rectangle, the shade of every pixel first (one branch-free
    /// loop, which vectorises; `normal` is the surface's outward local normal
    /// at a local hit point), then the colour and
    /// id stored where the primitive won. Per pixel the arithmetic is that
    /// of the one-pixel-at-a-time loop this replaced (the same operations in
    /// the same order, so the same bits); it was a tenth of an episode's CPU
    /// time with objects close to the camera.
    #[inline(always)]
    fn shade_curved<N: Fn(Vector3<f32>) -> Vector3<f32>>(
        &self,
        p: &Prim,
        curved: u32,
        light: &Vector3<f32>,
        shade_row: &mut [f32],
        out: &mut Frame,
        normal: N,
    ) {
        let w = self.intr.width as usize;
        let [u0, v0, u1, v1] = p.rect;
        let (c0, c1, c2, o, rot) = (p.c0, p.c1, p.c2, p.o, p.rot);
        for v in v0..v1 {
            let b = self.ray_b[v];
            let row = v * w;
            let tags = &self.tag[row + u0..row + u1];
            if !tags.contains(&curved) {
                continue;
            }
            let shades = &mut shade_row[..u1 - u0];
            let zs = &self.zbuf[row + u0..row + u1];
            for ((s, &a), &t) in shades.iter_mut().zip(&self.ray_a[u0..u1]).zip(zs) {
                let d = c0 * a + c1 * b + c2;
                let hit = o + d * t;
                let nl = normal(hit);
                let head = d.normalize().dot(&nl).abs();
                *s = 0.35 + 0.45 * (rot * nl).dot(light).max(0.0) + 0.2 * head;
            }
            for (k, (&tag, &shade)) in tags.iter().zip(shades.iter()).enumerate() {
                if tag != curved {
                    continue;
                }
                let i = row + u0 + k;
                let px = &mut out.rgb[i * 3..i * 3 + 3];
                px[0] = channel(p.color[0], shade);
                px[1] = channel(p.color[1], shade);
                px[2] = channel(p.color[2], shade);
                out.ids[i] = p.id;
            }
        }
    }

    /// Depth in mm from the z-buffer, with the noise model: per pixel two
    /// 32-bit draws, lo and hi (r = hi·2³² + lo), give dropout (bits
    /// 0..24 of r), flying pixel (24..48, where it lands: 48..64) and the
    /// Gaussian sample (12..24). Per row the draws are made first (one loop,
    /// which vectorises), then a branch-free float loop (which vectorises
    /// too) applies them.
    #[inline(always)]
    fn depth_pass(&mut self, noise: &NoiseParams, frame_key: u64, out: &mut Frame) {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        if w == 0 {
            return;
        }
        let (zmin, zmax) = (noise.min_range as f32, noise.max_range as f32);
        let k = noise.depth_k as f32;
        // Thresholds on 24-bit fields: capping them at 2²⁴ changes no
        // comparison and makes them fit i32 lanes.
        let cap = |p: f64| ((p * (1u64 << 24) as f64) as u64).min(1 << 24) as i32;
        let (drop, fly) = (cap(noise.dropout), cap(noise.flying_pixel));
        let edge = noise.edge_threshold as f32;
        let key = splitmix(frame_key);
        let (key_lo, key_hi) = (key as u32, (key >> 32) as u32);
        let mm = |z: f32| {
            let mm = trunc_u16((z * 1000.0 + 0.5).clamp(1.0, 65535.0));
            if (z < zmin) | (z > zmax) { 0 } else { mm }
        };
        let table = &*self.noise;
        let RowNoise { lo, hi, g } = &mut self.row_noise;
        for v in 0..h {
            let row = &self.zbuf[v * w..(v + 1) * w];
            // Below the last row is the row itself (no step there).
            let below_row = if v + 1 < h { &self.zbuf[(v + 1) * w..(v + 2) * w] } else { row };
            let drow = &mut out.depth[v * w..(v + 1) * w];
            if !noise.enabled {
                for (d, &z) in drow.iter_mut().zip(row) {
                    *d = if z.is_finite() { mm(z) } else { 0 };
                }
                continue;
            }
            // The draws (also made for pixels without depth: unused there):
            // pixel i's are mix32(x ^ key_lo) and mix32(x ^ key_hi) with
            // x = i·φ, in 32-bit lanes: AVX2 multiplies 8 of them at once,
            // where the 64-bit splitmix this replaced took three 32-bit
            // multiplies per 64-bit one, 4 lanes wide (a frame rendered back
            // to back took ~15 % less).
            let row_start = (v * w) as u32;
            for (i, (lo, hi)) in (row_start..).zip(lo.iter_mut().zip(hi.iter_mut())) {
                let x = i.wrapping_mul(PHI32);
                (*lo, *hi) = (mix32(x ^ key_lo), mix32(x ^ key_hi));
            }
            for (g, &lo) in g.iter_mut().zip(lo.iter()) {
                *g = table[(lo >> 12) as usize & (NOISE_TABLE - 1)];
            }
            let noisy = |z: f32, right: f32, below: f32, g: f32, lo: u32, hi: u32| -> u16 {
                let keep = (lo & 0xFF_FFFF) as i32 >= drop;
                let may_fly = (((lo >> 24) | ((hi & 0xFFFF) << 8)) as i32) < fly;
                // Flying pixel: on a depth step to the right or below,
                // the reading lands somewhere between the two sides.
                let step_right = (right - z).abs() > edge;
                let step_below = (below - z).abs() > edge;
                // (Two plain selects: an `else if` chain does not vectorise.)
                let below_or_z = if step_below { below } else { z };
                let other = if step_right { right } else { below_or_z };
                let flies = (other != z) & other.is_finite() & may_fly;
                let f = (hi >> 16) as i32 as f32 / 65536.0;
                let zf = if flies { z + (other - z) * f } else { z };
                let zn = zf + g * k * zf * zf;
                let z_mm = mm(zn);
                if z.is_finite() & keep { z_mm } else { 0 }
            };
            // Every column but the last has its right neighbour at the next
            // index: one loop over equal-length slices (the row and the row
            // shifted by one, without a copy of either), which vectorises.
            // The last column's right neighbour is itself.
            let n = w - 1;
            let (z, right, below, gs, los, his) = (&row[..n], &row[1..], &below_row[..n], &g[..n], &lo[..n], &hi[..n]);
            let out_row = &mut drow[..n];
            for i in 0..n {
                out_row[i] = noisy(z[i], right[i], below[i], gs[i], los[i], his[i]);
            }
            drow[n] = noisy(row[n], row[n], below_row[n], g[n], lo[n], hi[n]);
        }
    }
}

/// One past the end of the run of values equal to `xs[i]` that starts at
/// `i` (`i` < `xs.len()`; rows of tags and ids are long runs of one value):
/// measured 16 values at a time, by a compare that vectorises, then one by
/// one.
#[inline(always)]
pub(crate) fn run_end<T>(xs: &[T], i: usize) -> usize
where
    T: Copy + PartialEq + Default + std::ops::BitXor<Output = T> + std::ops::BitOr<Output = T>,
{
    let cur = xs[i];
    let mut j = i + 1;
    while let Some(block) = xs.get(j..j + 16) {
        if block.iter().fold(T::default(), |acc, &x| acc | (x ^ cur)) != T::default() {
            break;
        }
        j += 16;
    }
    while xs.get(j) == Some(&cur) {
        j += 1;
    }
    j
}

/// Every pixel of a run gets one flat face's colour and id: the colour
/// goes out 16 pixels at a time (two wide stores of the face's `rgb16`,
/// made once per frame in `prepare`), the rest pixel by pixel.
#[inline(always)]
fn fill_run(rgb: &mut [u8], ids: &mut [u16], f: &Flat) {
    ids.fill(f.id);
    let mut wide = rgb.chunks_exact_mut(48);
    for chunk in &mut wide {
        chunk.copy_from_slice(&f.rgb16);
    }
    for px in wide.into_remainder().chunks_exact_mut(3) {
        px.copy_from_slice(&f.rgb);
    }
}

/// `y as u16` for `y` in [1, 65535] or NaN (what the clamp in the depth
/// conversion leaves), with float adds and a bit cast only: a saturating
/// float-to-int cast does not vectorise, this does. Adding 2²³ rounds `y`
/// to the nearest integer (ties to even) in the mantissa; one less where
/// that rounded up gives the truncation. NaN gives 0 like the cast. (Checked
/// equal to `x.clamp(1.0, 65535.0) as u16` for all 2³² bit patterns `x`.)
#[inline(always)]
fn trunc_u16(y: f32) -> u16 {
    const TWO_23: f32 = 8_388_608.0;
    let s = y + TWO_23;
    let rounded = s.to_bits().wrapping_sub(TWO_23.to_bits());
    let r = if s - TWO_23 > y { rounded.wrapping_sub(1) } else { rounded };
    if y.is_nan() { 0 } else { r as u16 }
}

/// Nearest entry into a box (slabs): ray parameter (or +∞) and face code.
/// `lo`/`hi` are −h − o and h − o per axis; `d` the ray direction.
#[inline(always)]
fn hit_box(lo: &[f32; 3], hi: &[f32; 3], d: [f32; 3]) -> (f32, u32) {
    let mut tn = f32::NEG_INFINITY;
    let mut tf = f32::INFINITY;
    let mut face = 0u32;
    for i in 0..3 {
        let inv = 1.0 / d[i];
        let t1 = lo[i] * inv;
        let t2 = hi[i] * inv;
        let minus = t1 < t2;
        let (near, far) = if minus { (t1, t2) } else { (t2, t1) };
        let f = 2 * i as u32 + u32::from(!minus);
        let enter = near > tn;
        tn = if enter { near } else { tn };
        face = if enter { f } else { face };
        // min(tf, far) where a NaN `far` is ignored.
        tf = if far < tf { far } else { tf };
    }
    if (tn <= tf) & (tn > NEAR) { (tn, face) } else { (f32::INFINITY, 0) }
}

/// Exit from the room seen from inside: ray parameter (or +∞) and face code.
#[inline(always)]
fn hit_room(lo: &[f32; 3], hi: &[f32; 3], d: [f32; 3]) -> (f32, u32) {
    let mut tf = f32::INFINITY;
    let mut face = 0u32;
    for i in 0..3 {
        let inv = 1.0 / d[i];
        let t1 = lo[i] * inv;
        let t2 = hi[i] * inv;
        let minus = t1 > t2;
        let far = if minus { t1 } else { t2 };
        let f = 2 * i as u32 + u32::from(!minus);
        let exit = far < tf;
        tf = if exit { far } else { tf };
        face = if exit { f } else { face };
    }
    if tf > NEAR { (tf, face) } else { (f32::INFINITY, 0) }
}

/// `hit_room` for an origin strictly inside the room (every `lo` < 0 <
/// every `hi`): the exit plane of an axis is the one the direction points
/// to, so one product per axis instead of two (the same value: the sign of
/// 1/d decides which of the two products is the larger).
/// The products are never NaN, so the x axis is taken as is (where its
/// product is +∞ the face code differs, but so does nothing else: an
/// infinite result never wins a pixel).
#[inline(always)]
fn hit_room_inside(lo: &[f32; 3], hi: &[f32; 3], d: [f32; 3]) -> (f32, u32) {
    let exit_plane = |i: usize| {
        let inv = 1.0 / d[i];
        let plus = inv > 0.0;
        (if plus { hi[i] } else { lo[i] } * inv, 2 * i as u32 + u32::from(plus))
    };
    let (mut tf, mut face) = exit_plane(0);
    for i in 1..3 {
        let (far, f) = exit_plane(i);
        let exit = far < tf;
        tf = if exit { far } else { tf };
        face = if exit { f } else { face };
    }
    if tf > NEAR { (tf, face) } else { (f32::INFINITY, 0) }
}

/// Sphere of radius r at the local origin; `c` = o·o − r².
#[inline(always)]
fn hit_sphere(o: &Vector3<f32>, c: f32, [dx, dy, dz]: [f32; 3]) -> (f32, u32) {
    let b = o.x * dx + o.y * dy + o.z * dz;
    let a = dx * dx + dy * dy + dz * dz;
    let disc = b * b - a * c;
    let t = (-b - disc.sqrt()) / a;
    // A negative discriminant makes `t` NaN, which fails the test too.
    if t > NEAR { (t, CURVED) } else { (f32::INFINITY, CURVED) }
}

/// Per-primitive constants of a cylinder's hit test.
#[derive(Debug, Clone, Copy)]
struct Cyl {
    /// o_x² + o_y² − r².
    c: f32,
    /// r².
    rr: f32,
    /// Half height.
    hh: f32,
    /// Height of the cap facing the origin minus o_z.
    cap_dz: f32,
}

/// Upright cylinder (axis z) at the local origin: side or the cap facing the
/// ray origin.
#[inline(always)]
fn hit_cylinder(o: &Vector3<f32>, k: &Cyl, [dx, dy, dz]: [f32; 3]) -> (f32, u32) {
    let a = dx * dx + dy * dy;
    let b = o.x * dx + o.y * dy;
    let disc = b * b - a * k.c;
    let ts = (-b - disc.sqrt()) / a;
    let side = (a > 1e-12) & (disc >= 0.0) & (ts > NEAR) & ((o.z + ts * dz).abs() <= k.hh);
    let best = if side { ts } else { f32::INFINITY };
    let tc = k.cap_dz / dz;
    let x = o.x + tc * dx;
    let y = o.y + tc * dy;
    let cap = (dz.abs() > 1e-12) & (tc > NEAR) & (tc < best) & (x * x + y * y <= k.rr);
    (if cap { tc } else { best }, CURVED)
}

fn shade_of(n_world: &Vector3<f64>, head: f64, light: &Vector3<f64>) -> f64 {
    0.35 + 0.45 * n_world.dot(light).max(0.0) + 0.2 * head
}

/// The renderer as it was before the passes were restructured for speed
/// (kept verbatim as the reference the optimised one must match bit for bit).
#[cfg(test)]
mod reference {
    use nalgebra::{Matrix3, Vector3};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    use super::{Frame, NoiseParams, PrimShape, WorldPrim};
    use crate::camera::Intrinsics;

    const NEAR: f32 = 0.01;
    /// Face code of a curved surface (normal computed per pixel).
    pub(super) const CURVED: u8 = 255;
    const NOISE_TABLE: usize = 4096;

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

    /// The renderer and its reusable buffers.
    #[derive(Debug, Clone)]
    pub(super) struct RefRenderer {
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

    fn lowbias32(mut x: u32) -> u32 {
        x = (x ^ (x >> 16)).wrapping_mul(0x7FEB_352D);
        x = (x ^ (x >> 15)).wrapping_mul(0x846C_A68B);
        x ^ (x >> 16)
    }

    impl RefRenderer {
        pub(super) fn new(intr: Intrinsics, noise_seed: u64, wall_id: u16) -> Self {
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
        pub(super) fn render(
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
                        let x = (idx as u32).wrapping_mul(0x9E37_79B9);
                        let r =
                            u64::from(lowbias32(x ^ key as u32)) | (u64::from(lowbias32(x ^ (key >> 32) as u32)) << 32);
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
                    out.depth[idx] =
                        if z < zmin || z > zmax { 0 } else { (z * 1000.0 + 0.5).clamp(1.0, 65535.0) as u16 };
                }
            }
        }
    }

    /// Ray (origin `o`, direction `d`, both local) against a shape: the ray
    /// parameter of the first hit beyond NEAR (or +∞) and the face code.
    #[inline(always)]
    pub(super) fn intersect(shape: &PrimShape, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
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

    pub(super) const MISS: (f32, u8) = (f32::INFINITY, CURVED);

    #[inline(always)]
    pub(super) fn intersect_box(h: &Vector3<f32>, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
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
    pub(super) fn intersect_room(h: &Vector3<f32>, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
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
    pub(super) fn intersect_cylinder(r: f32, hh: f32, o: &Vector3<f32>, d: &Vector3<f32>) -> (f32, u8) {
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
}

#[cfg(test)]
mod tests {
    use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::reference::{self, RefRenderer};
    use super::*;
    use crate::scene::{EntityKind, Shape, builtin_scene_names};
    use crate::sim::{Entity, Sim, container_parts};

    /// The primitives of a scene as `Sim::build_prims` makes them.
    fn scene_prims(sim: &Sim) -> Vec<WorldPrim> {
        let spec = &sim.layout().spec;
        let [rx, ry] = spec.room.size;
        let rh = spec.room.height;
        let mut prims = Vec::new();
        for (i, e) in sim.entities.iter().enumerate() {
            let Entity { info, pose, .. } = e;
            let id = (i + 1) as u16;
            let rot: Matrix3<f64> = *pose.rotation.to_rotation_matrix().matrix();
            let center = pose.translation.vector;
            let color = info.color;
            let prim = |shape, rot, center| WorldPrim { shape, rot, center, id, color, alt_color: color };
            match (info.kind, info.shape) {
                (EntityKind::Floor, _) => {}
                (EntityKind::Wall, _) => prims.push(WorldPrim {
                    shape: PrimShape::Room(Vector3::new(rx / 2.0, ry / 2.0, rh / 2.0).cast()),
                    rot: Matrix3::identity(),
                    center: Vector3::new(0.0, 0.0, rh / 2.0),
                    id: 1,
                    color: spec.room.floor_color,
                    alt_color: color,
                }),
                (EntityKind::Container { wall }, Shape::Box { half }) => {
                    for (c, hh) in container_parts(&half, wall) {
                        prims.push(prim(PrimShape::Box(hh.cast()), rot, center + rot * c));
                    }
                }
                (_, Shape::Box { half }) => prims.push(prim(PrimShape::Box(half.cast()), rot, center)),
                (_, Shape::Cylinder { radius, half_height }) => {
                    prims.push(prim(PrimShape::Cylinder(radius as f32, half_height as f32), rot, center))
                }
                (_, Shape::Sphere { radius }) => prims.push(prim(PrimShape::Sphere(radius as f32), rot, center)),
            }
        }
        prims
    }

    /// A camera pose near `cam`: turned by up to `turn` rad about each axis,
    /// moved by up to `reach` m sideways and forward and by `dz` up.
    fn near_view(
        rng: &mut ChaCha8Rng,
        cam: &Isometry3<f64>,
        turn: f64,
        reach: f64,
        dz: std::ops::Range<f64>,
    ) -> (UnitQuaternion<f64>, Vector3<f64>) {
        let mut angle = || rng.random_range(-turn..turn);
        let r = cam.rotation * UnitQuaternion::from_scaled_axis(Vector3::new(angle(), angle(), angle()));
        let t = cam.translation.vector
            + Vector3::new(rng.random_range(-reach..reach), rng.random_range(-reach..reach), rng.random_range(dz));
        (r, t)
    }

    fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
        let q = nalgebra::Quaternion::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        UnitQuaternion::from_quaternion(q)
    }

    /// Rotations whose matrices are exact 0/±1 (rays parallel to faces).
    fn axis_rotation(k: usize) -> Matrix3<f64> {
        let m = [
            // optical z along world +x, y down (the camera looking ahead)
            Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0),
            // straight down
            Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
            // along world −y
            Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0),
            Matrix3::identity(),
        ];
        m[k % m.len()]
    }

    /// A few extra primitives near the camera: inside, across the near
    /// plane, touching, rotated, flat on a face plane.
    fn extra_prims(rng: &mut ChaCha8Rng, cam: &Isometry3<f64>, axis_aligned: bool) -> Vec<WorldPrim> {
        let mut out = Vec::new();
        for k in 0..rng.random_range(0..6) {
            let fwd = cam.rotation * Vector3::z();
            let dist = rng.random_range(-0.3..2.5);
            let jitter =
                Vector3::new(rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6));
            let mut center = cam.translation.vector + fwd * dist + jitter;
            let rot = if axis_aligned || rng.random_bool(0.3) {
                Matrix3::identity()
            } else {
                *random_rotation(rng).to_rotation_matrix().matrix()
            };
            let size = |rng: &mut ChaCha8Rng| rng.random_range(0.005..0.8f32);
            let shape = match rng.random_range(0..4) {
                0 | 1 => {
                    let h = Vector3::new(size(rng), size(rng), size(rng));
                    if axis_aligned && k == 0 {
                        // Camera exactly on a face plane of the box.
                        center.x = cam.translation.vector.x - h.x as f64;
                    }
                    PrimShape::Box(h)
                }
                2 => PrimShape::Cylinder(size(rng), size(rng)),
                _ => PrimShape::Sphere(size(rng)),
            };
            let color = [rng.random(), rng.random(), rng.random()];
            out.push(WorldPrim { shape, rot, center, id: rng.random_range(1..40), color, alt_color: color });
        }
        out
    }

    fn random_noise(rng: &mut ChaCha8Rng, base: &NoiseParams) -> NoiseParams {
        match rng.random_range(0..4) {
            0 => NoiseParams { enabled: false, ..*base },
            1 => *base,
            _ => NoiseParams {
                enabled: true,
                depth_k: rng.random_range(0.0..0.05),
                dropout: rng.random_range(0.0..0.3),
                flying_pixel: rng.random_range(0.0..1.0),
                edge_threshold: rng.random_range(0.0..0.3),
                min_range: rng.random_range(0.0..0.6),
                max_range: rng.random_range(1.0..12.0),
            },
        }
    }

    fn assert_same(new: &Frame, old: &Frame, what: &str) {
        assert_eq!((new.width, new.height), (old.width, old.height), "{what}: size");
        let w = new.width as usize;
        let at = |i: usize| (i % w, i / w);
        if let Some(i) = (0..old.ids.len()).find(|&i| new.ids[i] != old.ids[i]) {
            panic!("{what}: ids differ at {:?}: {} vs {}", at(i), new.ids[i], old.ids[i]);
        }
        if let Some(i) = (0..old.rgb.len()).find(|&i| new.rgb[i] != old.rgb[i]) {
            panic!("{what}: rgb differs at {:?}: {} vs {}", at(i / 3), new.rgb[i], old.rgb[i]);
        }
        if let Some(i) = (0..old.depth.len()).find(|&i| new.depth[i] != old.depth[i]) {
            panic!("{what}: depth differs at {:?}: {} vs {}", at(i), new.depth[i], old.depth[i]);
        }
        assert_eq!(new, old, "{what}");
    }

    /// Every built-in scene from many camera poses (the robot's own, random
    /// ones in and outside the room, axis-aligned ones with rays parallel to
    /// faces), with extra primitives and random noise settings: the
    /// optimised renderer's frames equal the reference renderer's byte for
    /// byte. The renderers are reused across frames (stale buffers show).
    #[test]
    fn frames_match_reference_renderer() {
        let mut rng = ChaCha8Rng::seed_from_u64(0x05EE_D0FF_4A3E);
        let mut frames = 0;
        for name in builtin_scene_names() {
            for seed in [1u64, 7] {
                let Ok(sim) = Sim::builtin(name, seed) else { panic!("scene {name}") };
                let c = &sim.layout().spec.camera;
                let intr = Intrinsics { width: c.width, height: c.height, fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy };
                let base_noise = sim.noise();
                let mut new = Renderer::new(intr, seed ^ 0x005E_ED0F_D0E5, 2);
                let mut old = RefRenderer::new(intr, seed ^ 0x005E_ED0F_D0E5, 2);
                let mut portable = Renderer::new(intr, seed ^ 0x005E_ED0F_D0E5, 2);
                let (mut fa, mut fb, mut fc) = (Frame::default(), Frame::default(), Frame::default());
                let scene = scene_prims(&sim);
                let [rx, ry] = sim.layout().spec.room.size;
                let rh = sim.layout().spec.room.height;
                let robot_cam = sim.camera_pose();
                for k in 0..14 {
                    let (rot, pos): (Matrix3<f64>, Vector3<f64>) = match k {
                        0 => (*robot_cam.rotation.to_rotation_matrix().matrix(), robot_cam.translation.vector),
                        1..=4 => {
                            let (r, t) = near_view(&mut rng, &robot_cam, 0.4, 1.0, -0.6..0.3);
                            (*r.to_rotation_matrix().matrix(), t)
                        }
                        5..=8 => {
                            let t = Vector3::new(
                                rng.random_range(-0.5..0.5) * rx,
                                rng.random_range(-0.5..0.5) * ry,
                                rng.random_range(0.0..rh),
                            );
                            (*random_rotation(&mut rng).to_rotation_matrix().matrix(), t)
                        }
                        9..=11 => {
                            // Axis-aligned, some at exact coordinates.
                            let t = if k == 9 {
                                Vector3::new(0.0, 0.0, 1.0)
                            } else {
                                Vector3::new(
                                    (rng.random_range(-0.5..0.5) * rx * 8.0).round() / 8.0,
                                    (rng.random_range(-0.5..0.5) * ry * 8.0).round() / 8.0,
                                    (rng.random_range(0.0..rh) * 8.0).round() / 8.0,
                                )
                            };
                            (axis_rotation(rng.random_range(0..4)), t)
                        }
                        _ => {
                            // Outside the room, or on its boundary.
                            let t = if k == 12 {
                                Vector3::new(rx / 2.0, 0.0, 1.0)
                            } else {
                                Vector3::new(rx * rng.random_range(0.55..1.5), ry * rng.random_range(-1.0..1.0), 1.2)
                            };
                            let r = Rotation3::face_towards(&-t, &Vector3::z());
                            let optical = r * crate::camera::optical_in_link().inverse().to_rotation_matrix();
                            (if k == 12 { axis_rotation(0) } else { *optical.matrix() }, t)
                        }
                    };
                    let cam = Isometry3::from_parts(
                        Translation3::from(pos),
                        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
                    );
                    let mut world = scene.clone();
                    if k > 0 {
                        world.extend(extra_prims(&mut rng, &cam, (9..=12).contains(&k)));
                    }
                    let noise = if k == 0 { base_noise } else { random_noise(&mut rng, &base_noise) };
                    let key: u64 = rng.random();
                    new.render(&rot, &pos, &world, &noise, key, &mut fa);
                    old.render(&rot, &pos, &world, &noise, key, &mut fb);
                    assert_same(&fa, &fb, &format!("{name} seed {seed} pose {k}"));
                    // The portable copy too (`render` runs the AVX2 one
                    // where the CPU has it).
                    let view = View { cam_rot: &rot, cam_pos: &pos, world: &world, noise: &noise, frame_key: key };
                    portable.render_passes(&view, &mut fc);
                    assert_same(&fc, &fb, &format!("{name} seed {seed} pose {k}, portable"));
                    frames += 1;
                }
            }
        }
        assert!(frames > 100);
    }

    /// Frame sizes that are not whole multiples of the passes' chunks (8
    /// lanes, the shading pass's 16-tag blocks and 16-pixel colour stores),
    /// down to one pixel, from poses near the robot's view with extra
    /// primitives and random noise settings: the same bytes as the
    /// reference renderer, in both copies of the passes.
    #[test]
    fn odd_frame_sizes_match_reference_renderer() {
        let mut rng = ChaCha8Rng::seed_from_u64(0x0DD5_12E5);
        let mut frames = 0;
        for name in ["tidy-desk", "bring-me-a-drink"] {
            let Ok(sim) = Sim::builtin(name, 1) else { panic!("scene {name}") };
            let c = &sim.layout().spec.camera;
            let base_noise = sim.noise();
            let scene = scene_prims(&sim);
            let robot_cam = sim.camera_pose();
            for (width, height) in
                [(1u32, 1u32), (1, 9), (9, 1), (7, 5), (37, 23), (65, 17), (127, 3), (11, 33), (203, 150)]
            {
                // The camera's field of view at this size.
                let (sx, sy) = (f64::from(width) / f64::from(c.width), f64::from(height) / f64::from(c.height));
                let intr = Intrinsics { width, height, fx: c.fx * sx, fy: c.fy * sy, cx: c.cx * sx, cy: c.cy * sy };
                let mut new = Renderer::new(intr, 0x0DD, 2);
                let mut old = RefRenderer::new(intr, 0x0DD, 2);
                let mut portable = Renderer::new(intr, 0x0DD, 2);
                let (mut fa, mut fb, mut fc) = (Frame::default(), Frame::default(), Frame::default());
                for k in 0..6 {
                    let (r, pos) = near_view(&mut rng, &robot_cam, 0.3, 0.5, -0.3..0.2);
                    let rot = *r.to_rotation_matrix().matrix();
                    let mut world = scene.clone();
                    if k > 0 {
                        world.extend(extra_prims(&mut rng, &Isometry3::from_parts(Translation3::from(pos), r), false));
                    }
                    let noise = if k == 0 { base_noise } else { random_noise(&mut rng, &base_noise) };
                    let key: u64 = rng.random();
                    new.render(&rot, &pos, &world, &noise, key, &mut fa);
                    old.render(&rot, &pos, &world, &noise, key, &mut fb);
                    let what = format!("{name} {width}x{height} pose {k}");
                    assert_same(&fa, &fb, &what);
                    let view = View { cam_rot: &rot, cam_pos: &pos, world: &world, noise: &noise, frame_key: key };
                    portable.render_passes(&view, &mut fc);
                    assert_same(&fc, &fb, &format!("{what}, portable"));
                    frames += 1;
                }
            }
        }
        assert!(frames > 90);
    }

    /// `Sim::render`'s per-id pixel counts (counted by runs) against a
    /// plain count of the frame's ids.
    #[test]
    fn sim_pixel_counts_match_ids() {
        for name in builtin_scene_names() {
            let Ok(mut sim) = Sim::builtin(name, 3) else { panic!("scene {name}") };
            for k in 0..3 {
                if k > 0 {
                    let _ = sim.step(&crate::robot::BodyCommand::stand(), 0.2);
                }
                let ids = sim.render().ids.clone();
                let mut want = vec![0u32; sim.pixel_counts.len()];
                for id in ids {
                    if let Some(c) = want.get_mut(id as usize) {
                        *c += 1;
                    }
                }
                assert_eq!(sim.pixel_counts, want, "{name} frame {k}");
            }
        }
    }

    /// The vectorisable conversion against the cast, on a spread of bit
    /// patterns (every one was checked once, offline) and the edges.
    #[test]
    fn trunc_u16_is_the_cast() {
        let specials =
            [1.0, 1.5, 2.5, 65534.5, 65535.0, 4095.999, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0];
        let spread = (0..u32::MAX / 4093).map(|i| f32::from_bits(i * 4093));
        for x in spread.chain(specials) {
            let y = x.clamp(1.0, 65535.0);
            assert_eq!(trunc_u16(y), y as u16, "{x:e}");
        }
    }

    /// The branch-free hit tests against the reference's, on random and
    /// degenerate rays (zero components, origins on face planes).
    #[test]
    fn hit_tests_match_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let pick = |rng: &mut ChaCha8Rng, h: f32| -> f32 {
            match rng.random_range(0..8) {
                0 => 0.0,
                1 => h,
                2 => -h,
                3 => -0.0,
                _ => rng.random_range(-2.0..2.0),
            }
        };
        for _ in 0..200_000 {
            let h =
                Vector3::new(rng.random_range(0.01..1.0f32), rng.random_range(0.01..1.0), rng.random_range(0.01..1.0));
            let o = Vector3::new(pick(&mut rng, h.x), pick(&mut rng, h.y), pick(&mut rng, h.z));
            let d = [pick(&mut rng, 1.0), pick(&mut rng, 0.5), pick(&mut rng, 1.0)];
            let dv = Vector3::from(d);
            let lo = [-h.x - o.x, -h.y - o.y, -h.z - o.z];
            let hi = [h.x - o.x, h.y - o.y, h.z - o.z];
            let same = |new: (f32, u32), old: (f32, u8), what: &str| {
                assert_eq!(new.0.to_bits(), old.0.to_bits(), "{what} t: o {o:?} d {d:?} h {h:?}");
                if new.0.is_finite() {
                    let old_face = if old.1 == reference::CURVED { CURVED } else { u32::from(old.1) };
                    assert_eq!(new.1, old_face, "{what} face: o {o:?} d {d:?} h {h:?}");
                }
            };
            same(hit_box(&lo, &hi, d), reference::intersect_box(&h, &o, &dv), "box");
            same(hit_room(&lo, &hi, d), reference::intersect_room(&h, &o, &dv), "room");
            if lo.iter().all(|&l| l < 0.0) && hi.iter().all(|&h| h > 0.0) {
                same(hit_room_inside(&lo, &hi, d), reference::intersect_room(&h, &o, &dv), "room inside");
            }
            let r = h.x;
            let old = reference::intersect(&PrimShape::Sphere(r), &o, &dv);
            same(hit_sphere(&o, o.dot(&o) - r * r, d), old, "sphere");
            let cyl = Cyl {
                c: o.x * o.x + o.y * o.y - r * r,
                rr: r * r,
                hh: h.z,
                cap_dz: (if o.z > 0.0 { h.z } else { -h.z }) - o.z,
            };
            same(hit_cylinder(&o, &cyl, d), reference::intersect_cylinder(r, h.z, &o, &dv), "cylinder");
        }
    }
}
