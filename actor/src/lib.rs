//! The actor process: runs exploring episodes (paper Alg. 1, acting half) with its local copy of the
//! ensemble and count table, pushes every transition to the replay service (iceoryx2 shared memory
//! on the replay's machine, the gRPC `Push` stream elsewhere), and swaps in new weights from the
//! learner's stream between decisions without stalling (a background thread receives and decodes
//! them; the acting loop only swaps an `Arc`).
//!
//! The actor needs no config files: the learner's weight messages carry the run and scenario
//! configs, so the two cannot disagree. It acts with the configs of the first message it receives.

pub mod curves;

use learner::config::RunConfig;
use learner::rollout::{Model, Worker};
use learner::weights::RunConfigs;
use proto::learner::learner_client::LearnerClient;
use proto::learner::{ActorReport, SubscribeRequest};
use proto::rpc::Bearer;
use replay::client::GrpcPusher;
use replay::ingest::{IngestConfig, Publisher};
use replay::Transition;
use sim::{Outcome, Scenario};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("invalid actor options: {0}")]
    Config(String),
    #[error("no weights from the learner at {addr} within {secs:.0} s: {last}")]
    NoLearner { addr: String, secs: f64, last: String },
    #[error("the learner's configs are unreadable: {0}")]
    BadConfigs(String),
    #[error("cannot deliver transitions to the replay service for {secs:.0} s: {last}")]
    Replay { secs: f64, last: String },
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    #[error("acting failed: {0}")]
    Net(#[from] learner::net::NetError),
    #[error("tensorboard curve: {0}")]
    Curve(#[from] proto::tfevents::TfEventsError),
}

/// How transitions reach the replay service.
#[derive(Clone, Debug)]
pub enum Transport {
    /// iceoryx2 shared memory (the replay service runs on this machine).
    Ipc { service: String },
    /// The gRPC `Push` stream (another machine).
    Grpc { addr: String },
}

#[derive(Clone, Debug)]
pub struct ActorOptions {
    pub id: u32,
    /// The learner's gRPC address.
    pub learner: String,
    /// Token and TLS for both gRPC links (the learner, and the replay service under `Grpc`).
    pub link: proto::rpc::Link,
    pub transport: Transport,
    /// Transitions per push (an episode end pushes at once).
    pub batch: usize,
    /// Wait this long for the first weights (and configs) from the learner.
    pub connect_timeout: Duration,
    /// Keep retrying a push this long before giving up.
    pub replay_timeout: Duration,
    /// Episode seed base; default: the run seed mixed with the actor id and the first version seen.
    pub seed: Option<u64>,
    /// Stop after this many frames (tests); default: when the learner says the budget is reached.
    pub max_frames: Option<u64>,
    /// Write the actor's TensorBoard curve into this folder (`runs/NAME/tb/actor-K`).
    pub tb_dir: Option<std::path::PathBuf>,
    /// Episodes per curve point.
    pub tb_window: u32,
}

impl ActorOptions {
    pub fn validate(&self) -> Result<(), ActorError> {
        if self.tb_window == 0 || self.tb_window > 100_000 {
            return Err(ActorError::Config(format!(
                "tb_window must be in 1..=100000 episodes, got {}",
                self.tb_window
            )));
        }
        if self.batch == 0 || self.batch > 4096 {
            return Err(ActorError::Config(format!(
                "batch must be in 1..=4096, got {}",
                self.batch
            )));
        }
        if self.id >= 1 << 16 {
            return Err(ActorError::Config(format!(
                "actor id {} is too large (max 65535)",
                self.id
            )));
        }
        // Refuse a token bound for clear text before connecting (retrying would not help).
        proto::rpc::check_link(&self.learner, &self.link).map_err(|e| ActorError::Config(e.to_string()))?;
        if let Transport::Grpc { addr } = &self.transport {
            proto::rpc::check_link(addr, &self.link).map_err(|e| ActorError::Config(e.to_string()))?;
        }
        Ok(())
    }
}

/// What an actor did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ActorSummary {
    pub frames: u64,
    pub episodes: u64,
    pub successes: u64,
    /// Weight versions swapped in.
    pub swaps: u64,
    pub last_version: u64,
    /// Transitions collected after the run's budget that the service no longer took.
    pub undelivered: u64,
    /// Why it stopped.
    pub stopped_by: String,
}

