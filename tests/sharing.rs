//! One server shared by many training jobs, against the real binary: tenants from headers, API
//! keys and client certificates; a greedy tenant never locks out a polite one; weights split
//! the batcher; quotas refuse with `QuotaFailure` and a `RetryInfo` that, honoured, succeeds; and
//! every error status carries `google.rpc.ErrorInfo`.
//!
//! Latency targets (the polite caller's p50 under load) are measured by
//! `reward-bench --tenants`, not here: these tests count outcomes, never time.

#[path = "common/certs.rs"]
mod certs;
mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::{TestServer, frame};
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{EmbedRequest, InfoRequest, ScoreTrajectoryRequest, Trajectory};
use tonic::transport::Channel;
use tonic::{Code, Request, Status};
use tonic_types::StatusExt;

/// Greedy callers: more than the 16 request slots and 8 places to wait for one that these tests
/// give the server (a tenant alone takes 6 places before the fair reserve), so the greedy tenant
/// holds all it may and is refused beyond. `reward-bench --tenants` measures the same with 64
/// callers and default flags.
const GREEDY: usize = 32;
/// Sequential calls of the polite caller.
const POLITE_CALLS: usize = 30;
/// The request slots of the fairness tests.
const SLOTS: &str = "16";
/// The places to wait for a request slot in the fairness tests.
const WAITING: &str = "8";

/// An Embed request of `n` small frames.
fn embed(n: u32, seed: u32) -> EmbedRequest {
    EmbedRequest {
        images: (0..n).map(|k| frame(32, 32, seed * 64 + k)).collect(),
        texts: vec![],
    }
}

/// `request` with the tenant header (and an API key, if given).
fn as_tenant<T>(request: T, tenant: Option<&str>, key: Option<&str>) -> Request<T> {
    let mut r = Request::new(request);
    if let Some(t) = tenant {
        r.metadata_mut()
            .insert("x-reward-tenant", t.parse().unwrap());
    }
    if let Some(k) = key {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {k}").parse().unwrap());
    }
    r
}

/// The `ErrorInfo` reason of a status; panics if it has none.
fn reason(s: &Status) -> String {
    let details = s.get_error_details();
    let info = details
        .error_info()
        .unwrap_or_else(|| panic!("no ErrorInfo on {s:?}"));
    assert_eq!(info.domain, "reward-server");
    info.reason.clone()
}

/// Greedy callers that loop until `stop`, counting outcomes by reason.
fn flood(
    channel: &Channel,
    callers: usize,
    tenant: Option<&'static str>,
    key: Option<&'static str>,
    stop: &Arc<AtomicBool>,
) -> (
    Vec<tokio::task::JoinHandle<()>>,
    Arc<AtomicUsize>,
    Arc<AtomicUsize>,
) {
    let (ok, refused) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let tasks = (0..callers)
        .map(|i| {
            let mut client = RewardServiceClient::new(channel.clone());
            let (stop, ok, refused) = (stop.clone(), ok.clone(), refused.clone());
            tokio::spawn(async move {
                while !stop.load(Ordering::Relaxed) {
                    match client
                        .embed(as_tenant(embed(2, i as u32), tenant, key))
                        .await
                    {
                        Ok(_) => ok.fetch_add(1, Ordering::Relaxed),
                        Err(s) => {
                            assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                            assert!(s.get_error_details().retry_info().is_some(), "{s:?}");
                            tokio::time::sleep(Duration::from_millis(2)).await;
                            refused.fetch_add(1, Ordering::Relaxed)
                        }
                    };
                }
            })
        })
        .collect();
    (tasks, ok, refused)
}

/// One polite caller's `calls` sequential requests: the refusals among them.
async fn polite_calls(
    channel: &Channel,
    calls: usize,
    tenant: Option<&str>,
    key: Option<&str>,
) -> Vec<Status> {
    let mut client = RewardServiceClient::new(channel.clone());
    let mut refused = Vec::new();
    for i in 0..calls {
        if let Err(s) = client
            .embed(as_tenant(embed(1, 9000 + i as u32), tenant, key))
            .await
        {
            refused.push(s);
        }
    }
    refused
}

