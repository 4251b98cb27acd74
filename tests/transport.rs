//! The transport's own defences against the real binary: API keys, HTTP/2 settings, connection
//! deadlines (silent, slow-loris and idle connections) and the server-side request timeout.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{TestServer, closed_within, frame};
use reward_server::proto::{EmbedRequest, InfoRequest};
use tonic::Code;
use tonic::metadata::MetadataValue;

const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

fn info_with_key(key: Option<&str>) -> tonic::Request<InfoRequest> {
    let mut request = tonic::Request::new(InfoRequest {});
    if let Some(key) = key {
        let value: MetadataValue<_> = format!("Bearer {key}").parse().unwrap();
        request.metadata_mut().insert("authorization", value);
    }
    request
}

#[tokio::test]
async fn api_keys_guard_every_rpc_but_health_and_rotate_without_restart() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "# the training cluster\nkey-one-7f3a\n").unwrap();
    let server = TestServer::start(&["--api-key-file", keys.to_str().unwrap()]);
    let mut client = server.client().await;

    let missing = client.info(info_with_key(None)).await.unwrap_err();
    assert_eq!(missing.code(), Code::Unauthenticated, "{missing:?}");
    assert!(
        missing.message().contains("authorization: Bearer"),
        "{missing:?}"
    );
    let wrong = client
        .info(info_with_key(Some("key-one-7f3b")))
        .await
        .unwrap_err();
    assert_eq!(wrong.code(), Code::Unauthenticated);
    assert!(
        !wrong.message().contains("key-one"),
        "the key is echoed: {wrong:?}"
    );
    assert!(
        client
            .info(info_with_key(Some("key-one-7f3a")))
            .await
            .is_ok()
    );

    // Health stays open for probes; reflection needs a key like the reward RPCs.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    assert!(
        health
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .is_ok()
    );
    let embed = client
        .embed(EmbedRequest {
            images: vec![frame(8, 8, 0)],
            texts: vec![],
        })
        .await
        .unwrap_err();
    assert_eq!(embed.code(), Code::Unauthenticated);

    // Rotation: the new key works and the old one stops, with no restart.
    std::fs::write(&keys, "key-two-longer-91c2\n").unwrap();
    let started = Instant::now();
    while client
        .info(info_with_key(Some("key-two-longer-91c2")))
        .await
        .is_err()
    {
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "the new key never took effect"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let old = client
        .info(info_with_key(Some("key-one-7f3a")))
        .await
        .unwrap_err();
    assert_eq!(old.code(), Code::Unauthenticated);

    assert!(server.metric("reward_auth_refused_total{reason=\"missing\"}") >= 2.0);
    assert!(server.metric("reward_auth_refused_total{reason=\"invalid\"}") >= 2.0);
    assert!(server.metric("reward_requests_total{rpc=\"Info\",status=\"unauthenticated\"}") >= 3.0);
    let stderr = server.stderr().join("\n");
    assert!(
        !stderr.contains("key-one") && !stderr.contains("key-two"),
        "{stderr}"
    );
}

/// Reads the server's first SETTINGS frame on a raw connection; returns its (id, value) pairs.
fn server_settings(addr: &str) -> Vec<(u16, u32)> {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(PREFACE).unwrap();
    s.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]).unwrap();
    let mut header = [0u8; 9];
    s.read_exact(&mut header).unwrap();
    assert_eq!(header[3], 4, "the server's first frame is SETTINGS");
    let len = u32::from_be_bytes([0, header[0], header[1], header[2]]) as usize;
    let mut payload = vec![0u8; len];
    s.read_exact(&mut payload).unwrap();
    payload
        .chunks_exact(6)
        .map(|c| {
            (
                u16::from_be_bytes([c[0], c[1]]),
                u32::from_be_bytes([c[2], c[3], c[4], c[5]]),
            )
        })
        .collect()
}

#[tokio::test]
async fn streams_per_connection_are_advertised() {
    let server = TestServer::start(&["--max-concurrent-streams", "17"]);
    let settings = server_settings(&server.addr);
    // SETTINGS_MAX_CONCURRENT_STREAMS is 0x3.
    assert!(settings.contains(&(3, 17)), "{settings:?}");
}

/// Whether the server has closed `s` (EOF or a reset), waiting up to `limit`.