/// The newest decoded weights, handed from the receiving thread to the acting loop.
struct Latest {
    model: Mutex<Option<Arc<Model>>>,
    /// Bumped on every new model (the acting loop compares it, lock-free, before swapping).
    seq: AtomicU64,
    frames: AtomicU64,
    configs: Mutex<Option<RunConfigs>>,
    stop: AtomicBool,
    last_error: Mutex<String>,
}

/// Progress the acting loop publishes for the reporter.
#[derive(Default)]
struct Counters {
    frames: AtomicU64,
    episodes: AtomicU64,
    successes: AtomicU64,
    recent: Mutex<(u32, u32)>,
    version: AtomicU64,
}

enum Sink {
    Ipc(Box<Publisher>),
    Grpc(Box<GrpcPusher>),
}

impl Sink {
    fn push(&mut self, ts: &[Transition]) -> Result<(), String> {
        match self {
            Sink::Ipc(p) => p.push_batch(ts).map_err(|e| e.to_string()),
            Sink::Grpc(p) => p.push_batch(ts).map(|_| ()).map_err(|e| e.to_string()),
        }
    }

    /// The service is there (a failed push was backpressure, not absence).
    fn present(&self) -> bool {
        match self {
            Sink::Ipc(p) => p.service_present(),
            Sink::Grpc(_) => true,
        }
    }

    /// Pushed but not yet taken by the service.
    fn unacked(&mut self) -> u64 {
        match self {
            Sink::Ipc(p) => p.unacked(),
            Sink::Grpc(_) => 0,
        }
    }

    fn flush(&mut self, timeout: Duration) -> Result<(), String> {
        match self {
            Sink::Ipc(p) => p.flush(timeout).map_err(|e| e.to_string()),
            Sink::Grpc(_) => Ok(()),
        }
    }
}

/// Run one actor until the learner reports the budget reached, `max_frames`, or `shutdown`.
pub fn run(opts: &ActorOptions, shutdown: Arc<AtomicBool>) -> Result<ActorSummary, ActorError> {
    opts.validate()?;
    let latest = Arc::new(Latest {
        model: Mutex::new(None),
        seq: AtomicU64::new(0),
        frames: AtomicU64::new(0),
        configs: Mutex::new(None),
        stop: AtomicBool::new(false),
        last_error: Mutex::new("not connected yet".into()),
    });
    let counters = Arc::new(Counters::default());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(ActorError::Runtime)?;
    let quit = Arc::new(AtomicBool::new(false));
    let receiver = {
        let (latest, counters, quit, opts) = (latest.clone(), counters.clone(), quit.clone(), opts.clone());
        std::thread::Builder::new()
            .name("weights".into())
            .spawn(move || rt.block_on(receive(opts, latest, counters, quit)))
            .expect("spawn the weights thread")
    };
    let result = act(opts, &latest, &counters, &shutdown);
    quit.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    result
}

