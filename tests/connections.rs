//! Connections against the real binary: the advertised stream limit; silent, slow-loris and idle
//! connections closed by the handshake and idle timeouts while a normal caller keeps its latency
//! (plain and TLS); HEADERS that never complete closed at `--header-timeout`; a busy connection
//! never taken for idle; a peer that answers no keepalive ping; bursts of streams reset before
//! the server accepted them (an honest burst of cancellations kept, a rapid-reset flood closed);
//! and running out of file descriptors.

#[path = "common/certs.rs"]
mod certs;
mod common;
#[path = "common/tls_files.rs"]
mod tls_files;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use certs::Ca;
use common::{TestServer, closed_within, embed_images, frame};
use reward_server::proto::{EmbedRequest, InfoRequest};
use tls_files::{Files, info_ok, tls_client};

const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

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

/// Hundreds of connections that open the TLS port and never finish a handshake (silent ones and
/// ones that send half a ClientHello) are closed within --handshake-timeout, each in its own task,
/// while a real TLS client keeps its latency.
#[tokio::test]
async fn a_tls_handshake_flood_is_closed_and_costs_callers_nothing() {
    use std::io::Write;
    let ca = Ca::new("test CA");
    let files = Files::new(&ca.issue(false));
    let server = files.serve(&["--handshake-timeout", "1s"]);
    let mut hostile: Vec<std::net::TcpStream> = (0..300)
        .map(|i| {
            let mut s = std::net::TcpStream::connect(&server.addr).unwrap();
            if i % 3 == 0 {
                // A TLS record header announcing a 512-byte handshake message, then nothing.
                s.write_all(&[0x16, 0x03, 0x01, 0x02, 0x00, 0x01, 0x00, 0x01, 0xfc])
                    .unwrap();
            }
            s
        })
        .collect();
    let mut client = tls_client(&server.addr, &ca, None).await.unwrap();
    let mut worst = Duration::ZERO;
    for _ in 0..20 {
        let t = Instant::now();
        assert!(info_ok(&mut client).await);
        worst = worst.max(t.elapsed());
    }
    eprintln!("slowest TLS Info with 300 stalled handshakes open: {worst:?}");
    assert!(worst < Duration::from_millis(500), "{worst:?}");
    // New TLS clients still get through while the flood is open.
    let mut fresh = tls_client(&server.addr, &ca, None).await.unwrap();
    assert!(info_ok(&mut fresh).await);
    for s in hostile.iter_mut() {
        assert!(
            common::closed_within(s, Duration::from_secs(5)),
            "a stalled TLS handshake stayed open"
        );
    }
    assert!(server.metric("reward_connections_closed_total{reason=\"handshake\"}") >= 300.0);
}

/// An HTTP/2 frame header and `payload` zero bytes.
fn h2_frame(kind: u8, flags: u8, stream: u32, payload: usize) -> Vec<u8> {
    let len = (payload as u32).to_be_bytes();
    let mut f = vec![len[1], len[2], len[3], kind, flags];
    f.extend(stream.to_be_bytes());
    f.resize(9 + payload, 0);
    f
}

#[tokio::test]
async fn headers_that_never_complete_are_closed_at_the_header_deadline() {
    let server = TestServer::start(&["--header-timeout", "1s", "--idle-timeout", "60s"]);
    let mut s = TcpStream::connect(&server.addr).unwrap();
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").unwrap();
    s.write_all(&h2_frame(0x4, 0, 0, 0)).unwrap(); // SETTINGS
    // HEADERS on stream 1 without END_HEADERS (0x4): the block stays open.
    s.write_all(&h2_frame(0x1, 0, 1, 8)).unwrap();
    let opened = Instant::now();
    assert!(
        closed_within(&mut s, Duration::from_secs(10)),
        "the connection is closed"
    );
    let took = opened.elapsed();
    assert!(
        took >= Duration::from_millis(900) && took < Duration::from_secs(8),
        "closed after {took:?}, at the 1 s header deadline, not the 60 s idle one"
    );
    server
        .wait_for_metric(
            r#"reward_connections_closed_total{reason="header"}"#,
            |n| n >= 1.0,
            Duration::from_secs(5),
        )
        .await;
    // Others are served as before, and a complete request on a slow connection is untouched.
    let mut client = server.client().await;
    client.info(InfoRequest {}).await.expect("served");
    // Past the 1 s header deadline: the span is what is under test, not a synchronisation.
    tokio::time::sleep(Duration::from_millis(1300)).await;
    client.info(InfoRequest {}).await.expect("still served");
}

/// A reward RPC whose message was announced and never finished gives back its request slot at
/// the header deadline, not at the 60 s request timeout.
#[tokio::test]
async fn a_request_body_that_stops_arriving_fails_at_the_header_deadline_and_frees_its_slot() {
    let server = TestServer::start(&[
        "--header-timeout",
        "1s",
        "--max-concurrent-requests",
        "1",
        "--max-waiting-requests",
        "0",
        "--idle-timeout",
        "60s",
    ]);
    let mut client = server.client().await;
    let opened = Instant::now();
    // The stuck Embed holds the only request slot until the deadline.
    let _stuck = server.hold_a_slot().await;
    let busy = client.info(InfoRequest {}).await.unwrap_err();
    assert_eq!(busy.code(), tonic::Code::ResourceExhausted, "{busy:?}");
    server
        .wait_for_metric(
            "reward_stalled_requests_total",
            |n| n >= 1.0,
            Duration::from_secs(10),
        )
        .await;
    let took = opened.elapsed();
    assert!(
        took >= Duration::from_millis(900) && took < Duration::from_secs(8),
        "failed after {took:?}, at the 1 s header deadline"
    );
    server
        .wait_for_metric(
            r#"reward_requests_total{rpc="Embed",status="deadline_exceeded"}"#,
            |n| n >= 1.0,
            Duration::from_secs(5),
        )
        .await;
    client
        .info(InfoRequest {})
        .await
        .expect("the slot is free again");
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
    // Several keepalive intervals pass: the time span is what is under test.
    tokio::time::sleep(Duration::from_secs(4)).await;
    assert!(client.info(InfoRequest {}).await.is_ok());
}

