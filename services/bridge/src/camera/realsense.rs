//! The head D435 through librealsense2's C API (cargo feature `realsense`,
//! off by default; needs librealsense2 installed, links `-lrealsense2`).
//!
//! A small hand-written FFI over the few functions the bridge needs (no
//! bindgen, no `-sys` crate): a pipeline with colour (RGB8) and depth (Z16)
//! at 640×480, 30 Hz, depth aligned to colour with librealsense's `align`
//! processing block, the colour stream's intrinsics.
//!
//! Honest status: this module is compiled only with the feature and has
//! been type-checked (`cargo check --features realsense`) but never run
//! against a camera in this project's CI, which has neither librealsense nor
//! a D435. The declarations follow librealsense2's public C headers (`rs.h`,
//! `rs_pipeline.h`, `rs_processing.h`, `rs_frame.h`, `rs_sensor.h`); check
//! them against the installed version on first use. Depth units are assumed
//! to be the D435's default 1 mm (Z16 values are millimetres).
#![allow(unsafe_code)]

use std::ffi::{CStr, c_char, c_int, c_uint, c_void};
use std::ptr;

use super::{CameraError, CameraFrame, CameraSource, Intrinsics};

/// Stream size and rate the bridge asks for.
pub const WIDTH: c_int = 640;
/// Height.
pub const HEIGHT: c_int = 480;
/// Frames per second.
pub const FPS: c_int = 30;
/// How long a frame may take, ms.
pub const TIMEOUT_MS: c_uint = 1000;

// rs2_stream / rs2_format values (rs_sensor.h).
const RS2_STREAM_DEPTH: c_int = 1;
const RS2_STREAM_COLOR: c_int = 2;
const RS2_FORMAT_Z16: c_int = 1;
const RS2_FORMAT_RGB8: c_int = 5;

#[repr(C)]
struct Opaque {
    _private: [u8; 0],
}

#[repr(C)]
#[derive(Default)]
struct Rs2Intrinsics {
    width: c_int,
    height: c_int,
    ppx: f32,
    ppy: f32,
    fx: f32,
    fy: f32,
    model: c_int,
    coeffs: [f32; 5],
}

type Err = *mut Opaque;

#[link(name = "realsense2")]
unsafe extern "C" {
    fn rs2_get_api_version(error: *mut Err) -> c_int;
    fn rs2_create_context(api_version: c_int, error: *mut Err) -> *mut Opaque;
    fn rs2_delete_context(ctx: *mut Opaque);
    fn rs2_create_pipeline(ctx: *mut Opaque, error: *mut Err) -> *mut Opaque;
    fn rs2_delete_pipeline(pipe: *mut Opaque);
    fn rs2_pipeline_stop(pipe: *mut Opaque, error: *mut Err);
    fn rs2_create_config(error: *mut Err) -> *mut Opaque;
    fn rs2_delete_config(config: *mut Opaque);
    fn rs2_config_enable_stream(
        config: *mut Opaque,
        stream: c_int,
        index: c_int,
        width: c_int,
        height: c_int,
        format: c_int,
        framerate: c_int,
        error: *mut Err,
    );
    fn rs2_pipeline_start_with_config(pipe: *mut Opaque, config: *mut Opaque, error: *mut Err) -> *mut Opaque;
    fn rs2_delete_pipeline_profile(profile: *mut Opaque);
    fn rs2_pipeline_wait_for_frames(pipe: *mut Opaque, timeout_ms: c_uint, error: *mut Err) -> *mut Opaque;
    fn rs2_create_align(align_to: c_int, error: *mut Err) -> *mut Opaque;
    fn rs2_delete_processing_block(block: *mut Opaque);
    fn rs2_create_frame_queue(capacity: c_int, error: *mut Err) -> *mut Opaque;
    fn rs2_delete_frame_queue(queue: *mut Opaque);
    fn rs2_start_processing_queue(block: *mut Opaque, queue: *mut Opaque, error: *mut Err);
    fn rs2_process_frame(block: *mut Opaque, frame: *mut Opaque, error: *mut Err);
    fn rs2_wait_for_frame(queue: *mut Opaque, timeout_ms: c_uint, error: *mut Err) -> *mut Opaque;
    fn rs2_embedded_frames_count(composite: *mut Opaque, error: *mut Err) -> c_int;
    fn rs2_extract_frame(composite: *mut Opaque, index: c_int, error: *mut Err) -> *mut Opaque;
    fn rs2_release_frame(frame: *mut Opaque);
    fn rs2_get_frame_stream_profile(frame: *const Opaque, error: *mut Err) -> *const Opaque;
    fn rs2_get_stream_profile_data(
        profile: *const Opaque,
        stream: *mut c_int,
        format: *mut c_int,
        index: *mut c_int,
        unique_id: *mut c_int,
        framerate: *mut c_int,
        error: *mut Err,
    );
    fn rs2_get_video_stream_intrinsics(profile: *const Opaque, intrinsics: *mut Rs2Intrinsics, error: *mut Err);
    fn rs2_get_frame_data(frame: *const Opaque, error: *mut Err) -> *const c_void;
    fn rs2_get_frame_width(frame: *const Opaque, error: *mut Err) -> c_int;
    fn rs2_get_frame_height(frame: *const Opaque, error: *mut Err) -> c_int;
    fn rs2_get_frame_stride_in_bytes(frame: *const Opaque, error: *mut Err) -> c_int;
    fn rs2_get_error_message(error: *const Opaque) -> *const c_char;
    fn rs2_free_error(error: *mut Opaque);
}

