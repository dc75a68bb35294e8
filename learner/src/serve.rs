//! The distributed learner (the `learner serve` process): samples from the replay service over gRPC
//! with one batch prefetched, trains the ensemble with the same [`Learner`] as single-process
//! training, writes priorities back asynchronously, publishes versioned weights and the count table
//! to actors over a latest-wins gRPC server stream, writes a stage checkpoint at every stage
//! boundary, resumes from the latest stage after a restart, and stops at the frame budget.
//!
//! A stage at `F` frames holds the weights after exactly `updates_due(F)` updates, as in
//! single-process training; the replay's accepted-transition count is the run's frame count. A
//! learner restarted from a stage cannot redo the batches its dead predecessor drew after that
//! stage (the replay counted them as sampled, and its samples-per-insert limit holds the pace): a
//! stage it cannot bring to `updates_due(F)` once the budget is collected is written with what it
//! has, and the shortfall goes into the stage's `meta.json` (`update_shortfall`) and the log.

use crate::config::{beta_at, updates_due, RunConfig};
use crate::counts::TrainCounts;
use crate::net::Ensemble;
use crate::stage::{stage_dir, stage_dirs, Stage};
use crate::train::Learner;
use proto::learner::learner_server::{Learner as LearnerRpc, LearnerServer};
use proto::learner::{ActorReport, ReportReply, StatusReply, StatusRequest, SubscribeRequest, Weights};
use proto::replay::{SampleReply, SampleRequest, StatsRequest, UpdatePrioritiesRequest};
use proto::tonic::{self, Request, Response, Status};
use sim::Config;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("invalid learner options: {0}")]
    Config(String),
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
    #[error("cannot resume from {path}: {reason}")]
    Resume { path: String, reason: String },
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("replay service: {0}")]
    Replay(String),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
}

/// Where the learner listens and what it talks to.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// The replay service's gRPC address.
    pub replay: String,
    /// Token for the replay service.
    pub replay_token: Option<String>,
    /// Weight-stream listen address (loopback unless told otherwise; anything else needs `token`).
    pub listen: SocketAddr,
    /// Bearer token actors must present.
    pub token: Option<String>,
    /// Publish new weights at most this often (and at every stage).
    pub publish_every: Duration,
    /// Keep retrying the replay service this long before giving up (at start and after it dies).
    pub replay_timeout: Duration,
    /// After the budget, keep the stream open this long so actors receive `stop`.
    pub linger: Duration,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            replay: proto::rpc::DEFAULT_REPLAY_ADDR.into(),
            replay_token: None,
            listen: proto::rpc::DEFAULT_LEARNER_ADDR.parse().unwrap(),
            token: None,
            publish_every: Duration::from_secs(1),
            replay_timeout: Duration::from_secs(60),
            linger: Duration::from_secs(2),
        }
    }
}

impl ServeOptions {
    pub fn validate(&self) -> Result<(), ServeError> {
        if !self.listen.ip().is_loopback() && self.token.is_none() {
            return Err(ServeError::Config(format!(
                "listening on non-loopback address {} requires a token (--token or UBRL_TOKEN)",
                self.listen
            )));
        }
        if self.publish_every.is_zero() {
            return Err(ServeError::Config("publish_every must be positive".into()));
        }
        Ok(())
    }
}

/// What the progress callback sees about once a second.
#[derive(Clone, Debug, Default)]
pub struct ServeProgress {
    pub frames: u64,
    pub frames_budget: u64,
    pub updates: u64,
    pub updates_per_s: f64,
    pub frames_per_s: f64,
    pub version: u64,
    pub actors: Vec<ActorReport>,
    /// Means of the updates since the previous report (loss, gradient norm, IS weight, |TD|).
    pub diag: crate::train::DiagMeans,
}

impl ServeProgress {
    /// Largest gap between the published version and what an actor acts with (in updates).
    pub fn max_lag(&self) -> Option<u64> {
        self.actors.iter().map(|a| self.version.saturating_sub(a.version)).max()
    }