/// Runs `greedy` flooding callers beside one polite caller; returns the polite refusals and the
/// greedy (ok, refused) counts.
async fn greedy_against_polite(
    server: &TestServer,
    greedy: (Option<&'static str>, Option<&'static str>),
    polite: (Option<&str>, Option<&str>),
    polite_channel: Channel,
) -> (Vec<Status>, usize, usize) {
    let stop = Arc::new(AtomicBool::new(false));
    let (tasks, ok, refused) = flood(&server.channel().await, GREEDY, greedy.0, greedy.1, &stop);
    // Wait until the greedy tenant is being refused: it holds all it may.
    let started = Instant::now();
    while refused.load(Ordering::Relaxed) == 0 && started.elapsed() < Duration::from_secs(30) {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let polite_refused = polite_calls(&polite_channel, POLITE_CALLS, polite.0, polite.1).await;
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.unwrap();
    }
    (
        polite_refused,
        ok.load(Ordering::Relaxed),
        refused.load(Ordering::Relaxed),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_polite_tenant_is_never_refused_while_a_greedy_one_floods() {
    let server = TestServer::start(&[
        "--max-concurrent-requests",
        SLOTS,
        "--max-waiting-requests",
        WAITING,
    ]);
    let channel = server.channel().await;
    let (polite, ok, refused) = greedy_against_polite(
        &server,
        (Some("sweep"), None),
        (Some("eval"), None),
        channel,
    )
    .await;
    assert!(polite.is_empty(), "polite refusals: {polite:?}");
    assert!(ok > 0 && refused > 0, "greedy ok {ok}, refused {refused}");
    let metrics = server.metrics();
    assert!(
        metrics
            .contains(r#"reward_tenant_refused_total{tenant="sweep",reason="TENANT_OVER_SHARE"}"#),
        "the greedy tenant's refusals are counted by reason"
    );
    assert!(server.metric(r#"reward_tenant_images_total{tenant="eval"}"#) >= POLITE_CALLS as f64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_from_api_keys_share_fairly_and_ignore_the_header() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(
        &keys,
        "greedy-key tenant=sweep\npolite-key tenant=eval weight=2\n",
    )
    .unwrap();
    let server = TestServer::start(&[
        "--api-key-file",
        keys.to_str().unwrap(),
        "--max-concurrent-requests",
        SLOTS,
        "--max-waiting-requests",
        WAITING,
    ]);
    // Key-file tenants are exported from the start.
    assert!(
        server
            .metrics()
            .contains(r#"reward_tenant_images_total{tenant="eval"} 0"#)
    );
    let channel = server.channel().await;
    let (polite, ok, refused) = greedy_against_polite(
        &server,
        // The greedy caller claims to be "eval" by header: the key decides.
        (Some("eval"), Some("greedy-key")),
        (None, Some("polite-key")),
        channel,
    )
    .await;
    assert!(polite.is_empty(), "polite refusals: {polite:?}");
    assert!(ok > 0 && refused > 0, "greedy ok {ok}, refused {refused}");
    assert!(
        server.metric(r#"reward_tenant_refused_total{tenant="eval",reason="TENANT_OVER_SHARE"}"#)
            == 0.0
    );
    assert!(
        server.metric(r#"reward_tenant_refused_total{tenant="sweep",reason="TENANT_OVER_SHARE"}"#)
            > 0.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_from_client_certificates_share_fairly() {
    let ca = certs::Ca::new("test CA");
    let dir = tempfile::tempdir().unwrap();
    let server_pair = ca.issue(false);
    certs::write_atomically(&dir.path().join("tls.crt"), &server_pair.0);
    certs::write_atomically(&dir.path().join("tls.key"), &server_pair.1);
    let ca_path = ca.write(dir.path(), "ca");
    let path = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let server = TestServer::start(&[
        "--tls-cert",
        &path("tls.crt"),
        "--tls-key",
        &path("tls.key"),
        "--tls-client-ca",
        &ca_path,
        "--tenant-from-client-cert",
        "--max-concurrent-requests",
        SLOTS,
        "--max-waiting-requests",
        WAITING,
    ]);
    let connect = |cn: &str| {
        let (cert, key) = ca.issue_client_named(cn);
        let tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(ca.pem()))
            .domain_name("localhost")
            .identity(tonic::transport::Identity::from_pem(cert, key));
        let addr = format!("https://{}", server.addr);
        async move {
            Channel::from_shared(addr)
                .unwrap()
                .tls_config(tls)
                .unwrap()
                .connect()
                .await
                .unwrap()
        }
    };
    let greedy_channel = connect("sweep job").await;
    let polite_channel = connect("eval").await;
    let stop = Arc::new(AtomicBool::new(false));
    let (tasks, ok, refused) = flood(&greedy_channel, GREEDY, Some("eval"), None, &stop);
    let started = Instant::now();
    while refused.load(Ordering::Relaxed) == 0 && started.elapsed() < Duration::from_secs(30) {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let polite = polite_calls(&polite_channel, POLITE_CALLS, None, None).await;
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.unwrap();
    }
    assert!(polite.is_empty(), "polite refusals: {polite:?}");
    assert!(ok.load(Ordering::Relaxed) > 0 && refused.load(Ordering::Relaxed) > 0);
    // The common name's space is not a tenant-name character: it becomes '_'.
    assert!(
        server.metric(
            r#"reward_tenant_refused_total{tenant="sweep_job",reason="TENANT_OVER_SHARE"}"#
        ) > 0.0
    );
    assert!(server.metric(r#"reward_tenant_images_total{tenant="eval"}"#) >= POLITE_CALLS as f64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn weights_three_to_one_split_the_batches_three_to_one() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "ka tenant=a weight=3\nkb tenant=b\n").unwrap();
    // One item per batch run, so both tenants keep a backlog queued and the order decides.
    let server = TestServer::start(&["--api-key-file", keys.to_str().unwrap(), "--max-batch", "4"]);
    let channel = server.channel().await;
    let stop = Arc::new(AtomicBool::new(false));
    let (ta, _, _) = flood(&channel, 24, None, Some("ka"), &stop);
    let (tb, _, _) = flood(&channel, 24, None, Some("kb"), &stop);
    // Let both saturate, then count images served in a window.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let before = (
        server.metric(r#"reward_tenant_images_total{tenant="a"}"#),
        server.metric(r#"reward_tenant_images_total{tenant="b"}"#),
    );
    tokio::time::sleep(Duration::from_secs(6)).await;
    let after = (
        server.metric(r#"reward_tenant_images_total{tenant="a"}"#),
        server.metric(r#"reward_tenant_images_total{tenant="b"}"#),
    );
    stop.store(true, Ordering::Relaxed);
    for t in ta.into_iter().chain(tb) {
        t.await.unwrap();
    }
    let (a, b) = (after.0 - before.0, after.1 - before.1);
    let share = a / (a + b);
    assert!(a + b > 100.0, "too little served to judge: {a} + {b}");
    assert!(
        (share - 0.75).abs() < 0.08,
        "a got {share:.3} of {a} + {b} images"
    );
}

#[tokio::test]
async fn a_tenant_over_its_quota_gets_quota_failure_and_a_retry_delay_that_works() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "k tenant=slow images-per-second=4\n").unwrap();
    let server = TestServer::start(&[
        "--api-key-file",
        keys.to_str().unwrap(),
        "--max-images-per-request",
        "4",
    ]);
    let mut client = server.client().await;
    client
        .embed(as_tenant(embed(4, 1), None, Some("k")))
        .await
        .expect("a full burst is allowed");
    let refused = client
        .embed(as_tenant(embed(2, 2), None, Some("k")))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert_eq!(reason(&refused), "QUOTA_EXCEEDED");
    let details = refused.get_error_details();
    let failure = details.quota_failure().expect("a QuotaFailure");
    assert_eq!(failure.violations[0].subject, "tenant:slow");
    let info = details.error_info().unwrap();
    assert_eq!(info.metadata["quota"], "images-per-second");
    assert_eq!(info.metadata["limit"], "4");
    let delay = details
        .retry_info()
        .and_then(|r| r.retry_delay)
        .expect("a RetryInfo");
    assert!(
        delay > Duration::ZERO && delay <= Duration::from_secs(1),
        "{delay:?}"
    );
    tokio::time::sleep(delay + Duration::from_millis(20)).await;
    client
        .embed(as_tenant(embed(2, 3), None, Some("k")))
        .await
        .expect("honouring RetryInfo succeeds");
}

/// One request of each kind of error the server returns: every one carries an `ErrorInfo` with
/// a stable reason, INVALID_ARGUMENT a `BadRequest` naming the field, RESOURCE_EXHAUSTED a
/// `RetryInfo`.
#[tokio::test]
async fn every_error_carries_error_info() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "k\n").unwrap();
    let server = TestServer::start(&[
        "--api-key-file",
        keys.to_str().unwrap(),
        "--max-message-bytes",
        "200000",
        "--max-inflight-request-bytes",
        "200000",
        "--queue-size",
        "4",
    ]);
    let mut client = server.client().await;
    let key = Some("k");
    let mut seen = Vec::new();
    let mut check = |result: Result<(), Status>, code: Code, expect: &str| {
        let s = result.expect_err(expect);
        assert_eq!(s.code(), code, "{s:?}");
        assert_eq!(reason(&s), expect, "{s:?}");
        seen.push((code, s));
    };
    check(
        client
            .info(as_tenant(InfoRequest {}, None, None))
            .await
            .map(drop),
        Code::Unauthenticated,
        "MISSING_API_KEY",
    );
    check(
        client
            .info(as_tenant(InfoRequest {}, None, Some("nope")))
            .await
            .map(drop),
        Code::Unauthenticated,
        "INVALID_API_KEY",
    );
    check(
        client
            .embed(as_tenant(EmbedRequest::default(), None, key))
            .await
            .map(drop),
        Code::InvalidArgument,
        "INVALID_REQUEST",
    );
    let mut bad = embed(3, 1);
    bad.images[2] = common::raw(4, 4, vec![0; 5]);
    check(
        client.embed(as_tenant(bad, None, key)).await.map(drop),
        Code::InvalidArgument,
        "INVALID_IMAGE",
    );
    check(
        client
            .embed(as_tenant(
                EmbedRequest {
                    images: vec![],
                    texts: vec!["x".into(); 300],
                },
                None,
                key,
            ))
            .await
            .map(drop),
        Code::InvalidArgument,
        "TOO_MANY_TEXTS",
    );
    check(
        client
            .embed(as_tenant(embed(6, 1), None, key))
            .await
            .map(drop),
        Code::InvalidArgument,
        "TOO_MANY_ITEMS",
    );
    check(
        client
            .embed(as_tenant(
                EmbedRequest {
                    images: vec![common::raw(300, 300, vec![7; 300 * 300 * 3])],
                    texts: vec![],
                },
                None,
                key,
            ))
            .await
            .map(drop),
        Code::InvalidArgument,
        "MESSAGE_TOO_LARGE",
    );
    check(
        client
            .score_trajectory(as_tenant(
                ScoreTrajectoryRequest {
                    head: "missing".into(),
                    trajectories: vec![Trajectory {
                        frames: vec![frame(8, 8, 1)],
                        instruction: "x".into(),
                    }],
                    ..Default::default()
                },
                None,
                key,
            ))
            .await
            .map(drop),
        Code::NotFound,
        "UNKNOWN_HEAD",
    );
    let mut timed = as_tenant(embed(1, 5), None, key);
    timed.set_timeout(Duration::from_micros(500));
    let s = client.embed(timed).await.unwrap_err();
    assert!(
        matches!(s.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{s:?}"
    );
    if s.code() == Code::DeadlineExceeded {
        assert!(["DEADLINE_EXCEEDED", "DEADLINE_TOO_SHORT"].contains(&reason(&s).as_str()));
    }
    // The bad fields are named.
    for (code, s) in &seen {
        if *code == Code::InvalidArgument && reason(s) == "INVALID_IMAGE" {
            let details = s.get_error_details();
            let v = &details
                .bad_request()
                .expect("a BadRequest")
                .field_violations[0];
            assert_eq!(v.field, "images[2]");
        }
        if *code == Code::InvalidArgument && reason(s) == "TOO_MANY_TEXTS" {
            let details = s.get_error_details();
            assert_eq!(
                details.error_info().unwrap().metadata["flag"],
                "--max-texts-per-request"
            );
        }
    }
}

#[tokio::test]
async fn a_bad_tenant_header_is_refused_naming_it() {
    let server = TestServer::start(&[]);
    let mut client = server.client().await;
    let long = "x".repeat(65);
    for bad in ["has space", long.as_str(), "tab\tname"] {
        let s = client
            .embed(as_tenant(embed(1, 1), Some(bad), None))
            .await
            .unwrap_err();
        assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
        assert_eq!(reason(&s), "INVALID_TENANT");
        assert!(s.message().contains("x-reward-tenant"), "{s:?}");
    }
    // Names beyond --max-tenant-labels share the label "other".
    let server = TestServer::start(&["--max-tenant-labels", "1"]);
    let mut client = server.client().await;
    for t in ["first", "second", "third"] {
        client
            .embed(as_tenant(embed(1, 2), Some(t), None))
            .await
            .unwrap();
    }
    assert_eq!(
        server.metric(r#"reward_tenant_images_total{tenant="first"}"#),
        1.0
    );
    assert_eq!(
        server.metric(r#"reward_tenant_images_total{tenant="other"}"#),
        2.0
    );
    assert!(!server.metrics().contains(r#"tenant="second""#));
}

#[test]
fn malformed_key_files_are_refused_at_start_with_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    for (text, expect) in [
        ("good\nbad weight=zero\n", "line 2"),
        ("k tenant=\"quoted\"\n", "line 1"),
        ("k speed=9\n", "unknown option"),
    ] {
        std::fs::write(&keys, text).unwrap();
        let (ok, _, stderr) = common::run_to_exit(
            &[
                "--model",
                common::tiny_clip().to_str().unwrap(),
                "--api-key-file",
                keys.to_str().unwrap(),
            ],
            &[],
        );
        assert!(!ok, "{text:?} started");
        assert!(stderr.contains(expect), "{text:?}: {stderr}");
    }
}
