//! A validated RGB-D frame: the wire's `RgbdFrame` checked once at the
//! boundary (sizes that agree, known encodings, finite non-zero intrinsics,
//! a unit camera pose), with every error naming its field path.

use cybo_proto::v1 as pb;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A bad field of a request: `field` is its path (`observation.frame.depth.data`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid `{field}`: {reason}")]
pub struct FieldError {
    /// Path of the field in the request.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl FieldError {
    /// A field error.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { field: field.into(), reason: reason.into() }
    }
}

/// Pinhole intrinsics (pixels), validated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f64,
    /// Focal length y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// The intrinsics of `pb`, checked; `path` names the message.
    pub fn from_proto(pb: &pb::CameraIntrinsics, path: &str) -> Result<Self, FieldError> {
        if pb.width == 0 || pb.height == 0 {
            return Err(FieldError::new(format!("{path}.width"), format!("size {}x{} is empty", pb.width, pb.height)));
        }
        for (name, v) in [("fx", pb.fx), ("fy", pb.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(FieldError::new(format!("{path}.{name}"), format!("must be finite and > 0, got {v}")));
            }
        }
        for (name, v) in [("cx", pb.cx), ("cy", pb.cy)] {
            if !v.is_finite() {
                return Err(FieldError::new(format!("{path}.{name}"), format!("must be finite, got {v}")));
            }
        }
        Ok(Self { width: pb.width, height: pb.height, fx: pb.fx, fy: pb.fy, cx: pb.cx, cy: pb.cy })
    }

    /// The wire form.
    pub fn to_proto(&self) -> pb::CameraIntrinsics {
        pb::CameraIntrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }
}

/// Precomputed ray slopes: a pixel `(u, v)` at depth `z` back-projects to
/// `(rx[u]·z, ry[v]·z, z)` in the camera's optical frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RayTable {
    intrinsics: Intrinsics,
    /// `(u − cx) / fx` per column.
    pub rx: Vec<f32>,
    /// `(v − cy) / fy` per row.
    pub ry: Vec<f32>,
}

impl RayTable {
    /// The tables of `k`.
    pub fn new(k: &Intrinsics) -> Self {
        let rx = (0..k.width).map(|u| ((f64::from(u) - k.cx) / k.fx) as f32).collect();
        let ry = (0..k.height).map(|v| ((f64::from(v) - k.cy) / k.fy) as f32).collect();
        Self { intrinsics: *k, rx, ry }
    }

    /// The intrinsics the tables were built for.
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }
}

/// A u16 image (depth in mm, or instance ids), row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct U16Image {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// One value a pixel.
    pub data: U16Pixels,
}

/// The pixels of a [`U16Image`]: owned, or a view of the wire bytes they
/// came in (a frame moved in process arrives as the renderer's `u16`
/// buffer; reading it in place saves a 1.2 MB copy a tick). Reads as
/// `[u16]`; a write to a view copies it first.
#[derive(Clone)]
pub struct U16Pixels(Pixels);

#[derive(Clone)]
enum Pixels {
    Owned(Vec<u16>),
    /// Little-endian `u16`s, the bytes 2-aligned and of even length
    /// (checked in [`U16Pixels::view`], on little-endian targets only).
    View(bytes::Bytes),
}

impl U16Pixels {
    /// A view of `bytes` if they can be read in place as `u16`s (a
    /// little-endian target, an aligned start, an even length), else a copy.
    fn view(bytes: &bytes::Bytes) -> Self {
        if !cfg!(target_endian = "little") {
            return Self(Pixels::Owned(bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()));
        }
        if bytemuck::try_cast_slice::<u8, u16>(bytes).is_ok() {
            return Self(Pixels::View(bytes.clone()));
        }
        // one copy (a start that is not 2-aligned: a slice of a receive buffer)
        let n = bytes.len() / 2;
        let mut v = vec![0u16; n];
        bytemuck::cast_slice_mut::<u16, u8>(&mut v).copy_from_slice(&bytes[..2 * n]);
        Self(Pixels::Owned(v))
    }
}

impl From<Vec<u16>> for U16Pixels {
    fn from(v: Vec<u16>) -> Self {
        Self(Pixels::Owned(v))
    }
}

impl std::ops::Deref for U16Pixels {
    type Target = [u16];

    fn deref(&self) -> &[u16] {
        match &self.0 {
            Pixels::Owned(v) => v,
            // checked when the view was made, so this cast cannot fail
            Pixels::View(b) => bytemuck::try_cast_slice(b).unwrap_or_default(),
        }
    }
}

