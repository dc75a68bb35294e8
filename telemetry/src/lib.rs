//! Prometheus metrics for the long-running services (`replay serve`, `learner serve`): one
//! process-wide `metrics` recorder rendered in the Prometheus text format, served at
//! `GET /metrics` by [`MetricsServer`] (axum). Off unless a process asks for it; where it is off,
//! the `metrics` macros go to the no-op recorder.
//!
//! **Invariant**: like the gRPC endpoints, the metrics endpoint binds loopback unless told
//! otherwise, a non-loopback address needs the run's token, and with a token every scrape must
//! present it (`authorization: Bearer <token>`, the rule in `proto::rpc::check_bearer`); given a
//! TLS identity it serves HTTPS (the same accept loop as gRPC, `proto::tls`), so a scrape's token
//! never crosses a network in clear text.

use axum::http::{header, HeaderMap, StatusCode};
use axum::routing::get;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("metrics on non-loopback address {0} require a token (--token or UBRL_TOKEN)")]
    NeedsToken(SocketAddr),
    #[error("cannot listen for metrics on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("cannot install the metrics recorder: {0}")]
    Recorder(String),
}

/// Histogram buckets for every `*_seconds` metric: 100 µs to 10 s.
const SECONDS_BUCKETS: [f64; 12] = [1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0];

/// The process-wide recorder (installed on first use).
fn recorder() -> Result<&'static PrometheusHandle, MetricsError> {
    static HANDLE: OnceLock<Result<PrometheusHandle, String>> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &SECONDS_BUCKETS)
                .map_err(|e| e.to_string())?
                .install_recorder()
                .map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| MetricsError::Recorder(e.clone()))
}

/// Called before every scrape so gauges and totals read from a service's own state are current.
pub type Refresh = Arc<dyn Fn() + Send + Sync>;

/// A running `/metrics` endpoint.
pub struct MetricsServer {
    addr: SocketAddr,
    scheme: &'static str,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
    refused: Arc<AtomicU64>,
}

