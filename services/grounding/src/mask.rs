//! Binary masks: a bitmap over the mask's bounding box, with the COCO-style
//! uncompressed RLE of the wire (`RleMask`: row-major runs alternating 0 and
//! 1, starting with 0), square erosion and dilation.
//!
//! Everything is proportional to the bounding box, never to the image, so a
//! small object in a large frame stays cheap.

use cybo_proto::v1::RleMask;

/// A binary mask of a `width`×`height` image, stored over its bounding box
/// (tight: every constructor shrinks it to the ones).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    width: u32,
    height: u32,
    /// Bounding box origin (pixels).
    u0: u32,
    v0: u32,
    /// Bounding box size (pixels); 0×0 for an empty mask.
    bw: u32,
    bh: u32,
    /// Row-major over the bounding box, 1 = in the mask.
    bits: Vec<u8>,
}

/// Why an RLE mask does not decode.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RleError {
    /// Width or height is zero.
    #[error("mask size {0}x{1} is empty")]
    Empty(u32, u32),
    /// The mask size differs from the image's.
    #[error("mask is {0}x{1} but the image is {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
    /// The runs do not add up to width × height.
    #[error("runs add up to {0} pixels, expected {1}")]
    Length(u64, u64),
}

impl Mask {
    /// An empty mask of a `width`×`height` image.
    pub fn empty(width: u32, height: u32) -> Self {
        Self { width, height, u0: 0, v0: 0, bw: 0, bh: 0, bits: Vec::new() }
    }

    /// The mask of pixels in the box `[u0, u1) × [v0, v1)` (clipped to the
    /// image) for which `inside(u, v)` holds.
    pub fn from_fn(
        width: u32,
        height: u32,
        (u0, v0, u1, v1): (u32, u32, u32, u32),
        mut inside: impl FnMut(u32, u32) -> bool,
    ) -> Self {
        let (u1, v1) = (u1.min(width), v1.min(height));
        if u0 >= u1 || v0 >= v1 {
            return Self::empty(width, height);
        }
        let (bw, bh) = (u1 - u0, v1 - v0);
        let mut bits = vec![0u8; (bw as usize) * (bh as usize)];
        for v in 0..bh {
            let row = (v as usize) * (bw as usize);
            for u in 0..bw {
                bits[row + u as usize] = u8::from(inside(u0 + u, v0 + v));
            }
        }
        Self { width, height, u0, v0, bw, bh, bits }.tightened()
    }

    /// Image width (pixels).
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height (pixels).
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The bounding box `(u0, v0, u1, v1)`, end exclusive; `None` when empty.
    pub fn bbox(&self) -> Option<(u32, u32, u32, u32)> {
        (self.bw > 0 && self.bh > 0).then_some((self.u0, self.v0, self.u0 + self.bw, self.v0 + self.bh))
    }

    /// The box as the wire's pixel `xyxy` (inclusive of the last pixel's far edge).
    pub fn box_xyxy(&self) -> cybo_proto::v1::BoxXyxy {
        let (u0, v0, u1, v1) = self.bbox().unwrap_or((0, 0, 0, 0));
        cybo_proto::v1::BoxXyxy { x0: f64::from(u0), y0: f64::from(v0), x1: f64::from(u1), y1: f64::from(v1) }
    }

    /// Whether pixel `(u, v)` is in the mask.
    pub fn get(&self, u: u32, v: u32) -> bool {
        if u < self.u0 || v < self.v0 || u >= self.u0 + self.bw || v >= self.v0 + self.bh {
            return false;
        }
        self.bits[((v - self.v0) as usize) * (self.bw as usize) + (u - self.u0) as usize] != 0
    }

    /// Number of pixels in the mask.
    pub fn area(&self) -> usize {
        // per chunk in bytes, which vectorises
        self.bits.chunks(255).map(|c| usize::from(c.iter().map(|&b| u8::from(b != 0)).sum::<u8>())).sum()
    }

    /// The bounding-box bitmap: `(u0, v0, bw, bh, bits)`.
    pub fn raw(&self) -> (u32, u32, u32, u32, &[u8]) {
        (self.u0, self.v0, self.bw, self.bh, &self.bits)
    }

    /// Calls `f(u, v)` for every pixel of the mask, row-major.
    pub fn for_each(&self, mut f: impl FnMut(u32, u32)) {
        for v in 0..self.bh {
            let row = &self.bits[(v as usize) * (self.bw as usize)..][..self.bw as usize];
            for (u, &b) in row.iter().enumerate() {
                if b != 0 {
                    f(self.u0 + u as u32, self.v0 + v);
                }
            }
        }
    }

