//! TLS for every link that leaves loopback (rustls, the `ring` provider): a server's identity from
//! PEM files, a client's trust anchor, and the accept loop that handshakes each connection on its
//! own task and counts the ones it refuses (plaintext clients, clients that distrust the
//! certificate, clients that never finish the handshake).
//!
//! **Invariant**: a bearer token never travels in clear text to a non-loopback address. The rule is
//! [`check_clear_text`], applied by every server (before it binds) and every client (before it
//! connects); `--insecure` is the only way around it, and it logs a warning.

use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// How long a client may take to finish its handshake before the connection is dropped (and
/// counted), so a silent client cannot hold a task forever.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("cannot read {what} {path}: {source}")]
    Read {
        what: &'static str,
        path: PathBuf,
        source: io::Error,
    },
    #[error("{path}: {reason}")]
    Pem { path: PathBuf, reason: String },
    #[error("invalid TLS identity ({cert} with {key}): {reason}")]
    Identity {
        cert: PathBuf,
        key: PathBuf,
        reason: String,
    },
    #[error(
        "{role} {addr} is not loopback and TLS is off: the bearer token would cross the network in \
         clear text (give {fix}, or --insecure to accept that)"
    )]
    ClearText {
        role: &'static str,
        addr: String,
        fix: &'static str,
    },
}

fn read(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_path_buf(),
        source,
    })
}

/// A server's certificate chain and key (PEM), ready to accept connections.
#[derive(Clone)]
pub struct ServerTls {
    acceptor: tokio_rustls::TlsAcceptor,
}

impl ServerTls {
    /// Load `cert` (a PEM chain, leaf first) and `key` (PKCS#8, PKCS#1 or SEC1 PEM).
    pub fn load(cert: &Path, key: &Path) -> Result<ServerTls, TlsError> {
        let pem_err = |path: &Path, e: rustls::pki_types::pem::Error| TlsError::Pem {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let chain = CertificateDer::pem_slice_iter(&read("certificate", cert)?)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| pem_err(cert, e))?;
        if chain.is_empty() {
            return Err(TlsError::Pem {
                path: cert.to_path_buf(),
                reason: "no certificate in the file".into(),
            });
        }
        let private = PrivateKeyDer::from_pem_slice(&read("key", key)?).map_err(|e| pem_err(key, e))?;
        // ring, as tonic's `tls-ring` client side (aws-lc-rs would need cmake to build); rustls
        // deprecates its provider only for lacking post-quantum key exchange.
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let config = rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .and_then(|b| b.with_no_client_auth().with_single_cert(chain, private))
            .map_err(|e| TlsError::Identity {
                cert: cert.to_path_buf(),
                key: key.to_path_buf(),
                reason: e.to_string(),
            })?;
        let mut config = config;
        // gRPC rides on HTTP/2; the metrics endpoint speaks HTTP/1.1.
        config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
        Ok(ServerTls {
            acceptor: tokio_rustls::TlsAcceptor::from(Arc::new(config)),
        })
    }
}

impl std::fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ServerTls")
    }
}

/// The certificate authority a client trusts (PEM), for `https://` channels.
#[derive(Clone, Debug)]
pub struct ClientTls {
    pub ca_pem: Arc<Vec<u8>>,
    pub path: PathBuf,
}

impl ClientTls {
    /// Load and check `ca` (at least one PEM certificate).
    pub fn load(ca: &Path) -> Result<ClientTls, TlsError> {
        let pem = read("CA certificate", ca)?;
        let n = CertificateDer::pem_slice_iter(&pem)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| TlsError::Pem {
                path: ca.to_path_buf(),
                reason: e.to_string(),
            })?
            .len();
        if n == 0 {
            return Err(TlsError::Pem {
                path: ca.to_path_buf(),
                reason: "no certificate in the file".into(),
            });
        }
        Ok(ClientTls {
            ca_pem: Arc::new(pem),
            path: ca.to_path_buf(),
        })
    }
}

