//! The camera port of the real body: the G1's head D435 is not on DDS, so the
//! `g1` backend reads RGB-D frames from a [`CameraSource`] and sends them in
//! the same `Observation` type as the simulator (RGB8, depth u16 mm aligned
//! to colour, the colour intrinsics).
//!
//! - [`ReplayCamera`]: recorded frames from a folder, in a loop;
//! - `realsense::RealsenseCamera` (cargo feature `realsense`, off by
//!   default): the D435 through librealsense2's C API.
//!
//! The replay folder holds `camera.json` (`{"width": W, "height": H, "fx":
//! .., "fy": .., "cx": .., "cy": ..}`) and, per frame `N` (six digits,
//! from 000000), `N.rgb` (W·H·3 bytes, row-major RGB8) and `N.depth`
//! (W·H little-endian u16, millimetres, 0 = invalid). [`ReplayCamera::record`]
//! writes that format.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

#[cfg(feature = "realsense")]
pub mod realsense;

/// Pinhole intrinsics of the colour stream, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

/// One aligned RGB-D frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Colour intrinsics (depth is registered to colour).
    pub intrinsics: Intrinsics,
    /// Row-major RGB8.
    pub rgb: Vec<u8>,
    /// Depth in millimetres, 0 = invalid, one per pixel.
    pub depth: Vec<u16>,
}

/// Why a camera gave no frame.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The replay folder or a file in it is unusable.
    #[error("bridge.camera_replay: {path}: {message}")]
    Replay {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The device failed.
    #[error("camera: {0}")]
    Device(String),
}

/// A source of aligned RGB-D frames.
pub trait CameraSource: Send + std::fmt::Debug {
    /// The next frame (blocking at most a frame period or so).
    fn next_frame(&mut self) -> Result<CameraFrame, CameraError>;
}

/// Recorded frames, replayed in order and then from the start again.
#[derive(Debug)]
pub struct ReplayCamera {
    dir: PathBuf,
    intrinsics: Intrinsics,
    frames: usize,
    next: usize,
}

fn replay_err(path: &Path, message: impl Into<String>) -> CameraError {
    CameraError::Replay { path: path.to_path_buf(), message: message.into() }
}

impl ReplayCamera {
    /// Opens a replay folder (checks `camera.json` and that frame 0 exists).
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, CameraError> {
        let dir = dir.into();
        let meta = dir.join("camera.json");
        let text = std::fs::read_to_string(&meta).map_err(|e| replay_err(&meta, e.to_string()))?;
        let intrinsics: Intrinsics = serde_json::from_str(&text).map_err(|e| replay_err(&meta, e.to_string()))?;
        if intrinsics.width == 0 || intrinsics.height == 0 {
            return Err(replay_err(&meta, "width and height must be positive"));
        }
        let mut frames = 0;
        while dir.join(format!("{frames:06}.rgb")).is_file() && dir.join(format!("{frames:06}.depth")).is_file() {
            frames += 1;
        }
        if frames == 0 {
            return Err(replay_err(&dir, "no frames (000000.rgb and 000000.depth)"));
        }
        Ok(ReplayCamera { dir, intrinsics, frames, next: 0 })
    }

    /// How many frames the folder holds.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether the folder holds no frames (never true for an opened replay).
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// Writes `frame` as frame `index` of a replay folder (and `camera.json`).
    pub fn record(dir: &Path, index: usize, frame: &CameraFrame) -> Result<(), CameraError> {
        std::fs::create_dir_all(dir).map_err(|e| replay_err(dir, e.to_string()))?;
        let meta = dir.join("camera.json");
        let json = serde_json::to_string(&frame.intrinsics).map_err(|e| replay_err(&meta, e.to_string()))?;
        std::fs::write(&meta, json).map_err(|e| replay_err(&meta, e.to_string()))?;
        let rgb = dir.join(format!("{index:06}.rgb"));
        std::fs::write(&rgb, &frame.rgb).map_err(|e| replay_err(&rgb, e.to_string()))?;
        let depth = dir.join(format!("{index:06}.depth"));
        let bytes: Vec<u8> = frame.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        std::fs::write(&depth, bytes).map_err(|e| replay_err(&depth, e.to_string()))
    }
}

impl CameraSource for ReplayCamera {
    fn next_frame(&mut self) -> Result<CameraFrame, CameraError> {
        let i = self.next;
        self.next = (self.next + 1) % self.frames;
        let pixels = self.intrinsics.width as usize * self.intrinsics.height as usize;
        let rgb_path = self.dir.join(format!("{i:06}.rgb"));
        let rgb = std::fs::read(&rgb_path).map_err(|e| replay_err(&rgb_path, e.to_string()))?;
        if rgb.len() != pixels * 3 {
            return Err(replay_err(&rgb_path, format!("has {} bytes, want {} (W·H·3)", rgb.len(), pixels * 3)));
        }
        let depth_path = self.dir.join(format!("{i:06}.depth"));
        let raw = std::fs::read(&depth_path).map_err(|e| replay_err(&depth_path, e.to_string()))?;
        if raw.len() != pixels * 2 {
            return Err(replay_err(&depth_path, format!("has {} bytes, want {} (W·H·2)", raw.len(), pixels * 2)));
        }
        let depth = raw.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
        Ok(CameraFrame { intrinsics: self.intrinsics, rgb, depth })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replay_round_trip_loops_and_names_bad_files() -> Result<(), CameraError> {
        let dir = std::env::temp_dir().join(format!("cybo-bridge-replay-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let k = Intrinsics { width: 4, height: 2, fx: 3.0, fy: 3.0, cx: 2.0, cy: 1.0 };
        for n in 0..2u8 {
            let f = CameraFrame { intrinsics: k, rgb: vec![n; 24], depth: vec![u16::from(n) * 1000; 8] };
            ReplayCamera::record(&dir, usize::from(n), &f)?;
        }
        let mut cam = ReplayCamera::open(&dir)?;
        assert_eq!(cam.len(), 2);
        assert_eq!(cam.next_frame()?.rgb[0], 0);
        assert_eq!(cam.next_frame()?.depth[0], 1000);
        assert_eq!(cam.next_frame()?.rgb[0], 0, "loops");
        std::fs::write(dir.join("000001.rgb"), [0u8; 5]).map_err(|e| replay_err(&dir, e.to_string()))?;
        let err = cam.next_frame().err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("000001.rgb") && err.contains("bridge.camera_replay"), "{err}");
        let missing = ReplayCamera::open(dir.join("nope")).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(missing.contains("camera.json"), "{missing}");
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }
}
