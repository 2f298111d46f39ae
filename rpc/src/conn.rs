//! Connection settings shared by servers and clients: bearer tokens, optional TLS (rustls with
//! ring) and the retry policy of long-lived clients.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

use crate::server::ServerCounters;

/// How long a client waits for the TCP (and TLS) connection.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// A server's TLS identity: PEM files of its certificate chain and private key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTls {
    pub cert_pem: PathBuf,
    pub key_pem: PathBuf,
}

/// How a client reaches a server.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientOptions {
    /// Sent as `authorization: Bearer <token>` with every request.
    pub token: Option<String>,
    /// PEM file of the CA that signed the server's certificate; required for `https://` URLs.
    pub ca_pem: Option<PathBuf>,
    /// The name the server's certificate must carry, when it is not the URL's host.
    pub tls_domain: Option<String>,
}

/// Reads a bearer token from `path`: the file's content without surrounding whitespace, which
/// must be non-empty printable ASCII (it travels in an HTTP header). Tokens live in files, not on
/// command lines, so that `ps` does not show them.
pub fn read_token_file(path: &std::path::Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read the token file {}", path.display()))?;
    let token = text.trim();
    anyhow::ensure!(!token.is_empty(), "the token file {} is empty", path.display());
    anyhow::ensure!(token.bytes().all(|b| b.is_ascii_graphic()), "the token in {} must be printable ASCII without spaces", path.display());
    Ok(token.to_string())
}

/// Capped exponential back-off of clients that reconnect on their own (rollout sink, weights).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
    /// Fail once the server has been unreachable this long; None: keep trying.
    pub give_up_after: Option<Duration>,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff { initial: Duration::from_millis(100), max: Duration::from_secs(5), give_up_after: None }
    }
}

impl Backoff {
    /// The delay after `delay`.
    pub(crate) fn next(&self, delay: Duration) -> Duration {
        (delay * 2).min(self.max)
    }
}

/// A connected channel that adds the bearer token to every request.
pub(crate) type Conn = InterceptedService<Channel, Bearer>;

/// Connects to `url` (`http://host:port` or `https://host:port`).
pub(crate) async fn connect(url: &str, opts: &ClientOptions) -> anyhow::Result<Conn> {
    let mut endpoint = Endpoint::from_shared(url.to_string()).with_context(|| format!("bad server URL `{url}`"))?.connect_timeout(CONNECT_TIMEOUT);
    let https = url.starts_with("https://");
    match (&opts.ca_pem, https) {
        (Some(ca), true) => {
            let pem = std::fs::read(ca).with_context(|| format!("cannot read the CA certificate {}", ca.display()))?;
            let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            if let Some(domain) = &opts.tls_domain {
                tls = tls.domain_name(domain.clone());
            }
            endpoint = endpoint.tls_config(tls).with_context(|| format!("TLS settings for {url}"))?;
        }
        (None, true) => anyhow::bail!("{url}: an https:// server needs the CA certificate that signed it"),
        (Some(_), false) => anyhow::bail!("{url}: a CA certificate is configured, so the URL must be https://"),
        (None, false) => {}
    }
    let channel = endpoint.connect().await.with_context(|| format!("cannot connect to {url}"))?;
    let header = match &opts.token {
        Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| anyhow::anyhow!("the token must be printable ASCII"))?),
        None => None,
    };
    Ok(InterceptedService::new(channel, Bearer(header)))
}

/// The client side of authentication: adds `authorization` when a token is configured.
#[derive(Debug, Clone)]
pub(crate) struct Bearer(Option<MetadataValue<Ascii>>);

impl Interceptor for Bearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// The server side: with a token configured, a request without `authorization: Bearer <token>`
/// is refused as UNAUTHENTICATED, counted, and logged (the 1st, 2nd, 4th, 8th, ... time, so a
/// misconfigured client cannot flood the log).
#[derive(Debug, Clone)]
pub(crate) struct Auth {
    token: Option<Arc<str>>,
    counters: Arc<ServerCounters>,
}

impl Auth {
    pub(crate) fn new(token: Option<&str>, counters: Arc<ServerCounters>) -> Auth {
        Auth { token: token.map(Arc::from), counters }
    }
}

impl Interceptor for Auth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(want) = &self.token else { return Ok(request) };
        let got = request.metadata().get("authorization").and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
        if got.is_some_and(|got| constant_time_eq(got.as_bytes(), want.as_bytes())) {
            return Ok(request);
        }
        let n = self.counters.unauthenticated.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            let peer = request.remote_addr().map_or_else(|| "an unknown peer".to_string(), |a| a.to_string());
            let what = if got.is_some() { "a wrong" } else { "no" };
            tracing::warn!("gRPC request from {peer} with {what} bearer token refused ({n} refused so far)");
        }
        Err(Status::unauthenticated("missing or wrong bearer token"))
    }
}

/// Compares without an early exit, so the time taken does not reveal how much of a guess matched.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_comparison() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secrets"));
    }

    #[test]
    fn backoff_doubles_up_to_the_cap() {
        let b = Backoff { initial: Duration::from_millis(100), max: Duration::from_millis(300), give_up_after: None };
        assert_eq!(b.next(b.initial), Duration::from_millis(200));
        assert_eq!(b.next(Duration::from_millis(200)), Duration::from_millis(300));
    }
}
