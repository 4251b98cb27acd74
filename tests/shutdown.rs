//! Shutdown of the real binary: after SIGTERM health says NOT_SERVING at once while new calls are
//! still accepted and served for `--drain-delay`; then the requests in flight finish and it exits
//! 0, within `--shutdown-grace` whatever connections are open (silent ones, a stream whose body
//! never ends), at once when only idle connections are; a second SIGTERM exits at once.

mod common;

use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{TestServer, frame, stuck_stream};
use reward_server::proto::{EmbedRequest, InfoRequest};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

/// Longest a test waits for the server to count a request it has sent in flight.
const IN_FLIGHT_WAIT: Duration = Duration::from_secs(20);

/// Opens a TCP connection that never says anything.
fn silent_connection(addr: &str) -> TcpStream {
    TcpStream::connect(addr).unwrap()
}

#[tokio::test]
async fn sigterm_drains_in_flight_requests_and_exits_zero() {
    let mut server = TestServer::start(&[]);
    let mut client = server.client().await;
    let images: Vec<_> = (0..64).map(|i| frame(320, 240, i)).collect();
    let in_flight = tokio::spawn(async move {
        client
            .embed(EmbedRequest {
                images,
                texts: vec![],
            })
            .await
    });
    // Once the server counts the request in flight, ask it to stop.
    server
        .wait_for_metric("reward_requests_in_flight", |n| n >= 1.0, IN_FLIGHT_WAIT)
        .await;
    let status = tokio::task::spawn_blocking(move || {
        let status = server.terminate();
        (status, server.stderr())
    });
    let response = in_flight
        .await
        .unwrap()
        .expect("the in-flight request completes");
    assert_eq!(response.into_inner().images.len(), 64);
    let (status, stderr) = status.await.unwrap();
    assert!(status.success(), "exit {status:?}; stderr {stderr:?}");
}

#[tokio::test]
async fn after_sigterm_health_is_not_serving_while_new_calls_still_succeed_for_the_drain_delay() {
    let mut server = TestServer::start(&["--drain-delay", "2s"]);
    let mut health = HealthClient::new(server.channel().await);
    let status = |r: tonic_health::pb::HealthCheckResponse| r.status;
    let check = HealthCheckRequest {
        service: String::new(),
    };
    assert_eq!(
        status(health.check(check.clone()).await.unwrap().into_inner()),
        ServingStatus::Serving as i32
    );
    server.signal_term();
    let asked = Instant::now();
    // Health turns NOT_SERVING at once (well inside the delay).
    loop {
        let now = status(health.check(check.clone()).await.unwrap().into_inner());
        if now == ServingStatus::NotServing as i32 {
            break;
        }
        assert!(
            asked.elapsed() < Duration::from_secs(1),
            "health still {now}"
        );
        tokio::task::yield_now().await;
    }
    // A balancer that has not noticed yet still routes here: a new connection is accepted and
    // served.
    let mut fresh = server.client().await;
    fresh
        .info(InfoRequest {})
        .await
        .expect("served during the drain delay");
    assert!(
        asked.elapsed() < Duration::from_secs(2),
        "the checks above ran inside the delay"
    );
    let exit = server
        .wait_exit(Duration::from_secs(15))
        .expect("the server exits after the delay and the drain");
    assert!(exit.success(), "{exit:?}");
    assert!(
        asked.elapsed() >= Duration::from_secs(2),
        "it served for the whole delay"
    );
}

/// Silent and half-open connections used to hold SIGTERM up forever.
#[tokio::test]
async fn sigterm_finishes_within_the_grace_whatever_is_open() {
    // A stuck stream counts as in flight: the grace bounds it.
    let mut server = TestServer::start(&["--shutdown-grace", "2s"]);
    let silent: Vec<_> = (0..20).map(|_| silent_connection(&server.addr)).collect();
    let stuck = stuck_stream(&server.addr);
    server
        .wait_for_metric("reward_requests_in_flight", |n| n >= 1.0, IN_FLIGHT_WAIT)
        .await;
    let started = Instant::now();
    server.signal_term();
    let status = server
        .wait_exit(Duration::from_secs(4))
        .expect("exits within the grace plus 2 s");
    assert!(status.success(), "{status:?}");
    eprintln!(
        "exited {:?} after SIGTERM with a stuck stream",
        started.elapsed()
    );
    drop((silent, stuck));

    // Idle connections alone do not count: no need to wait for the grace at all.
    let mut server = TestServer::start(&["--shutdown-grace", "30s"]);
    let silent: Vec<_> = (0..20).map(|_| silent_connection(&server.addr)).collect();
    let _client = server.client().await;
    let started = Instant::now();
    server.signal_term();
    let status = server
        .wait_exit(Duration::from_secs(3))
        .expect("exits at once when nothing is in flight");
    assert!(status.success(), "{status:?}");
    eprintln!(
        "exited {:?} after SIGTERM with idle connections",
        started.elapsed()
    );
    drop(silent);
}

/// A second SIGTERM means now, even with requests in flight.
#[tokio::test]
async fn a_second_sigterm_exits_at_once() {
    let mut server = TestServer::start(&["--shutdown-grace", "60s"]);
    let _stuck = stuck_stream(&server.addr);
    server
        .wait_for_metric("reward_requests_in_flight", |n| n >= 1.0, IN_FLIGHT_WAIT)
        .await;
    server.signal_term();
    server
        .wait_for_log("shutdown requested", Duration::from_secs(10))
        .await;
    // The first signal is taken; the server must still be running 300 ms on (this wait is the
    // window under test, not a synchronisation).
    assert!(
        server.wait_exit(Duration::from_millis(300)).is_none(),
        "the grace is 60 s"
    );
    server.signal_term();
    let status = server
        .wait_exit(Duration::from_secs(2))
        .expect("a second signal exits at once");
    assert!(!status.success());
}
