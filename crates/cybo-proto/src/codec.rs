//! The gRPC codec of the generated clients and servers: tonic-prost's
//! `application/grpc+proto` with one change on the encode side.
//!
//! tonic hands the encoder a buffer of 8 KiB and prost grows it as it writes,
//! so a 640×480 RGB-D observation (RGB, depth and ids, ~2.1 MB) was copied
//! again at each doubling of the buffer. [`Encoder`] reserves the message's
//! exact encoded length first, so each message is written once. The bytes on
//! the wire are the same. (Image payloads decode as `bytes::Bytes`, a slice of
//! the receive buffer rather than a copy; see `build.rs`.)

use prost::Message;
use std::marker::PhantomData;
use tonic::Status;
use tonic::codec::{Codec as TonicCodec, EncodeBuf};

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
    type Decoder = tonic_prost::ProstDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        Encoder { _pd: PhantomData }
    }

    fn decoder(&mut self) -> Self::Decoder {
        tonic_prost::ProstDecoder::default()
    }
}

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
