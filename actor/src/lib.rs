//! The actor process: runs exploring episodes (paper Alg. 1, acting half) with its local copy of the
//! ensemble and count table, pushes every transition to the replay service (iceoryx2 shared memory
//! on the replay's machine, the gRPC `Push` stream elsewhere), and swaps in new weights from the
//! learner's stream between decisions without stalling (a background thread receives and decodes
//! them; the acting loop only swaps an `Arc`).
//!
//! The actor needs no config files: the learner's weight messages carry the run and scenario
//! configs, so the two cannot disagree. It acts with the configs of the first message it receives.

pub mod curves;

use algo::config::RunConfig;
use algo::rollout::{Model, Worker};
use learner::subscriber::{Counters, Latest, Subscriber};
pub use replay::writer::Transport;
use replay::writer::{Writer, WriterError, WriterOptions};
use replay_core::Transition;
use sim::{Outcome, Scenario};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("invalid actor options: {0}")]
    Config(String),
    #[error("no weights from the learner at {addr} within {secs:.0} s: {last}")]
    NoLearner { addr: String, secs: f64, last: String },
    #[error(transparent)]
    Replay(#[from] WriterError),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    #[error("acting failed: {0}")]
    Net(#[from] algo::net::NetError),
    #[error("tensorboard curve: {0}")]
    Curve(#[from] tfevents::TfEventsError),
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

    /// The replay writer's half of these options.
    pub fn writer(&self) -> WriterOptions {
        WriterOptions {
            id: self.id,
            transport: self.transport.clone(),
            link: self.link.clone(),
            batch: self.batch,
            timeout: self.replay_timeout,
            budget: None,
        }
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
    /// This start's stream id and how many transitions it pushed (sequence numbers 0..pushed):
    /// with `undelivered` the actor's own account of what the service must hold from it.
    pub incarnation: u32,
    pub pushed: u64,
    /// Transitions sent again to a restarted replay service.
    pub resent: u64,
    /// Why it stopped.
    pub stopped_by: String,
}

/// How long an actor stopped by SIGTERM/SIGINT keeps trying to deliver what it holds.
const SIGNAL_GRACE: Duration = Duration::from_secs(15);

/// The wait for the service's acknowledgement naps from `ACK_NAP_FIRST`, doubling up to
/// `ACK_NAP_MAX`. An unheld batch is acknowledged within about a millisecond, so the first naps
/// keep that latency; a batch the samples-per-insert limit holds waits for the learner (about
/// 100 ms per episode's batch), and a fixed 200 µs nap woke each actor about 2,600 times a second,
/// each wake-up preempting a learner thread (about 2,000 preemptions a second of each, measured
/// in a `--preset paper` run). Held batches are already in the service's queue, so a later look
/// at the acknowledgement delays no training.
const ACK_NAP_FIRST: Duration = Duration::from_micros(100);
const ACK_NAP_MAX: Duration = Duration::from_millis(4);

/// Run one actor until the learner reports the budget reached, `max_frames`, or `shutdown`.
pub fn run(opts: &ActorOptions, shutdown: Arc<AtomicBool>) -> Result<ActorSummary, ActorError> {
    opts.validate()?;
    let sub = Subscriber::start(&opts.learner, &opts.link, opts.id).map_err(ActorError::Runtime)?;
    let result = act(opts, &sub.latest, &sub.counters, &shutdown);
    sub.close();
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
    let mut sink = Writer::connect(&WriterOptions {
        budget: Some(run.frames),
        ..opts.writer()
    })?;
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
        let mut nap = ACK_NAP_FIRST;
        while sink.unacked() > 0 && stop_reason(summary.frames).is_none() && sink.present() {
            std::thread::sleep(nap);
            nap = (nap * 2).min(ACK_NAP_MAX);
        }
        summary.swaps += swap_newer(latest, &mut seen, &mut model) as u64;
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
            c.decision(out.branch != algo::ubrl::ExploreBranch::Baseline);
        }
        if let Some(o) = out.outcome {
            record_outcome(o, &mut summary, &mut recent, counters);
            curve_episode(&mut tb, o, ep_len, latest, model.version, opts.id);
            ep_len = 0;
        }
        let due = pending.len() >= opts.batch || out.outcome.is_some();
        if due && !sink.deliver_all(&mut pending, || stop_reason(0).is_some())? {
            break match stop_reason(0) {
                Some(r) => r,
                None if sink.budget_collected() => "the replay service holds the run's budget",
                None => "stopped",
            };
        }
        counters.frames.store(summary.frames, Ordering::Relaxed);
        counters.episodes.store(summary.episodes, Ordering::Relaxed);
        counters.successes.store(summary.successes, Ordering::Relaxed);
        counters.version.store(model.version, Ordering::Relaxed);
    };
    pending.extend(worker.flush());
    // Stopped by a signal, the actor still delivers what it holds, for at most SIGNAL_GRACE (an
    // orchestrator's grace period is about 30 s); what is left then is reported, not retried.
    let t_stop = Instant::now();
    let signalled = stopped_by == "signal";
    let give_up = || latest.stop.load(Ordering::Relaxed) || (signalled && t_stop.elapsed() > SIGNAL_GRACE);
    let undelivered = sink.finish(&mut pending, give_up)?;
    if undelivered > 0 {
        tracing::info!("{undelivered} transitions collected after the budget were not taken by the service");
    }
    summary.undelivered = undelivered;
    (summary.incarnation, summary.pushed, summary.resent) = (sink.incarnation(), sink.pushed(), sink.resent());
    summary.last_version = model.version;
    summary.stopped_by = stopped_by.into();
    Ok(summary)
}

/// Swap in newer weights between decisions (an Arc clone; decoding happened elsewhere); whether
/// there were any.
fn swap_newer(latest: &Latest, seen: &mut u64, model: &mut Arc<Model>) -> bool {
    let s = latest.seq.load(Ordering::Acquire);
    if s == *seen {
        return false;
    }
    *seen = s;
    match latest.model.lock().unwrap().clone() {
        Some(m) => {
            *model = m;
            true
        }
        None => false,
    }
}

/// A finished episode's point on the actor's curve (acting with `version`).
fn curve_episode(tb: &mut Option<curves::ActorTb>, o: Outcome, len: u64, latest: &Latest, version: u64, id: u32) {
    let Some(c) = tb.as_mut() else { return };
    let newest = latest.model.lock().unwrap().as_ref().map_or(version, |m| m.version);
    let frames = latest.frames.load(Ordering::Relaxed);
    if let Err(e) = c.episode(o, len, frames, (version, newest)) {
        // The curve is an aid; collecting goes on without it.
        tracing::error!("actor {id}: tensorboard curve stopped: {e}");
        *tb = None;
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use algo::counts::TrainCounts;
    use algo::net::Ensemble;
    use learner::weights::RunConfigs;
    use replay::service::{self, ServeConfig};
    use std::sync::atomic::AtomicU64;
    use std::sync::Mutex;

    /// What the weight stream would have delivered: one model (version 1) and the configs.
    fn latest(run: &RunConfig, sc: &sim::Config) -> Latest {
        let net = Ensemble::new(run.net_config(sc), run.train, 3).unwrap();
        let counts = TrainCounts::new(run.counts, sc.obs_dim()).unwrap();
        Latest {
            model: Mutex::new(Some(Arc::new(Model {
                net,
                counts,
                version: 1,
            }))),
            seq: AtomicU64::new(1),
            frames: AtomicU64::new(0),
            configs: Mutex::new(Some(RunConfigs {
                run: run.clone(),
                scenario: sc.clone(),
            })),
            stop: AtomicBool::new(false),
            last_error: Mutex::new(String::new()),
        }
    }

    /// The acting loop alone: weights injected instead of streamed, a replay service in this
    /// process over gRPC. It acts `max_frames` decisions and pushes each transition once, as one
    /// stream numbered from 0, and its summary's account matches what the service holds; the same
    /// seed acts the same episodes. A stop before the first weights ends it at once.
    #[test]
    fn acts_its_frames_pushes_each_transition_once_and_accounts_for_them() {
        let before = replay::ingest::artefacts();
        let rt = tokio::runtime::Runtime::new().unwrap();
        let (run, sc) = (RunConfig::default(), sim::Config::default());
        let mut held = Vec::new();
        for k in 0..2 {
            let cfg = ServeConfig {
                grpc_addr: "127.0.0.1:0".parse().unwrap(),
                ipc_service: format!("ubrl/test/{}/actor-unit-{k}", std::process::id()),
                capacity: 10_000,
                ..Default::default()
            };
            let r = rt.block_on(service::start(cfg, None)).unwrap();
            let opts = ActorOptions {
                id: 5,
                learner: "127.0.0.1:1".into(),
                link: Default::default(),
                transport: Transport::Grpc {
                    addr: r.grpc_addr.to_string(),
                },
                batch: 16,
                connect_timeout: Duration::from_secs(5),
                replay_timeout: Duration::from_secs(5),
                seed: Some(11),
                max_frames: Some(300),
                tb_dir: None,
                tb_window: 100,
            };
            let s = act(&opts, &latest(&run, &sc), &Counters::default(), &AtomicBool::new(false)).unwrap();
            assert_eq!((s.frames, s.stopped_by.as_str(), s.undelivered), (300, "max_frames", 0));
            let st = r.shared.lock().unwrap();
            let stats = st.stats_reply();
            assert_eq!(
                (stats.inserted, stats.lost, stats.duplicates),
                (s.pushed, 0, 0),
                "{stats:?}"
            );
            let mut seqs: Vec<u64> = st
                .buffer
                .items()
                .filter(|t| (t.actor_id, t.incarnation) == (5, s.incarnation))
                .map(|t| t.seq)
                .collect();
            seqs.sort_unstable();
            assert_eq!(seqs, (0..s.pushed).collect::<Vec<_>>());
            let rewards: Vec<f32> = st.buffer.items().map(|t| t.reward).collect();
            drop(st);
            held.push((s.episodes, s.successes, s.pushed, rewards));
            rt.block_on(r.shutdown()).unwrap();
        }
        assert_eq!(held[0], held[1], "the same seed acts the same episodes");

        let stopped = AtomicBool::new(true);
        let empty = Latest {
            seq: AtomicU64::new(0),
            ..latest(&run, &sc)
        };
        let opts = ActorOptions {
            id: 6,
            learner: "127.0.0.1:1".into(),
            link: Default::default(),
            transport: Transport::Grpc {
                addr: "127.0.0.1:1".into(),
            },
            batch: 16,
            connect_timeout: Duration::from_secs(5),
            replay_timeout: Duration::from_secs(5),
            seed: None,
            max_frames: None,
            tb_dir: None,
            tb_window: 100,
        };
        let s = act(&opts, &empty, &Counters::default(), &stopped).unwrap();
        assert_eq!(
            (s.frames, s.stopped_by.as_str()),
            (0, "signal before the first weights")
        );
        let left = replay::ingest::leftovers(&before, Duration::from_secs(5));
        assert!(left.is_empty(), "left behind: {left:?}");
    }
}
