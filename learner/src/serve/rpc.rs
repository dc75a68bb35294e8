//! The learner's gRPC side: the `Learner` service (weight stream, status, actor reports), its
//! server (auth, message limits, refusal counts from `proto::rpc`), and the latest-wins publisher
//! that feeds the stream.

use super::ServeError;
use algo::train::{Learner, TrainError};
use proto::learner::learner_server::{Learner as LearnerRpc, LearnerServer};
use proto::learner::{ActorReport, ReportReply, StatusReply, StatusRequest, SubscribeRequest, Weights};
use proto::tonic::{self, Request, Response, Status};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// Most actors the learner keeps progress reports of (a hostile client cannot grow the table).
pub const MAX_ACTORS: usize = 4096;

/// The state the gRPC service shares with the training loop.
pub(super) struct Shared {
    weights: watch::Receiver<Arc<Weights>>,
    pub status: Mutex<StatusReply>,
    actors: Mutex<BTreeMap<u32, ActorReport>>,
    subscribers: Arc<AtomicU64>,
    /// Calls refused, by gRPC code (counted at the server's edge).
    pub(super) refusals: proto::rpc::Refusals,
}

impl Shared {
    pub fn reports(&self) -> Vec<ActorReport> {
        self.actors.lock().unwrap().values().cloned().collect()
    }

    /// Weight-stream subscribers connected now.
    pub fn subscribers(&self) -> u64 {
        self.subscribers.load(Ordering::Relaxed)
    }

    pub fn refusals_by_code(&self) -> Vec<(String, u64)> {
        self.refusals.by_code()
    }
}

struct Rpc(Arc<Shared>);

/// Decrements the subscriber count when a stream is dropped.
struct SubGuard(Arc<AtomicU64>);
impl Drop for SubGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

type WeightStream = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<Weights, Status>> + Send>>;

#[tonic::async_trait]
impl LearnerRpc for Rpc {
    type SubscribeStream = WeightStream;

