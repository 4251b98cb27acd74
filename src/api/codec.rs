//! The gRPC codec: prost encoding, with decode errors that tell the caller what was wrong.
//!
//! tonic's stock prost codec answers an undecodable request with INTERNAL and prost's terse text.
//! A request that is not valid protobuf, or a `string` field that is not UTF-8, is the caller's
//! mistake, so this codec answers INVALID_ARGUMENT and names the field and item index
//! (`texts[3] is not valid UTF-8`), found by walking the wire bytes with the service's own
//! descriptor set.

use std::marker::PhantomData;
use std::sync::OnceLock;

use bytes::{Buf, Bytes};
use prost::Message;
use prost::encoding::{WireType, decode_key, decode_varint};
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FileDescriptorSet};
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::ProstEncoder;

/// A prost codec whose decode errors are INVALID_ARGUMENT with a precise message.
#[derive(Debug, Clone, Default)]
pub(crate) struct RequestCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Codec for RequestCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = RequestDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        RequestDecoder(PhantomData)
    }
}

/// Decodes one message, explaining failures.
#[derive(Debug, Clone, Default)]
pub(crate) struct RequestDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for RequestDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let bytes = buf.copy_to_bytes(buf.remaining());
        match U::decode(bytes.clone()) {
            Ok(item) => Ok(Some(item)),
            Err(e) => Err(Status::invalid_argument(explain(&bytes, &e))),
        }
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

fn descriptors() -> &'static FileDescriptorSet {
    static SET: OnceLock<FileDescriptorSet> = OnceLock::new();
    SET.get_or_init(|| {
        FileDescriptorSet::decode(crate::proto::FILE_DESCRIPTOR_SET).unwrap_or_default()
    })
}

fn message_descriptor(name: &str) -> Option<&'static DescriptorProto> {
    descriptors()
        .file
        .iter()
        .flat_map(|f| &f.message_type)
        .find(|m| m.name() == name)
}

/// Turns prost's error into a message naming the offending field, with item indices.
pub(crate) fn explain(bytes: &[u8], error: &prost::DecodeError) -> String {
    let text = error.to_string();
    let detail = text
        .strip_prefix("failed to decode Protobuf message: ")
        .unwrap_or(&text);
    // prost lists (Message.field) frames innermost first, then the description.
    let frames: Vec<(&str, &str)> = detail
        .split(": ")
        .map_while(|part| {
            let (m, f) = part.split_once('.')?;
            (!m.is_empty()
                && m.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && f.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
            .then_some((m, f))
        })
        .collect();
    if detail.contains("not UTF-8") && !frames.is_empty() {
        let path: Vec<_> = frames.iter().rev().copied().collect();
        if let Some(location) = locate_bad_utf8(bytes, &path) {
            return format!("{location} is not valid UTF-8");
        }
    }
    format!("request is not a valid protobuf message: {detail}")
}

/// Finds the first item along `path` (outermost frame first) whose string is not UTF-8.
fn locate_bad_utf8(mut buf: &[u8], path: &[(&str, &str)]) -> Option<String> {
    let (message, field) = path[0];
    let descriptor = message_descriptor(message)?;
    let fd = descriptor.field.iter().find(|f| f.name() == field)?;
    let repeated = fd.label() == Label::Repeated;
    let mut index = 0usize;
    while buf.has_remaining() {
        let (number, wire_type) = decode_key(&mut buf).ok()?;
        let payload = skip_field(&mut buf, wire_type)?;
        if number != fd.number() as u32 {
            continue;
        }
        let name = if repeated {
            format!("{field}[{index}]")
        } else {
            field.to_string()
        };
        index += 1;
        let payload = payload?;
        let bad = if path.len() == 1 {
            (fd.r#type() == Type::String && std::str::from_utf8(&payload).is_err()).then_some(name)
        } else {
            locate_bad_utf8(&payload, &path[1..]).map(|inner| format!("{name}.{inner}"))
        };
        if bad.is_some() {
            return bad;
        }
    }
    None
}

/// Advances past one field's value; returns the payload of a length-delimited field.
fn skip_field(buf: &mut &[u8], wire_type: WireType) -> Option<Option<Bytes>> {
    match wire_type {
        WireType::Varint => decode_varint(buf).ok().map(|_| None),
        WireType::SixtyFourBit => (buf.remaining() >= 8).then(|| buf.advance(8)).map(|_| None),
        WireType::ThirtyTwoBit => (buf.remaining() >= 4).then(|| buf.advance(4)).map(|_| None),
        WireType::LengthDelimited => {
            let len = usize::try_from(decode_varint(buf).ok()?).ok()?;
            (buf.remaining() >= len).then(|| Some(buf.copy_to_bytes(len)))
        }
        WireType::StartGroup | WireType::EndGroup => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{EmbedRequest, SimilarityRequest};

    /// Encodes `msg`, then corrupts the first occurrence of `needle` into invalid UTF-8.
    fn corrupt(msg: impl Message, needle: &[u8]) -> Vec<u8> {
        let mut bytes = msg.encode_to_vec();
        let at = bytes
            .windows(needle.len())
            .position(|w| w == needle)
            .unwrap();
        bytes[at] = 0xff;
        bytes
    }

    #[test]
    fn names_the_repeated_item_that_is_not_utf8() {
        let req = EmbedRequest {
            images: vec![],
            texts: vec!["fine".into(), "also fine".into(), "XXbad".into()],
        };
        let bytes = corrupt(req, b"XX");
        let err = EmbedRequest::decode(&bytes[..]).unwrap_err();
        assert_eq!(explain(&bytes, &err), "texts[2] is not valid UTF-8");
    }

    #[test]
    fn names_a_singular_field() {
        let req = SimilarityRequest {
            text: "XXa red snake".into(),
            ..Default::default()
        };
        let bytes = corrupt(req, b"XX");
        let err = SimilarityRequest::decode(&bytes[..]).unwrap_err();
        assert_eq!(explain(&bytes, &err), "text is not valid UTF-8");
    }

    #[test]
    fn garbage_is_described_as_invalid_protobuf() {
        let bytes = [0x0a, 0xff, 0xff, 0xff];
        let err = EmbedRequest::decode(&bytes[..]).unwrap_err();
        let msg = explain(&bytes, &err);
        assert!(
            msg.starts_with("request is not a valid protobuf message"),
            "{msg}"
        );
    }
}