impl std::ops::DerefMut for U16Pixels {
    fn deref_mut(&mut self) -> &mut [u16] {
        if let Pixels::View(_) = &self.0 {
            self.0 = Pixels::Owned(self.to_vec());
        }
        match &mut self.0 {
            Pixels::Owned(v) => v,
            Pixels::View(_) => &mut [],
        }
    }
}

impl PartialEq for U16Pixels {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl Eq for U16Pixels {}

impl std::fmt::Debug for U16Pixels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        (**self).fmt(f)
    }
}

impl U16Image {
    /// Value at `(u, v)` (0 outside).
    pub fn get(&self, u: u32, v: u32) -> u16 {
        if u >= self.width || v >= self.height {
            return 0;
        }
        self.data[(v as usize) * (self.width as usize) + u as usize]
    }

    /// Decodes a wire image with `encoding`, checking it against `size`.
    fn from_proto(
        img: &pb::Image,
        encoding: pb::ImageEncoding,
        size: (u32, u32),
        path: &str,
    ) -> Result<Self, FieldError> {
        check_encoding(img, &[encoding], path)?;
        check_size(img, size, path)?;
        let n = (img.width as usize) * (img.height as usize);
        if img.data.len() != 2 * n {
            return Err(FieldError::new(
                format!("{path}.data"),
                format!("{} bytes, expected {} for {}x{} u16", img.data.len(), 2 * n, img.width, img.height),
            ));
        }
        let data = U16Pixels::view(&img.data);
        Ok(Self { width: img.width, height: img.height, data })
    }

    /// Encodes as a wire image.
    pub fn to_proto(&self, encoding: pb::ImageEncoding) -> pb::Image {
        let mut data = Vec::with_capacity(self.data.len() * 2);
        for v in self.data.iter() {
            data.extend_from_slice(&v.to_le_bytes());
        }
        pb::Image { width: self.width, height: self.height, encoding: encoding as i32, data: data.into() }
    }
}

/// RGB8 colour image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Three bytes a pixel: the wire image's own buffer, shared rather than
    /// copied (decoding the frame and handing the colour image on to the
    /// segmenter each copied its 0.9 MB at 640×480).
    pub data: bytes::Bytes,
}

impl RgbImage {
    /// Colour at `(u, v)`.
    pub fn get(&self, u: u32, v: u32) -> [u8; 3] {
        if u >= self.width || v >= self.height {
            return [0, 0, 0];
        }
        let i = 3 * ((v as usize) * (self.width as usize) + u as usize);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// One entry of a segmentation annotator's label table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Label {
    /// Instance id (non-zero).
    pub id: u16,
    /// Category, e.g. `cup`.
    pub category: String,
    /// Phrases that name the instance, e.g. `red cup`.
    pub phrases: Vec<String>,
}

/// The labels of a wire frame, checked.
pub fn labels_from_proto(labels: &[pb::InstanceLabel], path: &str) -> Result<Vec<Label>, FieldError> {
    let mut out: Vec<Label> = Vec::with_capacity(labels.len());
    for (i, l) in labels.iter().enumerate() {
        let id = u16::try_from(l.id)
            .ok()
            .filter(|&id| id != 0)
            .ok_or_else(|| FieldError::new(format!("{path}[{i}].id"), format!("must be in 1..=65535, got {}", l.id)))?;
        if out.iter().any(|o| o.id == id) {
            return Err(FieldError::new(format!("{path}[{i}].id"), format!("duplicate instance id {id}")));
        }
        out.push(Label { id, category: l.category.clone(), phrases: l.phrases.clone() });
    }
    Ok(out)
}

/// The colour image of a frame: decoded RGB8, or an encoded file passed
/// through (JPEG, PNG) for a remote segmenter.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Colour {
    /// Decoded pixels.
    Rgb8(RgbImage),
    /// An encoded file (JPEG or PNG), passed on as it is.
    Encoded(pb::Image),
    /// No colour image.
    None,
}

/// A validated aligned RGB-D frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Observation time, ns.
    pub stamp_nanos: i64,
    /// Intrinsics of the (aligned) colour stream.
    pub intrinsics: Intrinsics,
    /// Camera optical frame in the world (z forward, x right, y down).
    pub camera_pose: Isometry3<f64>,
    /// The colour image.
    pub colour: Colour,
    /// Depth in millimetres (0 = invalid).
    pub depth: U16Image,
    /// Simulation only: instance ids (0 = background).
    pub instance_ids: Option<U16Image>,
    /// The instance labels.
    pub labels: Vec<Label>,
}

