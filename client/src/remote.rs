//! How a client reaches prrd: the address (one, a comma-separated list of replicas, or
//! `dns:///host:port`), TLS and the bearer token. Every command connects through
//! [`Remote::connect`], which returns a channel that adds `authorization: Bearer <token>` to every
//! call when a token is known; several replicas make it a balanced channel ([`crate::balance`]).
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context as _;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// Adds `authorization: Bearer <token>` to every request, when it holds a token.
#[derive(Clone, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "BearerToken(<set>)" } else { "BearerToken(None)" })
    }
}

impl BearerToken {
    /// No token: requests go out as they are.
    pub fn none() -> Self {
        BearerToken(None)
    }

    /// `token`, which must be printable ASCII without spaces.
    pub fn new(token: &str) -> anyhow::Result<Self> {
        let token = token.trim();
        anyhow::ensure!(!token.is_empty(), "the token is empty");
        anyhow::ensure!(
            token.bytes().all(|b| b.is_ascii_graphic()),
            "the token has characters other than printable ASCII"
        );
        let value =
            MetadataValue::try_from(format!("Bearer {token}")).context("the token cannot be sent as metadata")?;
        Ok(BearerToken(Some(value)))
    }

    /// The token of a token file (its content without surrounding white space).
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading the token file {}", path.display()))?;
        BearerToken::new(&text).with_context(|| format!("the token file {}", path.display()))
    }

    /// Whether a token is sent.
    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }
}

impl Interceptor for BearerToken {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// A channel to prrd that sends the token: what every client is built on, e.g.
/// `TrainingClient::new(remote.connect().await?)`.
pub type AuthedChannel = InterceptedService<Channel, BearerToken>;

/// Where prrd is and how to talk to it.
#[derive(Debug, Clone)]
pub struct Remote {
    /// The address as given.
    pub addr: String,
    targets: Targets,
    tls: Option<ClientTlsConfig>,
    token: BearerToken,
}

/// The replicas an address names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Targets {
    /// One prrd, by URL.
    One(String),
    /// Several replicas, by URL, in the order given.
    List(Vec<String>),
    /// Every address a DNS name resolves to (e.g. a headless Service), re-resolved periodically.
    Dns {
        /// The name.
        host: String,
        /// The port of every replica.
        port: u16,
        /// Whether the replicas speak TLS (the name is then the certificate's, unless set).
        https: bool,
    },
}

/// Where prrd is and how to authenticate, as flags give it: see [`Remote::from_options`].
#[derive(Debug, Clone, Default)]
pub struct RemoteOptions {
    /// `host:port`, `http://host:port` or `https://host:port`; several of them separated by commas;
    /// or `dns:///host:port`.
    pub addr: String,
    /// The bearer token.
    pub token: Option<String>,
    /// A file holding the token; `token` wins over it.
    pub token_file: Option<PathBuf>,
    /// PEM certificates to trust for TLS instead of the system's roots.
    pub tls_ca: Option<PathBuf>,
    /// The name to check the daemon's certificate against.
    pub tls_domain: Option<String>,
}

/// TLS options of a [`Remote`].
#[derive(Debug, Clone, Default)]
pub struct TlsOptions {
    /// PEM certificates to trust instead of the system's roots (a CA, or the daemon's own
    /// self-signed certificate).
    pub ca_pem: Option<Vec<u8>>,
    /// The name to check the daemon's certificate against, instead of the address's host.
    pub domain: Option<String>,
}

impl Remote {
    /// `addr` (`host:port`, `http://host:port` or `https://host:port`) without a token;
    /// `https://` trusts the system's roots.
    pub fn new(addr: &str) -> anyhow::Result<Remote> {
        Remote::with(addr, None, BearerToken::none())
    }

