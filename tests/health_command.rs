//! `reward-server health` against the real server: the probe a container runs, in every
//! transport the server serves (plaintext, API keys, TLS, mutual TLS) and against one that hangs.

#[path = "common/certs.rs"]
mod certs;
mod common;

use std::process::{Command, Output};
use std::time::{Duration, Instant};

use certs::{Ca, write_atomically};
use common::{TestServer, server_binary};

fn health(args: &[&str]) -> Output {
    Command::new(server_binary())
        .arg("health")
        .args(args)
        .env_remove("REWARD_API_KEY")
        .env_remove("REWARD_SERVER")
        .output()
        .expect("run reward-server health")
}

fn health_owned(args: &[String]) -> Output {
    health(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn says(out: &Output) -> String {
    format!(
        "exit {:?}, stdout {:?}, stderr {:?}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn serving(out: &Output) -> bool {
    out.status.success() && String::from_utf8_lossy(&out.stdout).trim() == "SERVING"
}

#[test]
fn plaintext_with_api_keys_needs_no_key() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "s3cret\n").unwrap();
    let server = TestServer::start(&["--api-key-file", keys.to_str().unwrap()]);
    for address in [server.addr.clone(), format!("http://{}", server.addr)] {
        let out = health(&["--server", &address]);
        assert!(serving(&out), "{address}: {}", says(&out));
    }
    // Asking about a service the server does not have is not SERVING.
    let out = health(&["--server", &server.addr, "--service", "no.such.Service"]);
    assert!(!out.status.success(), "{}", says(&out));
    assert!(says(&out).contains("NotFound"), "{}", says(&out));
}

#[test]
fn tls_and_mutual_tls_need_the_right_ca_and_identity() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let server_ca = Ca::new("server CA");
    let client_ca = Ca::new("client CA");
    let (cert, key) = server_ca.issue(false);
    write_atomically(&dir.path().join("tls.crt"), &cert);
    write_atomically(&dir.path().join("tls.key"), &key);
    let ca = server_ca.write(dir.path(), "server-ca");
    let clients = client_ca.write(dir.path(), "client-ca");
    let (probe_cert, probe_key) = client_ca.issue(true);
    write_atomically(&dir.path().join("probe.crt"), &probe_cert);
    write_atomically(&dir.path().join("probe.key"), &probe_key);
    let server = TestServer::start(&[
        "--tls-cert",
        &path("tls.crt"),
        "--tls-key",
        &path("tls.key"),
        "--tls-client-ca",
        &clients,
    ]);
    let port = server.addr.rsplit(':').next().unwrap().to_string();
    // The probe dials the pod's loopback with a certificate made out for a service name.
    let loopback = format!("https://127.0.0.1:{port}");
    let identity = [
        "--tls-client-cert",
        &path("probe.crt"),
        "--tls-client-key",
        &path("probe.key"),
    ];
    let via_loopback = |ca: &str, with_identity: bool| -> Vec<String> {
        let mut args = [
            "--server",
            &loopback,
            "--tls-ca",
            ca,
            "--tls-server-name",
            "localhost",
        ]
        .map(String::from)
        .to_vec();
        if with_identity {
            args.extend(identity.map(String::from));
        }
        args
    };
    let out = health_owned(&via_loopback(&ca, true));
    assert!(serving(&out), "{}", says(&out));
    // host:port with --tls-ca is TLS too.
    let out = health(
        &[
            &["--server", &format!("localhost:{port}"), "--tls-ca", &ca][..],
            &identity[..],
        ]
        .concat(),
    );
    assert!(serving(&out), "{}", says(&out));
    // No client certificate, a CA that did not sign the server's, or plaintext: not healthy,
    // and each within the timeout.
    let stranger = Ca::new("stranger").write(dir.path(), "stranger");
    for (case, args) in [
        ("no identity", via_loopback(&ca, false)),
        ("wrong CA", via_loopback(&stranger, true)),
        (
            "plaintext",
            vec!["--server".to_string(), server.addr.clone()],
        ),
    ] {
        let mut args = args;
        args.extend(["--timeout", "5s"].map(String::from));
        let started = Instant::now();
        let out = health_owned(&args);
        assert!(!out.status.success(), "{case}: {}", says(&out));
        assert!(
            started.elapsed() < Duration::from_secs(8),
            "{case}: took {:?}",
            started.elapsed()
        );
        if case == "wrong CA" {
            assert!(
                says(&out).to_lowercase().contains("certificate"),
                "{case}: {}",
                says(&out)
            );
        }
    }
}

#[test]
fn a_server_that_never_answers_fails_within_the_timeout() {
    // A listener that accepts and then says nothing, like a wedged process.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let _held = std::thread::spawn(move || {
        let held: Vec<_> = listener.incoming().take(4).collect();
        std::thread::sleep(Duration::from_secs(30));
        drop(held);
    });
    let started = Instant::now();
    let out = health(&["--server", &addr, "--timeout", "1s"]);
    assert!(!out.status.success(), "{}", says(&out));
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "took {:?}",
        started.elapsed()
    );
    assert!(says(&out).contains("within 1s"), "{}", says(&out));
    // And nothing listening at all says so.
    let out = health(&["--server", "127.0.0.1:1", "--timeout", "2s"]);
    assert!(!out.status.success(), "{}", says(&out));
    assert!(says(&out).contains("refused"), "{}", says(&out));
    // An address in no accepted form names the forms.
    let out = health(&["--server", "localhost"]);
    assert!(says(&out).contains("host:port"), "{}", says(&out));
}
