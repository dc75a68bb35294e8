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

mod boundary;
mod metrics;
mod prefetch;
mod rpc;

pub use rpc::MAX_ACTORS;

use crate::weights::RunConfigs;
use algo::config::RunConfig;
use algo::curves::{LearnerTb, RunPoint};
use algo::train::{Diag, Learner, TrainError};
use boundary::Boundary;
use proto::learner::ActorReport;
use sim::Config;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("invalid learner options: {0}")]
    Config(String),
    #[error(transparent)]
    Train(#[from] algo::train::TrainError),
    #[error("cannot resume from {path}: {reason}")]
    Resume { path: String, reason: String },
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("replay service: {0}")]
    Replay(String),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    #[error(transparent)]
    Metrics(#[from] telemetry::MetricsError),
}

/// Where the learner listens and what it talks to.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// The replay service's gRPC address.
    pub replay: String,
    /// Token and TLS trust anchor for the replay service.
    pub replay_link: proto::rpc::Link,
    /// Weight-stream listen address (loopback unless told otherwise; anything else needs `token`).
    pub listen: SocketAddr,
    /// Bearer token actors must present.
    pub token: Option<String>,
    /// TLS identity of the weight stream and the metrics endpoint (off when `None`).
    pub tls: Option<proto::tls::ServerTls>,
    /// Accept the token in clear text on a non-loopback listen address (logs a warning).
    pub insecure: bool,
    /// Publish new weights at most this often (and at every stage).
    pub publish_every: Duration,
    /// Keep retrying the replay service this long before giving up (at start and after it dies).
    pub replay_timeout: Duration,
    /// After the budget, keep the stream open this long so actors receive `stop`.
    pub linger: Duration,
    /// A TensorBoard point every this many updates (`runs/NAME/tb/learner`); 0 = none.
    pub tb_every: u64,
    /// Serve Prometheus metrics at `http://ADDR/metrics` (off when `None`; non-loopback needs `token`).
    pub metrics: Option<SocketAddr>,
    /// A stage that cannot be written (a full disk) stops the learner with its error, instead of
    /// being logged and tried again at the next stage.
    pub stop_on_write_error: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            replay: proto::rpc::DEFAULT_REPLAY_ADDR.into(),
            replay_link: Default::default(),
            listen: proto::rpc::DEFAULT_LEARNER_ADDR.parse().unwrap(),
            token: None,
            tls: None,
            insecure: false,
            publish_every: Duration::from_secs(1),
            replay_timeout: Duration::from_secs(60),
            linger: Duration::from_secs(2),
            tb_every: algo::curves::DEFAULT_EVERY,
            metrics: None,
            stop_on_write_error: false,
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
        if let Some(m) = self.metrics.filter(|m| !m.ip().is_loopback() && self.token.is_none()) {
            return Err(ServeError::Metrics(telemetry::MetricsError::NeedsToken(m)));
        }
        proto::tls::check_listen(
            &[
                ("learner weight stream", Some(self.listen)),
                ("learner metrics", self.metrics),
            ],
            self.token.is_some(),
            self.tls.is_some(),
            self.insecure,
        )
        .map_err(|e| ServeError::Config(e.to_string()))?;
        proto::rpc::check_link(&self.replay, &self.replay_link).map_err(|e| ServeError::Config(e.to_string()))?;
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
    pub diag: algo::train::DiagMeans,
}

impl ServeProgress {
    /// Largest gap between the published version and what an actor acts with (in updates).
    pub fn max_lag(&self) -> Option<u64> {
        rpc::max_version_lag(&self.actors, self.version)
    }

    /// Success rate over the actors' recent episodes.
    pub fn recent_success(&self) -> Option<f64> {
        rpc::recent_success(&self.actors)
    }
}

/// A learner that is listening and connected to the replay service; [`Running::run`] trains it.
pub struct Running {
    rt: tokio::runtime::Runtime,
    learner: Learner,
    boundary: Boundary,
    shared: Arc<rpc::Shared>,
    publisher: rpc::Publisher,
    server: rpc::WeightServer,
    metrics: Option<telemetry::MetricsServer>,
    gates: prefetch::Gates,
    batches: mpsc::Receiver<prefetch::Sampled>,
    priorities: mpsc::UnboundedSender<prefetch::Priorities>,
    priority_task: tokio::task::JoinHandle<()>,
    cfg: (Config, RunConfig, PathBuf, ServeOptions),
    tb: Option<LearnerTb>,
    stop: Arc<AtomicBool>,
    t0: Instant,
    stages: Vec<PathBuf>,
    /// The last stage could not be written: when to try it again.
    retry_last_at: Option<Instant>,
}

