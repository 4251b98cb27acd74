//! Dialling a reward server from Rust: the address forms, TLS and API key every tool shares.
//!
//! `reward-server health`, `snake-ppo` and `reward-head` all talk to a server that may sit
//! behind TLS, mutual TLS or an API key. They take the same flags ([`ConnectArgs`]) and the same
//! address forms as the Python client (`host:port`, `http://host:port`, `https://host:port`),
//! so a user writes an address once and it works everywhere; this module turns them into a
//! tonic channel whose every call carries the key.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use crate::proto::reward_service_client::RewardServiceClient;

/// Why a connection could not be set up or made.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The address is not one of the accepted forms.
    #[error(
        "bad server address {address:?}: {reason} (use host:port, http://host:port or https://host:port)"
    )]
    Address {
        /// The address as given.
        address: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A TLS file could not be read.
    #[error("cannot read {what} {path}: {source}")]
    File {
        /// Which file it is (e.g. "--tls-ca").
        what: &'static str,
        /// Its path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The options contradict each other or the address.
    #[error("{0}")]
    Options(String),
    /// The API key cannot be sent as gRPC metadata.
    #[error("the API key holds characters gRPC metadata cannot carry (printable ASCII only)")]
    ApiKey,
    /// The transport refused the TLS setup or the connection failed.
    #[error("cannot reach the reward server at {address}: {reason}")]
    Transport {
        /// The address dialled.
        address: String,
        /// The transport's error and its causes, each said once.
        reason: String,
    },
}

impl ConnectError {
    /// A transport error with its chain of causes flattened; tonic and hyper repeat a cause's
    /// text in its wrapper ("tcp connect error: tcp connect error: ..."), said here once.
    fn transport(address: String, error: &(dyn std::error::Error + 'static)) -> Self {
        let mut parts: Vec<String> = Vec::new();
        let mut next = Some(error);
        while let Some(e) = next {
            let text = e.to_string();
            if !parts.iter().any(|p| p.contains(&text)) {
                parts.retain(|p| !text.contains(p.as_str()));
                parts.push(text);
            }
            next = e.source();
        }
        let mut reason = parts.join(": ");
        if reason.contains("InvalidContentType") {
            reason.push_str(
                " (the server answered in plaintext: use http:// or drop the TLS options)",
            );
        }
        Self::Transport { address, reason }
    }
}

/// How to reach a reward server: the flags every client tool takes.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ConnectArgs {
    /// The reward server: host:port, http://host:port, or https://host:port for TLS.
    #[arg(long, env = "REWARD_SERVER", default_value = "127.0.0.1:50051")]
    pub server: String,
    /// Use TLS even though the address has no https:// (implied by the --tls-* options).
    #[arg(long, env = "REWARD_TLS")]
    pub tls: bool,
    /// PEM CA certificates that sign the server's certificate (default: the system's roots).
    #[arg(long, env = "REWARD_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry, when it differs from the address's host
    /// (e.g. dialling 127.0.0.1 with a certificate for reward-server.training.svc).
    #[arg(long, env = "REWARD_TLS_SERVER_NAME")]
    pub tls_server_name: Option<String>,
    /// PEM client certificate chain for mutual TLS (with --tls-client-key).
    #[arg(long, env = "REWARD_TLS_CLIENT_CERT", requires = "tls_client_key")]
    pub tls_client_cert: Option<PathBuf>,
    /// The PEM private key of --tls-client-cert.
    #[arg(long, env = "REWARD_TLS_CLIENT_KEY", requires = "tls_client_cert")]
    pub tls_client_key: Option<PathBuf>,
    /// API key sent as `authorization: Bearer <key>` (prefer the environment variable: command
    /// lines are visible to every user of the machine).
    #[arg(long, env = "REWARD_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Longest the first connection may take.
    #[arg(long, default_value = "10s", value_parser = humantime::parse_duration)]
    pub connect_timeout: Duration,
}

impl ConnectArgs {
    /// Options for `server` with every other setting at its default (plaintext, no key).
    pub fn to(server: impl Into<String>) -> Self {
        Self {
            server: server.into(),
            connect_timeout: Duration::from_secs(10),
            ..Self::default()
        }
    }

    /// Whether these options ask for TLS, by scheme or by a TLS option.
    pub fn wants_tls(&self) -> bool {
        self.tls
            || self.tls_ca.is_some()
            || self.tls_server_name.is_some()
            || self.tls_client_cert.is_some()
            || self.server.trim().starts_with("https://")
    }

    /// The endpoint these options describe, TLS configured, not yet connected.
    pub fn endpoint(&self) -> Result<Endpoint, ConnectError> {
        let tls = self.wants_tls();
        let uri = normalize(&self.server, tls)?;
        let address = self.server.clone();
        let endpoint = Endpoint::from_shared(uri.clone())
            .map_err(|e| ConnectError::Address {
                address: address.clone(),
                reason: e.to_string(),
            })?
            .connect_timeout(self.connect_timeout);
        if !tls {
            return Ok(endpoint);
        }
        let mut config = ClientTlsConfig::new();
        config = match &self.tls_ca {
            Some(path) => config.ca_certificate(Certificate::from_pem(read(path, "--tls-ca")?)),
            None => config.with_native_roots(),
        };
        if let Some(name) = &self.tls_server_name {
            config = config.domain_name(name.clone());
        }
        if let (Some(cert), Some(key)) = (&self.tls_client_cert, &self.tls_client_key) {
            config = config.identity(Identity::from_pem(
                read(cert, "--tls-client-cert")?,
                read(key, "--tls-client-key")?,
            ));
        }
        endpoint
            .tls_config(config)
            .map_err(|e| ConnectError::transport(address, &e))
    }

    /// The API-key interceptor of these options.
    pub fn bearer(&self) -> Result<Bearer, ConnectError> {
        Bearer::new(self.api_key.as_deref())
    }

    /// Connect now; a missing server or a refused handshake fails here, not on the first call.
    pub async fn channel(&self) -> Result<Channel, ConnectError> {
        self.endpoint()?
            .connect()
            .await
            .map_err(|e| ConnectError::transport(self.server.clone(), &e))
    }

    /// Connect now and wrap the channel in a reward client whose every call carries the key.
    pub async fn connect(&self) -> Result<Client, ConnectError> {
        let bearer = self.bearer()?;
        let channel = self.channel().await?;
        Ok(RewardServiceClient::with_interceptor(channel, bearer))
    }
}

/// A reward-service client whose calls carry the API key, as [`ConnectArgs::connect`] makes.
pub type Client = RewardServiceClient<InterceptedService<Channel, Bearer>>;

/// Adds `authorization: Bearer <key>` to every call when a key is set.
#[derive(Clone, Debug, Default)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Bearer {
    /// An interceptor for `key` (none: calls go out unchanged). Surrounding whitespace is
    /// dropped, as the server does when it reads its key file.
    pub fn new(key: Option<&str>) -> Result<Self, ConnectError> {
        match key.map(str::trim).filter(|k| !k.is_empty()) {
            None => Ok(Self(None)),
            Some(key) => {
                let mut value: MetadataValue<Ascii> = format!("Bearer {key}")
                    .parse()
                    .map_err(|_| ConnectError::ApiKey)?;
                value.set_sensitive(true);
                Ok(Self(Some(value)))
            }
        }
    }
}

