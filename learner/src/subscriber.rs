//! The weight-stream client (the actors' side of `Learner.Subscribe`): a background thread that
//! subscribes, decodes each new version and hands it over as an `Arc` (so the acting loop only
//! swaps a pointer between decisions), reconnects when the learner goes away, and reports the
//! actor's progress every second. Beside the server it talks to, as the replay writer is.

use crate::weights::RunConfigs;
use algo::rollout::Model;
use proto::learner::learner_client::LearnerClient;
use proto::learner::{ActorReport, SubscribeRequest};
use proto::rpc::{Bearer, Link};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The newest decoded weights, handed from the receiving thread to the acting loop.
pub struct Latest {
    pub model: Mutex<Option<Arc<Model>>>,
    /// Bumped on every new model (the acting loop compares it, lock-free, before swapping).
    pub seq: AtomicU64,
    /// The run's frames when the newest weights were sent.
    pub frames: AtomicU64,
    /// The configs of the first message (taken once by the actor).
    pub configs: Mutex<Option<RunConfigs>>,
    /// The learner says the run's budget is reached.
    pub stop: AtomicBool,
    pub last_error: Mutex<String>,
}

/// Progress the acting loop publishes for the reports.
#[derive(Default)]
pub struct Counters {
    pub frames: AtomicU64,
    pub episodes: AtomicU64,
    pub successes: AtomicU64,
    /// Successes and episodes of the recent window.
    pub recent: Mutex<(u32, u32)>,
    pub version: AtomicU64,
}

/// A running subscription; [`Subscriber::close`] stops and joins its thread.
pub struct Subscriber {
    pub latest: Arc<Latest>,
    pub counters: Arc<Counters>,
    quit: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Subscriber {
    /// Start subscribing to the learner at `addr` as actor `id`.
    pub fn start(addr: &str, link: &Link, id: u32) -> std::io::Result<Subscriber> {
        let latest = Arc::new(Latest {
            model: Mutex::new(None),
            seq: AtomicU64::new(0),
            frames: AtomicU64::new(0),
            configs: Mutex::new(None),
            stop: AtomicBool::new(false),
            last_error: Mutex::new("not connected yet".into()),
        });
        let counters = Arc::new(Counters::default());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let quit = Arc::new(AtomicBool::new(false));
        let thread = {
            let (latest, counters, quit) = (latest.clone(), counters.clone(), quit.clone());
            let (addr, link) = (addr.to_string(), link.clone());
            std::thread::Builder::new()
                .name("weights".into())
                .spawn(move || rt.block_on(receive(&addr, &link, id, latest, counters, quit)))?
        };
        Ok(Subscriber {
            latest,
            counters,
            quit,
            thread: Some(thread),
        })
    }

    /// Stop receiving and join the thread.
    pub fn close(mut self) {
        self.quit.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The receiving thread: subscribe, decode each version, hand it over; reconnect when the learner
/// goes away (the acting loop keeps its last weights meanwhile). Also reports progress each second.
async fn receive(
    addr: &str,
    link: &Link,
    id: u32,
    latest: Arc<Latest>,
    counters: Arc<Counters>,
    quit: Arc<AtomicBool>,
) {
    let mut configs: Option<(u64, algo::config::RunConfig, sim::Config)> = None;
    let mut have: Option<(u64, u64)> = None;
    let t0 = Instant::now();
    while !quit.load(Ordering::Relaxed) {
        let client = match proto::rpc::channel(addr, link).await {
            Ok(ch) => match link.bearer() {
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
        let reporter = tokio::spawn(report_loop(client.clone(), id, counters.clone(), t0));
        let mut c = client;
        match c.subscribe(SubscribeRequest { actor_id: id }).await {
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
                                            format!("the learner's configs are unreadable: {e}");
                                        break;
                                    }
                                }
                            }
                            let (_, run, sc) = configs.as_ref().unwrap();
                            match crate::weights::decode(&w, run, sc) {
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
                                tracing::info!("the learner reports its budget reached (version {})", w.version);
                                latest.stop.store(true, Ordering::Relaxed);
                            }
                        }
                        Ok(None) => {
                            if !latest.stop.load(Ordering::Relaxed) {
                                tracing::warn!("the learner closed the weight stream; reconnecting");
                            }
                            break;
                        }
                        Err(e) => {
                            tracing::warn!("weight stream: {e}; reconnecting");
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