/// Resume or start the learner, listen for actors, connect to the replay service (retrying for
/// `opts.replay_timeout`) and start prefetching. Nothing trains until [`Running::run`].
pub fn start(
    scenario: &Config,
    run: &RunConfig,
    run_dir: &Path,
    opts: &ServeOptions,
    stop: Arc<AtomicBool>,
) -> Result<Running, ServeError> {
    run.validate().map_err(TrainError::from)?;
    opts.validate()?;
    let t0 = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(ServeError::Runtime)?;
    let (learner, boundary) = boundary::resume_or_start(scenario, run, run_dir)?;
    let tb = LearnerTb::create(run_dir, opts.tb_every, learner.net.updates).map_err(TrainError::from)?;
    let json = RunConfigs {
        run: run.clone(),
        scenario: scenario.clone(),
    }
    .to_json();
    let (publisher, shared) = rpc::Publisher::new(&learner, run.frames, json)?;
    let server = rpc::WeightServer::start(&rt, &shared, opts.listen, opts.token.as_deref(), opts.tls.clone())?;
    let metrics = match opts.metrics {
        None => None,
        Some(addr) => {
            let m = telemetry::MetricsServer::start(
                addr,
                opts.token.as_deref(),
                opts.tls.clone(),
                metrics::refresh(shared.clone()),
            );
            match rt.block_on(m) {
                Ok(m) => Some(m),
                Err(e) => {
                    server.shutdown(&rt);
                    return Err(ServeError::Metrics(e));
                }
            }
        }
    };
    let client = rt.block_on(prefetch::connect_retry(
        &opts.replay,
        &opts.replay_link,
        opts.replay_timeout,
        &stop,
    ));
    let client = match client {
        Ok(c) => c,
        Err(e) => {
            server.shutdown(&rt);
            if let Some(m) = metrics {
                rt.block_on(m.shutdown());
            }
            return Err(e);
        }
    };
    let gates = prefetch::Gates::new();
    let batches = prefetch::spawn(&rt, client.clone(), run.clone(), t0, gates.clone());
    let (priorities, priority_task) = prefetch::spawn_priority_writer(&rt, client);
    Ok(Running {
        rt,
        learner,
        boundary,
        shared,
        publisher,
        server,
        metrics,
        gates,
        batches,
        priorities,
        priority_task,
        cfg: (scenario.clone(), run.clone(), run_dir.to_path_buf(), opts.clone()),
        tb,
        stop,
        t0,
        stages: Vec::new(),
        retry_last_at: None,
    })
}

/// How often the last stage is tried again after it could not be written.
const STAGE_RETRY: Duration = Duration::from_secs(2);

/// Update and frame rates over ~2 s windows, and the diagnostics since the last progress report.
struct Meter {
    window: (Instant, u64, u64),
    rates: (f64, f64),
    last_report: Instant,
    diag: Diag,
}

impl Meter {
    fn new(updates: u64) -> Meter {
        Meter {
            window: (Instant::now(), updates, 0),
            rates: (0.0, 0.0),
            last_report: Instant::now(),
            diag: Diag::default(),
        }
    }

    fn tick(&mut self, updates: u64, frames: u64) {
        let (t, u, f) = self.window;
        if t.elapsed() >= Duration::from_secs(2) {
            let dt = t.elapsed().as_secs_f64();
            self.rates = ((updates - u) as f64 / dt, frames.saturating_sub(f) as f64 / dt);
            self.window = (Instant::now(), updates, frames);
        }
    }
}

impl Running {
    /// Where actors subscribe.
    pub fn addr(&self) -> SocketAddr {
        self.server.addr
    }