    /// Success rate over the actors' recent episodes.
    pub fn recent_success(&self) -> Option<f64> {
        let n: u32 = self.actors.iter().map(|a| a.recent_episodes).sum();
        let s: u32 = self.actors.iter().map(|a| a.recent_successes).sum();
        (n > 0).then(|| s as f64 / n as f64)
    }
}

/// The shared state behind the gRPC service.
struct Shared {
    weights: watch::Receiver<Arc<Weights>>,
    status: Mutex<StatusReply>,
    actors: Mutex<BTreeMap<u32, ActorReport>>,
    subscribers: Arc<AtomicU64>,
    /// Calls refused, by gRPC code (counted at the server's edge).
    refusals: proto::rpc::Refusals,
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
        s.actors = self.0.actors.lock().unwrap().values().cloned().collect();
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

/// Most actors the learner keeps progress reports of (a hostile client cannot grow the table).
pub const MAX_ACTORS: usize = 4096;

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

/// The configs actors receive with every weight message.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct RunConfigs {
    pub run: RunConfig,
    pub scenario: Config,
}

fn weights_message(
    learner: &Learner,
    incarnation: u64,
    frames: u64,
    config_json: &str,
    stop: bool,
) -> Result<Weights, ServeError> {
    Ok(Weights {
        incarnation,
        version: learner.net.updates,
        ensemble: learner
            .net
            .online_to_bytes()
            .map_err(crate::train::TrainError::from)?
            .into(),
        counts: learner.counts.to_bytes().into(),
        stop,
        frames,
        config_json: config_json.to_string(),
    })
}

/// The replay service settings a run needs (TOML for `replay serve --config`): capacity, α and
/// heads from the run, the scenario's shapes, and a samples-per-insert limit of
/// `replay_ratio × batch_size` with about 1,000 frames of slack (so actors cannot outrun the learner
/// by more, yet neither side waits on the other's round trips, as it did with 64),
/// and a short shared-memory queue (8 samples per actor) so a held-back push blocks the actor instead
/// of piling up stale transitions.
pub fn replay_config_toml(run: &RunConfig, sc: &Config) -> String {
    let spi = run.replay_ratio * run.batch_size as f64;
    let max_batch = (run.batch_size * 4).max(64);
    let error_buffer = spi.max(1.0) + max_batch as f64 + 1000.0 * spi.max(1.0);
    format!(
        "capacity = {}\nalpha = {}\nsamples_per_insert = {spi}\nmin_size_to_sample = {}\nerror_buffer = {error_buffer}\nmax_sample_batch = {max_batch}\nsubscriber_buffer = 8\nobs_dim = {}\nn_actions = {}\nn_heads = {}\nseed = {}\n",
        run.capacity,
        run.alpha,
        run.learning_starts.max(run.batch_size as u64),
        sc.obs_dim(),
        sc.n_actions(),
        run.heads,
        run.seed
    )
}

/// Decode a weight message into a model (the actor side).
pub fn decode_weights(w: &Weights, run: &RunConfig, sc: &Config) -> Result<crate::rollout::Model, String> {
    let net = Ensemble::from_bytes(
        run.net_config(sc),
        run.train,
        w.version,
        &w.ensemble,
        crate::net::Parts::Online,
    )
    .map_err(|e| format!("weights version {}: {e}", w.version))?;
    let counts = TrainCounts::from_bytes(&w.counts).map_err(|e| format!("counts version {}: {e}", w.version))?;
    Ok(crate::rollout::Model {
        net,
        counts,
        version: w.version,
    })
}

/// A sampled batch decoded and ready to train on.
struct Sampled {
    items: Vec<replay::Transition>,
    keys: Vec<u64>,
    weights: Vec<f32>,
    /// The replay's (inserted, sampled) counters once this batch was drawn.
    counters: (u64, u64),
}

