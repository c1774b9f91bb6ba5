//! The gRPC codec of the generated clients and servers: tonic-prost's
//! `application/grpc+proto` with one change on the encode side.
//!
//! tonic hands the encoder a buffer of 8 KiB and prost grows it as it writes,
//! so a 640×480 RGB-D observation (RGB, depth and ids, ~2.1 MB) was copied
//! again at each doubling of the buffer. [`Encoder`] reserves the message's
//! exact encoded length first, so each message is written once. The bytes on
//! the wire are the same. (Image payloads decode as `bytes::Bytes`, a slice of
//! the receive buffer rather than a copy; see `build.rs`.)
//!
//! On the decode side, tonic copies the body into a receive buffer of the
//! decoder's `buffer_size` (8 KiB by default) and, once it has read a
//! message's 5-byte header, reserves the message's length *beyond* what is
//! already buffered. An in-process call delivers the whole message as one
//! chunk, so a frame was copied into the buffer and then copied again when
//! that reservation doubled it. The decoders of the messages that carry
//! images ([`carries_images`]) start instead with room for twice the largest
//! such message decoded so far, plus the header, at most 32 MiB (see
//! [`receive_buffer_bytes`]):
//! both the chunk and the reservation fit, and the frame is copied once. The
//! decoded messages are the same; only the buffer's starting size differs.

use prost::Message;
use std::any::TypeId;
use std::marker::PhantomData;
use std::sync::atomic::{AtomicUsize, Ordering};
use tonic::Status;
use tonic::codec::{BufferSettings, Codec as TonicCodec, DecodeBuf, EncodeBuf};

use crate::v1;

/// The codec the generated code uses (`codec_path` in `build.rs`).
#[derive(Debug, Clone, Copy)]
pub struct Codec<T, U> {
    _pd: PhantomData<(T, U)>,
}

impl<T, U> Default for Codec<T, U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<T, U> TonicCodec for Codec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = Encoder<T>;
    type Decoder = Decoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        Encoder { _pd: PhantomData }
    }

    fn decoder(&mut self) -> Self::Decoder {
        let images = carries_images::<U>();
        let settings = if images {
            BufferSettings::new(receive_buffer_bytes(LARGEST_IMAGE_MESSAGE.load(Ordering::Relaxed)), YIELD_THRESHOLD)
        } else {
            BufferSettings::default()
        };
        Decoder { inner: tonic_prost::ProstDecoder::new(settings), images }
    }
}

/// Whether `U` is one of the messages that carry camera images (an RGB-D
/// frame or an image to segment): the bridge's `Observation`, grounding's
/// `GroundRequest`, the segmenter's `SegmentRequest`.
pub fn carries_images<U: 'static>() -> bool {
    let u = TypeId::of::<U>();
    [TypeId::of::<v1::Observation>(), TypeId::of::<v1::GroundRequest>(), TypeId::of::<v1::SegmentRequest>()]
        .contains(&u)
}

/// The largest message length (bytes, header excluded) an image-carrying
/// decoder of this process has decoded so far.
static LARGEST_IMAGE_MESSAGE: AtomicUsize = AtomicUsize::new(0);

/// The gRPC message header: compression flag and length.
const HEADER_BYTES: usize = 5;

/// tonic's default receive buffer, bytes.
const DEFAULT_BUFFER_BYTES: usize = 8 * 1024;

/// tonic's default yield threshold (unused by decoders without compression).
const YIELD_THRESHOLD: usize = 32 * 1024;

/// The starting size of a receive buffer expecting messages of up to
/// `largest` bytes: the message and its header as they arrive plus the
/// message's length again (what tonic reserves after reading the header),
/// so neither the arrival nor the reservation reallocates; never below
/// tonic's default, and never above [`MAX_START_BUFFER_BYTES`] (a single
/// message near the 64 MiB limit would otherwise make every later decoder
/// start at 128 MiB; a larger message still decodes, the buffer growing).
pub fn receive_buffer_bytes(largest: usize) -> usize {
    largest.saturating_mul(2).saturating_add(HEADER_BYTES).clamp(DEFAULT_BUFFER_BYTES, MAX_START_BUFFER_BYTES)
}

/// The largest receive buffer a decoder starts with, bytes (a 1280 × 720
/// RGB-D frame's message is about 4.6 MB).
pub const MAX_START_BUFFER_BYTES: usize = 32 * 1024 * 1024;

/// Encodes a prost message into a buffer reserved to its exact length.
#[derive(Debug, Clone, Copy)]
pub struct Encoder<T> {
    _pd: PhantomData<T>,
}

