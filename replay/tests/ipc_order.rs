//! The shared-memory receive loop's turn-giving, deterministic: while the limiter holds inserts
//! back, batches keep being received and are held in the order they arrived, and once inserts
//! may go on they are handed over in that order. This is what gives every actor its turn; the
//! end-to-end check in `tests/tests/distributed.rs` (`2 * lo >= hi`) watches it under real
//! scheduling.

use replay::ingest::{IngestConfig, Publisher, ServiceSizing};
use replay::ipc::{self, Ack, Flow, IpcStats, Sink};
use replay_core::Transition;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A sink that refuses inserts while `paused` and records what it takes, in order.
struct Recording {
    paused: Arc<AtomicBool>,
    taken: Arc<Mutex<Vec<(u32, u64)>>>,
    received: Arc<AtomicU64>,
    ready: Option<std::sync::mpsc::Sender<()>>,
}

impl Sink for Recording {
    fn ready(&mut self) {
        if let Some(t) = self.ready.take() {
            let _ = t.send(());
        }
    }
    fn can_take(&mut self) -> Flow {
        if self.paused.load(Ordering::SeqCst) {
            Flow::Pause
        } else {
            Flow::Continue
        }
    }
    fn ingest(&mut self, batch: &[Transition]) {
        self.taken
            .lock()
            .unwrap()
            .extend(batch.iter().map(|t| (t.actor_id, t.seq)));
    }
    fn acks(&mut self, _all: bool) -> Vec<Ack> {
        Vec::new()
    }
    fn tick(&mut self, stats: &IpcStats) {
        self.received.store(stats.samples, Ordering::SeqCst);
    }
}

fn until(what: &str, ok: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < Duration::from_secs(20), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn held_batches_are_handed_on_in_the_order_they_arrived() {
    let before = replay::ingest::artefacts();
    let svc = format!("ubrl/test/{}/ipc-order", std::process::id());
    let (paused, taken, received) = (
        Arc::new(AtomicBool::new(true)),
        Arc::new(Mutex::new(Vec::new())),
        Arc::new(AtomicU64::new(0)),
    );
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let mut sink = Recording {
        paused: paused.clone(),
        taken: taken.clone(),
        received: received.clone(),
        ready: Some(ready_tx),
    };
    let (svc2, stop2) = (svc.clone(), stop.clone());
    let loop_thread = std::thread::spawn(move || ipc::serve(&svc2, ServiceSizing::default(), &stop2, &mut sink));
    ready_rx.recv_timeout(Duration::from_secs(20)).unwrap();
    let cfg = IngestConfig {
        service: svc,
        ..Default::default()
    };
    let obs = sim::Config::default().obs_dim();
    let mut pubs = [
        Publisher::connect(cfg.clone(), 1).unwrap(),
        Publisher::connect(cfg, 2).unwrap(),
    ];
    // Actor 2 first, then 1, alternating; each batch received (and held) before the next is sent.
    let order = [1usize, 0, 1, 0, 1, 0, 1, 0];
    for (k, &who) in order.iter().enumerate() {
        let id = who as u32 + 1;
        pubs[who].push(&replay_core::synth::transition(id, 0, obs)).unwrap();
        until("the loop to receive the batch", || {
            received.load(Ordering::SeqCst) > k as u64
        });
    }
    assert!(
        taken.lock().unwrap().is_empty(),
        "nothing is taken while the limiter says no"
    );
    paused.store(false, Ordering::SeqCst);
    until("every held batch to be taken", || {
        taken.lock().unwrap().len() == order.len()
    });
    let got: Vec<(u32, u64)> = taken.lock().unwrap().clone();
    let want: Vec<(u32, u64)> = order
        .iter()
        .enumerate()
        .map(|(k, &who)| (who as u32 + 1, (k / 2) as u64))
        .collect();
    assert_eq!(got, want, "held batches are handed on in arrival order");
    stop.store(true, Ordering::SeqCst);
    drop(pubs);
    loop_thread.join().unwrap().unwrap();
    let left = replay::ingest::leftovers(&before, Duration::from_secs(5));
    assert!(left.is_empty(), "left behind: {left:?}");
}
