//! TLS for the gRPC port (rustls through tonic): the server's certificate and key from PEM
//! files, optionally a CA that client certificates must chain to (mutual TLS), and the same
//! files on the client side for the tools that call the server.

use std::path::{Path, PathBuf};

use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// The server's TLS files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTls {
    /// PEM certificate chain, leaf first.
    pub cert: PathBuf,
    /// PEM private key of the leaf.
    pub key: PathBuf,
    /// PEM CA certificates; when given, every client must present a certificate they signed.
    pub client_ca: Option<PathBuf>,
}

/// A client's TLS files.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// PEM CA certificates the server's certificate must chain to.
    pub ca: Option<PathBuf>,
    /// PEM client certificate, for a server that requires one.
    pub cert: Option<PathBuf>,
    /// PEM key of the client certificate.
    pub key: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the host in the address).
    pub domain: Option<String>,
}

/// Why a TLS set-up failed.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file cannot be read.
    #[error("TLS file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A certificate was given without its key, or the other way round.
    #[error("a TLS certificate needs its key and a key its certificate (got only the {0})")]
    Unpaired(&'static str),
    /// The address's scheme contradicts the TLS flags.
    #[error("{0}")]
    Scheme(String),
    /// The certificate, key or CA were refused.
    #[error("TLS configuration: {0}")]
    Config(#[from] tonic::transport::Error),
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        path: path.to_path_buf(),
        source,
    })
}

impl ServerTls {
    /// The tonic configuration, with every file read now so a bad path fails at start-up.
    pub fn config(&self) -> Result<ServerTlsConfig, TlsError> {
        let identity = Identity::from_pem(read(&self.cert)?, read(&self.key)?);
        let mut config = ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.client_ca {
            config = config.client_ca_root(Certificate::from_pem(read(ca)?));
        }
        Ok(config)
    }
}

impl ClientTls {
    /// Whether any TLS option is set (then the connection uses TLS).
    pub fn enabled(&self) -> bool {
        self.ca.is_some() || self.cert.is_some() || self.key.is_some() || self.domain.is_some()
    }

    /// The tonic configuration, or `None` for a plaintext connection.
    pub fn config(&self) -> Result<Option<ClientTlsConfig>, TlsError> {
        if !self.enabled() {
            return Ok(None);
        }
        let mut config = ClientTlsConfig::new();
        if let Some(ca) = &self.ca {
            config = config.ca_certificate(Certificate::from_pem(read(ca)?));
        }
        match (&self.cert, &self.key) {
            (Some(cert), Some(key)) => {
                config = config.identity(Identity::from_pem(read(cert)?, read(key)?));
            }
            (Some(_), None) => return Err(TlsError::Unpaired("certificate")),
            (None, Some(_)) => return Err(TlsError::Unpaired("key")),
            (None, None) => {}
        }
        if let Some(domain) = &self.domain {
            config = config.domain_name(domain.clone());
        }
        Ok(Some(config))
    }

    /// An endpoint for `addr` (`host:port` or a URL): `https://` when TLS is on, `http://`
    /// otherwise. A scheme that contradicts the flags is refused: tonic would otherwise send
    /// an `http://` address in plaintext despite a TLS configuration.
    pub fn endpoint(&self, addr: &str) -> Result<tonic::transport::Endpoint, TlsError> {
        let uri = match (addr.split_once("://").map(|(s, _)| s), self.enabled()) {
            (None, true) => format!("https://{addr}"),
            (None, false) => format!("http://{addr}"),
            (Some("https"), true) | (Some("http"), false) => addr.to_string(),
            (Some("http"), true) => {
                return Err(TlsError::Scheme(format!(
                    "{addr}: TLS flags given for an http:// address; use https://"
                )));
            }
            (Some("https"), false) => {
                return Err(TlsError::Scheme(format!(
                    "{addr}: an https:// address needs --tls-ca (the CA that signed the server's certificate)"
                )));
            }
            (Some(other), _) => {
                return Err(TlsError::Scheme(format!(
                    "{addr}: unknown scheme {other:?} (http or https)"
                )));
            }
        };
        let endpoint = tonic::transport::Endpoint::from_shared(uri)?;
        Ok(match self.config()? {
            Some(c) => endpoint.tls_config(c)?,
            None => endpoint,
        })
    }
}