/// Out of file descriptors, the accept loop used to spin at 90% CPU without a word.
#[tokio::test]
async fn running_out_of_file_descriptors_backs_off() {
    let server = TestServer::start_with_fd_limit(64, &[]);
    let connections: Vec<_> = (0..100)
        .filter_map(|_| TcpStream::connect(&server.addr).ok())
        .collect();
    // Out of descriptors once the server says so (its metrics endpoint cannot accept either).
    let mut logged = server
        .wait_for_log("cannot accept connections", Duration::from_secs(10))
        .await;
    let (ticks, t) = (server.cpu_ticks(), Instant::now());
    // The 2 s the server's CPU time is measured over: what is under test, not a synchronisation.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let used = (server.cpu_ticks() - ticks) as f64 / 100.0 / t.elapsed().as_secs_f64();
    assert!(
        used < 0.25,
        "the idle server used {:.0}% of a core",
        used * 100.0
    );
    logged.extend(server.stderr());
    let warnings = logged
        .iter()
        .filter(|l| l.contains("cannot accept connections"))
        .count();
    assert!(
        (1..=6).contains(&warnings),
        "{warnings} warnings in 2 s and the wait for the first"
    );
    drop(connections);
    // No wait: the call's connection stays in the listen backlog until an accept succeeds (the
    // server retries every 100 ms), once the dropped connections have given their descriptors back.
    assert!(embed_images(&server, vec![frame(8, 8, 0)]).await.is_ok());
}

/// Opens a raw HTTP/2 connection and, in one write, opens `n` Info streams and resets each at
/// once (RST_STREAM CANCEL), as a client cancelling a burst of calls does; then reads the
/// server's frames for `listen` and returns the error code of its GOAWAY, if it sent one.
fn reset_burst(addr: &str, n: u32, listen: Duration) -> Option<u32> {
    let mut s = TcpStream::connect(addr).unwrap();
    let mut out = PREFACE.to_vec();
    out.extend_from_slice(&[0, 0, 0, 4, 0, 0, 0, 0, 0]);
    let block = common::grpc_request_headers("/reward.v1.RewardService/Info");
    for i in 0..n {
        let id = (2 * i + 1).to_be_bytes();
        let len = (block.len() as u32).to_be_bytes();
        // HEADERS, END_HEADERS (the body never starts), then RST_STREAM CANCEL (0x8).
        out.extend_from_slice(&[len[1], len[2], len[3], 1, 4, id[0], id[1], id[2], id[3]]);
        out.extend_from_slice(&block);
        out.extend_from_slice(&[0, 0, 4, 3, 0, id[0], id[1], id[2], id[3], 0, 0, 0, 8]);
    }
    s.write_all(&out).unwrap();
    s.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let until = Instant::now() + listen;
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    while Instant::now() < until {
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(k) => buf.extend_from_slice(&chunk[..k]),
            Err(_) => {}
        }
    }
    // Walk the frames: GOAWAY (type 7) carries its error code after the last stream id.
    let mut at = 0;
    while at + 9 <= buf.len() {
        let len = u32::from_be_bytes([0, buf[at], buf[at + 1], buf[at + 2]]) as usize;
        let kind = buf[at + 3];
        let payload = &buf[(at + 9).min(buf.len())..(at + 9 + len).min(buf.len())];
        if kind == 7 && payload.len() >= 8 {
            return Some(u32::from_be_bytes([
                payload[4], payload[5], payload[6], payload[7],
            ]));
        }
        at += 9 + len;
    }
    None
}

/// ENHANCE_YOUR_CALM, HTTP/2's error code for a peer that floods.
const ENHANCE_YOUR_CALM: u32 = 0xb;

/// A client that cancels 100 calls at once before the server took them keeps its connection
/// (h2's own limit, 20, would close it and fail every call on it with UNAVAILABLE), and a normal
/// caller is served meanwhile; past `--http2-max-pending-resets` the flood is closed.
#[tokio::test]
async fn a_burst_of_cancellations_keeps_its_connection_and_a_reset_flood_is_closed() {
    let server = TestServer::start(&[]);
    assert_eq!(
        reset_burst(&server.addr, 100, Duration::from_millis(800)),
        None,
        "100 cancellations within the default bound of 128"
    );
    server
        .client()
        .await
        .info(InfoRequest {})
        .await
        .expect("served");
    let strict = TestServer::start(&["--http2-max-pending-resets", "16"]);
    assert_eq!(
        reset_burst(&strict.addr, 100, Duration::from_secs(3)),
        Some(ENHANCE_YOUR_CALM),
        "past the bound the connection is closed as a flood"
    );
    strict
        .client()
        .await
        .info(InfoRequest {})
        .await
        .expect("other connections are served");
}
