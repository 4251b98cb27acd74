//! Draining behind a balancer that polls health: after SIGTERM the server says NOT_SERVING at
//! once but keeps accepting and serving for `--drain-delay`, and only then drains and exits.

mod common;

use std::time::{Duration, Instant};

use common::TestServer;
use reward_server::proto::InfoRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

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