fn check_encoding(img: &pb::Image, allowed: &[pb::ImageEncoding], path: &str) -> Result<pb::ImageEncoding, FieldError> {
    let names = || allowed.iter().map(|e| e.as_str_name()).collect::<Vec<_>>().join(" or ");
    match pb::ImageEncoding::try_from(img.encoding) {
        Ok(e) if allowed.contains(&e) => Ok(e),
        Ok(e) => {
            Err(FieldError::new(format!("{path}.encoding"), format!("{} here, expected {}", e.as_str_name(), names())))
        }
        Err(_) => Err(FieldError::new(
            format!("{path}.encoding"),
            format!("unknown encoding {}, expected {}", img.encoding, names()),
        )),
    }
}

fn check_size(img: &pb::Image, (w, h): (u32, u32), path: &str) -> Result<(), FieldError> {
    if (img.width, img.height) != (w, h) {
        return Err(FieldError::new(
            format!("{path}.width"),
            format!("image is {}x{}, expected {w}x{h} (the frame's size)", img.width, img.height),
        ));
    }
    Ok(())
}

/// A pose from the wire, checked (finite, non-zero quaternion, normalised).
pub fn pose_from_proto(p: Option<&pb::Pose>, path: &str) -> Result<Isometry3<f64>, FieldError> {
    let p = p.ok_or_else(|| FieldError::new(path, "is required"))?;
    let t = p.position.unwrap_or_default();
    if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
        return Err(FieldError::new(format!("{path}.position"), "must be finite"));
    }
    let q = p.orientation.ok_or_else(|| FieldError::new(format!("{path}.orientation"), "is required"))?;
    let quat = Quaternion::new(q.w, q.x, q.y, q.z);
    let n = quat.norm();
    if !(n.is_finite() && n > 1e-9) {
        return Err(FieldError::new(format!("{path}.orientation"), "must be a finite, non-zero quaternion"));
    }
    Ok(Isometry3::from_parts(Translation3::new(t.x, t.y, t.z), UnitQuaternion::from_quaternion(quat)))
}

