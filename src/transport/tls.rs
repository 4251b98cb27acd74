//! TLS and mutual TLS for the gRPC port, with certificates that rotate without a restart.
//!
//! rustls with the `ring` provider: pure Rust above a small, long-audited assembly core, no
//! system OpenSSL to match, and no cmake or Go toolchain at build time (which `aws-lc-rs` needs).
//! TLS 1.2 and 1.3, ALPN `h2`. With a client CA, every client must present a certificate it
//! signed (mutual TLS).
//!
//! cert-manager and mounted Secrets replace certificate files in place, so the files are
//! checked once a second; a changed set is loaded into a new `ServerConfig` that the next
//! handshakes use, while established connections keep theirs. A set that cannot be used (a key
//! that does not match, a half-written file) is logged and the old one kept.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::SystemTime;

use rustls::ServerConfig;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::WebPkiClientVerifier;
use tokio_rustls::TlsAcceptor;

use crate::error::StartupError;

/// The PEM files TLS is served from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The server's certificate chain.
    pub cert: PathBuf,
    /// The server's private key.
    pub key: PathBuf,
    /// CA whose certificates clients must present (mutual TLS); `None` asks for none.
    pub client_ca: Option<PathBuf>,
}

impl TlsFiles {
    fn paths(&self) -> impl Iterator<Item = &Path> {
        [Some(&self.cert), Some(&self.key), self.client_ca.as_ref()]
            .into_iter()
            .flatten()
            .map(PathBuf::as_path)
    }

    /// Sizes and modification times of the files, to notice a change.
    fn stamp(&self) -> Vec<Option<(u64, SystemTime)>> {
        self.paths()
            .map(|p| {
                let meta = std::fs::metadata(p).ok()?;
                Some((meta.len(), meta.modified().ok()?))
            })
            .collect()
    }
}

/// ring's provider. rustls 0.23.48 deprecated it because it lacks the post-quantum hybrid key
/// exchange (X25519MLKEM768) that aws-lc-rs has; the build-time cost of aws-lc-rs (cmake and a C
/// toolchain) is why this server still uses ring. Revisit when ring gains ML-KEM.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Builds a server config from the files, naming the file that is wrong.
fn build(files: &TlsFiles) -> Result<ServerConfig, String> {
    let named = |path: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let certs = CertificateDer::pem_file_iter(&files.cert)
        .and_then(|certs| certs.collect::<Result<Vec<_>, _>>())
        .map_err(|e| named(&files.cert, &e))?;
    if certs.is_empty() {
        return Err(named(&files.cert, &"holds no PEM certificate"));
    }
    let key = PrivateKeyDer::from_pem_file(&files.key).map_err(|e| named(&files.key, &e))?;
    let builder = ServerConfig::builder_with_provider(provider())
        .with_protocol_versions(rustls::ALL_VERSIONS)
        .map_err(|e| e.to_string())?;
    let builder = match &files.client_ca {
        None => builder.with_no_client_auth(),
        Some(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            for cert in CertificateDer::pem_file_iter(ca).map_err(|e| named(ca, &e))? {
                roots
                    .add(cert.map_err(|e| named(ca, &e))?)
                    .map_err(|e| named(ca, &e))?;
            }
            let verifier = WebPkiClientVerifier::builder_with_provider(roots.into(), provider())
                .build()
                .map_err(|e| named(ca, &e))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    let mut config = builder
        .with_single_cert(certs, key)
        .map_err(|e| format!("{} and {}: {e}", files.cert.display(), files.key.display()))?;
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(config)
}

struct Loaded {
    config: Arc<ServerConfig>,
    stamp: Vec<Option<(u64, SystemTime)>>,
}

/// The TLS configuration in force, reloadable.
pub(crate) struct Tls {
    files: TlsFiles,
    current: RwLock<Loaded>,
}

impl Tls {
    /// Loads the files; any problem is a start-up error naming the file.
    pub(crate) fn load(files: TlsFiles) -> Result<Self, StartupError> {
        let stamp = files.stamp();
        let config = build(&files)
            .map_err(|e| StartupError::Serve(format!("TLS files cannot be used: {e}")))?;
        Ok(Self {
            files,
            current: RwLock::new(Loaded {
                config: Arc::new(config),
                stamp,
            }),
        })
    }

    /// Whether clients must present a certificate.
    pub(crate) fn mutual(&self) -> bool {
        self.files.client_ca.is_some()
    }

    /// An acceptor for the next handshake, with the configuration in force now.
    pub(crate) fn acceptor(&self) -> TlsAcceptor {
        let loaded = self.current.read().unwrap_or_else(|p| p.into_inner());
        TlsAcceptor::from(loaded.config.clone())
    }

    /// Reloads the files if any changed; returns whether a new configuration is in force.
    pub(crate) fn reload_if_changed(&self) -> bool {
        let stamp = self.files.stamp();
        if stamp == self.current.read().unwrap_or_else(|p| p.into_inner()).stamp {
            return false;
        }
        match build(&self.files) {
            Ok(config) => {
                *self.current.write().unwrap_or_else(|p| p.into_inner()) = Loaded {
                    config: Arc::new(config),
                    stamp,
                };
                metrics::counter!("reward_tls_reloads_total", "result" => "ok").increment(1);
                tracing::info!(cert = %self.files.cert.display(), "TLS certificate reloaded");
                true
            }
            Err(e) => {
                // Remember the stamp so a broken set is reported once, not every second.
                self.current
                    .write()
                    .unwrap_or_else(|p| p.into_inner())
                    .stamp = stamp;
                metrics::counter!("reward_tls_reloads_total", "result" => "error").increment(1);
                tracing::error!(error = %e, "TLS files changed but cannot be used; keeping the old certificate");
                false
            }
        }
    }
}