    /// Where Prometheus scrapes, if asked for.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics.as_ref().map(|m| m.addr())
    }

    /// Where Prometheus scrapes (`http(s)://ADDR/metrics`), if asked for.
    pub fn metrics_url(&self) -> Option<String> {
        self.metrics.as_ref().map(|m| m.url())
    }

    /// Calls refused so far by gRPC code (zeros included), as the metrics endpoint reports them;
    /// the handle stays valid after [`Running::run`] has consumed the learner.
    pub fn refusals(&self) -> proto::rpc::Refusals {
        self.shared.refusals.clone()
    }

    /// Train until the frame budget's last stage is written (or `stop` is raised), then shut down.
    /// Returns the stages written.
    pub fn run(mut self, mut progress: impl FnMut(&ServeProgress)) -> Result<Vec<PathBuf>, ServeError> {
        let mut meter = Meter::new(self.learner.net.updates);
        let result = loop {
            if self.stop.load(Ordering::Relaxed) {
                tracing::info!("stop requested at {} updates", self.learner.net.updates);
                break Ok(());
            }
            match self.step(&mut meter, &mut progress) {
                Ok(false) => {}
                Ok(true) => break Ok(()),
                Err(e) => break Err(e),
            }
        };
        let stages = std::mem::take(&mut self.stages);
        self.shutdown(result.is_ok());
        result.map(|_| stages)
    }

    /// One turn of the loop: a stage if due, one batch if ready, publish, watch the replay,
    /// report. Returns whether the run's last stage was written.
    fn step(&mut self, meter: &mut Meter, progress: &mut impl FnMut(&ServeProgress)) -> Result<bool, ServeError> {
        let f = self.gates.frames.load(Ordering::Relaxed);
        if self.stage_boundary(f)? {
            return Ok(true);
        }
        let batches = &mut self.batches;
        let waited = Instant::now();
        let b = self
            .rt
            .block_on(async { tokio::time::timeout(Duration::from_millis(20), batches.recv()).await });
        if let Ok(Some(b)) = b {
            metrics::batch_wait(waited.elapsed());
            let t = Instant::now();
            // Its Adam step runs in the next update's passes (`Ensemble::step_deferred`), so the
            // weights are settled before anything reads them: the publisher and the stage writer.
            let rep = self.learner.update_deferred(&b.items, &b.keys, &b.weights)?;
            metrics::update_took(t.elapsed());
            metrics::rows(&rep);
            meter.diag.add(&rep);
            if self
                .tb
                .as_mut()
                .is_some_and(|tb| tb.add(&rep, self.learner.net.updates))
            {
                if let Err(e) = self.tb_point(f) {
                    // The curve is an aid; training goes on without it.
                    tracing::error!("tensorboard curve stopped: {e}");
                    self.tb = None;
                }
            }
            let _ = self.priorities.send((b.keys, rep.priorities));
        }
        // Actors stop as soon as the budget is collected; the remaining updates need no new data.
        let (budget_reached, opts) = (f >= self.cfg.1.frames, &self.cfg.3);
        if self.publisher.since_last() >= opts.publish_every || (budget_reached && !self.publisher.stop_sent()) {
            self.learner.net.settle().map_err(TrainError::from)?;
            self.publisher.publish(&self.learner, f, budget_reached)?;
        }
        if !self.gates.replay_ok.load(Ordering::Relaxed) && self.gates.unanswered_for(self.t0) > opts.replay_timeout {
            return Err(ServeError::Replay(format!(
                "unreachable at {} for {:.0} s",
                opts.replay,
                opts.replay_timeout.as_secs_f64()
            )));
        }
        self.report(f, meter, progress);
        Ok(false)
    }

    /// Write the next stage if it is due (and publish it). Returns whether it was the last.
    fn stage_boundary(&mut self, f: u64) -> Result<bool, ServeError> {
        let (scenario, run, run_dir, _) = &self.cfg;
        let due = boundary::stage_due(
            run,
            self.boundary.next_stage,
            f,
            self.learner.net.updates,
            self.gates.sampled_batches.load(Ordering::Relaxed),
            self.batches.is_empty(),
        );
        if !due || self.retry_last_at.is_some_and(|t| Instant::now() < t) {
            return Ok(false);
        }
        let reports = self.shared.reports();
        let wall = self.t0.elapsed().as_secs_f64();
        self.learner.net.settle().map_err(TrainError::from)?;
        let written = self
            .boundary
            .write(&self.learner, (run_dir, run, scenario), &reports, wall);
        let (dir, last) = match written {
            Ok(w) => w,
            Err(e) => return self.stage_not_written(e).map(|()| false),
        };
        self.retry_last_at = None;
        self.stages.push(dir);
        self.shared.status.lock().unwrap().stages_written += 1;
        self.publisher.publish(&self.learner, f, last)?;
        Ok(last)
    }

    /// A stage write failed (a full disk, a read-only folder): the previous stage stays the
    /// latest complete one (a stage is complete once its `meta.json` is in, which is written
    /// last, and what this attempt left is removed). Training goes on and the next stage is tried;
    /// the last one is tried again every few seconds. With `stop_on_write_error`, stop instead.
    fn stage_not_written(&mut self, e: TrainError) -> Result<(), ServeError> {
        let (run, run_dir) = (&self.cfg.1, &self.cfg.2);
        let stage = self.boundary.next_stage;
        let dir = algo::stage::stage_dir(run_dir, stage);
        if !dir.join("meta.json").is_file() {
            let _ = std::fs::remove_dir_all(&dir);
        }
        self.shared.status.lock().unwrap().stage_write_failures += 1;
        if self.cfg.3.stop_on_write_error {
            return Err(e.into());
        }
        if stage >= run.frames {
            tracing::error!("the last stage ({stage} frames) was not written: {e}; trying again in {STAGE_RETRY:?}");
            self.retry_last_at = Some(Instant::now() + STAGE_RETRY);
        } else {
            tracing::error!("stage {stage} was not written: {e}; training goes on, the next stage will be tried");
            self.boundary.skip(run);
        }
        Ok(())
    }

    /// A TensorBoard point at `f` frames. The replay holds min(inserted, capacity) items (it evicts
    /// oldest first); samples per insert from its own counters.
    fn tb_point(&mut self, f: u64) -> Result<(), ServeError> {
        let run = &self.cfg.1;
        let reports = self.shared.reports();
        let version = self.publisher.version();
        let point = RunPoint {
            frames: f,
            updates: self.learner.net.updates,
            beta: algo::config::beta_at(run, f),
            replay_size: f.min(run.capacity as u64),
            samples_per_insert: (self.gates.sampled_batches.load(Ordering::Relaxed) * run.batch_size as u64) as f64
                / f.max(1) as f64,
            count_cells: self.learner.counts.cells(),
            max_version_lag: rpc::max_version_lag(&reports, version),
            recent_success: rpc::recent_success(&reports),
        };
        let tb = self.tb.as_mut().expect("called only with a curve");
        tb.write(&point).map_err(TrainError::from)?;
        Ok(())
    }

    /// Status for `learner status`, and the progress callback about twice a second.
    fn report(&self, f: u64, meter: &mut Meter, progress: &mut impl FnMut(&ServeProgress)) {
        meter.tick(self.learner.net.updates, f);
        let (ups, fps) = meter.rates;
        {
            let mut s = self.shared.status.lock().unwrap();
            s.version = self.learner.net.updates;
            s.updates = self.learner.net.updates;
            s.frames = f;
            s.updates_per_s = ups;
        }
        if meter.last_report.elapsed() >= Duration::from_millis(500) {
            meter.last_report = Instant::now();
            progress(&ServeProgress {
                frames: f,
                frames_budget: self.cfg.1.frames,
                updates: self.learner.net.updates,
                updates_per_s: ups,
                frames_per_s: fps,
                version: self.publisher.version(),
                actors: self.shared.reports(),
                diag: meter.diag.take(),
            });
        }
    }

    /// Stop prefetching, let queued priority updates go out, keep the stream open `linger` so
    /// actors see `stop` (after a clean end), and stop the server and the runtime.
    fn shutdown(self, linger: bool) {
        self.shared.status.lock().unwrap().done = true;
        self.gates.done.store(true, Ordering::Relaxed);
        drop(self.priorities);
        let linger = if linger { self.cfg.3.linger } else { Duration::ZERO };
        let task = self.priority_task;
        self.rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(2), task).await;
            tokio::time::sleep(linger).await;
        });
        self.server.shutdown(&self.rt);
        if let Some(m) = self.metrics {
            self.rt.block_on(m.shutdown());
        }
        self.rt.shutdown_timeout(Duration::from_secs(1));
    }
}