    /// Intersection-over-union with another mask of the same image.
    pub fn iou(&self, other: &Mask) -> f64 {
        let mut inter = 0usize;
        self.for_each(|u, v| inter += usize::from(other.get(u, v)));
        let union = self.area() + other.area() - inter;
        if union == 0 { 0.0 } else { inter as f64 / union as f64 }
    }

    /// Decodes the wire's RLE; `expect` is the image size it must have.
    pub fn from_rle(rle: &RleMask, expect: Option<(u32, u32)>) -> Result<Self, RleError> {
        let (w, h) = (rle.width, rle.height);
        if w == 0 || h == 0 {
            return Err(RleError::Empty(w, h));
        }
        if let Some((ew, eh)) = expect
            && (ew, eh) != (w, h)
        {
            return Err(RleError::SizeMismatch(w, h, ew, eh));
        }
        let total = u64::from(w) * u64::from(h);
        let sum: u64 = rle.counts.iter().map(|&c| u64::from(c)).sum();
        if sum != total {
            return Err(RleError::Length(sum, total));
        }
        // First pass: the bounding box of the ones.
        let (wu, mut pos) = (u64::from(w), 0u64);
        let (mut umin, mut vmin, mut umax, mut vmax) = (u64::MAX, u64::MAX, 0u64, 0u64);
        for (i, &c) in rle.counts.iter().enumerate() {
            let c = u64::from(c);
            if i % 2 == 1 && c > 0 {
                let (s, e) = (pos, pos + c - 1);
                let (vs, ve) = (s / wu, e / wu);
                vmin = vmin.min(vs);
                vmax = vmax.max(ve);
                if vs == ve {
                    umin = umin.min(s % wu);
                    umax = umax.max(e % wu);
                } else {
                    umin = 0;
                    umax = wu - 1;
                }
            }
            pos += c;
        }
        if umin == u64::MAX {
            return Ok(Self::empty(w, h));
        }
        let (u0, v0) = (umin as u32, vmin as u32);
        let (bw, bh) = ((umax - umin + 1) as u32, (vmax - vmin + 1) as u32);
        let mut bits = vec![0u8; (bw as usize) * (bh as usize)];
        pos = 0;
        for (i, &c) in rle.counts.iter().enumerate() {
            let c = u64::from(c);
            if i % 2 == 1 {
                for p in pos..pos + c {
                    let (u, v) = ((p % wu) as u32, (p / wu) as u32);
                    if u >= u0 && u < u0 + bw {
                        bits[((v - v0) as usize) * (bw as usize) + (u - u0) as usize] = 1;
                    }
                }
            }
            pos += c;
        }
        Ok(Self { width: w, height: h, u0, v0, bw, bh, bits })
    }

    /// Encodes the mask as the wire's RLE.
    pub fn to_rle(&self) -> RleMask {
        let total = u64::from(self.width) * u64::from(self.height);
        let mut counts: Vec<u32> = Vec::new();
        let mut cursor = 0u64;
        let push_run = |start: u64, len: u64, counts: &mut Vec<u32>, cursor: &mut u64| {
            let zeros = start - *cursor;
            if zeros == 0 && counts.len().is_multiple_of(2) && !counts.is_empty() {
                // Continues the previous ones-run (it ended at a row end).
                if let Some(last) = counts.last_mut() {
                    *last += len as u32;
                }
            } else {
                counts.push(zeros as u32);
                counts.push(len as u32);
            }
            *cursor = start + len;
        };
        for v in 0..self.bh {
            let row = &self.bits[(v as usize) * (self.bw as usize)..][..self.bw as usize];
            let base = u64::from(self.v0 + v) * u64::from(self.width) + u64::from(self.u0);
            let mut u = 0usize;
            while u < row.len() {
                if row[u] == 0 {
                    u += 1;
                    continue;
                }
                let s = u;
                while u < row.len() && row[u] != 0 {
                    u += 1;
                }
                push_run(base + s as u64, (u - s) as u64, &mut counts, &mut cursor);
            }
        }
        if cursor < total || counts.is_empty() {
            if counts.len().is_multiple_of(2) {
                counts.push((total - cursor) as u32);
            } else if let Some(last) = counts.last_mut() {
                *last += (total - cursor) as u32;
            }
        }
        RleMask { width: self.width, height: self.height, counts }
    }

