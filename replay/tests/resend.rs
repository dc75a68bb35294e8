//! The iceoryx2 publisher's resend after a service restart, in one process and without timing
//! assumptions: the service acknowledged 75 records but is restored from a snapshot of 50; the
//! publisher, which kept copies of everything not yet acknowledged as durable, sends them again
//! when it meets the new service, so the restored service ends with all 100 and nothing lost.

use replay::ingest::{IngestConfig, Publisher};
use replay::service::{self, ServeConfig};
use std::time::{Duration, Instant};

fn wait(what: &str, limit: Duration, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_publisher_resends_what_a_service_restored_from_an_older_snapshot_lacks() {
    let before = replay::ingest::artefacts();
    let dir = std::env::temp_dir().join(format!("ubrl-replay-resend-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (snap, older) = (dir.join("buffer.snap"), dir.join("older.snap"));
    let svc = format!("ubrl/test/{}/resend", std::process::id());
    let cfg = ServeConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        ipc_service: svc.clone(),
        capacity: 1000,
        snapshot: Some(snap.clone()),
        snapshot_every: 50,
        ..Default::default()
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let a = rt.block_on(service::start(cfg.clone(), None)).unwrap();
    let ingest = IngestConfig {
        service: svc,
        ..Default::default()
    };
    let mut p = Publisher::connect(ingest, 4).unwrap();
    let ts: Vec<_> = (0..100)
        .map(|i| replay_core::synth::transition(4, i, cfg.obs_dim))
        .collect();
    for c in ts[..50].chunks(25) {
        p.push_batch(c).unwrap();
    }
    p.flush(Duration::from_secs(5)).unwrap();
    let snapshots = |r: &service::Running| r.shared.lock().unwrap().stats_reply().snapshots_written;
    wait("the snapshot of 50", Duration::from_secs(10), || snapshots(&a) >= 1);
    p.push_batch(&ts[50..75]).unwrap();
    p.flush(Duration::from_secs(5)).unwrap();
    // The service holds (and acknowledged) 75; its snapshot holds 50. Restore that one.
    std::fs::copy(&snap, &older).unwrap();
    rt.block_on(a.shutdown()).unwrap();
    let b = rt.block_on(service::start(cfg.clone(), Some(&older))).unwrap();
    assert_eq!(b.shared.lock().unwrap().stats_reply().inserted, 50);
    p.push_batch(&ts[75..]).unwrap();
    p.flush(Duration::from_secs(10)).unwrap();
    let s = b.shared.lock().unwrap().stats_reply();
    assert_eq!((s.inserted, s.lost), (100, 0), "{s:?}");
    // 50..75 came again; any copy of what the snapshot already held is a counted duplicate.
    assert_eq!(p.resent, 25 + s.duplicates, "{s:?}");
    drop(p);
    rt.block_on(b.shutdown()).unwrap();
    let left = replay::ingest::leftovers(&before, Duration::from_secs(5));
    assert!(left.is_empty(), "left behind: {left:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