    /// `addr` with TLS options (a bare `host:port` then means `https://`) and a token. `addr` may
    /// be a comma-separated list of replicas or `dns:///host:port`: see [`crate::balance`].
    pub fn with(addr: &str, tls: Option<TlsOptions>, token: BearerToken) -> anyhow::Result<Remote> {
        let with_tls = tls.is_some();
        let targets = if let Some(rest) = addr.strip_prefix("dns:///") {
            let (host, port) = rest
                .rsplit_once(':')
                .filter(|(h, _)| !h.is_empty())
                .ok_or_else(|| anyhow::anyhow!("bad address `{addr}`: dns:/// takes host:port"))?;
            let port =
                port.parse().map_err(|_| anyhow::anyhow!("bad address `{addr}`: the port `{port}` is not a number"))?;
            let host = host.trim_start_matches('[').trim_end_matches(']').to_string();
            Targets::Dns { host, port, https: with_tls }
        } else if addr.contains(',') {
            let urls = addr
                .split(',')
                .map(|a| match a.trim() {
                    "" => anyhow::bail!("bad address list `{addr}`: an address is empty"),
                    a => url_of(a, with_tls),
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let https = urls.iter().filter(|u| u.starts_with("https://")).count();
            anyhow::ensure!(
                https == 0 || https == urls.len(),
                "bad address list `{addr}`: it mixes http:// and https:// replicas"
            );
            let distinct: std::collections::BTreeSet<_> = urls.iter().collect();
            anyhow::ensure!(distinct.len() == urls.len(), "bad address list `{addr}`: an address is there twice");
            Targets::List(urls)
        } else {
            Targets::One(url_of(addr, with_tls)?)
        };
        let https = match &targets {
            Targets::One(url) => url.starts_with("https://"),
            Targets::List(urls) => urls[0].starts_with("https://"),
            Targets::Dns { https, .. } => *https,
        };
        let tls = if https {
            let o = tls.unwrap_or_default();
            let mut c = ClientTlsConfig::new();
            c = match o.ca_pem {
                Some(pem) => c.ca_certificate(Certificate::from_pem(pem)),
                None => c.with_native_roots(),
            };
            // A DNS name's replicas are reached by IP address; their certificate names the name.
            let domain = match &targets {
                Targets::Dns { host, .. } => o.domain.or_else(|| Some(host.clone())),
                _ => o.domain,
            };
            if let Some(d) = domain {
                c = c.domain_name(d);
            }
            Some(c)
        } else {
            None
        };
        Ok(Remote { addr: addr.to_string(), targets, tls, token })
    }

    /// From [`RemoteOptions`] (prrctl's global flags): the address, TLS, and the token from
    /// `token`, else `token_file`, else the daemon's default token file if the daemon is on this
    /// machine (a loopback address) and the file is readable.
    pub fn from_options(o: &RemoteOptions) -> anyhow::Result<Remote> {
        let token = match (&o.token, &o.token_file) {
            (Some(t), _) => BearerToken::new(t).context("--token")?,
            (None, Some(path)) => BearerToken::from_file(path)?,
            (None, None) => match default_token_file() {
                Some(path) if is_loopback(&o.addr) && path.is_file() => {
                    BearerToken::from_file(&path).unwrap_or_default()
                }
                _ => BearerToken::none(),
            },
        };
        let tls = if o.tls_ca.is_some() || o.tls_domain.is_some() {
            let ca_pem = match &o.tls_ca {
                Some(p) => Some(std::fs::read(p).with_context(|| format!("reading --tls-ca {}", p.display()))?),
                None => None,
            };
            Some(TlsOptions { ca_pem, domain: o.tls_domain.clone() })
        } else {
            None
        };
        Remote::with(&o.addr, tls, token)
    }

    /// The token sent with every call.
    pub fn token(&self) -> &BearerToken {
        &self.token
    }

    /// Whether the address names several replicas (a list or a DNS name).
    pub fn is_several(&self) -> bool {
        !matches!(self.targets, Targets::One(_))
    }

    /// An error unless the address names one prrd: for the commands whose effect is that one
    /// daemon's (loading models, training jobs, attaching a game).
    pub fn require_one(&self, what: &str) -> anyhow::Result<()> {
        anyhow::ensure!(
            !self.is_several(),
            "{what} acts on one prrd, and the address `{}` names several replicas: give the address of the one to act on",
            self.addr
        );
        Ok(())
    }

    /// Each replica the address names, as a remote of its own (a `dns:///` name is resolved now).
    pub async fn replicas(&self) -> anyhow::Result<Vec<Remote>> {
        let urls = match &self.targets {
            Targets::One(url) => vec![url.clone()],
            Targets::List(urls) => urls.clone(),
            Targets::Dns { host, port, https } => {
                let scheme = if *https { "https" } else { "http" };
                let found = tokio::net::lookup_host((host.as_str(), *port))
                    .await
                    .with_context(|| format!("cannot resolve `{}`", self.addr))?;
                found.map(|a| format!("{scheme}://{a}")).collect()
            }
        };
        Ok(urls
            .into_iter()
            .map(|url| Remote {
                addr: url.clone(),
                targets: Targets::One(url),
                tls: self.tls.clone(),
                token: self.token.clone(),
            })
            .collect())
    }

    pub(crate) fn targets(&self) -> &Targets {
        &self.targets
    }

    /// The endpoint of one replica's URL, with this remote's TLS.
    pub(crate) fn endpoint(&self, url: &str) -> anyhow::Result<Endpoint> {
        let mut endpoint = Endpoint::from_shared(url.to_string())
            .with_context(|| format!("bad address `{url}`"))?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true);
        if let Some(tls) = &self.tls {
            endpoint = endpoint.tls_config(tls.clone()).context("TLS configuration")?;
        }
        Ok(endpoint)
    }

    /// Opens a plain channel (no token): to the one prrd, or balanced over the replicas.
    pub async fn channel(&self) -> anyhow::Result<Channel> {
        match &self.targets {
            Targets::One(url) => {
                self.endpoint(url)?.connect().await.with_context(|| format!("cannot connect to prrd at {url}"))
            }
            _ => crate::balance::connect(self).await,
        }
    }

    /// Opens a channel that sends the token with every call.
    pub async fn connect(&self) -> anyhow::Result<AuthedChannel> {
        Ok(self.intercept(self.channel().await?))
    }

    /// Wraps `channel` so that it sends the token.
    pub fn intercept(&self, channel: Channel) -> AuthedChannel {
        InterceptedService::new(channel, self.token.clone())
    }
}

/// The URL of one address: `host:port` (http, or https with TLS options), `http://` or `https://`.
fn url_of(addr: &str, with_tls: bool) -> anyhow::Result<String> {
    match (addr.split_once("://").map(|(s, _)| s), with_tls) {
        (None, false) => Ok(format!("http://{addr}")),
        (None, true) => Ok(format!("https://{addr}")),
        (Some("http"), true) => {
            anyhow::bail!("--tls-ca and --tls-domain are for https:// addresses, and `{addr}` is http://")
        }
        (Some("http" | "https"), _) => Ok(addr.to_string()),
        (Some(scheme), _) => anyhow::bail!("bad address `{addr}`: the scheme `{scheme}` is neither http nor https"),
    }
}

/// The daemon's default admin token file: `$XDG_STATE_HOME/prrd/admin.token`, else
/// `~/.local/state/prrd/admin.token`.
pub fn default_token_file() -> Option<PathBuf> {
    let dir = match std::env::var_os("XDG_STATE_HOME").filter(|s| !s.is_empty()) {
        Some(state) => PathBuf::from(state).join("prrd"),
        None => PathBuf::from(std::env::var_os("HOME").filter(|s| !s.is_empty())?).join(".local/state/prrd"),
    };
    Some(dir.join("admin.token"))
}

/// Whether `addr`'s host is `localhost` or a loopback IP address (every host, for a list).
fn is_loopback(addr: &str) -> bool {
    if let Some(rest) = addr.strip_prefix("dns:///") {
        return rest.rsplit_once(':').is_some_and(|(h, _)| h.eq_ignore_ascii_case("localhost"));
    }
    if addr.contains(',') {
        return addr.split(',').all(|a| is_loopback(a.trim()));
    }
    let rest = addr.split_once("://").map_or(addr, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or_default();
    let host = match authority.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or_default(),
        None => authority.rsplit_once(':').map_or(authority, |(h, _)| h),
    };
    host.eq_ignore_ascii_case("localhost") || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_and_tokens() {
        assert!(is_loopback("127.0.0.1:50051") && is_loopback("http://localhost:1") && is_loopback("https://[::1]:5"));
        assert!(!is_loopback("10.0.0.1:50051") && !is_loopback("https://prrd.example:443"));
        assert_eq!(Remote::new("127.0.0.1:1").unwrap().targets, Targets::One("http://127.0.0.1:1".into()));
        assert!(Remote::new("https://h:1").unwrap().tls.is_some());
        let tls = TlsOptions { ca_pem: None, domain: Some("localhost".into()) };
        assert_eq!(
            Remote::with("h:1", Some(tls.clone()), BearerToken::none()).unwrap().targets,
            Targets::One("https://h:1".into())
        );
        assert!(Remote::with("http://h:1", Some(tls), BearerToken::none()).is_err());
        assert!(Remote::new("ftp://h:1").is_err());
        let list = Remote::new("a:1, http://b:2").unwrap();
        assert_eq!(list.targets, Targets::List(vec!["http://a:1".into(), "http://b:2".into()]));
        assert!(list.is_several() && list.require_one("models load").unwrap_err().to_string().contains("models load"));
        for bad in ["a:1,,b:2", "a:1,a:1", "http://a:1,https://b:2", "dns:///h", "dns:///h:x", "dns:///:1"] {
            assert!(Remote::new(bad).is_err(), "{bad}");
        }
        let dns = Remote::new("dns:///prrd.example:50051").unwrap();
        assert_eq!(dns.targets, Targets::Dns { host: "prrd.example".into(), port: 50051, https: false });
        let tls = TlsOptions::default();
        assert!(Remote::with("dns:///h:1", Some(tls), BearerToken::none()).unwrap().tls.is_some());
        assert!(is_loopback("127.0.0.1:1,localhost:2") && !is_loopback("127.0.0.1:1,10.0.0.1:2"));
        assert!(is_loopback("dns:///localhost:1") && !is_loopback("dns:///prrd.example:1"));
        assert!(BearerToken::new(" abc\n").unwrap().is_set());
        assert!(BearerToken::new("").is_err() && BearerToken::new("a b").is_err());
        let mut req = tonic::Request::new(());
        req = BearerToken::new("abc").unwrap().call(req).unwrap();
        assert_eq!(req.metadata().get("authorization").unwrap(), "Bearer abc");
    }
}