fn act(
    opts: &ActorOptions,
    latest: &Latest,
    counters: &Counters,
    shutdown: &AtomicBool,
) -> Result<ActorSummary, ActorError> {
    let Some((run, sc, mut model, mut seen)) = first_weights(opts, latest, shutdown)? else {
        return Ok(ActorSummary {
            stopped_by: "signal before the first weights".into(),
            ..Default::default()
        });
    };
    let seed = opts
        .seed
        .unwrap_or_else(|| run.seed ^ model.version.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xac7);
    let mut worker = Worker::new(&sc, seed, opts.id, &run);
    let mut sink = connect_sink(opts)?;
    let mut pending: Vec<Transition> = Vec::with_capacity(opts.batch);
    let mut recent: VecDeque<bool> = VecDeque::new();
    let mut summary = ActorSummary::default();
    let mut tb = opts
        .tb_dir
        .as_deref()
        .map(|d| curves::ActorTb::create(d, opts.id, opts.tb_window))
        .transpose()?;
    let mut ep_len = 0u64;
    let stop_reason = |frames: u64| {
        if shutdown.load(Ordering::Relaxed) {
            Some("signal")
        } else if latest.stop.load(Ordering::Relaxed) {
            Some("learner reached its budget")
        } else if opts.max_frames.is_some_and(|m| frames >= m) {
            Some("max_frames")
        } else {
            None
        }
    };
    let stopped_by = loop {
        if let Some(r) = stop_reason(summary.frames) {
            break r;
        }
        // Flow control: at most one batch in flight. The service takes publishers in a fixed order,
        // so an actor that kept its queue full would starve the others whenever the service's
        // samples-per-insert limit holds inserts back; waiting for the acknowledgement first gives
        // every actor its turn.
        while sink.unacked() > 0 && stop_reason(summary.frames).is_none() && sink.present() {
            std::thread::sleep(Duration::from_micros(200));
        }
        // Swap in newer weights between decisions (an Arc clone; decoding happened elsewhere).
        let s = latest.seq.load(Ordering::Acquire);
        if s != seen {
            seen = s;
            if let Some(m) = latest.model.lock().unwrap().clone() {
                model = m;
                summary.swaps += 1;
            }
        }
        let out = worker.step(
            &sc,
            Some(model.view()),
            latest.frames.load(Ordering::Relaxed),
            &run.explore,
        )?;
        pending.extend(out.transitions);
        summary.frames += 1;
        ep_len += 1;
        if let Some(c) = tb.as_mut() {
            c.decision(out.branch != learner::ubrl::ExploreBranch::Baseline);
        }
        if let Some(o) = out.outcome {
            record_outcome(o, &mut summary, &mut recent, counters);
            if let Some(c) = tb.as_mut() {
                let newest = latest
                    .model
                    .lock()
                    .unwrap()
                    .as_ref()
                    .map_or(model.version, |m| m.version);
                let frames = latest.frames.load(Ordering::Relaxed);
                if let Err(e) = c.episode(o, ep_len, frames, (model.version, newest)) {
                    // The curve is an aid; collecting goes on without it.
                    tracing::error!("actor {}: tensorboard curve stopped: {e}", opts.id);
                    tb = None;
                }
            }
            ep_len = 0;
        }
        let due = pending.len() >= opts.batch || out.outcome.is_some();
        if due && !deliver_all(&mut sink, &mut pending, opts, || stop_reason(0).is_some())? {
            break stop_reason(0).unwrap_or("stopped");
        }
        counters.frames.store(summary.frames, Ordering::Relaxed);
        counters.episodes.store(summary.episodes, Ordering::Relaxed);
        counters.successes.store(summary.successes, Ordering::Relaxed);
        counters.version.store(model.version, Ordering::Relaxed);
    };
    let undelivered = finish(&mut sink, &mut pending, worker.flush(), opts, latest)?;
    summary.undelivered = undelivered;
    summary.last_version = model.version;
    summary.stopped_by = stopped_by.into();
    Ok(summary)
}

/// The run, the scenario, the model and the weights sequence number an actor starts from.
type FirstWeights = (RunConfig, Scenario, Arc<Model>, u64);