    /// Erosion by a (2r+1)×(2r+1) square: a pixel stays when its whole
    /// window is in the mask (outside the image counts as outside the mask).
    /// Separable: the horizontal pass keeps the middle of every run of at
    /// least 2r+1 ones, the vertical one ANDs 2r+1 rows.
    pub fn eroded(&self, r: u32) -> Mask {
        let mut out = Mask::empty(self.width, self.height);
        self.erode_into(r, &mut Vec::new(), &mut out);
        out
    }

    /// [`Mask::eroded`] written into `out`, reusing its buffer and `horiz`
    /// (scratch of the horizontal pass): no allocation once they are big
    /// enough.
    pub fn erode_into(&self, r: u32, horiz: &mut Vec<u8>, out: &mut Mask) {
        (out.width, out.height) = (self.width, self.height);
        out.bits.clear();
        if r == 0 || self.bits.is_empty() {
            (out.u0, out.v0, out.bw, out.bh) = (self.u0, self.v0, self.bw, self.bh);
            out.bits.extend_from_slice(&self.bits);
            return;
        }
        let (bw, bh, r) = (self.bw as usize, self.bh as usize, r as usize);
        let win = 2 * r + 1;
        if bw < win || bh < win {
            (out.u0, out.v0, out.bw, out.bh) = (0, 0, 0, 0);
            return;
        }
        horiz.clear();
        horiz.resize(bw * bh, 0);
        for (row, o) in self.bits.chunks_exact(bw).zip(horiz.chunks_exact_mut(bw)) {
            for_each_run(row, |s, e| {
                if e - s >= win {
                    o[s + r..e - r].fill(1);
                }
            });
        }
        // rows r..bh − r (the others are empty), each the AND of its window
        for c in r..bh - r {
            let at = out.bits.len();
            out.bits.extend_from_slice(&horiz[(c - r) * bw..][..bw]);
            let o = &mut out.bits[at..];
            for k in c - r + 1..=c + r {
                for (o, &x) in o.iter_mut().zip(&horiz[k * bw..][..bw]) {
                    *o &= x;
                }
            }
        }
        (out.u0, out.v0, out.bw, out.bh) = (self.u0, self.v0 + r as u32, self.bw, (bh - 2 * r) as u32);
        out.tighten();
    }

    /// Dilation by a (2r+1)×(2r+1) square, clipped to the image. Separable:
    /// every run of ones widens by r each side, then every row is ORed into
    /// the 2r+1 rows around it.
    pub fn dilated(&self, r: u32) -> Mask {
        if r == 0 || self.bits.is_empty() {
            return self.clone();
        }
        let u0 = self.u0.saturating_sub(r);
        let v0 = self.v0.saturating_sub(r);
        let u1 = (self.u0 + self.bw + r).min(self.width);
        let v1 = (self.v0 + self.bh + r).min(self.height);
        let (bw, bh) = ((u1 - u0) as usize, (v1 - v0) as usize);
        let (sw, r) = (self.bw as usize, r as usize);
        // the source box's offset in the dilated one
        let (du, dv) = ((self.u0 - u0) as usize, (self.v0 - v0) as usize);
        let mut horiz = vec![0u8; bw];
        let mut bits = vec![0u8; bw * bh];
        for (sv, row) in self.bits.chunks_exact(sw).enumerate() {
            horiz.fill(0);
            let mut any = false;
            for_each_run(row, |s, e| {
                horiz[(s + du).saturating_sub(r)..(e + du + r).min(bw)].fill(1);
                any = true;
            });
            if !any {
                continue;
            }
            let v = sv + dv;
            for out in bits[v.saturating_sub(r) * bw..(v + r + 1).min(bh) * bw].chunks_exact_mut(bw) {
                for (o, &x) in out.iter_mut().zip(&horiz) {
                    *o |= x;
                }
            }
        }
        Self { width: self.width, height: self.height, u0, v0, bw: bw as u32, bh: bh as u32, bits }.tightened()
    }

