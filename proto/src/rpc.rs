//! What every gRPC server and client of ubrl shares, in one place: the default addresses, the
//! message limit, the bearer-token check (server) and header (client), the channel with Nagle off,
//! the listener with Nagle off, and counting refused calls at the edge of a server (a wrapper that
//! looks at each response's `grpc-status` and counts refusals by code, whatever refused them: the
//! auth interceptor, tonic's message-size limit, an unknown method, the handler's own checks).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tonic::codegen::{http, BoxFuture, Service};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::server::NamedService;
use tonic::transport::Channel;
use tonic::{Code, Request, Status};

/// Largest gRPC message either side accepts (a 4096-batch of 32-float observations is ~1.3 MB).
pub const MAX_MESSAGE: usize = 64 << 20;

#[derive(Debug, thiserror::Error)]
pub enum RpcError {
    #[error("invalid address {addr:?}: {reason}")]
    Address { addr: String, reason: String },
    #[error("cannot connect to {addr}: {reason}")]
    Connect { addr: String, reason: String },
    #[error("token is not valid header text")]
    Token,
    #[error(transparent)]
    Tls(#[from] crate::tls::TlsError),
}

/// Checks `authorization: Bearer <token>` on every call when a token is configured (both
/// servers), and counts the calls it refuses.
#[derive(Clone)]
pub struct Auth {
    token: Option<Arc<str>>,
    refused: Arc<AtomicU64>,
}

impl Auth {
    pub fn new(token: Option<&str>) -> Auth {
        Auth::counting(token, Default::default())
    }

    /// The same check, counting refusals into `refused`.
    pub fn counting(token: Option<&str>, refused: Arc<AtomicU64>) -> Auth {
        Auth {
            token: token.map(Arc::from),
            refused,
        }
    }

    /// Calls refused so far.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else { return Ok(req) };
        let got = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
        let Err(why) = check_bearer(got, token) else {
            return Ok(req);
        };
        let n = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
        if n <= 5 || n.is_power_of_two() {
            tracing::warn!(count = n, "refused a call: {why}");
        }
        Err(Status::unauthenticated(why))
    }
}

/// The one bearer-token rule (gRPC calls and metrics scrapes): `authorization` must be
/// `Bearer <token>`, compared in constant time. The error says what was wrong, never the token.
pub fn check_bearer(authorization: Option<&str>, token: &str) -> Result<(), &'static str> {
    match authorization.and_then(|v| v.strip_prefix("Bearer ")) {
        Some(t) if constant_time_eq(t.as_bytes(), token.as_bytes()) => Ok(()),
        Some(_) => Err("wrong bearer token"),
        None => Err("missing bearer token (authorization: Bearer <token>)"),
    }
}

/// Compares without an early exit, so the time taken says nothing about the token.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Adds `authorization: Bearer <token>` to every request when a token is set (both clients).
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Bearer {
    /// The interceptor for `token` (none: calls go out without the header).
    pub fn new(token: Option<&str>) -> Result<Bearer, RpcError> {
        Ok(Bearer(match token {
            Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| RpcError::Token)?),
            None => None,
        }))
    }
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// How a client reaches a server beyond the address: the bearer token it presents, the CA it
/// trusts (TLS on), and whether it may send the token in clear text to a non-loopback host.
#[derive(Clone, Debug, Default)]
pub struct Link {
    pub token: Option<String>,
    pub tls: Option<crate::tls::ClientTls>,
    pub insecure: bool,
}

impl Link {
    /// The bearer interceptor for this link's token.
    pub fn bearer(&self) -> Result<Bearer, RpcError> {
        Bearer::new(self.token.as_deref())
    }
}

/// The host of `addr` (`host:port`, `[v6]:port`, optionally with a scheme), for the clear-text rule.
fn host_of(addr: &str) -> &str {
    let rest = addr.split_once("://").map_or(addr, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or(rest);
    match authority.rfind(':') {
        Some(i) if !authority[i..].contains(']') => &authority[..i],
        _ => authority,
    }
}

/// Check `addr` against `link` before connecting (a config error, not worth retrying): the scheme
/// matches the TLS setting and the token would not cross the network in clear text. Returns the
/// address without its scheme.
pub fn check_link<'a>(addr: &'a str, link: &Link) -> Result<&'a str, RpcError> {
    let bad = |reason: String| RpcError::Address {
        addr: addr.to_string(),
        reason,
    };
    let bare = match addr.split_once("://") {
        Some(("http", r)) if link.tls.is_none() => r,
        Some(("https", r)) if link.tls.is_some() => r,
        Some(("https", _)) => return Err(bad("an https:// address needs --tls-ca".into())),
        Some((scheme, _)) => return Err(bad(format!("scheme {scheme}:// does not match the TLS setting"))),
        None => addr,
    };
    crate::tls::check_clear_text(
        "server",
        addr,
        crate::tls::is_loopback_host(host_of(bare)),
        link.token.is_some(),
        link.tls.is_some(),
        link.insecure,
        "--tls-ca FILE",
    )?;
    Ok(bare)
}

