//! The replay service (`replay serve`): its config, the shared state that validates, accounts
//! and stores incoming transitions, the gRPC API, snapshots, and the process lifecycle
//! (`start → Running → shutdown`).

mod config;
mod grpc;
mod scrape;
mod state;

pub use config::ServeConfig;
pub use grpc::ReplayGrpc;
pub use state::{restore, snapshot, IngestOutcome, Refusal, ServiceStats, Shared, Source, State, MAX_SEQ_GAP};

use crate::ipc;
use crate::ipc::Ack;
use proto::replay::replay_server::ReplayServer;
use proto::rpc::{Auth, MAX_MESSAGE};
use proto::tonic;
use replay_core::buffer::PrioritizedBuffer;
use replay_core::record::Transition;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("invalid replay config: {0}")]
    Config(String),
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("cannot write snapshot {path}: {source}")]
    Write { path: String, source: std::io::Error },
    #[error("refusing to restore from {path}: {reason}")]
    Restore { path: String, reason: String },
    #[error("cannot bind {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error(transparent)]
    Ingest(#[from] crate::ingest::IngestError),
    #[error("grpc server failed: {0}")]
    Grpc(String),
}

/// The service's state as the iceoryx2 receive loop's sink: batches go through [`State::ingest`]
/// under the lock, the rate limiter decides when to take more, and the periodic tick writes the
/// snapshot when it is due.
struct IpcSink<'a> {
    shared: &'a Shared,
    ready: Option<std::sync::mpsc::Sender<Result<(), String>>>,
    snapshot_every: u64,
    snapshot: Option<&'a Path>,
    /// The limiter is holding inserts back (counted once per hold).
    holding: bool,
}

impl ipc::Sink for IpcSink<'_> {
    fn ready(&mut self) {
        if let Some(tx) = self.ready.take() {
            let _ = tx.send(Ok(()));
        }
    }

    fn can_take(&mut self) -> ipc::Flow {
        let mut st = self.shared.lock().unwrap();
        if st.ipc_may_take() {
            self.holding = false;
            ipc::Flow::Continue
        } else {
            // Count each hold once, not every poll while it lasts.
            if !std::mem::replace(&mut self.holding, true) {
                st.limiter_waits.0 += 1;
            }
            ipc::Flow::Pause
        }
    }

    fn ingest(&mut self, batch: &[Transition]) {
        self.shared.lock().unwrap().ingest(batch, Source::Ipc);
    }

    fn acks(&mut self, all: bool) -> Vec<Ack> {
        self.shared.lock().unwrap().acks(all)
    }

    fn tick(&mut self, stats: &ipc::IpcStats) {
        let due = {
            let mut st = self.shared.lock().unwrap();
            st.stats.dead_nodes_cleaned = stats.dead_nodes_cleaned;
            st.since_snapshot >= self.snapshot_every
        };
        if let (true, Some(p)) = (due, self.snapshot) {
            if let Err(e) = snapshot(self.shared, p) {
                tracing::error!("periodic snapshot failed: {e}");
            }
        }
    }
}

/// A running service (used by `replay serve` and by in-process benchmarks and tests).
pub struct Running {
    pub shared: Shared,
    pub grpc_addr: SocketAddr,
    stop: Arc<AtomicBool>,
    ipc_thread: Option<std::thread::JoinHandle<Result<(), ServiceError>>>,
    shutdown_tx: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<Result<(), tonic::transport::Error>>>,
    snapshot_path: Option<PathBuf>,
    metrics: Option<telemetry::MetricsServer>,
}

