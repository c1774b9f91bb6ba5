//! Pictures for people: RGB | colour-mapped depth | instance ids, side by side, as PNG.

use std::io::BufWriter;
use std::path::Path;

use crate::error::SimError;
use crate::render::Frame;

/// Colour of an instance id (0 black; others a fixed hash colour).
pub fn id_color(id: u16) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    let mut x = (id as u32).wrapping_mul(0x9E37_79B1);
    x ^= x >> 15;
    x = x.wrapping_mul(0x85EB_CA6B);
    x ^= x >> 13;
    [(x & 0xFF) as u8 | 0x30, ((x >> 8) & 0xFF) as u8 | 0x30, ((x >> 16) & 0xFF) as u8 | 0x30]
}

/// Colour of a depth value in [lo, hi] mm: a blue → green → yellow → red ramp;
/// 0 (invalid) is black.
pub fn depth_color(d: u16, lo: u16, hi: u16) -> [u8; 3] {
    if d == 0 {
        return [0, 0, 0];
    }
    let t = if hi > lo { ((d.clamp(lo, hi) - lo) as f32) / ((hi - lo) as f32) } else { 0.0 };
    let seg = |a: [f32; 3], b: [f32; 3], s: f32| -> [u8; 3] {
        [(a[0] + (b[0] - a[0]) * s) as u8, (a[1] + (b[1] - a[1]) * s) as u8, (a[2] + (b[2] - a[2]) * s) as u8]
    };
    let stops = [[40.0, 40.0, 200.0], [30.0, 200.0, 80.0], [240.0, 220.0, 40.0], [220.0, 40.0, 30.0]];
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    seg(stops[i], stops[i + 1], x - i as f32)
}

/// Compose RGB | depth | ids into one RGB image three frames wide.
/// Returns (width, height, pixels).
pub fn compose_side_by_side(frame: &Frame) -> (u32, u32, Vec<u8>) {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let mut out = vec![0u8; w * 3 * h * 3];
    let valid = frame.depth.iter().copied().filter(|d| *d > 0);
    let (lo, hi) = valid.fold((u16::MAX, 0u16), |(a, b), d| (a.min(d), b.max(d)));
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let row = v * w * 3;
            let put = |out: &mut Vec<u8>, panel: usize, c: [u8; 3]| {
                let o = (row + panel * w + u) * 3;
                if let Some(s) = out.get_mut(o..o + 3) {
                    s.copy_from_slice(&c);
                }
            };
            let rgb = [
                frame.rgb.get(i * 3).copied().unwrap_or(0),
                frame.rgb.get(i * 3 + 1).copied().unwrap_or(0),
                frame.rgb.get(i * 3 + 2).copied().unwrap_or(0),
            ];
            put(&mut out, 0, rgb);
            put(&mut out, 1, depth_color(frame.depth.get(i).copied().unwrap_or(0), lo, hi));
            put(&mut out, 2, id_color(frame.ids.get(i).copied().unwrap_or(0)));
        }
    }
    ((w * 3) as u32, h as u32, out)
}

/// Write an 8-bit RGB image as PNG.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), SimError> {
    let io = |e: &dyn std::fmt::Display| SimError::Io { path: path.display().to_string(), message: e.to_string() };
    if rgb.len() != width as usize * height as usize * 3 {
        return Err(io(&"pixel buffer does not match width × height × 3"));
    }
    let file = std::fs::File::create(path).map_err(|e| io(&e))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(|e| io(&e))?;
    wr.write_image_data(rgb).map_err(|e| io(&e))?;
    wr.finish().map_err(|e| io(&e))
}

/// RGB | depth | ids of `frame`, side by side, written to `path` as PNG
/// (what `cybo sim show` calls).
pub fn write_frame_png(frame: &Frame, path: &Path) -> Result<(), SimError> {
    let (w, h, px) = compose_side_by_side(frame);
    write_png(path, w, h, &px)
}