    /// Flips each pixel on the mask's boundary (inside or just outside) when
    /// `flip()` says so: a pixel is on the boundary when one of its 4
    /// neighbours differs from it; `flip` is called once per boundary pixel,
    /// row-major over the box grown by one pixel (a random `flip` with
    /// probability p flips each with probability p).
    pub fn jittered_boundary(&self, mut flip: impl FnMut() -> bool) -> Mask {
        if self.bits.is_empty() {
            return Mask::empty(self.width, self.height);
        }
        // The box grown by one pixel, clipped to the image: the box of
        // `self.dilated(1)`, as the box is tight (every constructor tightens).
        let u0 = self.u0.saturating_sub(1);
        let v0 = self.v0.saturating_sub(1);
        let u1 = (self.u0 + self.bw + 1).min(self.width);
        let v1 = (self.v0 + self.bh + 1).min(self.height);
        let (bw, bh) = ((u1 - u0) as usize, (v1 - v0) as usize);
        // the bits (0 or 1) with a 2-pixel frame of zeros: every neighbour
        // of the grown box is inside it
        let (sw, sh) = (self.bw as usize, self.bh as usize);
        let pw = sw + 4;
        let mut pad = vec![0u8; pw * (sh + 4)];
        for (row, out) in self.bits.chunks_exact(sw).zip(pad[2 * pw..].chunks_exact_mut(pw)) {
            for (o, &b) in out[2..].iter_mut().zip(row) {
                *o = u8::from(b != 0);
            }
        }
        // the grown box's origin in the padded frame
        let (ox, oy) = ((u0 + 2 - self.u0) as usize, (v0 + 2 - self.v0) as usize);
        let mut bits = vec![0u8; bw * bh];
        let mut edge = vec![0u8; bw];
        for (y, out) in bits.chunks_exact_mut(bw).enumerate() {
            let at = (oy + y) * pw + ox;
            let here = &pad[at..][..bw];
            let (left, right) = (&pad[at - 1..][..bw], &pad[at + 1..][..bw]);
            let (up, down) = (&pad[at - pw..][..bw], &pad[at + pw..][..bw]);
            let sides = left.iter().zip(right).zip(up.iter().zip(down));
            for ((e, &c), ((&l, &r), (&a, &b))) in edge.iter_mut().zip(here).zip(sides) {
                *e = (c ^ l) | (c ^ r) | (c ^ a) | (c ^ b);
            }
            out.copy_from_slice(here);
            let mut u = 0;
            while let Some(i) = first_nonzero(&edge[u..]) {
                u += i;
                if flip() {
                    out[u] ^= 1;
                }
                u += 1;
            }
        }
        Self { width: self.width, height: self.height, u0, v0, bw: bw as u32, bh: bh as u32, bits }.tightened()
    }

    /// The mask of the box `[u0, u1) × [v0, v1)` (clipped to the image)
    /// whose rows `fill(u0, v, row)` writes: `row` (the box's width, zeros
    /// when called) gets 1 where pixel `(u0 + i, v)` is in the mask.
    pub(crate) fn from_rows(
        width: u32,
        height: u32,
        (u0, v0, u1, v1): (u32, u32, u32, u32),
        mut fill: impl FnMut(u32, u32, &mut [u8]),
    ) -> Self {
        let (u1, v1) = (u1.min(width), v1.min(height));
        if u0 >= u1 || v0 >= v1 {
            return Self::empty(width, height);
        }
        let (bw, bh) = (u1 - u0, v1 - v0);
        let mut bits = vec![0u8; (bw as usize) * (bh as usize)];
        for (v, row) in (v0..v1).zip(bits.chunks_exact_mut(bw as usize)) {
            fill(u0, v, row);
        }
        Self { width, height, u0, v0, bw, bh, bits }.tightened()
    }

    /// Shrinks the bounding box to the ones.
    fn tightened(mut self) -> Mask {
        self.tighten();
        self
    }

    /// Shrinks the bounding box to the ones, in place (the rows are moved
    /// to the front of the buffer).
    fn tighten(&mut self) {
        let (bw, bh) = (self.bw as usize, self.bh as usize);
        let empty = |m: &mut Mask| {
            (m.u0, m.v0, m.bw, m.bh) = (0, 0, 0, 0);
            m.bits.clear();
        };
        if bw == 0 || bh == 0 {
            return empty(self);
        }
        let rows = || self.bits.chunks_exact(bw);
        let Some(vmin) = rows().position(|row| first_nonzero(row).is_some()) else {
            return empty(self);
        };
        let vmax = bh - 1 - rows().rev().position(|row| first_nonzero(row).is_some()).unwrap_or(0);
        // umin: the first one so far; uend: one past the last one so far.
        // Each row only needs looking at left of umin and from uend on.
        let (mut umin, mut uend) = (bw, 0usize);
        for row in rows().skip(vmin).take(vmax + 1 - vmin) {
            if let Some(i) = first_nonzero(&row[..umin]) {
                umin = i;
            }
            if let Some(i) = last_nonzero(&row[uend..]) {
                uend += i + 1;
            }
            if umin == 0 && uend == bw {
                break;
            }
        }
        let umax = uend - 1;
        if umin == 0 && vmin == 0 && umax + 1 == bw && vmax + 1 == bh {
            return;
        }
        let (nw, nh) = (umax - umin + 1, vmax - vmin + 1);
        // row v moves from (v + vmin)·bw + umin to v·nw, never past where it was
        for v in 0..nh {
            let from = (v + vmin) * bw + umin;
            self.bits.copy_within(from..from + nw, v * nw);
        }
        self.bits.truncate(nw * nh);
        self.u0 += umin as u32;
        self.v0 += vmin as u32;
        self.bw = nw as u32;
        self.bh = nh as u32;
    }
}