impl MetricsServer {
    /// Install the recorder, bind `addr` and serve on the current tokio runtime (HTTPS with `tls`).
    pub async fn start(
        addr: SocketAddr,
        token: Option<&str>,
        tls: Option<proto::tls::ServerTls>,
        refresh: Refresh,
    ) -> Result<MetricsServer, MetricsError> {
        if !addr.ip().is_loopback() && token.is_none() {
            return Err(MetricsError::NeedsToken(addr));
        }
        let handle = recorder()?;
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| MetricsError::Bind { addr, source })?;
        let local = listener
            .local_addr()
            .map_err(|source| MetricsError::Bind { addr, source })?;
        let refused = Arc::new(AtomicU64::new(0));
        let (token, counted) = (token.map(Arc::<str>::from), refused.clone());
        let app = axum::Router::new().route(
            "/metrics",
            get(move |headers: HeaderMap| {
                let (token, refresh, counted) = (token.clone(), refresh.clone(), counted.clone());
                async move {
                    if let Some(t) = token.as_deref() {
                        let got = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
                        if let Err(why) = proto::rpc::check_bearer(got, t) {
                            counted.fetch_add(1, Ordering::Relaxed);
                            metrics::counter!("ubrl_metrics_refused_total").increment(1);
                            return (StatusCode::UNAUTHORIZED, why.to_string());
                        }
                    }
                    refresh();
                    handle.run_upkeep();
                    (StatusCode::OK, handle.render())
                }
            }),
        );
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let scheme = if tls.is_some() { "https" } else { "http" };
        let listener = Incoming {
            conns: proto::rpc::incoming(listener, tls, Default::default()),
            local,
        };
        let task = tokio::spawn(async move {
            let serve = axum::serve(listener, app).with_graceful_shutdown(async {
                let _ = stopped.await;
            });
            if let Err(e) = serve.await {
                tracing::warn!("metrics endpoint stopped: {e}");
            }
        });
        tracing::info!("metrics on {scheme}://{local}/metrics");
        Ok(MetricsServer {
            addr: local,
            scheme,
            stop: Some(stop),
            task: Some(task),
            refused,
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Where to scrape: `http(s)://ADDR/metrics`.
    pub fn url(&self) -> String {
        format!("{}://{}/metrics", self.scheme, self.addr)
    }

    /// Scrapes refused for a missing or wrong token.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// Stop serving and wait (at most 2 s) for the server to end.
    pub async fn shutdown(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.task.take() {
            let _ = tokio::time::timeout(std::time::Duration::from_secs(2), t).await;
        }
    }
}

/// The accepted (and, with TLS, handshaken) connections as an axum listener.
struct Incoming {
    conns: tokio_stream::wrappers::ReceiverStream<std::io::Result<proto::tls::Conn>>,
    local: SocketAddr,
}

impl axum::serve::Listener for Incoming {
    type Io = proto::tls::Conn;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        use tokio_stream::StreamExt;
        loop {
            match self.conns.next().await {
                Some(Ok(c)) => {
                    let peer = c.peer_addr().unwrap_or(self.local);
                    return (c, peer);
                }
                Some(Err(e)) => {
                    tracing::warn!("metrics listener failed: {e}");
                    std::future::pending::<()>().await;
                }
                None => std::future::pending::<()>().await,
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        Ok(self.local)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    /// A plain HTTP/1.1 GET (the test is its own independent client).
    fn get(addr: SocketAddr, auth: Option<&str>) -> (u16, String) {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        let auth = auth
            .map(|t| format!("authorization: Bearer {t}\r\n"))
            .unwrap_or_default();
        write!(s, "GET /metrics HTTP/1.1\r\nhost: x\r\n{auth}connection: close\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        let code = out[9..12].parse().unwrap();
        (code, out)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn serves_what_is_recorded_and_refreshed_and_checks_the_token() {
        let refresh: Refresh = Arc::new(|| metrics::gauge!("ubrl_test_refreshed").set(7.0));
        let m = MetricsServer::start("127.0.0.1:0".parse().unwrap(), Some("s3cret"), None, refresh)
            .await
            .unwrap();
        assert!(m.addr().ip().is_loopback());
        metrics::counter!("ubrl_test_things_total").increment(3);
        metrics::histogram!("ubrl_test_call_seconds").record(0.002);
        let addr = m.addr();
        let (code, body) = tokio::task::spawn_blocking(move || get(addr, Some("s3cret")))
            .await
            .unwrap();
        assert_eq!(code, 200, "{body}");
        assert!(body.contains("ubrl_test_things_total 3"), "{body}");
        assert!(body.contains("ubrl_test_refreshed 7"), "{body}");
        assert!(body.contains("ubrl_test_call_seconds_bucket{le=\"0.003\"} 1"), "{body}");
        for bad in [None, Some("wrong")] {
            let (code, body) = tokio::task::spawn_blocking(move || get(addr, bad)).await.unwrap();
            assert_eq!(code, 401, "{body}");
            assert!(!body.contains("ubrl_test_things_total"));
        }
        assert_eq!(m.refused(), 2);
        m.shutdown().await;
    }

    /// Raw bytes in, whatever comes back (until the server closes or 5 s pass).
    fn raw(addr: SocketAddr, req: &[u8]) -> String {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_secs(5))).unwrap();
        // The server may answer (and close) before it has read everything.
        let _ = s.write_all(req);
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    }

    /// Hostile scrapers: a megabyte of header, garbage, other methods and paths, and two thousand
    /// connections held open at once. Each gets an HTTP error or a closed connection, and a
    /// normal scrape is still answered, during the flood and after it.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn hostile_scrapes_get_errors_and_the_endpoint_keeps_serving() {
        let refresh: Refresh = Arc::new(|| {});
        let m = MetricsServer::start("127.0.0.1:0".parse().unwrap(), None, None, refresh)
            .await
            .unwrap();
        let addr = m.addr();
        let answers = tokio::task::spawn_blocking(move || {
            let huge = format!(
                "GET /metrics HTTP/1.1\r\nhost: x\r\nx-big: {}\r\n\r\n",
                "a".repeat(1 << 20)
            );
            let many_headers: String = (0..5000).map(|i| format!("x-{i}: y\r\n")).collect();
            let many = format!("GET /metrics HTTP/1.1\r\nhost: x\r\n{many_headers}\r\n");
            [
                raw(addr, huge.as_bytes()),
                raw(addr, many.as_bytes()),
                raw(addr, b"\x00\x01\x02 not http at all\r\n\r\n"),
                raw(
                    addr,
                    b"POST /metrics HTTP/1.1\r\nhost: x\r\ncontent-length: 0\r\nconnection: close\r\n\r\n",
                ),
                raw(
                    addr,
                    b"GET /../../etc/passwd HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n",
                ),
            ]
        })
        .await
        .unwrap();
        for (what, a) in ["1 MiB header", "5,000 headers", "garbage", "POST", "unknown path"]
            .iter()
            .zip(&answers)
        {
            let first = a.lines().next().unwrap_or("(connection closed, no answer)");
            println!("{what}: {first}");
        }
        for (i, a) in answers.iter().enumerate() {
            // An error status or a closed connection; never metrics.
            let code: Option<u16> = a.get(9..12).and_then(|c| c.parse().ok());
            assert!(code.is_none_or(|c| c >= 400), "request {i}: {a}");
            assert!(!a.contains("# TYPE"), "request {i} got metrics: {a}");
        }
        let (code, _) = tokio::task::spawn_blocking(move || {
            // Two thousand idle connections, then a real scrape while they are still open.
            let held: Vec<_> = (0..2000)
                .filter_map(|_| std::net::TcpStream::connect(addr).ok())
                .collect();
            assert!(held.len() >= 1000, "only {} connections opened", held.len());
            let answer = get(addr, None);
            drop(held);
            answer
        })
        .await
        .unwrap();
        assert_eq!(code, 200);
        let (code, _) = tokio::task::spawn_blocking(move || get(addr, None)).await.unwrap();
        assert_eq!(code, 200, "still serving after the flood");
        m.shutdown().await;
    }

    #[tokio::test]
    async fn a_non_loopback_address_needs_a_token() {
        let refresh: Refresh = Arc::new(|| {});
        let e = MetricsServer::start("0.0.0.0:0".parse().unwrap(), None, None, refresh)
            .await
            .err()
            .unwrap();
        assert!(e.to_string().contains("require a token"), "{e}");
    }
}
