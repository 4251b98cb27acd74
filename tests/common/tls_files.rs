//! TLS clients and a server's certificate files, for the tests that serve TLS.
//!
//! Included by path beside `certs` and `common` (`#[path = "common/certs.rs"] mod certs;`,
//! `#[path = "common/tls_files.rs"] mod tls_files;`, `mod common;`).
#![allow(dead_code)]

use reward_server::proto::InfoRequest;
use reward_server::proto::reward_service_client::RewardServiceClient;
use tonic::transport::{Certificate as CaCert, Channel, ClientTlsConfig, Identity};

use crate::certs::{Ca, write_atomically};
use crate::common::TestServer;

/// A client of the TLS server at `addr` that trusts `trust` (and presents `identity`), dialling
/// 127.0.0.1 with the certificate's name `localhost`.
pub async fn tls_client(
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

/// Whether an Info call succeeds.
pub async fn info_ok(client: &mut RewardServiceClient<Channel>) -> bool {
    client.info(InfoRequest {}).await.is_ok()
}

/// A server's certificate and key (`tls.crt`, `tls.key`) in a folder of their own.
pub struct Files {
    pub dir: tempfile::TempDir,
}

impl Files {
    pub fn new(server: &(String, String)) -> Self {
        let dir = tempfile::tempdir().unwrap();
        write_atomically(&dir.path().join("tls.crt"), &server.0);
        write_atomically(&dir.path().join("tls.key"), &server.1);
        Self { dir }
    }

    pub fn path(&self, name: &str) -> String {
        self.dir.path().join(name).to_str().unwrap().to_string()
    }

    /// A server on these files' certificate and key, with `extra` flags.
    pub fn serve(&self, extra: &[&str]) -> TestServer {
        let (cert, key) = (self.path("tls.crt"), self.path("tls.key"));
        let mut args = vec!["--tls-cert", &cert, "--tls-key", &key];
        args.extend_from_slice(extra);
        TestServer::start(&args)
    }
}
