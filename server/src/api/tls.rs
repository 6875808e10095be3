//! TLS for the gRPC listener (rustls with ring): `--tls-cert` and `--tls-key`, PEM files read
//! and checked at start. The metrics endpoint stays plain HTTP.
use std::path::{Path, PathBuf};

use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::config::check::ConfigError;

/// The certificate chain and private key files, both PEM.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// Certificate chain, leaf first.
    pub cert: PathBuf,
    /// Private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
}

fn read(path: &Path, what: &str, marker: &str) -> Result<Vec<u8>, ConfigError> {
    let bytes =
        std::fs::read(path).map_err(|e| ConfigError(format!("cannot read the TLS {what} {}: {e}", path.display())))?;
    if !String::from_utf8_lossy(&bytes).contains(marker) {
        return Err(ConfigError(format!("the TLS {what} {} holds no PEM `{marker}` block", path.display())));
    }
    Ok(bytes)
}

impl TlsFiles {
    /// From `--tls-cert` and `--tls-key`: both or neither.
    pub fn from_options(cert: Option<PathBuf>, key: Option<PathBuf>) -> Result<Option<TlsFiles>, ConfigError> {
        match (cert, key) {
            (Some(cert), Some(key)) => Ok(Some(TlsFiles { cert, key })),
            (None, None) => Ok(None),
            (Some(_), None) => Err(ConfigError("tls_cert is given without tls_key (--tls-key)".into())),
            (None, Some(_)) => Err(ConfigError("tls_key is given without tls_cert (--tls-cert)".into())),
        }
    }

    /// Reads both files and checks that rustls accepts them as a server identity.
    pub fn load(&self) -> Result<ServerTlsConfig, ConfigError> {
        let cert = read(&self.cert, "certificate", "-----BEGIN CERTIFICATE-----")?;
        let key = read(&self.key, "key", "PRIVATE KEY-----")?;
        let config = ServerTlsConfig::new().identity(Identity::from_pem(cert, key));
        // tonic parses the PEM and builds the rustls configuration here, not at the first call.
        Server::builder().tls_config(config.clone()).map_err(|e| {
            // tonic's own message is only "transport error"; its source says what is wrong.
            let why = std::error::Error::source(&e).map_or_else(|| e.to_string(), |s| s.to_string());
            ConfigError(format!("TLS certificate {} with key {}: {why}", self.cert.display(), self.key.display()))
        })?;
        tracing::info!(cert = %self.cert.display(), "the gRPC listener serves TLS");
        Ok(config)
    }
}