/// Build the state (restoring if asked), start the iceoryx2 receive thread and the gRPC server on
/// the current tokio runtime, and return once both accept traffic.
pub async fn start(cfg: ServeConfig, restore_from: Option<&Path>) -> Result<Running, ServiceError> {
    cfg.validate()?;
    let (buffer, restored) = match restore_from {
        Some(p) => {
            let (buffer, acc) = restore(&cfg, p)?;
            if acc.is_none() {
                tracing::warn!(
                    "snapshot {} has no sequence accounting (older format): losses since it cannot be counted",
                    p.display()
                );
            }
            (buffer, Some(acc))
        }
        None => (
            PrioritizedBuffer::new(cfg.buffer_config()).map_err(|e| ServiceError::Config(e.to_string()))?,
            None,
        ),
    };
    let tls = match (&cfg.tls_cert, &cfg.tls_key) {
        (Some(c), Some(k)) => Some(proto::tls::ServerTls::load(c, k).map_err(|e| ServiceError::Config(e.to_string()))?),
        _ => None,
    };
    let shared: Shared = Arc::new(Mutex::new(State::new(&cfg, buffer, restored)?));
    let stop = Arc::new(AtomicBool::new(false));
    let metrics = match cfg.metrics {
        Some(addr) => Some(
            telemetry::MetricsServer::start(addr, cfg.token.as_deref(), tls.clone(), scrape::refresh(shared.clone()))
                .await
                .map_err(|e| ServiceError::Config(e.to_string()))?,
        ),
        None => None,
    };

    // iceoryx2 receive loop on its own thread (its ports are not Send).
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let ipc_thread = {
        let (shared, stop, cfg) = (shared.clone(), stop.clone(), cfg.clone());
        std::thread::Builder::new()
            .name("replay-ipc".into())
            .spawn(move || {
                let ready_tx2 = ready_tx.clone();
                let mut sink = IpcSink {
                    shared: &shared,
                    ready: Some(ready_tx),
                    snapshot_every: cfg.snapshot_every,
                    snapshot: cfg.snapshot.as_deref(),
                    holding: false,
                };
                let r = ipc::serve(&cfg.ipc_service, cfg.sizing(), &stop, &mut sink);
                if let Err(e) = &r {
                    let _ = ready_tx2.send(Err(e.to_string()));
                }
                r.map(|_| ()).map_err(ServiceError::from)
            })
            .expect("spawn the ipc thread")
    };
    match tokio::task::spawn_blocking(move || ready_rx.recv()).await {
        Ok(Ok(Ok(()))) => {}
        Ok(Ok(Err(e))) => return Err(ServiceError::Config(format!("iceoryx2 ingest failed to start: {e}"))),
        _ => return Err(ServiceError::Config("iceoryx2 ingest thread died at start".into())),
    }

    let (listener, grpc_addr) = proto::rpc::bind(cfg.grpc_addr)
        .await
        .map_err(|source| ServiceError::Bind {
            addr: cfg.grpc_addr,
            source,
        })?;
    let server = ReplayServer::new(ReplayGrpc {
        shared: shared.clone(),
        max_batch: cfg.max_sample_batch,
    })
    .max_decoding_message_size(MAX_MESSAGE)
    .max_encoding_message_size(MAX_MESSAGE);
    let auth = Auth::counting(cfg.token.as_deref(), shared.lock().unwrap().auth_refused.clone());
    let svc = tonic::service::interceptor::InterceptedService::new(server, auth);
    let refusals = shared.lock().unwrap().refused_by_code.clone();
    let svc = proto::rpc::CountRefusals::new(svc, refusals.clone());
    let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(svc)
            .serve_with_incoming_shutdown(proto::rpc::incoming(listener, tls, refusals), async {
                let _ = shutdown_rx.await;
            }),
    );
    Ok(Running {
        shared,
        grpc_addr,
        stop,
        ipc_thread: Some(ipc_thread),
        shutdown_tx: Some(shutdown_tx),
        server: Some(server),
        snapshot_path: cfg.snapshot.clone(),
        metrics,
    })
}

impl Running {
    /// Where Prometheus scrapes, if asked for.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics.as_ref().map(|m| m.addr())
    }

    /// Where Prometheus scrapes (`http(s)://ADDR/metrics`), if asked for.
    pub fn metrics_url(&self) -> Option<String> {
        self.metrics.as_ref().map(|m| m.url())
    }

    /// Stop both front ends (and the metrics endpoint), then write the final snapshot (if configured).
    pub async fn shutdown(mut self) -> Result<(), ServiceError> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(m) = self.metrics.take() {
            m.shutdown().await;
        }
        if let Some(tx) = self.shutdown_tx.take() {
            let _ = tx.send(());
        }
        if let Some(mut s) = self.server.take() {
            // Graceful shutdown waits for open connections; an idle client (a learner, an actor's
            // pusher) would hold it forever, so give in-flight calls a moment and then stop.
            match tokio::time::timeout(Duration::from_secs(2), &mut s).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => return Err(ServiceError::Grpc(e.to_string())),
                Ok(Err(e)) => return Err(ServiceError::Grpc(e.to_string())),
                Err(_) => {
                    tracing::info!("closing idle gRPC connections");
                    s.abort();
                    // Wait for the task to be gone, so its listener is closed when this returns
                    // (a service restarted in the same process can bind the address again).
                    let _ = s.await;
                }
            }
        }
        if let Some(t) = self.ipc_thread.take() {
            let r = tokio::task::spawn_blocking(move || t.join()).await;
            match r {
                Ok(Ok(res)) => res?,
                _ => return Err(ServiceError::Grpc("ipc thread panicked".into())),
            }
        }
        if let Some(p) = self.snapshot_path.take() {
            snapshot(&self.shared, &p)?;
        }
        Ok(())
    }
}