fn decode_sample(r: SampleReply) -> Result<Sampled, String> {
    let items = replay::wire::from_columns(&r.batch.unwrap_or_default()).map_err(|e| e.to_string())?;
    if items.len() != r.keys.len() || items.len() != r.weights.len() {
        return Err("sample reply columns disagree in length".into());
    }
    Ok(Sampled {
        items,
        keys: r.keys,
        weights: r.weights,
        counters: (r.inserted, r.sampled),
    })
}

/// Run the learner until the frame budget is trained (or `stop` is raised). Returns the stages written.
pub fn serve(
    scenario: &Config,
    run: &RunConfig,
    run_dir: &Path,
    opts: &ServeOptions,
    stop: Arc<AtomicBool>,
    mut progress: impl FnMut(&ServeProgress),
    on_listening: impl FnOnce(SocketAddr),
) -> Result<Vec<PathBuf>, ServeError> {
    run.validate().map_err(crate::train::TrainError::from)?;
    opts.validate()?;
    let t0 = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(ServeError::Runtime)?;

    let Resumed {
        mut learner,
        mut next_stage,
        wall_before,
        episodes_before,
    } = resume_or_start(scenario, run, run_dir)?;
    // Tells a restarted learner's versions (which restart at the stage's update count) from old ones.
    let incarnation = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_nanos() as u64)
        ^ std::process::id() as u64;
    let config_json = serde_json::to_string(&RunConfigs {
        run: run.clone(),
        scenario: scenario.clone(),
    })
    .expect("configs serialise");

    // The weight stream.
    let (wtx, wrx) = watch::channel(Arc::new(weights_message(
        &learner,
        incarnation,
        0,
        &config_json,
        false,
    )?));
    let shared = Arc::new(Shared {
        weights: wrx,
        status: Mutex::new(StatusReply {
            frames_budget: run.frames,
            ..Default::default()
        }),
        actors: Mutex::new(BTreeMap::new()),
        subscribers: Arc::new(AtomicU64::new(0)),
        refusals: Default::default(),
    });
    let server = start_weight_server(&rt, &shared, opts)?;
    let addr = server.addr;
    on_listening(addr);

    // The replay client, with retries while the service is (re)starting.
    let client = rt.block_on(connect_retry(
        &opts.replay,
        opts.replay_token.as_deref(),
        opts.replay_timeout,
        &stop,
    ))?;
    let gates = Gates::new();
    let mut brx = spawn_prefetch(&rt, client.clone(), run.clone(), t0, gates.clone());
    let Gates {
        frames,
        replay_ok,
        replay_seen,
        done,
        sampled_batches,
    } = gates;

    // Priorities go back without blocking training; keys of evicted items are ignored there.
    let (ptx, mut prx) = mpsc::unbounded_channel::<(Vec<u64>, Vec<f32>)>();
    let prio_task = rt.spawn({
        let mut c = client.clone();
        async move {
            while let Some((keys, priorities)) = prx.recv().await {
                if let Err(e) = c.update_priorities(UpdatePrioritiesRequest { keys, priorities }).await {
                    tracing::debug!("priority update dropped: {e}");
                }
            }
        }
    });

    let mut stages = Vec::new();
    let mut last_publish = Instant::now();
    let mut last_progress = Instant::now();
    let (mut rate_t, mut rate_updates, mut rate_frames) = (Instant::now(), learner.net.updates, 0u64);
    let (mut ups, mut fps) = (0.0, 0.0);
    let mut diag = crate::train::Diag::default();
    let result = loop {
        if stop.load(Ordering::Relaxed) {
            tracing::info!("stop requested at {} updates", learner.net.updates);
            break Ok(());
        }
        let f = frames.load(Ordering::Relaxed);
        // Stage F is written once F frames are in and the learner has made `updates_due(F)`
        // updates; or, once the budget is collected, when the sampler has drawn everything the
        // replay's count allows and nothing is left in the prefetch queue (a restarted learner's
        // shortfall, recorded in the stage).
        let due = updates_due(run, next_stage);
        let starved = f >= run.frames
            && sampled_batches.load(Ordering::Relaxed) >= updates_due(run, run.frames)
            && brx.is_empty();
        if f >= next_stage && (learner.net.updates >= due || starved) {
            if learner.net.updates < due {
                tracing::warn!(
                    "stage {next_stage}: {} updates of the {due} due (restarted learner: {} batches the previous one drew were never applied)",
                    learner.net.updates,
                    due - learner.net.updates
                );
            }
            let dir = stage_dir(run_dir, next_stage);
            let reports: Vec<ActorReport> = shared.actors.lock().unwrap().values().cloned().collect();
            let episodes = reports.iter().map(|a| a.episodes).sum::<u64>();
            let recent_n: u32 = reports.iter().map(|a| a.recent_episodes).sum();
            let recent_s: u32 = reports.iter().map(|a| a.recent_successes).sum();
            let meta = learner.stage_meta(
                next_stage,
                episodes.max(episodes_before),
                wall_before + t0.elapsed().as_secs_f64(),
                recent_s as f64 / recent_n.max(1) as f64,
                run,
                scenario,
            );
            learner.write_stage(&dir, &meta)?;
            tracing::info!("stage {} written ({} updates)", dir.display(), learner.net.updates);
            stages.push(dir);
            shared.status.lock().unwrap().stages_written += 1;
            let finished = next_stage >= run.frames;
            wtx.send_replace(Arc::new(weights_message(
                &learner,
                incarnation,
                f,
                &config_json,
                finished,
            )?));
            last_publish = Instant::now();
            if finished {
                break Ok(());
            }
            next_stage = (next_stage + run.stage_every).min(run.frames);
        }
        let b = rt.block_on(async { tokio::time::timeout(Duration::from_millis(20), brx.recv()).await });
        if let Ok(Some(b)) = b {
            let rep = learner.update(&b.items, &b.keys, &b.weights)?;
            diag.add(&rep);
            let _ = ptx.send((b.keys, rep.priorities));
        }
        // Actors stop as soon as the budget is collected; the remaining updates need no new data.
        let budget_reached = f >= run.frames;
        if last_publish.elapsed() >= opts.publish_every || (budget_reached && !wtx.borrow().stop) {
            wtx.send_replace(Arc::new(weights_message(
                &learner,
                incarnation,
                f,
                &config_json,
                budget_reached,
            )?));
            last_publish = Instant::now();
        }
        let since_seen = t0
            .elapsed()
            .saturating_sub(Duration::from_millis(replay_seen.load(Ordering::Relaxed)));
        if !replay_ok.load(Ordering::Relaxed) && since_seen > opts.replay_timeout {
            break Err(ServeError::Replay(format!(
                "unreachable at {} for {:.0} s",
                opts.replay,
                opts.replay_timeout.as_secs_f64()
            )));
        }
        if rate_t.elapsed() >= Duration::from_secs(2) {
            let dt = rate_t.elapsed().as_secs_f64();
            ups = (learner.net.updates - rate_updates) as f64 / dt;
            fps = f.saturating_sub(rate_frames) as f64 / dt;
            (rate_t, rate_updates, rate_frames) = (Instant::now(), learner.net.updates, f);
        }
        {
            let mut s = shared.status.lock().unwrap();
            s.version = learner.net.updates;
            s.updates = learner.net.updates;
            s.frames = f;
            s.updates_per_s = ups;
        }
        if last_progress.elapsed() >= Duration::from_millis(500) {
            last_progress = Instant::now();
            progress(&ServeProgress {
                frames: f,
                frames_budget: run.frames,
                updates: learner.net.updates,
                updates_per_s: ups,
                frames_per_s: fps,
                version: wtx.borrow().version,
                actors: shared.actors.lock().unwrap().values().cloned().collect(),
                diag: diag.take(),
            });
        }
    };
    shared.status.lock().unwrap().done = true;
    done.store(true, Ordering::Relaxed);
    drop(ptx);
    // Let queued priority updates go out, and actors see `stop`.
    rt.block_on(async {
        let _ = tokio::time::timeout(Duration::from_secs(2), prio_task).await;
        tokio::time::sleep(opts.linger).await;
    });
    server.shutdown(&rt);
    rt.shutdown_timeout(Duration::from_secs(1));
    result.map(|_| stages)
}

