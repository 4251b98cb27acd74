//! Requests a typed tonic client cannot send: pre-encoded message bytes, and calls over plain
//! HTTP/2 with headers tonic would handle itself.
//!
//! Included by path (`#[path = "common/raw_grpc.rs"] mod raw_grpc;`) beside `mod common;`.
#![allow(dead_code)]

use reward_server::proto::EmbedResponse;
use tonic::Code;

use crate::common::TestServer;

/// Sends pre-encoded bytes as a request, so tests can send what a typed client cannot.
mod raw_codec {
    use bytes::{BufMut, Bytes};
    use tonic::Status;
    use tonic::codec::{Codec, EncodeBuf, Encoder};

    pub struct RawCodec<U>(pub std::marker::PhantomData<U>);

    pub struct RawEncoder;
    impl Encoder for RawEncoder {
        type Item = Bytes;
        type Error = Status;
        fn encode(&mut self, item: Bytes, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
            dst.put_slice(&item);
            Ok(())
        }
    }

    impl<U: prost::Message + Default + Send + 'static> Codec for RawCodec<U> {
        type Encode = Bytes;
        type Decode = U;
        type Encoder = RawEncoder;
        type Decoder = tonic_prost::ProstDecoder<U>;
        fn encoder(&mut self) -> RawEncoder {
            RawEncoder
        }
        fn decoder(&mut self) -> Self::Decoder {
            tonic_prost::ProstDecoder::default()
        }
    }
}

/// Sends `body` as the message of an Embed request; `limit_client` keeps tonic's own limit on
/// the size of what it sends.
pub async fn send_raw_embed(
    server: &TestServer,
    body: Vec<u8>,
    limit_client: bool,
) -> Result<EmbedResponse, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(server.channel().await);
    if !limit_client {
        grpc = grpc.max_encoding_message_size(usize::MAX);
    }
    grpc.ready().await.unwrap();
    grpc.unary(
        tonic::Request::new(bytes::Bytes::from(body)),
        http::uri::PathAndQuery::from_static("/reward.v1.RewardService/Embed"),
        raw_codec::RawCodec::<EmbedResponse>(std::marker::PhantomData),
    )
    .await
    .map(|r| r.into_inner())
}

/// One unary gRPC call over plain HTTP/2; returns the status code the server answered.
pub async fn raw_grpc_call(
    addr: &str,
    path: &str,
    message: Vec<u8>,
    headers: &[(&str, &str)],
) -> Code {
    use http_body_util::BodyExt;
    let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut sender, connection) = hyper::client::conn::http2::handshake(
        hyper_util::rt::TokioExecutor::new(),
        hyper_util::rt::TokioIo::new(stream),
    )
    .await
    .unwrap();
    tokio::spawn(connection);
    let mut body = vec![0u8];
    body.extend((message.len() as u32).to_be_bytes());
    body.extend(message);
    let mut request = http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (name, value) in headers {
        request = request.header(*name, *value);
    }
    let request = request
        .body(http_body_util::Full::new(bytes::Bytes::from(body)))
        .unwrap();
    let response = sender.send_request(request).await.unwrap();
    let head = response.headers().clone();
    let trailers = response
        .into_body()
        .collect()
        .await
        .unwrap()
        .trailers()
        .cloned();
    tonic::Status::from_header_map(&head)
        .or_else(|| trailers.as_ref().and_then(tonic::Status::from_header_map))
        .map_or(Code::Ok, |s| s.code())
}
