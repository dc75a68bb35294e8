//! End-to-end tests of the replay service with real processes: `replay serve`, `replay synth`
//! publishers over iceoryx2 shared memory, and gRPC clients over loopback.
//!
//! The tests run one at a time (they share the machine's iceoryx2 namespace) and each checks that it
//! left no iceoryx2 segment, node or process behind.

use proto::replay::{PushRequest, SampleRequest, StatsReply, StatsRequest, UpdatePrioritiesRequest};
use replay::client;
use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());
const BIN: &str = env!("CARGO_BIN_EXE_replay");

/// A child process that is killed (SIGKILL) and reaped if the test does not stop it itself.
struct Proc(Option<Child>);

impl Proc {
    fn pid(&self) -> i32 {
        self.0.as_ref().unwrap().id() as i32
    }
    fn signal(&self, sig: i32) {
        unsafe { libc::kill(self.pid(), sig) };
    }
    /// Wait for exit with a deadline; panics (after killing) if it does not come.
    fn wait(mut self, limit: Duration) -> std::process::Output {
        let mut c = self.0.take().unwrap();
        let t0 = Instant::now();
        loop {
            if c.try_wait().unwrap().is_some() {
                return c.wait_with_output().unwrap();
            }
            if t0.elapsed() > limit {
                let _ = c.kill();
                let out = c.wait_with_output().unwrap();
                panic!(
                    "process did not exit within {limit:?}; stderr: {}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn unique(tag: &str) -> String {
    format!("ubrl/test/{}/{tag}", std::process::id())
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ubrl-replay-e2e-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Start `replay serve` and return it with its gRPC address (read from its ready line).
fn serve(service: &str, extra: &[&str]) -> (Proc, String) {
    serve_at(service, "127.0.0.1:0", extra)
}

/// [`serve`] on a given gRPC address (a restart on the same one).
fn serve_at(service: &str, grpc_addr: &str, extra: &[&str]) -> (Proc, String) {
    let mut c = Command::new(BIN)
        .args(["serve", "--grpc-addr", grpc_addr, "--ipc-service", service])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = c.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let line = rx
        .recv_timeout(Duration::from_secs(20))
        .expect("replay serve printed its ready line");
    let addr = line
        .strip_prefix("replay ready: grpc ")
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    (Proc(Some(c)), addr)
}

fn synth(service: &str, actor: u32, count: u64, extra: &[&str]) -> Proc {
    Proc(Some(
        Command::new(BIN)
            .args(["synth", "--actor-id", &actor.to_string(), "--count", &count.to_string()])
            .args(["--ipc-service", service])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    ))
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn stats(addr: &str) -> StatsReply {
    stats_with(addr, None)
}

fn stats_with(addr: &str, token: Option<&str>) -> StatsReply {
    rt().block_on(async {
        let mut c = client::connect(addr, token).await.unwrap();
        c.stats(StatsRequest {}).await.unwrap().into_inner()
    })
}

fn wait_for(addr: &str, what: &str, limit: Duration, ok: impl Fn(&StatsReply) -> bool) -> StatsReply {
    let t0 = Instant::now();
    loop {
        let s = stats(addr);
        if ok(&s) {
            return s;
        }
        assert!(t0.elapsed() < limit, "timed out waiting for {what}: {s:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// iceoryx2 artefacts on this machine: shared-memory segments (except the global management
/// segment iceoryx2 keeps for the whole machine) and node/service entries.
fn iceoryx2_artefacts() -> BTreeSet<String> {
    replay::ingest::artefacts()
}

fn assert_no_leftovers(before: &BTreeSet<String>) {
    let left = replay::ingest::leftovers(before, Duration::from_secs(5));
    assert!(left.is_empty(), "left behind: {left:?}");
}

fn sigterm_and_wait(p: Proc) -> std::process::Output {
    p.signal(libc::SIGTERM);
    let out = p.wait(Duration::from_secs(20));
    assert!(out.status.success(), "service exit: {:?}", out.status);
    out
}

#[test]
fn four_publishers_lose_nothing_and_samples_match() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let svc = unique("four");
    let (server, addr) = serve(&svc, &["--capacity", "100000", "--min-size-to-sample", "1"]);
    let pubs: Vec<Proc> = (0..4).map(|a| synth(&svc, a, 20_000, &["--batch", "64"])).collect();
    for p in pubs {
        let out = p.wait(Duration::from_secs(60));
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let s = wait_for(&addr, "80000 inserts", Duration::from_secs(20), |s| {
        s.inserted >= 80_000
    });
    assert_eq!(s.inserted, 80_000);
    assert_eq!(s.lost, 0);
    assert_eq!(s.duplicates, 0);
    assert_eq!(s.received_ipc, 80_000);
    assert_eq!(s.actors_seen, 4);
    assert!(s.rejected.values().all(|&n| n == 0), "{:?}", s.rejected);

    rt().block_on(async {
        let mut c = client::connect(&addr, None).await.unwrap();
        for _ in 0..20 {
            let r = c
                .sample(SampleRequest {
                    batch_size: 64,
                    beta: 0.4,
                    wait_ms: 1000,
                })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(r.keys.len(), 64);
            assert!(r.weights.iter().all(|w| *w > 0.0 && *w <= 1.0));
            let got = replay::wire::from_columns(r.batch.as_ref().unwrap()).unwrap();
            for t in got {
                // Exactly what the publisher sent for (actor, seq), with the incarnation the
                // publisher stamped (it travels over gRPC too).
                let mut want = replay_core::synth::transition(t.actor_id, t.seq, obs_dim());
                assert_ne!(t.incarnation, 0);
                want.incarnation = t.incarnation;
                assert_eq!(t, want);
            }
        }
        let r = c
            .update_priorities(UpdatePrioritiesRequest {
                keys: vec![0, 1, u64::MAX - 5],
                priorities: vec![2.0, 3.0, 1.0],
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((r.applied, r.stale), (2, 1));
        let e = c
            .update_priorities(UpdatePrioritiesRequest {
                keys: vec![0],
                priorities: vec![f32::NAN],
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument);
        assert!(e.message().contains("not a finite"), "{}", e.message());
        let e = c
            .sample(SampleRequest {
                batch_size: 0,
                beta: 0.4,
                wait_ms: 0,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument);
    });
    sigterm_and_wait(server);
    assert_no_leftovers(&before);
}

#[test]
fn killed_publisher_does_not_stop_the_others_and_is_cleaned_up() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let svc = unique("kill-pub");
    let (server, addr) = serve(&svc, &["--capacity", "200000"]);
    let victim = synth(&svc, 7, 100_000_000, &["--batch", "8", "--pause-us", "500"]);
    let others: Vec<Proc> = (0..2).map(|a| synth(&svc, a, 30_000, &["--pause-us", "200"])).collect();
    wait_for(&addr, "the victim to publish", Duration::from_secs(20), |s| {
        s.actors_seen >= 3
    });
    victim.signal(libc::SIGKILL);
    let _ = victim.wait(Duration::from_secs(5));
    for p in others {
        let out = p.wait(Duration::from_secs(60));
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let s = wait_for(&addr, "the others' transitions", Duration::from_secs(20), |s| {
        s.inserted >= 60_000
    });
    assert_eq!(s.lost, 0);
    // The killed actor's stale iceoryx2 node is removed while the service runs (the service's
    // periodic sweep, or iceoryx2's own dead-publisher handling, whichever sees it first).
    let victim_node = replay::ingest::actor_node_name(7);
    let t0 = Instant::now();
    while replay::ingest::nodes().iter().any(|n| n.name == victim_node) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "stale node of the killed actor remains"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(replay::ingest::nodes()
        .iter()
        .any(|n| n.name == "ubrl-replay" && n.alive));
    // The killed actor restarts under the same id and is taken again from seq 0.
    let again = synth(&svc, 7, 1000, &[]);
    let out = again.wait(Duration::from_secs(30));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s2 = wait_for(&addr, "the restarted actor", Duration::from_secs(10), |x| {
        x.inserted >= s.inserted + 1000
    });
    assert_eq!(s2.lost, 0);
    assert_eq!(s2.duplicates, 0);
    sigterm_and_wait(server);
    assert_no_leftovers(&before);
}

#[test]
fn killed_service_does_not_hang_blocked_publishers() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let d = tmp("blocked");
    let cfg = d.join("replay.toml");
    // A rate limit that stops taking inserts after ~100 items (nobody samples), and a tiny queue: the
    // publisher blocks.
    std::fs::write(
        &cfg,
        "capacity = 10000\nsamples_per_insert = 1.0\nmin_size_to_sample = 10\nerror_buffer = 65.0\nmax_sample_batch = 64\nsubscriber_buffer = 4\n",
    )
    .unwrap();
    let svc = unique("blocked");
    let (server, addr) = serve(&svc, &["--config", cfg.to_str().unwrap()]);
    let p = synth(&svc, 1, 1_000_000, &["--batch", "16", "--block-timeout", "1.0"]);
    // Nobody samples. The shared-memory path takes a sample only while there is room for the
    // largest one (64): always below min_size (10), then while `inserted + 64 <= 10 + 65`. The
    // first 16-record sample goes in (0 < 10); at 16, 16 + 64 > 75 holds the rest.
    wait_for(&addr, "the limiter's cap", Duration::from_secs(20), |s| {
        s.inserted >= 16
    });
    // (Watching that nothing more arrives takes time by nature: half a second of 16-record pushes
    // retried every millisecond.)
    std::thread::sleep(Duration::from_millis(500));
    let inserted = stats(&addr).inserted;
    assert_eq!(inserted, 16, "the limiter holds inserts at its cap");
    server.signal(libc::SIGKILL);
    let _ = server.wait(Duration::from_secs(5));
    let t0 = Instant::now();
    let out = p.wait(Duration::from_secs(30));
    assert!(!out.status.success(), "a publisher without a service must fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("replay service"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(20), "gave up in {:?}", t0.elapsed());
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn garbage_is_rejected_counted_and_survived() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let svc = unique("garbage");
    let (server, addr) = serve(&svc, &["--capacity", "10000", "--token", "s3cret"]);
    let out = synth(&svc, 3, 1000, &["--garbage-every", "10"]).wait(Duration::from_secs(30));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    rt().block_on(async {
        // Without the token, and with a wrong one: refused.
        let mut anon = client::connect(&addr, None).await.unwrap();
        let e = anon.stats(StatsRequest {}).await.unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::Unauthenticated);
        let mut wrong = client::connect(&addr, Some("guess")).await.unwrap();
        assert_eq!(
            wrong.stats(StatsRequest {}).await.unwrap_err().code(),
            proto::tonic::Code::Unauthenticated
        );

        let mut c = client::connect(&addr, Some("s3cret")).await.unwrap();
        let s = loop {
            let s = c.stats(StatsRequest {}).await.unwrap().into_inner();
            if s.received_ipc >= 1000 {
                break s;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        assert_eq!(s.inserted, 900);
        assert_eq!(s.rejected["non_finite"], 100);
        assert_eq!(s.lost, 0, "rejected records arrived; they are not lost");

        // A ragged batch over gRPC is refused as malformed; the service keeps serving.
        let mut cols = replay::wire::to_columns(&[replay_core::synth::transition(9, 0, obs_dim())]);
        cols.rewards.clear();
        let e = c
            .push(tokio_stream::iter(vec![PushRequest {
                batch: Some(cols),
                ..Default::default()
            }]))
            .await
            .unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument);
        // Out-of-range content is counted per reason.
        let mut t = replay_core::synth::transition(9, 0, obs_dim());
        t.action = 99;
        let mut u = replay_core::synth::transition(9, 1, obs_dim());
        u.mask = 0xffff;
        let ok = replay_core::synth::transition(9, 2, obs_dim());
        let r = c
            .push(tokio_stream::iter(vec![PushRequest {
                batch: Some(replay::wire::to_columns(&[t, u, ok])),
                ..Default::default()
            }]))
            .await
            .unwrap()
            .into_inner();
        assert_eq!((r.accepted, r.rejected), (1, 2));
        assert_eq!(r.rejected_by_reason["action_out_of_range"], 1);
        assert_eq!(r.rejected_by_reason["mask_out_of_range"], 1);
        let s = c.stats(StatsRequest {}).await.unwrap().into_inner();
        assert_eq!(s.inserted, 901);
        assert_eq!(s.rejected["malformed_batch"], 1);
        assert_eq!(s.received_grpc, 3);

        // Refused calls are counted by reason: the two unauthenticated ones above, a bad sample
        // request, a bad priority update, and a push message larger than the service reads.
        let e = c
            .sample(SampleRequest {
                batch_size: 0,
                beta: 0.4,
                wait_ms: 0,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument);
        let e = c
            .update_priorities(UpdatePrioritiesRequest {
                keys: vec![0, 1],
                priorities: vec![1.0],
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument);
        let mut huge = replay::wire::to_columns(&[replay_core::synth::transition(9, 3, obs_dim())]);
        huge.states = vec![0.5; (proto::rpc::MAX_MESSAGE / 4) + 16];
        // (The service refuses it with OUT_OF_RANGE while the client is still sending, so the
        // client may see the stream reset instead.)
        let e = c
            .push(tokio_stream::iter(vec![PushRequest {
                batch: Some(huge),
                ..Default::default()
            }]))
            .await
            .unwrap_err();
        assert!(
            matches!(e.code(), proto::tonic::Code::OutOfRange | proto::tonic::Code::Internal),
            "{e}"
        );
        // The client can see the refusal (the server resetting the stream) before the handler has
        // read its broken stream and counted it: wait for the count, briefly.
        let mut s = c.stats(StatsRequest {}).await.unwrap().into_inner();
        for _ in 0..100 {
            if s.refused_calls["broken_push_stream"] > 0 {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            s = c.stats(StatsRequest {}).await.unwrap().into_inner();
        }
        assert_eq!(s.refused_calls["unauthenticated"], 2, "{s:?}");
        assert_eq!(s.refused_calls["invalid_sample_request"], 1, "{s:?}");
        assert_eq!(s.refused_calls["invalid_priority_update"], 1, "{s:?}");
        assert_eq!(s.refused_calls["broken_push_stream"], 1, "{s:?}");
        assert_eq!(s.inserted, 901, "nothing of the refused calls went in");
    });
    // An actor on another machine pushes over gRPC with the blocking pusher.
    let mut pusher = client::GrpcPusher::connect(&addr, Some("s3cret"), 11).unwrap();
    let batch: Vec<replay_core::Transition> = (0..500)
        .map(|i| replay_core::synth::transition(11, i, obs_dim()))
        .collect();
    assert_eq!(pusher.push_batch(&batch).unwrap(), (500, 0));
    assert_eq!(pusher.push_batch(&batch[..100]).unwrap(), (100, 0));
    let s = stats_with(&addr, Some("s3cret"));
    assert_eq!(s.inserted, 1501);
    assert_eq!(s.lost, 0);
    assert!(client::GrpcPusher::connect(&addr, Some("nope"), 12)
        .unwrap()
        .push_batch(&batch[..1])
        .is_err());
    // Raw garbage bytes on the gRPC port do not take the service down either.
    {
        use std::io::Write;
        let mut sock = std::net::TcpStream::connect(&addr).unwrap();
        let _ = sock.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n\x00\xff garbage");
    }
    rt().block_on(async {
        let mut c = client::connect(&addr, Some("s3cret")).await.unwrap();
        assert!(c.stats(StatsRequest {}).await.is_ok());
    });
    sigterm_and_wait(server);
    assert_no_leftovers(&before);
}

#[test]
fn snapshot_restore_and_refusal_of_bad_snapshots() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let d = tmp("snap");
    let snap = d.join("buffer.snap");
    let snap_s = snap.to_str().unwrap().to_string();
    let svc = unique("snap");
    let args = ["--capacity", "50000", "--snapshot", &snap_s, "--snapshot-every", "5000"];
    let (server, addr) = serve(&svc, &args);
    // Two 5000-insert marks, each waited for: the periodic check (every 100 ms) sees both whatever
    // the machine's speed (one fast publisher of 12,000 could pass both marks between two checks).
    for (actor, count, snapshots) in [(0, 6_000, 1), (1, 6_000, 2)] {
        let out = synth(&svc, actor, count, &[]).wait(Duration::from_secs(60));
        assert!(out.status.success());
        wait_for(&addr, "a periodic snapshot", Duration::from_secs(20), |s| {
            s.snapshots_written >= snapshots
        });
    }
    let s = wait_for(&addr, "every insert", Duration::from_secs(20), |s| s.inserted == 12_000);
    let total_priority = s.total_priority;
    sigterm_and_wait(server);
    assert!(snap.exists());

    // Restore: everything comes back.
    let mut rargs = args.to_vec();
    rargs.push("--restore");
    let (server, addr) = serve(&svc, &rargs);
    let s = stats(&addr);
    assert_eq!((s.size, s.inserted), (12_000, 12_000));
    assert!((s.total_priority - total_priority).abs() < 1e-6 * total_priority);
    // A restored service keeps taking the same actor's stream without inventing losses.
    let out = synth(&svc, 5, 100, &[]).wait(Duration::from_secs(30));
    assert!(out.status.success());
    wait_for(&addr, "new inserts after restore", Duration::from_secs(10), |s| {
        s.inserted == 12_100
    });
    sigterm_and_wait(server);

    // Truncated and corrupted snapshots are refused with a clear error, nothing half-loaded.
    let bytes = std::fs::read(&snap).unwrap();
    for (what, data, msg) in [
        ("truncated", bytes[..bytes.len() / 2].to_vec(), "truncated"),
        (
            "corrupt",
            {
                let mut b = bytes.clone();
                let k = b.len() / 3;
                b[k] ^= 0x55;
                b
            },
            "checksum mismatch",
        ),
    ] {
        std::fs::write(&snap, &data).unwrap();
        let out = Command::new(BIN)
            .args(["serve", "--grpc-addr", "127.0.0.1:0", "--ipc-service", &svc])
            .args(&rargs)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{what} snapshot accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("refusing to restore") && err.contains(msg),
            "{what}: {err}"
        );
    }
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(d).unwrap();
}

/// The replay-restart fault for a gRPC actor, deterministic: the service acknowledged 75 records
/// but its snapshot holds 50 when it dies. Restored, it asks the pusher (which kept the 25 it had
/// not yet made durable) to send them again, instead of taking the next batch and counting 25
/// lost (what a pusher without copies, or one that reconnected as a new stream, left behind).
#[test]
fn a_restored_service_gets_back_from_a_grpc_pusher_what_its_snapshot_lacks() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let d = tmp("grpc-resend");
    let snap = d.join("buffer.snap").display().to_string();
    let svc = unique("grpc-resend");
    let addr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().to_string()
    };
    let args = ["--capacity", "1000", "--snapshot", &snap, "--snapshot-every", "50"];
    let (server, _) = serve_at(&svc, &addr, &args);
    let ts: Vec<_> = (0..100)
        .map(|i| replay_core::synth::transition(3, i, obs_dim()))
        .collect();
    let mut p = client::GrpcPusher::connect(&addr, None, 3).unwrap();
    p.push_batch(&ts[..50]).unwrap();
    // The snapshot (and with it the durable mark) is in before the next push's reply.
    wait_for(&addr, "the first snapshot", Duration::from_secs(10), |s| {
        s.snapshots_written >= 1
    });
    p.push_batch(&ts[50..75]).unwrap();
    server.signal(libc::SIGKILL);
    server.wait(Duration::from_secs(10));

    let mut rargs = args.to_vec();
    rargs.push("--restore");
    let (server, _) = serve_at(&svc, &addr, &rargs);
    assert_eq!(stats(&addr).inserted, 50, "the snapshot holds the first 50");
    if p.push_batch(&ts[75..]).is_err() {
        // The old connection died with the service: a new one, the same stream.
        p.reconnect().unwrap();
        p.push_batch(&ts[75..]).unwrap();
    }
    let s = stats(&addr);
    assert_eq!((s.inserted, s.lost, s.duplicates), (100, 0, 0), "{s:?}");
    assert_eq!(p.resent, 25);
    sigterm_and_wait(server);
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn exposing_the_service_requires_a_token() {
    let out = Command::new(BIN)
        .args(["serve", "--grpc-addr", "0.0.0.0:0", "--ipc-service", &unique("expose")])
        .env_remove("UBRL_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("set a token"));
}

/// The observation size valid transitions have (the default scenario's).
fn obs_dim() -> usize {
    sim::Config::default().obs_dim()
}