/// Is `host` (an IP literal or a name, no port) this machine's loopback? Names other than
/// `localhost` count as remote: what they resolve to can change.
pub fn is_loopback_host(host: &str) -> bool {
    let h = host.trim_start_matches('[').trim_end_matches(']');
    h.eq_ignore_ascii_case("localhost") || h.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// The clear-text rule: with a token, a non-loopback link needs TLS unless `insecure` (which
/// warns). `role` and `fix` name the endpoint and the flags in the error.
pub fn check_clear_text(
    role: &'static str,
    addr: &str,
    loopback: bool,
    token: bool,
    tls: bool,
    insecure: bool,
    fix: &'static str,
) -> Result<(), TlsError> {
    if loopback || !token || tls {
        return Ok(());
    }
    if insecure {
        tracing::warn!("--insecure: the bearer token crosses the network in clear text to or from {role} {addr}");
        return Ok(());
    }
    Err(TlsError::ClearText {
        role,
        addr: addr.to_string(),
        fix,
    })
}

/// The clear-text rule for a server's listen addresses (`role`, address; absent ones skipped):
/// with a token, every non-loopback one needs TLS unless `insecure`.
pub fn check_listen(
    addrs: &[(&'static str, Option<SocketAddr>)],
    token: bool,
    tls: bool,
    insecure: bool,
) -> Result<(), TlsError> {
    for (role, addr) in addrs {
        if let Some(a) = addr {
            let fix = "--tls-cert FILE --tls-key FILE";
            check_clear_text(role, &a.to_string(), a.ip().is_loopback(), token, tls, insecure, fix)?;
        }
    }
    Ok(())
}

/// One accepted connection: plain TCP (no TLS configured) or TLS over TCP.
pub enum Conn {
    Plain(TcpStream),
    Tls(Box<tokio_rustls::server::TlsStream<TcpStream>>),
}

impl Conn {
    pub fn peer_addr(&self) -> Option<SocketAddr> {
        match self {
            Conn::Plain(s) => s.peer_addr().ok(),
            Conn::Tls(s) => s.get_ref().0.peer_addr().ok(),
        }
    }
}

macro_rules! both {
    ($self:ident, $s:ident => $e:expr) => {
        match $self.get_mut() {
            Conn::Plain($s) => {
                let $s = Pin::new($s);
                $e
            }
            Conn::Tls($s) => {
                let $s = Pin::new($s.as_mut());
                $e
            }
        }
    };
}

impl AsyncRead for Conn {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        both!(self, s => s.poll_read(cx, buf))
    }
}

impl AsyncWrite for Conn {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        both!(self, s => s.poll_write(cx, buf))
    }
    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        both!(self, s => s.poll_flush(cx))
    }
    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        both!(self, s => s.poll_shutdown(cx))
    }
    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        both!(self, s => s.poll_write_vectored(cx, bufs))
    }
    fn is_write_vectored(&self) -> bool {
        match self {
            Conn::Plain(s) => s.is_write_vectored(),
            Conn::Tls(s) => s.is_write_vectored(),
        }
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;
    fn connect_info(&self) -> Self::ConnectInfo {
        match self {
            Conn::Plain(s) => s.connect_info(),
            Conn::Tls(s) => s.get_ref().0.connect_info(),
        }
    }
}

/// Accept connections on `listener` with Nagle off; with `tls`, handshake each on its own task
/// (a slow client delays nobody) and pass on only those that complete, counting the rest in
/// `refusals` (as `tls_handshake`). The stream ends when the listener fails or the receiver is dropped.
pub fn incoming(
    listener: tokio::net::TcpListener,
    tls: Option<ServerTls>,
    refused: crate::rpc::Refusals,
) -> tokio_stream::wrappers::ReceiverStream<io::Result<Conn>> {
    let (tx, rx) = tokio::sync::mpsc::channel::<io::Result<Conn>>(64);
    tokio::spawn(async move {
        loop {
            // The server dropped the stream (it stopped): close the listener now, not at the next
            // connection, so the address is free for a successor in the same process.
            let accepted = tokio::select! {
                a = listener.accept() => a,
                () = tx.closed() => return,
            };
            let (stream, peer) = match accepted {
                Ok(s) => s,
                Err(e) if is_transient(&e) => {
                    tracing::warn!("accept failed (retrying): {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
                Err(e) => {
                    let _ = tx.send(Err(e)).await;
                    return;
                }
            };
            let _ = stream.set_nodelay(true);
            let Some(tls) = tls.clone() else {
                if tx.send(Ok(Conn::Plain(stream))).await.is_err() {
                    return;
                }
                continue;
            };
            let (conns, refused) = (tx.clone(), refused.clone());
            tokio::spawn(async move {
                match tokio::time::timeout(HANDSHAKE_TIMEOUT, tls.acceptor.accept(stream)).await {
                    Ok(Ok(s)) => {
                        let _ = conns.send(Ok(Conn::Tls(Box::new(s)))).await;
                    }
                    Ok(Err(e)) => refused.tls_refused(peer, &e.to_string()),
                    Err(_) => refused.tls_refused(peer, "handshake timed out"),
                }
            });
            if tx.is_closed() {
                return;
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Accept errors that concern one connection (or a momentary shortage), not the listener.
fn is_transient(e: &io::Error) -> bool {
    use io::ErrorKind::*;
    matches!(e.kind(), ConnectionAborted | ConnectionReset | Interrupted | WouldBlock)
        || e.raw_os_error().is_some_and(|c| c == 24 || c == 23) // EMFILE, ENFILE
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_hosts() {
        for h in ["127.0.0.1", "localhost", "[::1]", "::1", "127.3.2.1"] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in ["10.0.0.1", "replay", "0.0.0.0", "example.com"] {
            assert!(!is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn the_clear_text_rule() {
        let c = |loopback, token, tls, insecure| check_clear_text("x", "a:1", loopback, token, tls, insecure, "--f");
        assert!(c(true, true, false, false).is_ok());
        assert!(c(false, false, false, false).is_ok());
        assert!(c(false, true, true, false).is_ok());
        assert!(c(false, true, false, true).is_ok());
        let e = c(false, true, false, false).unwrap_err().to_string();
        assert!(
            e.contains("clear text") && e.contains("--f") && e.contains("--insecure"),
            "{e}"
        );
    }

    #[test]
    fn bad_files_are_named() {
        let e = ServerTls::load(Path::new("/nonexistent/cert.pem"), Path::new("/nonexistent/key.pem")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/cert.pem"), "{e}");
        let dir = std::env::temp_dir().join(format!("ubrl-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate").unwrap();
        let e = ClientTls::load(&junk).unwrap_err().to_string();
        assert!(e.contains("junk.pem") && e.contains("no certificate"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
