//! `--header-timeout`: a request whose HEADERS never complete (a HEADERS frame without
//! END_HEADERS and no CONTINUATION that ends it) is not idle, so the idle timeout would let it
//! hold its connection for minutes; the header deadline closes it, counted by reason.

mod common;

use std::io::Write;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{TestServer, closed_within};
use reward_server::proto::InfoRequest;

/// An HTTP/2 frame header and `payload` zero bytes.
fn frame(kind: u8, flags: u8, stream: u32, payload: usize) -> Vec<u8> {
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
    s.write_all(&frame(0x4, 0, 0, 0)).unwrap(); // SETTINGS
    // HEADERS on stream 1 without END_HEADERS (0x4): the block stays open.
    s.write_all(&frame(0x1, 0, 1, 8)).unwrap();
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
    let series = r#"reward_connections_closed_total{reason="header"}"#;
    let asked = Instant::now();
    while server.metric(series) < 1.0 {
        assert!(
            asked.elapsed() < Duration::from_secs(5),
            "{series} is not counted"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Others are served as before, and a complete request on a slow connection is untouched.
    let mut client = server.client().await;
    client.info(InfoRequest {}).await.expect("served");
    tokio::time::sleep(Duration::from_millis(1300)).await;
    client.info(InfoRequest {}).await.expect("still served");
}