    async fn subscribe(&self, req: Request<SubscribeRequest>) -> Result<Response<WeightStream>, Status> {
        use tokio_stream::StreamExt;
        // The request names the actor; every subscriber gets the same stream.
        drop(req);
        self.0.subscribers.fetch_add(1, Ordering::Relaxed);
        let guard = SubGuard(self.0.subscribers.clone());
        // A watch channel keeps only the newest value: a slow subscriber skips versions.
        let stream = tokio_stream::wrappers::WatchStream::new(self.0.weights.clone()).map(move |w| {
            let _ = &guard;
            Ok(Weights::clone(&w))
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn status(&self, _: Request<StatusRequest>) -> Result<Response<StatusReply>, Status> {
        let mut s = self.0.status.lock().unwrap().clone();
        s.subscribers = self.0.subscribers.load(Ordering::Relaxed);
        s.actors = self.0.reports();
        s.refused_by_code = self.0.refusals.by_code().into_iter().collect();
        Ok(Response::new(s))
    }

    async fn report(&self, req: Request<ActorReport>) -> Result<Response<ReportReply>, Status> {
        let r = req.into_inner();
        check_report(&r).map_err(Status::invalid_argument)?;
        let mut actors = self.0.actors.lock().unwrap();
        if actors.len() >= MAX_ACTORS && !actors.contains_key(&r.actor_id) {
            return Err(Status::resource_exhausted(format!(
                "already {MAX_ACTORS} actors reporting; actor {} is not tracked",
                r.actor_id
            )));
        }
        actors.insert(r.actor_id, r);
        Ok(Response::new(ReportReply {}))
    }
}

/// Success rate over the actors' recent episodes (`None` before any has ended one).
pub fn recent_success(reports: &[ActorReport]) -> Option<f64> {
    let (n, s) = reports.iter().fold((0u64, 0u64), |(n, s), a| {
        (n + a.recent_episodes as u64, s + a.recent_successes as u64)
    });
    (n > 0).then(|| s as f64 / n as f64)
}

/// Largest gap (in updates) between `version` and what an actor acts with.
pub fn max_version_lag(reports: &[ActorReport], version: u64) -> Option<u64> {
    reports.iter().map(|a| version.saturating_sub(a.version)).max()
}

/// A report's numbers must be possible: counts consistent, a finite non-negative rate.
fn check_report(r: &ActorReport) -> Result<(), String> {
    if r.successes > r.episodes || r.recent_successes > r.recent_episodes || r.recent_episodes > 100 {
        return Err(format!(
            "inconsistent report from actor {}: {} of {} episodes, {} of the last {}",
            r.actor_id, r.successes, r.episodes, r.recent_successes, r.recent_episodes
        ));
    }
    if !(r.frames_per_s.is_finite() && r.frames_per_s >= 0.0) {
        return Err(format!("frames_per_s must be finite and >= 0, got {}", r.frames_per_s));
    }
    Ok(())
}

/// Publishes versioned weights to the stream (latest wins): every `publish_every`, at every stage,
/// and once with `stop` when the budget is collected.
pub(super) struct Publisher {
    tx: watch::Sender<Arc<Weights>>,
    incarnation: u64,
    config_json: String,
    last: Instant,
}

impl Publisher {
    /// A publisher with the learner's initial weights, and the shared state serving them.
    pub fn new(
        learner: &Learner,
        frames_budget: u64,
        config_json: String,
    ) -> Result<(Publisher, Arc<Shared>), TrainError> {
        let incarnation = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(1, |d| d.as_nanos() as u64)
            ^ std::process::id() as u64;
        let first = crate::weights::message(learner, incarnation, 0, &config_json, false)?;
        let (tx, rx) = watch::channel(Arc::new(first));
        let shared = Arc::new(Shared {
            weights: rx,
            status: Mutex::new(StatusReply {
                frames_budget,
                ..Default::default()
            }),
            actors: Mutex::new(BTreeMap::new()),
            subscribers: Arc::new(AtomicU64::new(0)),
            refusals: Default::default(),
        });
        let p = Publisher {
            tx,
            incarnation,
            config_json,
            last: Instant::now(),
        };
        Ok((p, shared))
    }

    pub fn publish(&mut self, learner: &Learner, frames: u64, stop: bool) -> Result<(), TrainError> {
        let t = Instant::now();
        let w = crate::weights::message(learner, self.incarnation, frames, &self.config_json, stop)?;
        super::metrics::published(t.elapsed(), w.ensemble.len(), w.counts.len());
        self.tx.send_replace(Arc::new(w));
        self.last = Instant::now();
        Ok(())
    }

    pub fn since_last(&self) -> Duration {
        self.last.elapsed()
    }

    pub fn version(&self) -> u64 {
        self.tx.borrow().version
    }

    pub fn stop_sent(&self) -> bool {
        self.tx.borrow().stop
    }
}

/// The weight stream's gRPC server, running on the serve runtime.
pub(super) struct WeightServer {
    pub addr: SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    handle: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

impl WeightServer {
    /// Bind `listen` and serve the `Learner` service (auth, message limits, refusal counts).
    pub fn start(
        rt: &tokio::runtime::Runtime,
        shared: &Arc<Shared>,
        listen: SocketAddr,
        token: Option<&str>,
        tls: Option<proto::tls::ServerTls>,
    ) -> Result<WeightServer, ServeError> {
        let (listener, addr) = rt
            .block_on(proto::rpc::bind(listen))
            .map_err(|source| ServeError::Bind { addr: listen, source })?;
        let (stop, server_stop_rx) = tokio::sync::oneshot::channel::<()>();
        let svc = LearnerServer::new(Rpc(shared.clone()))
            .max_encoding_message_size(proto::rpc::MAX_MESSAGE)
            .max_decoding_message_size(proto::rpc::MAX_MESSAGE);
        let svc = tonic::service::interceptor::InterceptedService::new(svc, proto::rpc::Auth::new(token));
        let svc = proto::rpc::CountRefusals::new(svc, shared.refusals.clone());
        // `incoming` spawns its accept loop: it must run inside the serve runtime.
        let _in_rt = rt.enter();
        let handle = rt.spawn(
            tonic::transport::Server::builder()
                .add_service(svc)
                .serve_with_incoming_shutdown(proto::rpc::incoming(listener, tls, shared.refusals.clone()), async {
                    let _ = server_stop_rx.await;
                }),
        );
        Ok(WeightServer { addr, stop, handle })
    }

    /// Stop accepting calls and wait (at most 2 s) for the server to end.
    pub fn shutdown(self, rt: &tokio::runtime::Runtime) {
        let _ = self.stop.send(());
        rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(2), self.handle).await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(episodes: u64, successes: u64, recent: (u32, u32), fps: f64) -> ActorReport {
        ActorReport {
            actor_id: 1,
            episodes,
            successes,
            recent_episodes: recent.0,
            recent_successes: recent.1,
            frames_per_s: fps,
            ..Default::default()
        }
    }

    #[test]
    fn possible_reports_pass_and_impossible_ones_are_named() {
        assert!(check_report(&report(10, 4, (10, 4), 250.0)).is_ok());
        assert!(check_report(&report(3, 4, (0, 0), 1.0))
            .unwrap_err()
            .contains("inconsistent"));
        assert!(check_report(&report(10, 4, (5, 6), 1.0)).is_err());
        assert!(check_report(&report(500, 4, (101, 4), 1.0)).is_err());
        assert!(check_report(&report(1, 0, (1, 0), f64::NAN))
            .unwrap_err()
            .contains("frames_per_s"));
        assert!(check_report(&report(1, 0, (1, 0), -1.0)).is_err());
    }
}
