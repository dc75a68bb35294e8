//! The learner's replay side: connect (with retries while the service starts), keep one decoded
//! batch waiting while the current one trains, and send priorities back without blocking training.

use super::ServeError;
use algo::config::{beta_at, updates_due, RunConfig};
use proto::replay::{SampleReply, SampleRequest, StatsRequest, UpdatePrioritiesRequest};
use replay::client::Client;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// A sampled batch decoded and ready to train on.
pub(super) struct Sampled {
    pub items: Vec<replay_core::Transition>,
    pub keys: Vec<u64>,
    pub weights: Vec<f32>,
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

/// What the prefetch task and the training loop share: the replay's frame count, whether it is
/// reachable and when it last answered (milliseconds since the start), how many batches the
/// replay has handed out, and the loop's "done".
#[derive(Clone)]
pub(super) struct Gates {
    pub frames: Arc<AtomicU64>,
    pub replay_ok: Arc<AtomicBool>,
    pub replay_seen: Arc<AtomicU64>,
    pub done: Arc<AtomicBool>,
    pub sampled_batches: Arc<AtomicU64>,
}

impl Gates {
    pub fn new() -> Gates {
        Gates {
            frames: Default::default(),
            replay_ok: Arc::new(AtomicBool::new(true)),
            replay_seen: Default::default(),
            done: Default::default(),
            sampled_batches: Default::default(),
        }
    }

