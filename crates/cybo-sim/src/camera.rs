//! The head RGB-D camera: intrinsics, pose and the noise model's defaults.

use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Camera pitch of the URDF's `d435_joint` (rad, positive looks down).
pub const DEFAULT_CAMERA_PITCH: f64 = 0.830_776_723_949_300_9;
/// Largest |pitch| a scene or command may ask for, rad.
pub const MAX_CAMERA_PITCH: f64 = 1.4;
/// Pitch rate of the simulated camera tilt, rad/s.
pub const CAMERA_PITCH_RATE: f64 = 1.5;
/// Stereo baseline of the D435, m (for the default depth noise factor).
pub const D435_BASELINE: f64 = 0.050;
/// Subpixel disparity RMS of the D435 (for the default depth noise factor).
pub const D435_SUBPIXEL: f64 = 0.08;

/// Pinhole intrinsics of the colour stream (depth is aligned to it), px.
///
/// Pixel (u, v) with depth z (m) lifts to the optical-frame point
/// x = (u − cx)·z/fx, y = (v − cy)·z/fy, z: integer pixel coordinates, no
/// half-pixel offset, no distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
}

impl Intrinsics {
    /// Pixel count.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// Rotation from the optical frame (x right, y down, z forward) to the URDF
/// camera link frame (x forward, y left, z up).
pub fn optical_in_link() -> UnitQuaternion<f64> {
    let m = Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    );
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// The optical frame in the world, from the camera link pose (with its URDF
/// pitch) and the commanded pitch.
pub fn optical_pose(link_in_world: &Isometry3<f64>, pitch: f64) -> Isometry3<f64> {
    let extra = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch - DEFAULT_CAMERA_PITCH);
    let mut pose = *link_in_world;
    pose.rotation = pose.rotation * extra * optical_in_link();
    pose
}

/// The default depth noise factor k (σ_z = k·z²) for focal length `fx`, 1/m:
/// subpixel / (fx · baseline) (`reference/perception.md`).
pub fn default_depth_k(fx: f64) -> f64 {
    D435_SUBPIXEL / (fx * D435_BASELINE)
}
