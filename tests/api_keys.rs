//! API keys against the real binary: every RPC but health needs one, a wrong or missing key is
//! UNAUTHENTICATED without echoing it, the key file rotates without a restart, and no key is ever
//! logged.

mod common;

use std::time::Duration;

use common::{TestServer, frame};
use reward_server::proto::{EmbedRequest, InfoRequest};
use tonic::Code;
use tonic::metadata::MetadataValue;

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
    server
        .wait_for_metric(
            r#"reward_api_key_reloads_total{result="ok"}"#,
            |n| n >= 1.0,
            Duration::from_secs(5),
        )
        .await;
    assert!(
        client
            .info(info_with_key(Some("key-two-longer-91c2")))
            .await
            .is_ok(),
        "the new key works once the reload is counted"
    );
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