#[tokio::test]
async fn silent_slow_and_idle_connections_are_closed_and_cost_callers_nothing() {
    let server = TestServer::start(&["--handshake-timeout", "1s", "--idle-timeout", "2s"]);
    // 500 connections that never say hello, and slow-loris ones: the preface, then a HEADERS
    // frame that never ends (no END_HEADERS, no CONTINUATION).
    let mut silent: Vec<_> = (0..500)
        .map(|_| TcpStream::connect(&server.addr).unwrap())
        .collect();
    let mut slow: Vec<_> = (0..20)
        .map(|_| {
            let mut s = TcpStream::connect(&server.addr).unwrap();
            s.write_all(PREFACE).unwrap();
            s.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]).unwrap();
            s.write_all(&[0, 0, 40, 1, 0, 0, 0, 0, 1, 0x82]).unwrap();
            s
        })
        .collect();
    // A normal caller keeps its latency meanwhile.
    let mut client = server.client().await;
    let mut worst = Duration::ZERO;
    for _ in 0..20 {
        let t = Instant::now();
        client.info(InfoRequest {}).await.unwrap();
        worst = worst.max(t.elapsed());
    }
    eprintln!("slowest Info with 520 hostile connections open: {worst:?}");
    assert!(worst < Duration::from_millis(500), "{worst:?}");
    // The silent ones go after the handshake timeout, the slow ones after the idle timeout.
    let started = Instant::now();
    for s in silent.iter_mut() {
        assert!(
            closed_within(s, Duration::from_secs(4)),
            "a silent connection stayed open"
        );
    }
    for s in slow.iter_mut() {
        assert!(
            closed_within(s, Duration::from_secs(5)),
            "a slow-loris connection stayed open"
        );
    }
    eprintln!(
        "all hostile connections closed {:?} after the check began",
        started.elapsed()
    );
    assert!(server.metric("reward_connections_closed_total{reason=\"handshake\"}") >= 500.0);
    assert!(server.metric("reward_connections_closed_total{reason=\"idle\"}") >= 20.0);
    // The caller's own connection was busy or recent and still works.
    assert!(client.info(InfoRequest {}).await.is_ok());
}

#[tokio::test]
async fn a_busy_connection_is_never_idle() {
    let idle = Duration::from_millis(300);
    let server = TestServer::start(&["--idle-timeout", "300ms", "--max-batch", "1"]);
    // One request that runs longer than the idle timeout, on a fresh connection (an idle one
    // would rightly be closed while the frames are made). 48 frames took 0.57 s on an idle
    // machine, under the 0.6 s this needs; 128 leave a margin.
    let request = EmbedRequest {
        images: (0..128).map(|i| frame(320, 240, i)).collect(),
        texts: vec![],
    };
    let mut client = server.client().await;
    let started = Instant::now();
    let response = client.embed(request).await.unwrap().into_inner();
    assert_eq!(response.images.len(), 128);
    let took = started.elapsed();
    assert!(
        took > 2 * idle,
        "the request ({took:?}) must outlast the idle timeout to test it"
    );
}

#[tokio::test]
async fn the_server_side_request_timeout_applies_without_a_caller_deadline() {
    let server = TestServer::start(&["--request-timeout", "200ms", "--max-batch", "1"]);
    let request = EmbedRequest {
        images: (0..64).map(|i| frame(320, 240, i)).collect(),
        texts: vec![],
    };
    let status = server.client().await.embed(request).await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("--request-timeout"), "{status:?}");
}

/// A peer that completes the HTTP/2 handshake and then never answers a PING (a half-dead NAT
/// mapping, a frozen process) is closed once a keepalive ping goes unanswered.
#[tokio::test]
async fn a_peer_that_never_answers_keepalive_pings_is_closed() {
    let server = TestServer::start(&[
        "--http2-keepalive-interval",
        "1s",
        "--http2-keepalive-timeout",
        "1s",
        // Long enough that only the keepalive can close it.
        "--idle-timeout",
        "60s",
    ]);
    let mut mute = TcpStream::connect(&server.addr).unwrap();
    mute.write_all(PREFACE).unwrap();
    mute.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]).unwrap();
    // It reads what the server sends (SETTINGS, PINGs) and never acknowledges anything.
    let started = Instant::now();
    assert!(
        closed_within(&mut mute, Duration::from_secs(8)),
        "a peer that answers no ping stayed open"
    );
    let took = started.elapsed();
    eprintln!("closed {took:?} after the handshake");
    assert!(
        took >= Duration::from_secs(1),
        "closed before any ping was due: {took:?}"
    );
    // A real client answers the pings and keeps its connection past several intervals.
    let mut client = server.client().await;
    client.info(InfoRequest {}).await.unwrap();
    tokio::time::sleep(Duration::from_secs(4)).await;
    assert!(client.info(InfoRequest {}).await.is_ok());
}