/// Bytes looked at together by the scans below (a vector's worth or two).
const CHUNK: usize = 32;

/// Index of the first non-zero byte.
pub(crate) fn first_nonzero(row: &[u8]) -> Option<usize> {
    let mut base = 0;
    for chunk in row.chunks(CHUNK) {
        if chunk.iter().fold(0u8, |a, &b| a | b) != 0 {
            return chunk.iter().position(|&b| b != 0).map(|i| base + i);
        }
        base += chunk.len();
    }
    None
}

/// Index of the last non-zero byte.
fn last_nonzero(row: &[u8]) -> Option<usize> {
    let mut end = row.len();
    for chunk in row.rchunks(CHUNK) {
        end -= chunk.len();
        if chunk.iter().fold(0u8, |a, &b| a | b) != 0 {
            return chunk.iter().rposition(|&b| b != 0).map(|i| end + i);
        }
    }
    None
}

/// Index of the first zero byte.
fn first_zero(row: &[u8]) -> Option<usize> {
    let mut base = 0;
    for chunk in row.chunks(CHUNK) {
        if chunk.iter().fold(u8::MAX, |a, &b| a.min(b)) == 0 {
            return chunk.iter().position(|&b| b == 0).map(|i| base + i);
        }
        base += chunk.len();
    }
    None
}