/// Turns a set `rs2_error` into a `CameraError` (and frees it).
fn check(what: &str, e: Err) -> Result<(), CameraError> {
    if e.is_null() {
        return Ok(());
    }
    // SAFETY: `e` is a non-null error librealsense returned; its message is
    // a NUL-terminated string owned by the error, copied before freeing it.
    let msg = unsafe {
        let m = rs2_get_error_message(e);
        let s = if m.is_null() { String::new() } else { CStr::from_ptr(m).to_string_lossy().into_owned() };
        rs2_free_error(e);
        s
    };
    Err(CameraError::Device(format!("realsense {what}: {msg}")))
}

/// The D435 behind the bridge.
#[derive(Debug)]
pub struct RealsenseCamera {
    ctx: *mut Opaque,
    pipe: *mut Opaque,
    config: *mut Opaque,
    profile: *mut Opaque,
    align: *mut Opaque,
    queue: *mut Opaque,
}

// SAFETY: librealsense's pipeline objects may be used from any one thread at
// a time; the bridge keeps the camera behind a mutex.
unsafe impl Send for RealsenseCamera {}

impl RealsenseCamera {
    /// Starts the pipeline (colour RGB8 + depth Z16, 640×480 at 30 Hz) and
    /// the align-to-colour block.
    pub fn open() -> Result<Self, CameraError> {
        let mut e: Err = ptr::null_mut();
        let mut cam = RealsenseCamera {
            ctx: ptr::null_mut(),
            pipe: ptr::null_mut(),
            config: ptr::null_mut(),
            profile: ptr::null_mut(),
            align: ptr::null_mut(),
            queue: ptr::null_mut(),
        };
        // SAFETY: each call gets valid pointers from the previous ones and an
        // error out-pointer; every error is checked before the next call, and
        // `Drop` releases whatever was created.
        unsafe {
            let version = rs2_get_api_version(&mut e);
            check("get_api_version", e)?;
            cam.ctx = rs2_create_context(version, &mut e);
            check("create_context", e)?;
            cam.pipe = rs2_create_pipeline(cam.ctx, &mut e);
            check("create_pipeline", e)?;
            cam.config = rs2_create_config(&mut e);
            check("create_config", e)?;
            rs2_config_enable_stream(cam.config, RS2_STREAM_COLOR, -1, WIDTH, HEIGHT, RS2_FORMAT_RGB8, FPS, &mut e);
            check("enable colour stream", e)?;
            rs2_config_enable_stream(cam.config, RS2_STREAM_DEPTH, -1, WIDTH, HEIGHT, RS2_FORMAT_Z16, FPS, &mut e);
            check("enable depth stream", e)?;
            cam.profile = rs2_pipeline_start_with_config(cam.pipe, cam.config, &mut e);
            check("pipeline start", e)?;
            cam.align = rs2_create_align(RS2_STREAM_COLOR, &mut e);
            check("create_align", e)?;
            cam.queue = rs2_create_frame_queue(1, &mut e);
            check("create_frame_queue", e)?;
            rs2_start_processing_queue(cam.align, cam.queue, &mut e);
            check("start_processing_queue", e)?;
        }
        Ok(cam)
    }
}

/// Copies one video frame's rows (without the stride padding).
///
/// # Safety
/// `frame` must be a valid video frame.
unsafe fn copy_rows(frame: *mut Opaque, bytes_per_pixel: usize) -> Result<(usize, usize, Vec<u8>), CameraError> {
    let mut e: Err = ptr::null_mut();
    // SAFETY: the caller passes a valid frame; the data pointer covers
    // `stride * height` bytes while the frame is alive.
    unsafe {
        let w = rs2_get_frame_width(frame, &mut e);
        check("frame width", e)?;
        let h = rs2_get_frame_height(frame, &mut e);
        check("frame height", e)?;
        let stride = rs2_get_frame_stride_in_bytes(frame, &mut e);
        check("frame stride", e)?;
        let data = rs2_get_frame_data(frame, &mut e).cast::<u8>();
        check("frame data", e)?;
        let (w, h, stride) = (w.max(0) as usize, h.max(0) as usize, stride.max(0) as usize);
        if data.is_null() || stride < w * bytes_per_pixel {
            return Err(CameraError::Device("realsense frame: no data".to_owned()));
        }
        let mut out = Vec::with_capacity(w * h * bytes_per_pixel);
        for row in 0..h {
            let start = data.add(row * stride);
            out.extend_from_slice(std::slice::from_raw_parts(start, w * bytes_per_pixel));
        }
        Ok((w, h, out))
    }
}