/// Where a run stands when `serve` starts: resumed from its latest stage, or fresh.
struct Resumed {
    learner: Learner,
    next_stage: u64,
    wall_before: f64,
    episodes_before: u64,
}

/// Resume from the run's latest stage (it must have been trained with the same configs and be
/// short of the budget), or start a fresh learner.
fn resume_or_start(scenario: &Config, run: &RunConfig, run_dir: &Path) -> Result<Resumed, ServeError> {
    let r = match stage_dirs(run_dir).last() {
        Some(last) => {
            let stage = Stage::load(last).map_err(|reason| ServeError::Resume {
                path: last.display().to_string(),
                reason,
            })?;
            if stage.meta.run != *run || stage.meta.scenario != *scenario {
                return Err(ServeError::Resume {
                    path: last.display().to_string(),
                    reason: "the stage was trained with a different config".into(),
                });
            }
            if stage.meta.frames >= run.frames {
                return Err(ServeError::Config(format!(
                    "{} already reached the {}-frame budget",
                    run_dir.display(),
                    run.frames
                )));
            }
            tracing::info!(
                "resuming from {} ({} frames, {} updates)",
                last.display(),
                stage.meta.frames,
                stage.meta.updates
            );
            let (frames, wall, episodes) = (stage.meta.frames, stage.meta.wall_time_s, stage.meta.episodes);
            Resumed {
                learner: Learner::from_stage(stage),
                next_stage: (frames + run.stage_every).min(run.frames),
                wall_before: wall,
                episodes_before: episodes,
            }
        }
        None => Resumed {
            learner: Learner::new(
                Ensemble::new(run.net_config(scenario), run.train, run.seed).map_err(crate::train::TrainError::from)?,
                TrainCounts::new(run.counts, scenario.obs_dim()).map_err(crate::train::TrainError::from)?,
            ),
            next_stage: run.stage_every.min(run.frames),
            wall_before: 0.0,
            episodes_before: 0,
        },
    };
    Ok(r)
}