/// Calls `f(s, e)` for every maximal run `[s, e)` of non-zero bytes, left to right.
fn for_each_run(row: &[u8], mut f: impl FnMut(usize, usize)) {
    let mut u = 0;
    while let Some(i) = first_nonzero(&row[u..]) {
        let s = u + i;
        let e = first_zero(&row[s..]).map_or(row.len(), |j| s + j);
        f(s, e);
        u = e;
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The implementations before the run- and row-based ones, kept to
    /// check that those give identical masks.
    pub(crate) mod reference {
        use super::Mask;

        pub(crate) fn from_fn(
            width: u32,
            height: u32,
            (u0, v0, u1, v1): (u32, u32, u32, u32),
            mut inside: impl FnMut(u32, u32) -> bool,
        ) -> Mask {
            let (u1, v1) = (u1.min(width), v1.min(height));
            if u0 >= u1 || v0 >= v1 {
                return Mask::empty(width, height);
            }
            let (bw, bh) = (u1 - u0, v1 - v0);
            let mut bits = vec![0u8; (bw as usize) * (bh as usize)];
            for v in 0..bh {
                let row = (v as usize) * (bw as usize);
                for u in 0..bw {
                    bits[row + u as usize] = u8::from(inside(u0 + u, v0 + v));
                }
            }
            tightened(Mask { width, height, u0, v0, bw, bh, bits })
        }

        pub(crate) fn eroded(m: &Mask, r: u32) -> Mask {
            if r == 0 || m.bits.is_empty() {
                return m.clone();
            }
            let (bw, bh, r) = (m.bw as usize, m.bh as usize, r as usize);
            let win = 2 * r + 1;
            let mut horiz = vec![0u8; bw * bh];
            for v in 0..bh {
                let row = &m.bits[v * bw..][..bw];
                let out = &mut horiz[v * bw..][..bw];
                let mut run = 0usize;
                let mut left = vec![0usize; bw];
                for u in 0..bw {
                    run = if row[u] != 0 { run + 1 } else { 0 };
                    left[u] = run;
                }
                for u in r..bw.saturating_sub(r) {
                    out[u] = u8::from(left[u + r] >= win);
                }
            }
            let mut bits = vec![0u8; bw * bh];
            for u in 0..bw {
                let mut run = 0usize;
                for v in 0..bh {
                    run = if horiz[v * bw + u] != 0 { run + 1 } else { 0 };
                    if run >= win && v >= 2 * r {
                        bits[(v - r) * bw + u] = 1;
                    }
                }
            }
            tightened(Mask { bits, ..m.clone() })
        }

        pub(crate) fn dilated(m: &Mask, r: u32) -> Mask {
            if r == 0 || m.bits.is_empty() {
                return m.clone();
            }
            let u0 = m.u0.saturating_sub(r);
            let v0 = m.v0.saturating_sub(r);
            let u1 = (m.u0 + m.bw + r).min(m.width);
            let v1 = (m.v0 + m.bh + r).min(m.height);
            let (bw, bh) = ((u1 - u0) as usize, (v1 - v0) as usize);
            let ri = r as i64;
            let mut horiz = vec![0u8; bw * bh];
            for v in 0..bh {
                let gv = v0 + v as u32;
                for u in 0..bw {
                    let gu = (u0 + u as u32) as i64;
                    let any = (-ri..=ri).any(|d| gu + d >= 0 && m.get((gu + d) as u32, gv));
                    horiz[v * bw + u] = u8::from(any);
                }
            }
            let mut bits = vec![0u8; bw * bh];
            for v in 0..bh {
                for u in 0..bw {
                    let any = (-ri..=ri).any(|d| {
                        let vv = v as i64 + d;
                        vv >= 0 && (vv as usize) < bh && horiz[vv as usize * bw + u] != 0
                    });
                    bits[v * bw + u] = u8::from(any);
                }
            }
            tightened(Mask { width: m.width, height: m.height, u0, v0, bw: bw as u32, bh: bh as u32, bits })
        }

        pub(crate) fn jittered_boundary(m: &Mask, mut flip: impl FnMut() -> bool) -> Mask {
            let grown = dilated(m, 1);
            let (u0, v0, u1, v1) = grown.bbox().unwrap_or((0, 0, 0, 0));
            let boundary = |u: u32, v: u32| {
                let here = m.get(u, v);
                [(0i64, -1i64), (0, 1), (-1, 0), (1, 0)].iter().any(|&(du, dv)| {
                    let (nu, nv) = (u as i64 + du, v as i64 + dv);
                    let inside = nu >= 0 && nv >= 0 && m.get(nu as u32, nv as u32);
                    inside != here
                })
            };
            from_fn(m.width, m.height, (u0, v0, u1, v1), |u, v| {
                let here = m.get(u, v);
                if boundary(u, v) && flip() { !here } else { here }
            })
        }

        pub(crate) fn tightened(m: Mask) -> Mask {
            let (bw, bh) = (m.bw as usize, m.bh as usize);
            let (mut umin, mut vmin, mut umax, mut vmax) = (usize::MAX, usize::MAX, 0, 0);
            for v in 0..bh {
                for u in 0..bw {
                    if m.bits[v * bw + u] != 0 {
                        umin = umin.min(u);
                        umax = umax.max(u);
                        vmin = vmin.min(v);
                        vmax = vmax.max(v);
                    }
                }
            }
            if umin == usize::MAX {
                return Mask::empty(m.width, m.height);
            }
            if umin == 0 && vmin == 0 && umax + 1 == bw && vmax + 1 == bh {
                return m;
            }
            let (nw, nh) = (umax - umin + 1, vmax - vmin + 1);
            let mut bits = vec![0u8; nw * nh];
            for v in 0..nh {
                bits[v * nw..][..nw].copy_from_slice(&m.bits[(v + vmin) * bw + umin..][..nw]);
            }
            Mask {
                width: m.width,
                height: m.height,
                u0: m.u0 + umin as u32,
                v0: m.v0 + vmin as u32,
                bw: nw as u32,
                bh: nh as u32,
                bits,
            }
        }
    }

    /// A random mask of a random image: noise, blobs, boxes, lines, holes,
    /// often touching the border; sometimes empty or full.
    pub(crate) fn random_mask(rng: &mut ChaCha8Rng) -> Mask {
        let (w, h) = (rng.random_range(1..48u32), rng.random_range(1..40u32));
        random_mask_of(rng, w, h)
    }

    pub(crate) fn random_mask_of(rng: &mut ChaCha8Rng, w: u32, h: u32) -> Mask {
        let kind = rng.random_range(0..6u32);
        let density: f64 = rng.random_range(0.0..1.0);
        let blobs: Vec<(f64, f64, f64, bool)> = (0..rng.random_range(1..5))
            .map(|_| {
                (
                    rng.random_range(-3.0..f64::from(w) + 3.0),
                    rng.random_range(-3.0..f64::from(h) + 3.0),
                    rng.random_range(0.5..f64::from(w.max(h))),
                    rng.random_bool(0.3),
                )
            })
            .collect();
        let b = if rng.random_bool(0.5) {
            (0, 0, w, h)
        } else {
            let (u0, v0) = (rng.random_range(0..w), rng.random_range(0..h));
            (u0, v0, rng.random_range(u0 + 1..w + 3), rng.random_range(v0 + 1..h + 3))
        };
        let mut noise = ChaCha8Rng::seed_from_u64(rng.random());
        let mut inside = |u: u32, v: u32| -> bool {
            let (x, y) = (f64::from(u), f64::from(v));
            let blob = |&(cu, cv, r, _): &(f64, f64, f64, bool)| (x - cu).powi(2) + (y - cv).powi(2) <= r * r;
            let square = |&(cu, cv, r, _): &(f64, f64, f64, bool)| (x - cu).abs() <= r && (y - cv).abs() <= r * 0.7;
            match kind {
                0 => noise.random_bool(density),
                1 => blobs.iter().any(blob),
                2 => {
                    blobs.iter().any(square) && !blobs.iter().filter(|b| b.3).any(|b| blob(&(b.0, b.1, b.2 * 0.4, b.3)))
                }
                3 => blobs.iter().any(blob) ^ noise.random_bool(density * 0.2),
                4 => (u + 2 * v).is_multiple_of(2 + (density * 6.0) as u32),
                _ => true,
            }
        };
        Mask::from_fn(w, h, b, &mut inside)
    }

    fn check_same(new: &Mask, old: &Mask, what: &str) {
        assert_eq!(new, old, "{what}");
        assert_eq!(new.bbox(), old.bbox(), "{what}");
        if let Some((u0, v0, u1, v1)) = new.bbox() {
            let (_, _, bw, bh, bits) = new.raw();
            assert_eq!((u1 - u0, v1 - v0), (bw, bh), "{what}");
            assert!(bits.iter().all(|&b| b <= 1), "{what}");
            // tight: some one on every edge of the box
            assert!((v0..v1).any(|v| new.get(u0, v)) && (v0..v1).any(|v| new.get(u1 - 1, v)), "{what}");
            assert!((u0..u1).any(|u| new.get(u, v0)) && (u0..u1).any(|u| new.get(u, v1 - 1)), "{what}");
        }
    }

    #[test]
    fn from_fn_and_from_rows_match_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..3000 {
            let (w, h) = (rng.random_range(1..48u32), rng.random_range(1..40u32));
            let b = (
                rng.random_range(0..w + 2),
                rng.random_range(0..h + 2),
                rng.random_range(0..w + 4),
                rng.random_range(0..h + 4),
            );
            let density: f64 = rng.random_range(0.0..1.0);
            let seed = rng.random();
            let pick = |seed: u64| {
                let mut noise = ChaCha8Rng::seed_from_u64(seed);
                move |_: u32, _: u32| noise.random_bool(density)
            };
            let old = reference::from_fn(w, h, b, pick(seed));
            check_same(&Mask::from_fn(w, h, b, pick(seed)), &old, &format!("from_fn case {case}"));
            let mut inside = pick(seed);
            let rows = Mask::from_rows(w, h, b, |u0, v, row| {
                for (i, o) in row.iter_mut().enumerate() {
                    *o = u8::from(inside(u0 + i as u32, v));
                }
            });
            check_same(&rows, &old, &format!("from_rows case {case}"));
        }
    }

    #[test]
    fn tightened_matches_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for case in 0..3000 {
            // an untightened box with ones anywhere in it (or none)
            let (w, h) = (rng.random_range(1..48u32), rng.random_range(1..40u32));
            let (u0, v0) = (rng.random_range(0..w), rng.random_range(0..h));
            let (bw, bh) = (rng.random_range(0..=w - u0), rng.random_range(0..=h - v0));
            let density = [0.0, 0.001, 0.01, 0.1, 0.5, 1.0][case % 6];
            let bits: Vec<u8> = (0..bw * bh).map(|_| u8::from(rng.random_bool(density))).collect();
            let m = Mask { width: w, height: h, u0, v0, bw, bh, bits };
            assert_eq!(m.clone().tightened(), reference::tightened(m), "case {case}");
        }
    }

    #[test]
    fn dilated_and_eroded_match_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        for case in 0..2000 {
            let m = random_mask(&mut rng);
            for r in 0..5 {
                check_same(&m.dilated(r), &reference::dilated(&m, r), &format!("dilated({r}) case {case}: {m:?}"));
                check_same(&m.eroded(r), &reference::eroded(&m, r), &format!("eroded({r}) case {case}: {m:?}"));
            }
            // chained, as the segmenter and the lift do
            let d = m.dilated(1);
            check_same(&d.eroded(2), &reference::eroded(&reference::dilated(&m, 1), 2), &format!("chain {case}"));
        }
    }

    #[test]
    fn jittered_boundary_matches_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        for case in 0..3000 {
            let m = random_mask(&mut rng);
            let m = match case % 3 {
                0 => m,
                1 => m.dilated(1),
                _ => m.eroded(1),
            };
            let p = [0.0, 0.15, 0.5, 1.0][case % 4];
            let seed = rng.random();
            let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(seed), ChaCha8Rng::seed_from_u64(seed));
            let (mut calls_new, mut calls_old) = (0usize, 0usize);
            let new = m.jittered_boundary(|| {
                calls_new += 1;
                a.random::<f64>() < p
            });
            let old = reference::jittered_boundary(&m, || {
                calls_old += 1;
                b.random::<f64>() < p
            });
            check_same(&new, &old, &format!("jittered case {case}: {m:?}"));
            assert_eq!(calls_new, calls_old, "flip calls, case {case}");
            // the generators are in the same state after
            assert_eq!(a.random::<u64>(), b.random::<u64>(), "case {case}");
        }
    }

    #[test]
    fn big_masks_match_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        for case in 0..12 {
            let m = random_mask_of(&mut rng, 640, 480);
            for r in 0..4 {
                check_same(&m.dilated(r), &reference::dilated(&m, r), &format!("dilated({r}) big case {case}"));
                check_same(&m.eroded(r), &reference::eroded(&m, r), &format!("eroded({r}) big case {case}"));
            }
            let seed = rng.random();
            let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(seed), ChaCha8Rng::seed_from_u64(seed));
            let new = m.jittered_boundary(|| a.random::<f64>() < 0.15);
            let old = reference::jittered_boundary(&m, || b.random::<f64>() < 0.15);
            check_same(&new, &old, &format!("jittered big case {case}"));
            assert_eq!(a.random::<u64>(), b.random::<u64>(), "big case {case}");
        }
    }

    fn disc(w: u32, h: u32, cu: f64, cv: f64, r: f64) -> Mask {
        Mask::from_fn(w, h, (0, 0, w, h), |u, v| {
            let (du, dv) = (f64::from(u) - cu, f64::from(v) - cv);
            du * du + dv * dv <= r * r
        })
    }

    #[test]
    fn rle_round_trips() -> Result<(), RleError> {
        for m in [
            disc(17, 11, 8.0, 5.0, 4.0),
            disc(17, 11, 0.0, 0.0, 30.0),
            disc(17, 11, 16.0, 10.0, 2.0),
            Mask::empty(5, 4),
            Mask::from_fn(6, 3, (0, 0, 6, 3), |u, _| u == 5 || u == 0),
        ] {
            let rle = m.to_rle();
            assert_eq!(rle.counts.iter().map(|&c| u64::from(c)).sum::<u64>(), u64::from(m.width * m.height));
            let back = Mask::from_rle(&rle, Some((m.width, m.height)))?;
            assert_eq!(back.area(), m.area());
            for v in 0..m.height {
                for u in 0..m.width {
                    assert_eq!(back.get(u, v), m.get(u, v), "({u},{v})");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn rle_rejects_bad_lengths() {
        let bad = RleMask { width: 3, height: 2, counts: vec![1, 2] };
        assert_eq!(Mask::from_rle(&bad, None), Err(RleError::Length(3, 6)));
        let ok = RleMask { width: 3, height: 2, counts: vec![1, 2, 3] };
        assert!(matches!(Mask::from_rle(&ok, Some((4, 2))), Err(RleError::SizeMismatch(..))));
    }

    #[test]
    fn erosion_and_dilation_of_a_square() {
        let sq = Mask::from_fn(20, 20, (5, 5, 15, 15), |_, _| true);
        assert_eq!(sq.area(), 100);
        let e = sq.eroded(2);
        assert_eq!(e.area(), 36);
        assert_eq!(e.bbox(), Some((7, 7, 13, 13)));
        let d = sq.dilated(1);
        assert_eq!(d.area(), 144);
        // a square touching the image edge: the edge counts as outside
        let edge = Mask::from_fn(10, 10, (0, 0, 4, 4), |_, _| true);
        assert_eq!(edge.eroded(1).area(), 4);
        assert_eq!(edge.dilated(1).area(), 25);
    }
}
