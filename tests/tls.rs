//! TLS and mutual TLS against the real binary, with certificates made per test (rcgen).

#[path = "common/certs.rs"]
mod certs;
mod common;

use std::time::{Duration, Instant};

use certs::{Ca, write_atomically};
use common::{TestServer, repo};
use reward_server::proto::InfoRequest;
use reward_server::proto::reward_service_client::RewardServiceClient;
use tonic::transport::{Certificate as CaCert, Channel, ClientTlsConfig, Identity};

async fn tls_client(
    addr: &str,
    trust: &Ca,
    identity: Option<&(String, String)>,
) -> Result<RewardServiceClient<Channel>, tonic::transport::Error> {
    let port = addr.rsplit(':').next().unwrap();
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(CaCert::from_pem(trust.pem()))
        .domain_name("localhost");
    if let Some((cert, key)) = identity {
        tls = tls.identity(Identity::from_pem(cert, key));
    }
    let channel = Channel::from_shared(format!("https://127.0.0.1:{port}"))
        .unwrap()
        .tls_config(tls)?
        .connect()
        .await?;
    Ok(RewardServiceClient::new(channel))
}

async fn info_ok(client: &mut RewardServiceClient<Channel>) -> bool {
    client.info(InfoRequest {}).await.is_ok()
}

struct Files {
    dir: tempfile::TempDir,
}

impl Files {
    fn new(server: &(String, String)) -> Self {
        let dir = tempfile::tempdir().unwrap();
        write_atomically(&dir.path().join("tls.crt"), &server.0);
        write_atomically(&dir.path().join("tls.key"), &server.1);
        Self { dir }
    }

    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).to_str().unwrap().to_string()
    }

    /// A server on these files' certificate and key, with `extra` flags.
    fn serve(&self, extra: &[&str]) -> TestServer {
        let (cert, key) = (self.path("tls.crt"), self.path("tls.key"));
        let mut args = vec!["--tls-cert", &cert, "--tls-key", &key];
        args.extend_from_slice(extra);
        TestServer::start(&args)
    }
}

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
    let failed = || server.metric("reward_tls_handshake_failures_total");
    let deadline = Instant::now() + Duration::from_secs(5);
    while failed() < 1.0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(failed() >= 1.0);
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
    tokio::time::sleep(Duration::from_millis(1500)).await;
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

#[test]
fn unusable_tls_files_refuse_to_start() {
    let ca = Ca::new("test CA");
    let files = Files::new(&ca.issue(false));
    // A key that belongs to another certificate.
    write_atomically(&files.dir.path().join("tls.key"), &ca.issue(false).1);
    let out = std::process::Command::new(common::server_binary())
        .args(["--model", "models/tiny-clip"])
        .args(["--listen", "127.0.0.1:0", "--no-metrics"])
        .args([
            "--tls-cert",
            &files.path("tls.crt"),
            "--tls-key",
            &files.path("tls.key"),
        ])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(last.contains("TLS") && last.contains("tls.crt"), "{stderr}");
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