/// The weight stream's gRPC server, running on the serve runtime.
struct WeightServer {
    addr: SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    handle: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

/// Bind `opts.listen` and serve the `Learner` service (auth, message limits, refusal counts).
fn start_weight_server(
    rt: &tokio::runtime::Runtime,
    shared: &Arc<Shared>,
    opts: &ServeOptions,
) -> Result<WeightServer, ServeError> {
    let (listener, addr) = rt
        .block_on(proto::rpc::bind(opts.listen))
        .map_err(|source| ServeError::Bind {
            addr: opts.listen,
            source,
        })?;
    let (stop, server_stop_rx) = tokio::sync::oneshot::channel::<()>();
    let handle = {
        let svc = LearnerServer::new(Rpc(shared.clone()))
            .max_encoding_message_size(proto::rpc::MAX_MESSAGE)
            .max_decoding_message_size(proto::rpc::MAX_MESSAGE);
        let svc =
            tonic::service::interceptor::InterceptedService::new(svc, proto::rpc::Auth::new(opts.token.as_deref()));
        let svc = proto::rpc::CountRefusals::new(svc, shared.refusals.clone());
        let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
        rt.spawn(
            tonic::transport::Server::builder()
                .add_service(svc)
                .serve_with_incoming_shutdown(incoming, async {
                    let _ = server_stop_rx.await;
                }),
        )
    };
    Ok(WeightServer { addr, stop, handle })
}

impl WeightServer {
    /// Stop accepting calls and wait (at most 2 s) for the server to end.
    fn shutdown(self, rt: &tokio::runtime::Runtime) {
        let _ = self.stop.send(());
        rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(2), self.handle).await;
        });
    }
}