impl<T: Message> tonic::codec::Encoder for Encoder<T> {
    type Item = T;
    type Error = Status;

    fn encode(&mut self, item: T, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        buf.reserve(item.encoded_len());
        item.encode(buf).map_err(|e| Status::internal(format!("cannot encode the message: {e}")))
    }
}

/// tonic-prost's decoder, which records the lengths of the image-carrying
/// messages it decodes (for [`receive_buffer_bytes`]).
#[derive(Debug, Clone)]
pub struct Decoder<U> {
    inner: tonic_prost::ProstDecoder<U>,
    images: bool,
}

impl<U: Message + Default> tonic::codec::Decoder for Decoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        if self.images {
            LARGEST_IMAGE_MESSAGE.fetch_max(bytes::Buf::remaining(buf), Ordering::Relaxed);
        }
        self.inner.decode(buf)
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.inner.buffer_settings()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::future::Future;
    use std::task::{Context, Poll, Waker};
    use tonic::codec::{EncodeBody, Streaming};

    /// An observation with a `w`×`h` RGB-D frame (and ids) of varied bytes.
    fn observation(w: u32, h: u32) -> v1::Observation {
        let n = (w * h) as usize;
        let image = |encoding: v1::ImageEncoding, bytes_per_px: usize, salt: usize| v1::Image {
            width: w,
            height: h,
            encoding: encoding as i32,
            data: (0..n * bytes_per_px).map(|i| (i.wrapping_mul(31) ^ salt) as u8).collect::<Vec<u8>>().into(),
        };
        v1::Observation {
            frame: Some(v1::RgbdFrame {
                rgb: Some(image(v1::ImageEncoding::Rgb8, 3, 1)),
                depth: Some(image(v1::ImageEncoding::DepthU16Mm, 2, 2)),
                instance_ids: Some(image(v1::ImageEncoding::InstanceU16, 2, 3)),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    /// `msg` through the codec as a client sends it and a server receives
    /// it (one message, one body, as the in-process transport delivers it).
    fn round_trip<T: Message + Default + Send + 'static>(msg: T) -> T {
        let mut codec = Codec::<T, T>::default();
        let source = tonic::codegen::tokio_stream::iter([Ok::<T, Status>(msg)]);
        let body = EncodeBody::new_client(codec.encoder(), source, None, None);
        let mut stream = Streaming::new_request(codec.decoder(), body, None, None);
        let mut fut = std::pin::pin!(stream.message());
        match fut.as_mut().poll(&mut Context::from_waker(Waker::noop())) {
            Poll::Ready(Ok(Some(m))) => m,
            Poll::Ready(Ok(None)) => panic!("decode: no message"),
            Poll::Ready(Err(status)) => panic!("decode: {status}"),
            Poll::Pending => panic!("decode: pending"),
        }
    }

    #[test]
    fn image_messages_are_the_ones_with_frames() {
        assert!(carries_images::<v1::Observation>());
        assert!(carries_images::<v1::GroundRequest>());
        assert!(carries_images::<v1::SegmentRequest>());
        assert!(!carries_images::<v1::ObserveRequest>());
        assert!(!carries_images::<v1::StepBodyRequest>());
        assert!(!carries_images::<v1::RgbdFrame>(), "only top-level messages are decoded");
    }

    #[test]
    fn receive_buffer_holds_a_message_and_its_reservation() {
        assert_eq!(receive_buffer_bytes(0), DEFAULT_BUFFER_BYTES);
        assert_eq!(receive_buffer_bytes(100), DEFAULT_BUFFER_BYTES);
        let frame = 640 * 480 * 7 + 200;
        assert_eq!(receive_buffer_bytes(frame), 2 * frame + HEADER_BYTES);
        assert_eq!(receive_buffer_bytes(usize::MAX), MAX_START_BUFFER_BYTES);
    }

    /// Frames decode to the message that was sent, before and after the
    /// decoders learned their size, and the size learned covers them.
    #[test]
    fn frames_round_trip_and_size_the_next_buffer() {
        for (w, h) in [(4, 3), (640, 480), (320, 240), (1, 1)] {
            let msg = observation(w, h);
            for _ in 0..2 {
                assert_eq!(round_trip(msg.clone()), msg, "{w}x{h}");
                let learned = LARGEST_IMAGE_MESSAGE.load(Ordering::Relaxed);
                assert!(learned >= msg.encoded_len(), "{w}x{h}: learned {learned}");
            }
        }
        let small = v1::ObserveRequest { state_only: true };
        assert_eq!(round_trip(small), small);
    }
}