impl Interceptor for Bearer {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The URI of an address in one of the accepted forms: `host:port` gets `http://` or, when
/// `tls`, `https://`; an explicit `http://` with `tls` is a contradiction and refused.
pub fn normalize(address: &str, tls: bool) -> Result<String, ConnectError> {
    let trimmed = address.trim();
    let bad = |reason: &str| ConnectError::Address {
        address: address.to_string(),
        reason: reason.to_string(),
    };
    let (scheme, rest) = match trimmed.split_once("://") {
        Some((scheme, rest)) => (Some(scheme.to_ascii_lowercase()), rest),
        None => (None, trimmed),
    };
    let rest = rest.trim_end_matches('/');
    if rest.is_empty() {
        return Err(bad("no host"));
    }
    if rest.contains('/') {
        return Err(bad("a server address has no path"));
    }
    let scheme = match scheme.as_deref() {
        None if tls => "https",
        None => "http",
        Some("https") => "https",
        Some("http") if tls => {
            return Err(ConnectError::Options(format!(
                "{address} says http:// but TLS options are set; use https:// or drop them"
            )));
        }
        Some("http") => "http",
        Some(other) => return Err(bad(&format!("unknown scheme {other}://"))),
    };
    let has_port = match rest.rsplit_once(':') {
        // An IPv6 literal needs brackets before its port: [::1]:50051.
        Some((host, port)) => !host.is_empty() && !port.is_empty() && !rest.ends_with(']'),
        None => false,
    };
    if !has_port {
        return Err(bad("no port"));
    }
    Ok(format!("{scheme}://{rest}"))
}

fn read(path: &Path, what: &'static str) -> Result<Vec<u8>, ConnectError> {
    std::fs::read(path).map_err(|source| ConnectError::File {
        what,
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_address_form_becomes_one_uri() {
        assert_eq!(
            normalize("127.0.0.1:50051", false).unwrap(),
            "http://127.0.0.1:50051"
        );
        assert_eq!(
            normalize("localhost:1", true).unwrap(),
            "https://localhost:1"
        );
        assert_eq!(normalize("http://h:2/", false).unwrap(), "http://h:2");
        assert_eq!(normalize("HTTPS://h:3", false).unwrap(), "https://h:3");
        assert_eq!(normalize("[::1]:4", false).unwrap(), "http://[::1]:4");
    }

    #[test]
    fn a_bad_address_names_what_is_wrong() {
        for (address, says) in [
            ("localhost", "no port"),
            ("[::1]", "no port"),
            ("grpc://h:1", "unknown scheme grpc://"),
            ("http://h:1/v1", "no path"),
            ("https://", "no host"),
        ] {
            let e = normalize(address, false).unwrap_err().to_string();
            assert!(e.contains(says), "{address}: {e}");
            assert!(e.contains("host:port"), "{address}: {e}");
        }
        let e = normalize("http://h:1", true).unwrap_err().to_string();
        assert!(e.contains("https://"), "{e}");
    }

    #[test]
    fn tls_options_imply_tls() {
        let mut args = ConnectArgs::to("h:1");
        assert!(!args.wants_tls());
        args.tls_ca = Some("ca.pem".into());
        assert!(args.wants_tls());
        assert!(ConnectArgs::to("https://h:1").wants_tls());
    }

    #[test]
    fn the_key_rides_on_every_call_and_is_sensitive() {
        let mut bearer = Bearer::new(Some(" k3y \n")).unwrap();
        let request = bearer.call(tonic::Request::new(())).unwrap();
        let value = request.metadata().get("authorization").unwrap();
        assert_eq!(value.to_str().unwrap(), "Bearer k3y");
        assert!(value.is_sensitive());
        let mut none = Bearer::new(Some("  ")).unwrap();
        let request = none.call(tonic::Request::new(())).unwrap();
        assert!(request.metadata().get("authorization").is_none());
        assert!(matches!(
            Bearer::new(Some("ключ")),
            Err(ConnectError::ApiKey)
        ));
    }
}