/// A channel to `addr` (`host:port`, `http://host:port` or, with TLS, `https://host:port`) with
/// Nagle off and a 5 s connect timeout. The token must not go in clear text to a remote host
/// ([`crate::tls::check_clear_text`]); with `link.tls` the server's certificate must chain to the
/// CA and name the host.
pub async fn channel(addr: &str, link: &Link) -> Result<Channel, RpcError> {
    let bad = |reason: String| RpcError::Address {
        addr: addr.to_string(),
        reason,
    };
    let bare = check_link(addr, link)?;
    let host = host_of(bare);
    let scheme = if link.tls.is_some() { "https" } else { "http" };
    let mut endpoint = Channel::from_shared(format!("{scheme}://{bare}")).map_err(|e| bad(e.to_string()))?;
    if let Some(tls) = &link.tls {
        let cfg = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(tls.ca_pem.as_slice()))
            .domain_name(host.trim_start_matches('[').trim_end_matches(']'));
        endpoint = endpoint.tls_config(cfg).map_err(|e| bad(format!("TLS: {e}")))?;
    }
    endpoint
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .connect()
        .await
        .map_err(|e| RpcError::Connect {
            addr: addr.to_string(),
            reason: error_chain(&e),
        })
}

/// An error and its sources, joined (a TLS refusal hides two levels down).
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let t = c.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        cur = c.source();
    }
    s
}

/// Bind `addr` and say where it listens (port 0 picks a free one).
pub async fn bind(addr: std::net::SocketAddr) -> std::io::Result<(tokio::net::TcpListener, std::net::SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}

/// Accepted connections of `listener` with Nagle off (small request/reply messages must not wait
/// for delayed ACKs: without it a `Sample` round trip costs ~40 ms), TLS-terminated when `tls` is
/// given, refused handshakes counted in `refusals`.
pub fn incoming(
    listener: tokio::net::TcpListener,
    tls: Option<crate::tls::ServerTls>,
    refusals: Refusals,
) -> tokio_stream::wrappers::ReceiverStream<std::io::Result<crate::tls::Conn>> {
    crate::tls::incoming(listener, tls, refusals)
}

/// Where `replay serve` listens for gRPC unless told otherwise (loopback: nothing outside this
/// machine reaches it without an explicit address and a token).
pub const DEFAULT_REPLAY_ADDR: &str = "127.0.0.1:50051";
/// Where `learner serve` listens for actors unless told otherwise.
pub const DEFAULT_LEARNER_ADDR: &str = "127.0.0.1:50052";

/// The codes that mean "this call was refused" (not "try again later" or success).
pub const REFUSAL_CODES: [Code; 6] = [
    Code::InvalidArgument,
    Code::OutOfRange,
    Code::Unauthenticated,
    Code::PermissionDenied,
    Code::ResourceExhausted,
    Code::Unimplemented,
];

/// Refusals so far, one counter per [`REFUSAL_CODES`] entry plus refused TLS handshakes (which
/// never reach gRPC); shared by clones.
#[derive(Clone, Debug, Default)]
pub struct Refusals(Arc<RefusalCounts>);

#[derive(Debug, Default)]
struct RefusalCounts {
    codes: [AtomicU64; REFUSAL_CODES.len()],
    tls: AtomicU64,
}

/// The name under which refused TLS handshakes are counted beside the gRPC codes.
pub const TLS_REFUSAL: &str = "tls_handshake";

impl Refusals {
    /// Count a response status (as its decimal code) of a call to `method`; anything not a
    /// refusal is ignored. Logged for the first few of each code and at powers of two, so an
    /// operator sees refusals in the log as well as in the counters, and a flood of bad calls
    /// cannot flood the log.
    pub fn observe(&self, code: i32, method: &str) {
        if let Some(k) = REFUSAL_CODES.iter().position(|c| *c as i32 == code) {
            let n = self.0.codes[k].fetch_add(1, Ordering::Relaxed) + 1;
            if n <= 5 || n.is_power_of_two() {
                let code = snake(REFUSAL_CODES[k]);
                tracing::warn!(count = n, "refused a call to {method}: {code}");
            }
        }
    }

