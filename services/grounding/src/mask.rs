//! Binary masks: a bitmap over the mask's bounding box, with the COCO-style
//! uncompressed RLE of the wire (`RleMask`: row-major runs alternating 0 and
//! 1, starting with 0), square erosion and dilation.
//!
//! Everything is proportional to the bounding box, never to the image, so a
//! small object in a large frame stays cheap.

use cybo_proto::v1::RleMask;

/// A binary mask of a `width`×`height` image, stored over its bounding box.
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
        self.bits.iter().filter(|&&b| b != 0).count()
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
    pub fn eroded(&self, r: u32) -> Mask {
        if r == 0 || self.bits.is_empty() {
            return self.clone();
        }
        let (bw, bh, r) = (self.bw as usize, self.bh as usize, r as usize);
        let win = 2 * r + 1;
        let mut horiz = vec![0u8; bw * bh];
        for v in 0..bh {
            let row = &self.bits[v * bw..][..bw];
            let out = &mut horiz[v * bw..][..bw];
            // run length of ones ending at u, and starting at u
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
        Self { bits, ..self.clone() }.tightened()
    }

    /// Dilation by a (2r+1)×(2r+1) square, clipped to the image.
    pub fn dilated(&self, r: u32) -> Mask {
        if r == 0 || self.bits.is_empty() {
            return self.clone();
        }
        let u0 = self.u0.saturating_sub(r);
        let v0 = self.v0.saturating_sub(r);
        let u1 = (self.u0 + self.bw + r).min(self.width);
        let v1 = (self.v0 + self.bh + r).min(self.height);
        let (bw, bh) = ((u1 - u0) as usize, (v1 - v0) as usize);
        let ri = r as i64;
        let mut horiz = vec![0u8; bw * bh];
        for v in 0..bh {
            let gv = v0 + v as u32;
            for u in 0..bw {
                let gu = (u0 + u as u32) as i64;
                let any = (-ri..=ri).any(|d| gu + d >= 0 && self.get((gu + d) as u32, gv));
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
        Self { width: self.width, height: self.height, u0, v0, bw: bw as u32, bh: bh as u32, bits }.tightened()
    }

    /// Flips each pixel on the mask's boundary (inside or just outside) with
    /// probability given by `flip(u, v)`.
    pub fn jittered_boundary(&self, mut flip: impl FnMut() -> bool) -> Mask {
        let grown = self.dilated(1);
        let (u0, v0, u1, v1) = grown.bbox().unwrap_or((0, 0, 0, 0));
        let boundary = |u: u32, v: u32| {
            let here = self.get(u, v);
            [(0i64, -1i64), (0, 1), (-1, 0), (1, 0)].iter().any(|&(du, dv)| {
                let (nu, nv) = (u as i64 + du, v as i64 + dv);
                let inside = nu >= 0 && nv >= 0 && self.get(nu as u32, nv as u32);
                inside != here
            })
        };
        Mask::from_fn(self.width, self.height, (u0, v0, u1, v1), |u, v| {
            let here = self.get(u, v);
            if boundary(u, v) && flip() { !here } else { here }
        })
    }

    /// Shrinks the bounding box to the ones.
    fn tightened(self) -> Mask {
        let (bw, bh) = (self.bw as usize, self.bh as usize);
        let (mut umin, mut vmin, mut umax, mut vmax) = (usize::MAX, usize::MAX, 0, 0);
        for v in 0..bh {
            for u in 0..bw {
                if self.bits[v * bw + u] != 0 {
                    umin = umin.min(u);
                    umax = umax.max(u);
                    vmin = vmin.min(v);
                    vmax = vmax.max(v);
                }
            }
        }
        if umin == usize::MAX {
            return Mask::empty(self.width, self.height);
        }
        if umin == 0 && vmin == 0 && umax + 1 == bw && vmax + 1 == bh {
            return self;
        }
        let (nw, nh) = (umax - umin + 1, vmax - vmin + 1);
        let mut bits = vec![0u8; nw * nh];
        for v in 0..nh {
            bits[v * nw..][..nw].copy_from_slice(&self.bits[(v + vmin) * bw + umin..][..nw]);
        }
        Mask {
            width: self.width,
            height: self.height,
            u0: self.u0 + umin as u32,
            v0: self.v0 + vmin as u32,
            bw: nw as u32,
            bh: nh as u32,
            bits,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
