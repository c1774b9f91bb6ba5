//! The current RGB frame as a JPEG for VLM prompts.
//!
//! JPEG frames pass through unchanged; raw RGB8 and 8-bit PNG (RGB, RGBA,
//! grey) are encoded to JPEG. Anything else is an error naming the field.

use base64::Engine as _;
use cybo_proto::v1 as pb;

/// Why a frame cannot be attached.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{path}: {message}")]
pub struct ImageError {
    /// The request field, e.g. `image.data`.
    pub path: String,
    /// What is wrong.
    pub message: String,
}

fn bad(path: &str, message: impl Into<String>) -> ImageError {
    ImageError { path: path.to_owned(), message: message.into() }
}

/// The frame as JPEG bytes.
pub fn to_jpeg(image: &pb::Image, quality: u8, field: &str) -> Result<Vec<u8>, ImageError> {
    let enc = pb::ImageEncoding::try_from(image.encoding).unwrap_or(pb::ImageEncoding::Unspecified);
    let data_path = format!("{field}.data");
    match enc {
        pb::ImageEncoding::Jpeg => {
            if image.data.len() < 4 || image.data[..2] != [0xFF, 0xD8] {
                return Err(bad(&data_path, "is not a JPEG file (no SOI marker)"));
            }
            Ok(image.data.to_vec())
        }
        pb::ImageEncoding::Rgb8 => {
            let (w, h) = dims(image, field)?;
            let want = usize::from(w) * usize::from(h) * 3;
            if image.data.len() != want {
                return Err(bad(&data_path, format!("RGB8 {w}x{h} needs {want} bytes, got {}", image.data.len())));
            }
            encode(&image.data, w, h, jpeg_encoder::ColorType::Rgb, quality, &data_path)
        }
        pb::ImageEncoding::Png => {
            let decoder = png::Decoder::new(std::io::Cursor::new(&image.data));
            let mut reader = decoder.read_info().map_err(|e| bad(&data_path, format!("not a readable PNG: {e}")))?;
            let size = reader.output_buffer_size().ok_or_else(|| bad(&data_path, "PNG too large"))?;
            let mut buf = vec![0; size];
            let info = reader.next_frame(&mut buf).map_err(|e| bad(&data_path, format!("not a readable PNG: {e}")))?;
            if info.bit_depth != png::BitDepth::Eight {
                return Err(bad(&data_path, "only 8-bit PNG frames are supported"));
            }
            let w = u16::try_from(info.width).map_err(|_| bad(&data_path, "PNG wider than 65535"))?;
            let h = u16::try_from(info.height).map_err(|_| bad(&data_path, "PNG taller than 65535"))?;
            let color = match info.color_type {
                png::ColorType::Rgb => jpeg_encoder::ColorType::Rgb,
                png::ColorType::Rgba => jpeg_encoder::ColorType::Rgba,
                png::ColorType::Grayscale => jpeg_encoder::ColorType::Luma,
                other => return Err(bad(&data_path, format!("PNG colour type {other:?} is not supported"))),
            };
            buf.truncate(info.buffer_size());
            encode(&buf, w, h, color, quality, &data_path)
        }
        other => Err(bad(
            &format!("{field}.encoding"),
            format!("{} cannot be sent to a VLM (use RGB8, JPEG or PNG)", other.as_str_name()),
        )),
    }
}

fn dims(image: &pb::Image, field: &str) -> Result<(u16, u16), ImageError> {
    let w = u16::try_from(image.width).ok().filter(|w| *w > 0);
    let h = u16::try_from(image.height).ok().filter(|h| *h > 0);
    match (w, h) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(bad(field, format!("bad size {}x{}", image.width, image.height))),
    }
}

fn encode(
    data: &[u8],
    w: u16,
    h: u16,
    color: jpeg_encoder::ColorType,
    quality: u8,
    path: &str,
) -> Result<Vec<u8>, ImageError> {
    let mut out = Vec::new();
    let encoder = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
    encoder.encode(data, w, h, color).map_err(|e| bad(path, format!("JPEG encoding failed: {e}")))?;
    Ok(out)
}

/// Base64 of the bytes (Ollama's `images` entries).
pub fn base64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// `data:image/jpeg;base64,...` (OpenAI's `image_url.url`).
pub fn data_url(jpeg: &[u8]) -> String {
    format!("data:image/jpeg;base64,{}", base64(jpeg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb8_becomes_a_jpeg_data_url() -> Result<(), ImageError> {
        let img =
            pb::Image { width: 4, height: 2, encoding: pb::ImageEncoding::Rgb8 as i32, data: vec![200; 24].into() };
        let jpeg = to_jpeg(&img, 85, "image")?;
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8]);
        assert!(data_url(&jpeg).starts_with("data:image/jpeg;base64,/9j/"));
        Ok(())
    }

    #[test]
    fn bad_frames_name_the_field() {
        let short =
            pb::Image { width: 4, height: 2, encoding: pb::ImageEncoding::Rgb8 as i32, data: vec![0; 5].into() };
        assert_eq!(to_jpeg(&short, 85, "image").err().map(|e| e.path), Some("image.data".to_owned()));
        let depth =
            pb::Image { width: 1, height: 1, encoding: pb::ImageEncoding::DepthU16Mm as i32, data: vec![0; 2].into() };
        assert_eq!(to_jpeg(&depth, 85, "image").err().map(|e| e.path), Some("image.encoding".to_owned()));
        let fake =
            pb::Image { width: 1, height: 1, encoding: pb::ImageEncoding::Jpeg as i32, data: vec![1, 2, 3, 4].into() };
        assert!(to_jpeg(&fake, 85, "image").is_err());
    }
}
