//! `reward-head` and `snake-ppo` against a locked-down server: an API key, TLS and mutual TLS,
//! through the real binaries, with certificates made per test (rcgen).

#[path = "../../../tests/common/certs.rs"]
mod certs;
#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::{Command, Output};

use certs::{Ca, write_atomically};
use common::{TestServer, repo};

const KEY: &str = "trainer-key-7c1f0b";
const WRONG_KEY: &str = "guessed-key-55e2aa";

/// Runs a tool of this crate from the repository root, with none of the client settings of the
/// environment the tests run in, plus `env`.
fn run(binary: &str, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut command = Command::new(binary);
    command.args(args).current_dir(repo());
    for var in [
        "REWARD_SERVER",
        "SNAKE_SERVER",
        "REWARD_API_KEY",
        "REWARD_TLS",
        "REWARD_TLS_CA",
        "REWARD_TLS_SERVER_NAME",
        "REWARD_TLS_CLIENT_CERT",
        "REWARD_TLS_CLIENT_KEY",
    ] {
        command.env_remove(var);
    }
    command.envs(env.iter().copied());
    let out = command.output().expect("run the tool");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    out
}

fn reward_head(args: &[&str], env: &[(&str, &str)]) -> Output {
    run(env!("CARGO_BIN_EXE_reward-head"), args, env)
}