impl CameraSource for RealsenseCamera {
    fn next_frame(&mut self) -> Result<CameraFrame, CameraError> {
        let mut e: Err = ptr::null_mut();
        // SAFETY: the pipeline and align block are alive (owned by self);
        // every frame obtained is released on every path below.
        unsafe {
            let frames = rs2_pipeline_wait_for_frames(self.pipe, TIMEOUT_MS, &mut e);
            check("wait_for_frames", e)?;
            // rs2_process_frame takes ownership of `frames`.
            rs2_process_frame(self.align, frames, &mut e);
            check("align", e)?;
            let aligned = rs2_wait_for_frame(self.queue, TIMEOUT_MS, &mut e);
            check("aligned frames", e)?;
            let n = rs2_embedded_frames_count(aligned, &mut e);
            if let Err(err) = check("frames count", e) {
                rs2_release_frame(aligned);
                return Err(err);
            }
            let mut rgb = None;
            let mut depth = None;
            let mut intrinsics = None;
            let mut failure = None;
            for i in 0..n {
                let f = rs2_extract_frame(aligned, i, &mut e);
                if let Err(err) = check("extract frame", e) {
                    failure = Some(err);
                    break;
                }
                let profile = rs2_get_frame_stream_profile(f, &mut e);
                let (mut stream, mut format, mut index, mut uid, mut fps) = (0, 0, 0, 0, 0);
                if check("stream profile", e).is_ok() {
                    rs2_get_stream_profile_data(
                        profile,
                        &mut stream,
                        &mut format,
                        &mut index,
                        &mut uid,
                        &mut fps,
                        &mut e,
                    );
                    let _ = check("profile data", e);
                }
                if stream == RS2_STREAM_COLOR && format == RS2_FORMAT_RGB8 {
                    let mut k = Rs2Intrinsics::default();
                    rs2_get_video_stream_intrinsics(profile, &mut k, &mut e);
                    if check("intrinsics", e).is_ok() {
                        intrinsics = Some(Intrinsics {
                            width: k.width.max(0) as u32,
                            height: k.height.max(0) as u32,
                            fx: f64::from(k.fx),
                            fy: f64::from(k.fy),
                            cx: f64::from(k.ppx),
                            cy: f64::from(k.ppy),
                        });
                    }
                    rgb = Some(copy_rows(f, 3));
                } else if stream == RS2_STREAM_DEPTH && format == RS2_FORMAT_Z16 {
                    depth = Some(copy_rows(f, 2));
                }
                rs2_release_frame(f);
            }
            rs2_release_frame(aligned);
            if let Some(err) = failure {
                return Err(err);
            }
            let (Some(rgb), Some(depth), Some(intrinsics)) = (rgb, depth, intrinsics) else {
                return Err(CameraError::Device(
                    "realsense: the frame set lacks colour, depth or intrinsics".to_owned(),
                ));
            };
            let (_, _, rgb) = rgb?;
            let (_, _, raw) = depth?;
            let depth: Vec<u16> = raw.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
            if rgb.len() != intrinsics.width as usize * intrinsics.height as usize * 3 || depth.len() * 3 != rgb.len() {
                return Err(CameraError::Device("realsense: colour and aligned depth sizes differ".to_owned()));
            }
            Ok(CameraFrame { intrinsics, rgb, depth })
        }
    }
}

impl Drop for RealsenseCamera {
    fn drop(&mut self) {
        let mut e: Err = ptr::null_mut();
        // SAFETY: each handle is either null or owned by self and deleted once.
        unsafe {
            if !self.pipe.is_null() && !self.profile.is_null() {
                rs2_pipeline_stop(self.pipe, &mut e);
                let _ = check("pipeline stop", e);
            }
            if !self.queue.is_null() {
                rs2_delete_frame_queue(self.queue);
            }
            if !self.align.is_null() {
                rs2_delete_processing_block(self.align);
            }
            if !self.profile.is_null() {
                rs2_delete_pipeline_profile(self.profile);
            }
            if !self.config.is_null() {
                rs2_delete_config(self.config);
            }
            if !self.pipe.is_null() {
                rs2_delete_pipeline(self.pipe);
            }
            if !self.ctx.is_null() {
                rs2_delete_context(self.ctx);
            }
        }
    }
}