    /// How long the replay has not answered (measured from `t0`, the serve start).
    pub fn unanswered_for(&self, t0: Instant) -> Duration {
        t0.elapsed()
            .saturating_sub(Duration::from_millis(self.replay_seen.load(Ordering::Relaxed)))
    }
}

/// Connect to the replay service, retrying every 200 ms for `timeout` (or until `stop`).
pub(super) async fn connect_retry(
    addr: &str,
    link: &proto::rpc::Link,
    timeout: Duration,
    stop: &AtomicBool,
) -> Result<Client, ServeError> {
    let t0 = Instant::now();
    loop {
        match replay::client::connect_with(addr, link).await {
            Ok(c) => return Ok(c),
            Err(e) if t0.elapsed() >= timeout || stop.load(Ordering::Relaxed) => {
                return Err(ServeError::Replay(e.to_string()))
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

/// New priorities for the keys of a trained batch.
pub(super) type Priorities = (Vec<u64>, Vec<f32>);

/// The priority writer: keys of items evicted meanwhile are ignored by the service.
pub(super) fn spawn_priority_writer(
    rt: &tokio::runtime::Runtime,
    mut c: Client,
) -> (mpsc::UnboundedSender<Priorities>, tokio::task::JoinHandle<()>) {
    let (ptx, mut prx) = mpsc::unbounded_channel::<Priorities>();
    let task = rt.spawn(async move {
        while let Some((keys, priorities)) = prx.recv().await {
            if let Err(e) = c.update_priorities(UpdatePrioritiesRequest { keys, priorities }).await {
                tracing::debug!("priority update dropped: {e}");
            }
        }
    });
    (ptx, task)
}

/// Prefetch: keep one decoded batch waiting while the current one trains. The gate uses the
/// replay's own counters (accepted transitions, sampled items), so it stays consistent when the
/// service restarts from an older snapshot or this learner restarts from an older stage: the
/// run's pace is `updates_due(inserted)` sampled batches, and the service's samples-per-insert
/// limit holds actors to it.
pub(super) fn spawn(
    rt: &tokio::runtime::Runtime,
    c: Client,
    run: RunConfig,
    t0: Instant,
    g: Gates,
) -> mpsc::Receiver<Sampled> {
    let (btx, brx) = mpsc::channel::<Sampled>(1);
    rt.spawn(prefetch_loop(c, run, t0, g, btx));
    brx
}

async fn prefetch_loop(mut c: Client, run: RunConfig, t0: Instant, g: Gates, btx: mpsc::Sender<Sampled>) {
    let mut warned = false;
    // Counters from the last sample reply: while the learner is behind it samples back to
    // back, asking Stats only when that reply says it has caught up.
    let mut known: Option<(u64, u64)> = None;
    while !g.done.load(Ordering::Relaxed) {
        let (inserted, sampled) = match known.take() {
            Some(k) => k,
            None => match c.stats(StatsRequest {}).await {
                Ok(s) => {
                    let s = s.into_inner();
                    (s.inserted, s.sampled)
                }
                Err(e) => {
                    if g.replay_ok.swap(false, Ordering::Relaxed) || !warned {
                        tracing::warn!("replay service: {}; retrying", e.message());
                        warned = true;
                    }
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        if !g.replay_ok.swap(true, Ordering::Relaxed) {
            tracing::info!("replay service reachable again");
        }
        warned = false;
        g.replay_seen.store(t0.elapsed().as_millis() as u64, Ordering::Relaxed);
        g.frames.store(inserted, Ordering::Relaxed);
        let sb = sampled / run.batch_size as u64;
        g.sampled_batches.store(sb, Ordering::Relaxed);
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

#[cfg(test)]
mod tests {
    use super::*;
    use replay::service::{self, ServeConfig, Source};

    async fn replay_at(addr: &str, svc: &str) -> service::Running {
        let cfg = ServeConfig {
            grpc_addr: addr.parse().unwrap(),
            ipc_service: svc.to_string(),
            capacity: 10_000,
            min_size_to_sample: 1,
            ..Default::default()
        };
        service::start(cfg, None).await.unwrap()
    }

    fn insert(r: &service::Running, actor: u32, n: u64) {
        let obs = sim::Config::default().obs_dim();
        let ts: Vec<_> = (0..n).map(|i| replay_core::synth::transition(actor, i, obs)).collect();
        r.shared.lock().unwrap().ingest(&ts, Source::Grpc);
    }

    async fn stats(r: &service::Running) -> (u64, u64) {
        let s = r.shared.lock().unwrap().stats_reply();
        (s.inserted, s.sampled)
    }

    async fn until(what: &str, ok: impl Fn() -> bool) {
        let t0 = Instant::now();
        while !ok() {
            assert!(t0.elapsed() < Duration::from_secs(10), "timed out waiting for {what}");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    /// The gate, against a real replay service in this process: exactly `updates_due(inserted)`
    /// batches are drawn (no more while nothing new arrives, one more per two new frames at a
    /// replay ratio of 0.5), and a service that goes away and comes back is ridden out, the gate
    /// following the new service's own counters.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn draws_exactly_the_batches_due_and_rides_out_a_replay_restart() {
        let before = replay::ingest::artefacts();
        let svc = format!("ubrl/test/{}/prefetch", std::process::id());
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let addr = format!("127.0.0.1:{port}");
        let r = replay_at(&addr, &svc).await;
        insert(&r, 1, 400);
        let run = RunConfig {
            frames: 10_000,
            learning_starts: 300,
            batch_size: 32,
            replay_ratio: 0.5,
            ..Default::default()
        };
        let due = updates_due(&run, 400);
        assert_eq!(due, 50);
        let g = Gates::new();
        let c = replay::client::connect(&addr, None).await.unwrap();
        let (btx, mut brx) = mpsc::channel::<Sampled>(1);
        let task = tokio::spawn(prefetch_loop(c, run.clone(), Instant::now(), g.clone(), btx));
        for _ in 0..due {
            let b = tokio::time::timeout(Duration::from_secs(10), brx.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!(b.items.len(), 32);
        }
        // Nothing new arrived: nothing more is drawn (watched for a while: a negative needs time).
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(brx.try_recv().is_err());
        assert_eq!(stats(&r).await, (400, 50 * 32));
        // Two more frames: one more batch due, and exactly one drawn.
        insert(&r, 2, 2);
        tokio::time::timeout(Duration::from_secs(10), brx.recv())
            .await
            .unwrap()
            .unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(brx.try_recv().is_err());
        assert_eq!(stats(&r).await, (402, 51 * 32));
        assert_eq!(g.frames.load(Ordering::Relaxed), 402);

        // The service goes away: the loop notices and keeps asking.
        r.shutdown().await.unwrap();
        until("the loop to see the replay gone", || {
            !g.replay_ok.load(Ordering::Relaxed)
        })
        .await;
        // A new service on the same address (empty, then 400 frames): the gate follows its counters.
        let r = replay_at(&addr, &svc).await;
        insert(&r, 3, 400);
        for _ in 0..due {
            tokio::time::timeout(Duration::from_secs(20), brx.recv())
                .await
                .unwrap()
                .unwrap();
        }
        assert!(g.replay_ok.load(Ordering::Relaxed));
        assert_eq!(stats(&r).await, (400, 50 * 32));
        g.done.store(true, Ordering::Relaxed);
        drop(brx);
        let _ = tokio::time::timeout(Duration::from_secs(5), task).await;
        r.shutdown().await.unwrap();
        let left = replay::ingest::leftovers(&before, Duration::from_secs(5));
        assert!(left.is_empty(), "left behind: {left:?}");
    }
}