fn snake_ppo(args: &[&str], env: &[(&str, &str)]) -> Output {
    run(env!("CARGO_BIN_EXE_snake-ppo"), args, env)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn succeeded(out: &Output) -> bool {
    if !out.status.success() {
        eprintln!("stderr: {}", stderr(out));
    }
    out.status.success()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A synthetic benchmark of four trajectories; returns its manifest.
fn manifest(dir: &Path) -> String {
    let synth = dir.join("synth");
    let out = reward_head(&["synth", "--out", s(&synth), "--count", "4"], &[]);
    assert!(succeeded(&out));
    s(&synth.join("manifest.jsonl")).to_string()
}

/// `reward-head embed` of `manifest` into a fresh cache under `dir`.
fn embed(manifest: &str, dir: &Path, connect: &[&str], env: &[(&str, &str)]) -> Output {
    let cache = tempfile::tempdir_in(dir).unwrap().keep();
    let mut args = vec!["embed", manifest, "--out", s(&cache)];
    args.extend_from_slice(connect);
    reward_head(&args, env)
}

/// A short `snake-ppo` run (two envs, one episode each) into a fresh folder under `dir`.
fn train(dir: &Path, connect: &[&str], env: &[(&str, &str)]) -> Output {
    let out = tempfile::tempdir_in(dir).unwrap().keep();
    let mut args = vec![
        "--steps",
        "60",
        "--envs",
        "2",
        "--rollout",
        "30",
        "--quiet",
        "--prompt",
        "a red snake",
        "--out",
        s(&out),
    ];
    args.extend_from_slice(connect);
    snake_ppo(&args, env)
}

#[test]
fn the_tools_send_the_api_key_and_say_when_it_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys.txt");
    std::fs::write(&keys, format!("# trainers\n{KEY}\n")).unwrap();
    let server = TestServer::start(&["--api-key-file", s(&keys)]);
    let manifest = manifest(dir.path());
    let at = ["--server", server.addr.as_str()];

    for (env, what) in [
        (vec![], "no key"),
        (vec![("REWARD_API_KEY", WRONG_KEY)], "a wrong key"),
    ] {
        for out in [
            embed(&manifest, dir.path(), &at, &env),
            train(dir.path(), &at, &env),
        ] {
            assert!(!out.status.success(), "{what} was accepted");
            let err = stderr(&out);
            assert!(
                err.contains("UNAUTHENTICATED") && err.contains("REWARD_API_KEY"),
                "{what}: {err}"
            );
            assert!(
                !err.contains(WRONG_KEY) && !err.contains(KEY),
                "a key is echoed: {err}"
            );
        }
    }

    // The right key, from the environment or the flag; host:port, http:// and the old variable.
    let out = embed(&manifest, dir.path(), &at, &[("REWARD_API_KEY", KEY)]);
    assert!(succeeded(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("embedded 4 trajectories"));
    let url = format!("http://{}", server.addr);
    let out = train(dir.path(), &["--server", &url, "--api-key", KEY], &[]);
    assert!(succeeded(&out));
    let out = train(
        dir.path(),
        &[],
        &[("SNAKE_SERVER", &url), ("REWARD_API_KEY", KEY)],
    );
    assert!(succeeded(&out));
    assert!(stderr(&out).contains("SNAKE_SERVER is deprecated"));
    assert!(server.metric("reward_requests_total{rpc=\"Similarity\",status=\"ok\"}") >= 2.0);
}

/// Writes `ca`'s leaf (a server's for localhost and 127.0.0.1, or a client's) as `NAME.crt` and
/// `NAME.key` in `dir`; returns both paths.
fn issue(ca: &Ca, dir: &Path, name: &str, client: bool) -> (String, String) {
    let (cert, key) = ca.issue(client);
    let (cert_path, key_path) = (
        dir.join(format!("{name}.crt")),
        dir.join(format!("{name}.key")),
    );
    write_atomically(&cert_path, &cert);
    write_atomically(&key_path, &key);
    (s(&cert_path).into(), s(&key_path).into())
}

#[test]
fn the_tools_speak_tls_and_mutual_tls() {
    let dir = tempfile::tempdir().unwrap();
    let ca = Ca::new("server CA");
    let (cert, key) = issue(&ca, dir.path(), "server", false);
    let ca_pem = ca.write(dir.path(), "ca");
    let manifest = manifest(dir.path());

    let server = TestServer::start(&["--tls-cert", &cert, "--tls-key", &key]);
    let port = server.addr.rsplit(':').next().unwrap();
    let https = format!("https://127.0.0.1:{port}");
    let out = embed(
        &manifest,
        dir.path(),
        &["--server", &https, "--tls-ca", &ca_pem],
        &[],
    );
    assert!(succeeded(&out));
    // host:port with a TLS option is TLS too, and the name to check can differ from the host.
    let out = train(
        dir.path(),
        &["--server", &server.addr, "--tls-server-name", "localhost"],
        &[("REWARD_TLS_CA", &ca_pem)],
    );
    assert!(succeeded(&out));
    // Plaintext, or a CA the server's certificate does not come from, gets no rewards.
    let stranger = Ca::new("stranger CA").write(dir.path(), "stranger");
    for connect in [
        vec!["--server", server.addr.as_str()],
        vec!["--server", https.as_str(), "--tls-ca", stranger.as_str()],
    ] {
        let out = embed(&manifest, dir.path(), &connect, &[]);
        assert!(!out.status.success(), "{connect:?} was served");
        assert!(
            stderr(&out).contains("reward server"),
            "{connect:?}: {}",
            stderr(&out)
        );
    }
    drop(server);

    // Mutual TLS: only a client with a certificate from the client CA is served.
    let clients = Ca::new("client CA");
    let clients_pem = clients.write(dir.path(), "clients");
    let (client_cert, client_key) = issue(&clients, dir.path(), "trainer", true);
    let server = TestServer::start(&[
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--tls-client-ca",
        &clients_pem,
    ]);
    let port = server.addr.rsplit(':').next().unwrap();
    let https = format!("https://127.0.0.1:{port}");
    let tls = ["--server", https.as_str(), "--tls-ca", ca_pem.as_str()];
    let out = embed(&manifest, dir.path(), &tls, &[]);
    assert!(
        !out.status.success(),
        "a client without a certificate was served"
    );
    let with_cert = [
        &tls[..],
        &[
            "--tls-client-cert",
            &client_cert,
            "--tls-client-key",
            &client_key,
        ],
    ]
    .concat();
    assert!(succeeded(&embed(&manifest, dir.path(), &with_cert, &[])));
    assert!(succeeded(&train(dir.path(), &with_cert, &[])));
}