/// Wait for the first weights (they bring the configs); `None` if a signal came first.
fn first_weights(
    opts: &ActorOptions,
    latest: &Latest,
    shutdown: &AtomicBool,
) -> Result<Option<FirstWeights>, ActorError> {
    let t0 = Instant::now();
    while latest.seq.load(Ordering::Acquire) == 0 {
        if shutdown.load(Ordering::Relaxed) {
            return Ok(None);
        }
        if t0.elapsed() > opts.connect_timeout {
            return Err(ActorError::NoLearner {
                addr: opts.learner.clone(),
                secs: opts.connect_timeout.as_secs_f64(),
                last: latest.last_error.lock().unwrap().clone(),
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let configs = latest
        .configs
        .lock()
        .unwrap()
        .take()
        .expect("configs arrive with the first weights");
    let seen = latest.seq.load(Ordering::Acquire);
    let model = latest
        .model
        .lock()
        .unwrap()
        .clone()
        .expect("a model arrives with its seq");
    Ok(Some((configs.run, Scenario::new(configs.scenario), model, seen)))
}

/// Count a finished episode, and publish the last 100 episodes' successes for the reports.
fn record_outcome(o: Outcome, summary: &mut ActorSummary, recent: &mut VecDeque<bool>, counters: &Counters) {
    summary.episodes += 1;
    summary.successes += (o == Outcome::Success) as u64;
    recent.push_back(o == Outcome::Success);
    if recent.len() > 100 {
        recent.pop_front();
    }
    *counters.recent.lock().unwrap() = (recent.iter().filter(|&&x| x).count() as u32, recent.len() as u32);
}

/// Deliver what is left when the loop ends (with `tail`, the unfinished episode's n-step window,
/// spanning to its latest decision) and flush shared memory. Returns the transitions not taken.
fn finish(
    sink: &mut Sink,
    pending: &mut Vec<Transition>,
    tail: Vec<Transition>,
    opts: &ActorOptions,
    latest: &Latest,
) -> Result<u64, ActorError> {
    let budget_done = || latest.stop.load(Ordering::Relaxed);
    pending.extend(tail);
    deliver_all(sink, pending, opts, budget_done)?;
    let mut undelivered = pending.len() as u64;
    // What still sits in shared memory: once the budget is reached the service's rate limit no
    // longer takes data, so a short flush reports the remainder rather than hiding it.
    let flush_wait = if budget_done() { 0.5 } else { 5.0 };
    if let Err(e) = sink.flush(Duration::from_secs_f64(flush_wait)) {
        if !budget_done() {
            return Err(ActorError::Replay {
                secs: flush_wait,
                last: e,
            });
        }
        undelivered += sink.unacked();
    }
    if undelivered > 0 {
        tracing::info!("{undelivered} transitions collected after the budget were not taken by the service");
    }
    Ok(undelivered)
}

fn connect_sink(opts: &ActorOptions) -> Result<Sink, ActorError> {
    let t0 = Instant::now();
    loop {
        let r = match &opts.transport {
            Transport::Ipc { service } => Publisher::connect(
                IngestConfig {
                    service: service.clone(),
                    ..Default::default()
                },
                opts.id,
            )
            .map(|p| Sink::Ipc(Box::new(p)))
            .map_err(|e| e.to_string()),
            Transport::Grpc { addr } => GrpcPusher::connect_with(addr, &opts.link, opts.id)
                .map(|p| Sink::Grpc(Box::new(p)))
                .map_err(|e| e.to_string()),
        };
        match r {
            Ok(s) => return Ok(s),
            Err(last) if t0.elapsed() > opts.replay_timeout => {
                return Err(ActorError::Replay {
                    secs: opts.replay_timeout.as_secs_f64(),
                    last,
                })
            }
            Err(_) => std::thread::sleep(Duration::from_millis(200)),
        }
    }
}

/// Deliver `pending` in pushes of at most `opts.batch` records (and the publisher's `max_batch`):
/// an episode's end adds its whole n-step window at once, which can take `pending` past one push.
/// Delivered records leave `pending`; what is left when `abandon()` turned true was not delivered.
fn deliver_all(
    sink: &mut Sink,
    pending: &mut Vec<Transition>,
    opts: &ActorOptions,
    abandon: impl Fn() -> bool,
) -> Result<bool, ActorError> {
    let chunk = opts.batch.min(IngestConfig::default().max_batch).max(1);
    while !pending.is_empty() {
        let n = pending.len().min(chunk);
        if !deliver(sink, &pending[..n], opts, &abandon)? {
            return Ok(false);
        }
        pending.drain(..n);
    }
    Ok(true)
}

/// Push with retries for up to `replay_timeout` (the publisher itself waits boundedly): a replay
/// restart costs a pause, not data; only a service gone for good ends the actor, with an error.
/// Returns `false` when `abandon()` turned true while retrying (the run ended).
fn deliver(
    sink: &mut Sink,
    ts: &[Transition],
    opts: &ActorOptions,
    abandon: impl Fn() -> bool,
) -> Result<bool, ActorError> {
    if ts.is_empty() {
        return Ok(true);
    }
    let t0 = Instant::now();
    loop {
        match sink.push(ts) {
            Ok(()) => return Ok(true),
            Err(_) if abandon() => return Ok(false),
            // Held back by a service that is there (the learner is behind or restarting): keep
            // waiting; only a service that is gone for `replay_timeout` is an error.
            Err(_) if sink.present() && !matches!(opts.transport, Transport::Grpc { .. }) => {
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
            Err(last) if t0.elapsed() > opts.replay_timeout => {
                return Err(ActorError::Replay {
                    secs: opts.replay_timeout.as_secs_f64(),
                    last,
                })
            }
            Err(e) => {
                tracing::warn!("push failed ({e}); retrying");
                std::thread::sleep(Duration::from_millis(200));
                if matches!(opts.transport, Transport::Grpc { .. }) {
                    if let Ok(s) = connect_sink(opts) {
                        *sink = s;
                    }
                }
            }
        }
    }
}

/// The receiving thread: subscribe, decode each version, hand it over; reconnect when the learner
/// goes away (the acting loop keeps its last weights meanwhile). Also reports progress each second.
async fn receive(opts: ActorOptions, latest: Arc<Latest>, counters: Arc<Counters>, quit: Arc<AtomicBool>) {
    let mut configs: Option<(u64, learner::config::RunConfig, sim::Config)> = None;
    let mut have: Option<(u64, u64)> = None;
    let t0 = Instant::now();
    while !quit.load(Ordering::Relaxed) {
        let client = match proto::rpc::channel(&opts.learner, &opts.link).await {
            Ok(ch) => match opts.link.bearer() {
                Ok(b) => LearnerClient::with_interceptor(ch, b)
                    .max_decoding_message_size(proto::rpc::MAX_MESSAGE)
                    .max_encoding_message_size(proto::rpc::MAX_MESSAGE),
                Err(e) => {
                    *latest.last_error.lock().unwrap() = e.to_string();
                    return;
                }
            },
            Err(e) => {
                *latest.last_error.lock().unwrap() = e.to_string();
                tokio::time::sleep(Duration::from_millis(300)).await;
                continue;
            }
        };
        let reporter = tokio::spawn(report_loop(client.clone(), opts.id, counters.clone(), t0));
        let mut c = client;
        match c.subscribe(SubscribeRequest { actor_id: opts.id }).await {
            Ok(resp) => {
                let mut stream = resp.into_inner();
                loop {
                    let msg = tokio::select! {
                        m = stream.message() => m,
                        _ = tokio::time::sleep(Duration::from_millis(200)) => {
                            if quit.load(Ordering::Relaxed) { break } else { continue }
                        }
                    };
                    match msg {
                        Ok(Some(w)) => {
                            if have == Some((w.incarnation, w.version)) && !w.stop {
                                continue;
                            }
                            if configs.as_ref().is_none_or(|c| c.0 != w.incarnation) {
                                match serde_json::from_str::<RunConfigs>(&w.config_json) {
                                    Ok(rc) => {
                                        if configs.is_none() {
                                            *latest.configs.lock().unwrap() = Some(RunConfigs {
                                                run: rc.run.clone(),
                                                scenario: rc.scenario.clone(),
                                            });
                                        }
                                        configs = Some((w.incarnation, rc.run, rc.scenario));
                                    }
                                    Err(e) => {
                                        *latest.last_error.lock().unwrap() =
                                            ActorError::BadConfigs(e.to_string()).to_string();
                                        break;
                                    }
                                }
                            }
                            let (_, run, sc) = configs.as_ref().unwrap();
                            match learner::weights::decode(&w, run, sc) {
                                Ok(m) => {
                                    have = Some((w.incarnation, w.version));
                                    *latest.model.lock().unwrap() = Some(Arc::new(m));
                                    latest.frames.store(w.frames, Ordering::Relaxed);
                                    latest.seq.fetch_add(1, Ordering::Release);
                                }
                                Err(e) => {
                                    tracing::error!("dropping undecodable weights: {e}");
                                    *latest.last_error.lock().unwrap() = e;
                                }
                            }
                            if w.stop {
                                latest.stop.store(true, Ordering::Relaxed);
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            *latest.last_error.lock().unwrap() = format!("weight stream: {e}");
                            break;
                        }
                    }
                }
            }
            Err(e) => *latest.last_error.lock().unwrap() = format!("subscribe: {}", e.message()),
        }
        reporter.abort();
        if !quit.load(Ordering::Relaxed) {
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
    }
}

async fn report_loop(
    mut client: LearnerClient<
        proto::tonic::service::interceptor::InterceptedService<proto::tonic::transport::Channel, Bearer>,
    >,
    id: u32,
    c: Arc<Counters>,
    t0: Instant,
) {
    loop {
        tokio::time::sleep(Duration::from_secs(1)).await;
        let frames = c.frames.load(Ordering::Relaxed);
        let (rs, rn) = *c.recent.lock().unwrap();
        // Two separate counters: read so the report can never claim more successes than episodes
        // (the learner refuses such a report).
        let successes = c.successes.load(Ordering::Relaxed);
        let r = ActorReport {
            actor_id: id,
            frames,
            episodes: c.episodes.load(Ordering::Relaxed).max(successes),
            successes,
            recent_successes: rs,
            recent_episodes: rn,
            version: c.version.load(Ordering::Relaxed),
            frames_per_s: frames as f64 / t0.elapsed().as_secs_f64(),
        };
        if client.report(r).await.is_err() {
            return;
        }
    }
}