    /// Count a TLS handshake that failed (logged for the first few and at powers of two).
    pub fn tls_refused(&self, peer: std::net::SocketAddr, why: &str) {
        let n = self.0.tls.fetch_add(1, Ordering::Relaxed) + 1;
        if n <= 5 || n.is_power_of_two() {
            tracing::warn!(count = n, "refused a TLS handshake from {peer}: {why}");
        }
    }

    /// `(snake_case code name, count)` for every refusal code, zeros included, then
    /// [`TLS_REFUSAL`].
    pub fn by_code(&self) -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = REFUSAL_CODES
            .iter()
            .zip(self.0.codes.iter())
            .map(|(c, n)| (snake(*c), n.load(Ordering::Relaxed)))
            .collect();
        v.push((TLS_REFUSAL.into(), self.0.tls.load(Ordering::Relaxed)));
        v
    }
}

fn snake(c: Code) -> String {
    let s = format!("{c:?}");
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if ch.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(ch.to_ascii_lowercase());
    }
    out
}

/// `inner` with every refused call counted into `refusals`.
#[derive(Clone)]
pub struct CountRefusals<S> {
    inner: S,
    refusals: Refusals,
}

impl<S> CountRefusals<S> {
    pub fn new(inner: S, refusals: Refusals) -> Self {
        CountRefusals { inner, refusals }
    }
}

impl<S, B, RB> Service<http::Request<B>> for CountRefusals<S>
where
    S: Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<S::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        // The path names the method (`/package.Service/Method`); it carries no secret. Bounded,
        // since a hostile client chooses it.
        let method: String = req.uri().path().chars().take(80).collect();
        let (fut, refusals) = (self.inner.call(req), self.refusals.clone());
        Box::pin(async move {
            let resp = fut.await?;
            // A refusal is answered before any message: the status sits in the headers
            // ("trailers-only"); a stream that fails later carries it in trailers instead.
            let code = resp
                .headers()
                .get("grpc-status")
                .and_then(|v| v.to_str().ok()?.parse().ok());
            if let Some(code) = code {
                refusals.observe(code, &method);
            }
            Ok(resp)
        })
    }
}

impl<S: NamedService> NamedService for CountRefusals<S> {
    const NAME: &'static str = S::NAME;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_of_addresses() {
        assert_eq!(host_of("replay:50051"), "replay");
        assert_eq!(host_of("https://10.1.2.3:9/x"), "10.1.2.3");
        assert_eq!(host_of("[::1]:50051"), "[::1]");
        assert_eq!(host_of("[::1]"), "[::1]");
    }

    #[tokio::test]
    async fn a_token_never_goes_in_clear_text_to_a_remote_host() {
        let link = Link {
            token: Some("t".into()),
            ..Default::default()
        };
        let e = channel("10.255.255.1:1", &link).await.unwrap_err().to_string();
        assert!(e.contains("clear text") && e.contains("--tls-ca"), "{e}");
        let e = channel("https://127.0.0.1:1", &link).await.unwrap_err().to_string();
        assert!(e.contains("needs --tls-ca"), "{e}");
        // Loopback is fine (nothing listens there: a connect error, not a refusal).
        let e = channel("127.0.0.1:1", &link).await.unwrap_err().to_string();
        assert!(e.contains("cannot connect"), "{e}");
    }

    #[test]
    fn counts_refusals_only_by_code_name() {
        let r = Refusals::default();
        for code in [
            Code::OutOfRange,
            Code::OutOfRange,
            Code::Ok,
            Code::Unavailable,
            Code::Unauthenticated,
        ] {
            r.observe(code as i32, "/t.T/M");
        }
        r.observe(999, "/t.T/M");
        let m: std::collections::BTreeMap<_, _> = r.by_code().into_iter().collect();
        assert_eq!(m["out_of_range"], 2);
        assert_eq!(m["unauthenticated"], 1);
        assert_eq!(m["invalid_argument"], 0);
        assert_eq!(m.values().sum::<u64>(), 3);
        assert_eq!(m.len(), REFUSAL_CODES.len() + 1);
        assert_eq!(m[TLS_REFUSAL], 0);
    }
}