/// A pose to the wire.
pub fn pose_to_proto(p: &Isometry3<f64>) -> pb::Pose {
    let q = p.rotation.quaternion();
    pb::Pose {
        position: Some(vec3(&p.translation.vector)),
        orientation: Some(pb::Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
    }
}

/// A vector to the wire.
pub fn vec3(v: &Vector3<f64>) -> pb::Vec3 {
    pb::Vec3 { x: v.x, y: v.y, z: v.z }
}

impl Frame {
    /// Checks and decodes a wire frame; `path` names it (`observation.frame`).
    pub fn from_proto(f: &pb::RgbdFrame, path: &str) -> Result<Self, FieldError> {
        let k = f.intrinsics.as_ref().ok_or_else(|| FieldError::new(format!("{path}.intrinsics"), "is required"))?;
        let intrinsics = Intrinsics::from_proto(k, &format!("{path}.intrinsics"))?;
        let size = (intrinsics.width, intrinsics.height);
        let camera_pose = pose_from_proto(f.camera_pose.as_ref(), &format!("{path}.camera_pose"))?;
        let depth_pb = f.depth.as_ref().ok_or_else(|| FieldError::new(format!("{path}.depth"), "is required"))?;
        let depth = U16Image::from_proto(depth_pb, pb::ImageEncoding::DepthU16Mm, size, &format!("{path}.depth"))?;
        let colour = match &f.rgb {
            None => Colour::None,
            Some(img) if img.width == 0 && img.height == 0 && img.data.is_empty() => Colour::None,
            Some(img) => {
                let p = format!("{path}.rgb");
                let enc = check_encoding(
                    img,
                    &[pb::ImageEncoding::Rgb8, pb::ImageEncoding::Jpeg, pb::ImageEncoding::Png],
                    &p,
                )?;
                if enc == pb::ImageEncoding::Rgb8 {
                    check_size(img, size, &p)?;
                    let n = 3 * (img.width as usize) * (img.height as usize);
                    if img.data.len() != n {
                        return Err(FieldError::new(
                            format!("{p}.data"),
                            format!("{} bytes, expected {n} for {}x{} RGB8", img.data.len(), img.width, img.height),
                        ));
                    }
                    Colour::Rgb8(RgbImage { width: img.width, height: img.height, data: img.data.clone() })
                } else {
                    if img.data.is_empty() {
                        return Err(FieldError::new(format!("{p}.data"), "is empty"));
                    }
                    Colour::Encoded(img.clone())
                }
            }
        };
        let instance_ids = match &f.instance_ids {
            None => None,
            Some(img) => {
                Some(U16Image::from_proto(img, pb::ImageEncoding::InstanceU16, size, &format!("{path}.instance_ids"))?)
            }
        };
        let labels = labels_from_proto(&f.labels, &format!("{path}.labels"))?;
        let stamp_nanos = f.stamp.map_or(0, |s| s.nanos);
        Ok(Self { stamp_nanos, intrinsics, camera_pose, colour, depth, instance_ids, labels })
    }

    /// The colour image as the wire's, for a segmenter.
    pub fn colour_proto(&self) -> Option<pb::Image> {
        match &self.colour {
            Colour::Rgb8(img) => Some(pb::Image {
                width: img.width,
                height: img.height,
                encoding: pb::ImageEncoding::Rgb8 as i32,
                data: img.data.clone(),
            }),
            Colour::Encoded(img) => Some(img.clone()),
            Colour::None => None,
        }
    }
}

/// Checks a wire image of the segmenter port (any known encoding).
pub fn check_segment_image(img: Option<&pb::Image>, path: &str) -> Result<(), FieldError> {
    let Some(img) = img else { return Err(FieldError::new(path, "is required")) };
    let enc = check_encoding(img, &[pb::ImageEncoding::Rgb8, pb::ImageEncoding::Jpeg, pb::ImageEncoding::Png], path)?;
    if enc == pb::ImageEncoding::Rgb8 {
        if img.width == 0 || img.height == 0 {
            return Err(FieldError::new(format!("{path}.width"), "image is empty"));
        }
        let n = 3 * (img.width as usize) * (img.height as usize);
        if img.data.len() != n {
            return Err(FieldError::new(
                format!("{path}.data"),
                format!("{} bytes, expected {n} for {}x{} RGB8", img.data.len(), img.width, img.height),
            ));
        }
    } else if img.data.is_empty() {
        return Err(FieldError::new(format!("{path}.data"), "is empty"));
    }
    Ok(())
}

/// Decodes the instance image of a segment request, checked against the
/// colour image's size when that is known.
pub fn instance_image_from_proto(
    img: &pb::Image,
    size: Option<(u32, u32)>,
    path: &str,
) -> Result<U16Image, FieldError> {
    let size = size.unwrap_or((img.width, img.height));
    if size.0 == 0 || size.1 == 0 {
        return Err(FieldError::new(format!("{path}.width"), "image is empty"));
    }
    U16Image::from_proto(img, pb::ImageEncoding::InstanceU16, size, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_wire_bytes_are_read_in_place_and_copied_on_write() {
        let values: Vec<u16> = (0..1000u16).map(|i| i.wrapping_mul(977)).collect();
        let wire: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        // one spare byte in front, so both a 2-aligned and an odd start exist
        let mut buf = vec![0u8];
        buf.extend_from_slice(&wire);
        buf.push(0);
        let buf = bytes::Bytes::from(buf);
        let (a, b) = (buf.slice(0..wire.len()), buf.slice(1..1 + wire.len()));
        let (aligned, odd) = if (a.as_ptr() as usize).is_multiple_of(2) { (a, b) } else { (b, a) };
        let aligned_values: Vec<u16> = aligned.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let odd_values: Vec<u16> = odd.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();

        let mut view = U16Pixels::view(&aligned);
        assert_eq!(&*view, &aligned_values[..]);
        if cfg!(target_endian = "little") {
            assert_eq!(view.as_ptr().cast::<u8>(), aligned.as_ptr(), "an aligned start is read in place");
        }
        let copy = U16Pixels::view(&odd);
        assert_eq!(&*copy, &odd_values[..]);
        assert_ne!(copy.as_ptr().cast::<u8>(), odd.as_ptr());

        view[0] = 4242;
        assert_eq!(view[0], 4242);
        assert_eq!(&view[1..], &aligned_values[1..]);
        assert_eq!(u16::from_le_bytes([aligned[0], aligned[1]]), aligned_values[0], "the wire bytes are left alone");
        assert_eq!(U16Pixels::from(aligned_values.clone()), U16Pixels::view(&aligned));
    }
}
