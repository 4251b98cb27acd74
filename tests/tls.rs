//! TLS and mutual TLS against the real binary, with certificates made per test (rcgen): TLS
//! served and plaintext not, client certificates from the right CA only, and certificates that
//! rotate without dropping connections. Unusable files at start are in `startup.rs`, a handshake
//! flood in `connections.rs`.

#[path = "common/certs.rs"]
mod certs;
mod common;
#[path = "common/tls_files.rs"]
mod tls_files;

use std::time::{Duration, Instant};

use certs::{Ca, write_atomically};
use reward_server::proto::InfoRequest;
use reward_server::proto::reward_service_client::RewardServiceClient;
use tls_files::{Files, info_ok, tls_client};
use tonic::transport::Channel;

#[tokio::test]
async fn tls_serves_and_plaintext_does_not() {
    let ca = Ca::new("test CA");
    let files = Files::new(&ca.issue(false));
    let server = files.serve(&[]);
    // The security series exist from the start, at 0.
    let metrics = server.metrics();
    for series in [
        "reward_tls_handshake_failures_total 0",
        "reward_tls_reloads_total{result=\"error\"} 0",
        "reward_connections_closed_total{reason=\"idle\"} 0",
    ] {
        assert!(
            metrics.lines().any(|l| l == series),
            "{series} in {metrics}"
        );
    }
    let mut client = tls_client(&server.addr, &ca, None).await.unwrap();
    assert!(info_ok(&mut client).await);
    // A plaintext client gets no answer from a TLS port.
    let plain = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(2))
        .connect()
        .await;
    if let Ok(channel) = plain {
        assert!(
            RewardServiceClient::new(channel)
                .info(InfoRequest {})
                .await
                .is_err()
        );
    }
    // Counted as a failed handshake.
    server
        .wait_for_metric(
            "reward_tls_handshake_failures_total",
            |n| n >= 1.0,
            Duration::from_secs(5),
        )
        .await;
    // A client that does not trust the certificate's CA is refused.
    assert!(
        tls_client(&server.addr, &Ca::new("other CA"), None)
            .await
            .is_err()
            || {
                let mut c = tls_client(&server.addr, &Ca::new("other CA"), None)
                    .await
                    .unwrap();
                !info_ok(&mut c).await
            }
    );
}

#[tokio::test]
async fn mutual_tls_requires_a_client_certificate_from_the_ca() {
    let server_ca = Ca::new("server CA");
    let client_ca = Ca::new("client CA");
    let files = Files::new(&server_ca.issue(false));
    write_atomically(&files.dir.path().join("clients.pem"), &client_ca.pem());
    let server = files.serve(&["--tls-client-ca", &files.path("clients.pem")]);
    let refused = |r: Result<RewardServiceClient<Channel>, _>| async move {
        match r {
            Err(_) => true,
            Ok(mut c) => !info_ok(&mut c).await,
        }
    };
    assert!(refused(tls_client(&server.addr, &server_ca, None).await).await);
    let stranger = Ca::new("stranger CA").issue(true);
    assert!(refused(tls_client(&server.addr, &server_ca, Some(&stranger)).await).await);
    let trainer = client_ca.issue(true);
    let mut client = tls_client(&server.addr, &server_ca, Some(&trainer))
        .await
        .unwrap();
    assert!(info_ok(&mut client).await);
}

#[tokio::test]
async fn certificates_rotate_without_dropping_connections() {
    let first = Ca::new("first CA");
    let files = Files::new(&first.issue(false));
    let server = files.serve(&[]);
    let mut before = tls_client(&server.addr, &first, None).await.unwrap();
    assert!(info_ok(&mut before).await);

    // A broken file is logged and the old certificate kept.
    write_atomically(&files.dir.path().join("tls.key"), "not a key\n");
    server
        .wait_for_metric(
            "reward_tls_reloads_total{result=\"error\"}",
            |n| n >= 1.0,
            Duration::from_secs(10),
        )
        .await;
    let mut still = tls_client(&server.addr, &first, None).await.unwrap();
    assert!(info_ok(&mut still).await);

    // cert-manager writes a certificate from another CA.
    let second = Ca::new("second CA");
    let (cert, key) = second.issue(false);
    write_atomically(&files.dir.path().join("tls.crt"), &cert);
    write_atomically(&files.dir.path().join("tls.key"), &key);
    let started = Instant::now();
    loop {
        if let Ok(mut c) = tls_client(&server.addr, &second, None).await
            && info_ok(&mut c).await
        {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "the new certificate never served"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The connection made before the rotation is still open and served.
    assert!(info_ok(&mut before).await);
    assert!(server.metric("reward_tls_reloads_total{result=\"ok\"}") >= 1.0);
    assert!(server.metric("reward_tls_reloads_total{result=\"error\"}") >= 1.0);
}