/// What the prefetch task and the training loop share: the replay's frame count, whether it is
/// reachable and when it last answered (milliseconds since the start), how many batches the
/// replay has handed out, and the loop's "done".
#[derive(Clone)]
struct Gates {
    frames: Arc<AtomicU64>,
    replay_ok: Arc<AtomicBool>,
    replay_seen: Arc<AtomicU64>,
    done: Arc<AtomicBool>,
    sampled_batches: Arc<AtomicU64>,
}

impl Gates {
    fn new() -> Gates {
        Gates {
            frames: Default::default(),
            replay_ok: Arc::new(AtomicBool::new(true)),
            replay_seen: Default::default(),
            done: Default::default(),
            sampled_batches: Default::default(),
        }
    }
}

/// Prefetch: keep one decoded batch waiting while the current one trains. The gate uses the
/// replay's own counters (accepted transitions, sampled items), so it stays consistent when the
/// service restarts from an older snapshot or this learner restarts from an older stage: the
/// run's pace is `updates_due(inserted)` sampled batches, and the service's samples-per-insert
/// limit holds actors to it.
fn spawn_prefetch(
    rt: &tokio::runtime::Runtime,
    client: replay::client::Client,
    run: RunConfig,
    t0: Instant,
    g: Gates,
) -> mpsc::Receiver<Sampled> {
    let (btx, brx) = mpsc::channel::<Sampled>(1);
    rt.spawn({
        let mut c = client;
        let Gates {
            frames,
            replay_ok: ok,
            replay_seen: seen,
            done,
            sampled_batches,
        } = g;
        async move {
            let mut warned = false;
            let fail = |e: String, warned: &mut bool| {
                if ok.swap(false, Ordering::Relaxed) || !*warned {
                    tracing::warn!("replay service: {e}; retrying");
                    *warned = true;
                }
            };
            // Counters from the last sample reply: while the learner is behind it samples back to
            // back, asking Stats only when that reply says it has caught up.
            let mut known: Option<(u64, u64)> = None;
            while !done.load(Ordering::Relaxed) {
                let (inserted, sampled) = match known.take() {
                    Some(k) => k,
                    None => match c.stats(StatsRequest {}).await {
                        Ok(s) => {
                            let s = s.into_inner();
                            (s.inserted, s.sampled)
                        }
                        Err(e) => {
                            fail(e.message().to_string(), &mut warned);
                            tokio::time::sleep(Duration::from_millis(100)).await;
                            continue;
                        }
                    },
                };
                if !ok.swap(true, Ordering::Relaxed) {
                    tracing::info!("replay service reachable again");
                }
                warned = false;
                seen.store(t0.elapsed().as_millis() as u64, Ordering::Relaxed);
                frames.store(inserted, Ordering::Relaxed);
                let sb = sampled / run.batch_size as u64;
                sampled_batches.store(sb, Ordering::Relaxed);
                if sb >= updates_due(&run, inserted.min(run.frames)) {
                    tokio::time::sleep(Duration::from_millis(2)).await;
                    continue;
                }
                let req = SampleRequest {
                    batch_size: run.batch_size as u32,
                    beta: beta_at(&run, inserted),
                    wait_ms: 200,
                };
                match c
                    .sample(req)
                    .await
                    .map_err(|e| e.message().to_string())
                    .and_then(|r| decode_sample(r.into_inner()))
                {
                    Ok(b) => {
                        known = Some(b.counters);
                        if btx.send(b).await.is_err() {
                            break;
                        }
                    }
                    // The limiter said not yet (or the service is restarting): ask again shortly.
                    Err(e) => {
                        tracing::debug!("sample: {e}");
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                }
            }
        }
    });
    brx
}

async fn connect_retry(
    addr: &str,
    token: Option<&str>,
    timeout: Duration,
    stop: &AtomicBool,
) -> Result<replay::client::Client, ServeError> {
    let t0 = Instant::now();
    loop {
        match replay::client::connect(addr, token).await {
            Ok(c) => return Ok(c),
            Err(e) if t0.elapsed() >= timeout || stop.load(Ordering::Relaxed) => {
                return Err(ServeError::Replay(e.to_string()))
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}
