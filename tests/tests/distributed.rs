//! The distributed runtime as real processes: `replay serve`, `learner serve` and `actor`s over
//! iceoryx2 and loopback gRPC. Normal runs, SIGKILLed actors, learner and replay service, wrong
//! tokens and garbage. Tests run one at a time (they share the machine's iceoryx2 namespace) and
//! each checks that it left no process or iceoryx2 artefact behind.

use proto::replay::StatsRequest;
use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use ubrl_tests::cluster::{lost_in, shortfall_bound, stop_replay, stopped_count, strs, wait_file, Cluster};
use ubrl_tests::{assert_no_leftovers, bin, iceoryx2_artefacts, Proc};

static SERIAL: Mutex<()> = Mutex::new(());

/// An actor's summary line (its last JSON object on stdout).
fn summary(log: &str) -> serde_json::Value {
    let line = log
        .lines()
        .rev()
        .find_map(|l| l.find("{\"frames\"").map(|i| &l[i..]))
        .unwrap_or_else(|| panic!("no actor summary line in:\n{log}"));
    serde_json::from_str(line).unwrap()
}

#[test]
fn a_small_run_trains_end_to_end_and_cleans_up() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let mut c = Cluster::new("e2e", 3000);
    let replay = c.replay(&[]);
    let learner = c.learner(&[]);
    let actors: Vec<Proc> = (0..2).map(|i| c.actor(i, &[])).collect();
    let (st, log) = learner.wait(Duration::from_secs(300));
    assert!(st.success(), "learner: {log}");
    let mut frames = Vec::new();
    for a in actors {
        let (st, log) = a.wait(Duration::from_secs(30));
        assert!(st.success(), "actor: {log}");
        assert!(log.contains("learner reached its budget"), "{log}");
        frames.push(summary(&log)["frames"].as_u64().unwrap());
    }
    // Both actors are served: the replay service holds batches in arrival order while the rate
    // limiter pauses inserts, instead of leaving them in a queue that favours the first publisher.
    // The mechanism is tested deterministically (`replay/tests/ipc_order.rs`); this ratio is what
    // it gives under real scheduling, an observation with a wide margin rather than the proof.
    let (lo, hi) = (*frames.iter().min().unwrap(), *frames.iter().max().unwrap());
    assert!(2 * lo >= hi, "actor frames {frames:?}");
    let s = c.stats();
    assert!(s.inserted >= 3000, "{s:?}");
    assert!(s.rejected.values().all(|&v| v == 0), "{s:?}");
    let stages = c.stages();
    assert_eq!(stages.len(), 3, "{stages:?}");
    let last = algo::stage::Stage::load(stages.last().unwrap()).unwrap();
    assert_eq!(last.meta.frames, 3000);
    // Every stage holds exactly the updates due at its frames (0.5 per frame after learning_starts).
    for dir in &stages {
        let m = algo::stage::Stage::load_meta(dir).unwrap();
        let due = algo::config::updates_due(&m.run, m.frames);
        assert_eq!((m.updates, m.update_shortfall), (due, 0), "stage {}", m.frames);
    }
    assert!(last.counts.total() > 0);
    let log = stop_replay(replay);
    assert_eq!(lost_in(&log), 0, "{log}");
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(&c.dir).unwrap();
}

#[test]
fn killed_actor_and_learner_recover() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let mut c = Cluster::new("kill", 5000);
    let replay = c.replay(&[]);
    let learner = c.learner(&[]);
    let a0 = c.actor(0, &[]);
    let a1 = c.actor(1, &[]);
    c.wait_frames(1200, Duration::from_secs(120));

    // SIGKILL actor 1: the run goes on; a restarted actor 1 rejoins (its stale node is cleaned).
    a1.signal(libc::SIGKILL);
    let (_, _) = a1.wait(Duration::from_secs(10));
    let f = c.stats().inserted;
    c.wait_frames(f + 300, Duration::from_secs(60));
    let a1 = c.actor(1, &[]);
    let f = c.stats().inserted;
    c.wait_frames(f + 200, Duration::from_secs(60));
    // The restarted actor delivers, and the killed one's node is gone (cleaned by the publisher or
    // the service, whichever looked first).
    let name = replay::ingest::actor_node_name(1);
    let mine: Vec<_> = replay::ingest::nodes().into_iter().filter(|n| n.name == name).collect();
    assert!(mine.len() == 1 && mine[0].alive, "nodes named {name}: {mine:?}");

    // SIGKILL the learner after its first stage: actors keep their weights and wait boundedly; a
    // restarted learner resumes from the stage and the actors pick up its stream.
    let t0 = Instant::now();
    while c.stages().is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no stage written");
        std::thread::sleep(Duration::from_millis(100));
    }
    learner.signal(libc::SIGKILL);
    let _ = learner.wait(Duration::from_secs(10));
    // The condition under test, not a synchronisation: actors outlive two seconds without a learner.
    std::thread::sleep(Duration::from_secs(2));
    let (mut a0, mut a1) = (a0, a1);
    assert!(a0.alive() && a1.alive(), "actors must survive a dead learner");
    let learner = c.learner(&[]);
    // "resuming from" is logged (stderr) before "listening" (stdout); separate readers take them.
    learner.wait_log("resuming from", Duration::from_secs(10));
    let (st, log) = learner.wait(Duration::from_secs(300));
    assert!(st.success(), "restarted learner: {log}");
    for a in [a0, a1] {
        let (st, log) = a.wait(Duration::from_secs(30));
        assert!(st.success(), "actor: {log}");
        assert!(log.contains("learner reached its budget"), "{log}");
    }
    assert_eq!(c.stages().last().unwrap().file_name().unwrap(), "00005000");
    // Batches the killed learner drew after its last stage are not redone: whatever the final
    // stage lacks is recorded in its meta.json and said in the log, never silent.
    let m = algo::stage::Stage::load_meta(c.stages().last().unwrap()).unwrap();
    let due = algo::config::updates_due(&m.run, 5000);
    assert_eq!(
        m.updates + m.update_shortfall,
        due,
        "{} + {} vs {due}",
        m.updates,
        m.update_shortfall
    );
    // ... and bounded: one restart forgoes at most a stage interval of updates (a restarted
    // learner that trained nothing would lack them all).
    let bound = shortfall_bound(&m.run, 1);
    assert!(
        m.update_shortfall <= bound,
        "shortfall {} > {bound}",
        m.update_shortfall
    );
    if m.update_shortfall > 0 {
        assert!(log.contains("never applied"), "{log}");
    }
    let log = stop_replay(replay);
    assert_eq!(lost_in(&log), 0, "{log}");
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(&c.dir).unwrap();
}

/// An actor on the gRPC `Push` path, SIGKILLed and restarted with the same id: its new incarnation
/// starts again at sequence 0 and is a new stream, not a retry of the old one (before the
/// incarnation travelled over gRPC, every record of the restarted actor counted as a duplicate and
/// none was inserted).
#[test]
fn a_restarted_grpc_actor_is_a_new_stream_not_a_retry() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let mut c = Cluster::new("grpc-restart", 3000);
    let replay = c.replay(&[]);
    let learner = c.learner(&[]);
    let grpc = ["--replay-grpc", &c.replay_addr.clone()].map(str::to_string);
    let grpc: Vec<&str> = grpc.iter().map(String::as_str).collect();
    let a = c.actor(0, &grpc);
    c.wait_frames(600, Duration::from_secs(120));
    a.signal(libc::SIGKILL);
    let _ = a.wait(Duration::from_secs(10));
    let f = c.stats().inserted;
    let a = c.actor(0, &grpc);
    c.wait_frames(f + 400, Duration::from_secs(120));
    let s = c.stats();
    assert_eq!(s.duplicates, 0, "{s:?}");
    assert!(s.received_grpc >= s.inserted && s.received_ipc == 0, "{s:?}");
    let (st, log) = learner.wait(Duration::from_secs(300));
    assert!(st.success(), "learner: {log}");
    let (st, log) = a.wait(Duration::from_secs(30));
    assert!(st.success(), "actor: {log}");
    let log = stop_replay(replay);
    assert_eq!(lost_in(&log), 0, "{log}");
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(&c.dir).unwrap();
}

#[test]
fn wrong_tokens_and_garbage_are_refused_and_services_keep_running() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let mut c = Cluster::new("auth", 2000);
    let replay = c.replay(&[]);
    let learner = c.learner(&["--token", "sesame", "--metrics", "127.0.0.1:0"]);
    let metrics = metrics_addr(&learner, "learner");
    let learner_log = learner.log.clone();
    // An actor with the wrong token gets no weights and says why.
    let bad = c.actor(9, &["--token", "wrong", "--connect-timeout", "3"]);
    let (st, log) = bad.wait(Duration::from_secs(30));
    assert!(!st.success());
    assert!(log.contains("wrong bearer token"), "{log}");
    // Raw garbage on the learner's port.
    {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(&c.learner_addr).unwrap();
        s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n\x00\x01garbage")
            .unwrap();
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut buf = [0u8; 64];
        let _ = s.read(&mut buf);
    }
    // Refused calls are counted by gRPC code on both services.
    let (learner_refused, replay_refused) = refuse_a_few_calls(&c);
    assert!(learner_refused["unauthenticated"] >= 2, "{learner_refused:?}");
    assert_eq!(learner_refused["invalid_argument"], 1, "{learner_refused:?}");
    // ... where an operator looks: the learner's metrics endpoint and its log.
    let (code, body) = scrape(&metrics, Some("sesame"));
    assert_eq!(code, 200, "{body}");
    let unauth = sample(&body, "ubrl_learner_refused_total{code=\"unauthenticated\"}");
    assert_eq!(unauth, Some(learner_refused["unauthenticated"] as f64), "{body}");
    let invalid = sample(&body, "ubrl_learner_refused_total{code=\"invalid_argument\"}");
    assert_eq!(invalid, Some(1.0), "{body}");
    assert_eq!(replay_refused.refused_by_code["out_of_range"], 1, "{replay_refused:?}");
    assert_eq!(
        replay_refused.refused_by_code["invalid_argument"], 1,
        "{replay_refused:?}"
    );
    assert_eq!(
        replay_refused.refused_calls["invalid_sample_request"], 1,
        "{replay_refused:?}"
    );
    // The right token trains to the end.
    let good = c.actor(0, &["--token", "sesame"]);
    let (st, _) = learner.wait(Duration::from_secs(300));
    let log = learner_log.lock().unwrap().join("\n");
    assert!(st.success(), "learner: {log}");
    assert!(
        log.contains("refused a call to /ubrl.learner.v1.Learner/Report: invalid_argument"),
        "{log}"
    );
    let last = log
        .lines()
        .rev()
        .find(|l| l.contains("learner done in"))
        .unwrap_or_default();
    assert!(
        last.contains(&format!("{} unauthenticated", learner_refused["unauthenticated"]))
            && last.contains("1 invalid_argument"),
        "{last}"
    );
    assert!(!log.contains("sesame"), "the token must not appear in the log");
    let (st, log) = good.wait(Duration::from_secs(30));
    assert!(st.success(), "actor: {log}");
    stop_replay(replay);
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(&c.dir).unwrap();
}

/// Against the learner (token "sesame"): a call without a token and an impossible report; against
/// the replay service: an oversized message and an invalid sample request. Returns what each then
/// reports as refused.
fn refuse_a_few_calls(c: &Cluster) -> (std::collections::HashMap<String, u64>, proto::replay::StatsReply) {
    use proto::learner::{learner_client::LearnerClient, ActorReport, StatusRequest};
    use proto::replay::{SampleRequest, UpdatePrioritiesRequest};
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut l = LearnerClient::connect(format!("http://{}", c.learner_addr))
            .await
            .unwrap();
        assert!(l.status(StatusRequest {}).await.is_err());
        fn with_token<T>(m: T) -> proto::tonic::Request<T> {
            let mut r = proto::tonic::Request::new(m);
            r.metadata_mut()
                .insert("authorization", "Bearer sesame".parse().unwrap());
            r
        }
        let impossible = ActorReport {
            actor_id: 5,
            episodes: 1,
            successes: 2,
            ..Default::default()
        };
        let e = l.report(with_token(impossible)).await.unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument, "{e}");
        let s = l.status(with_token(StatusRequest {})).await.unwrap().into_inner();
        // A plain client (ours refuses to send an oversized message itself).
        let mut r = proto::replay::replay_client::ReplayClient::connect(format!("http://{}", c.replay_addr))
            .await
            .unwrap();
        let huge = UpdatePrioritiesRequest {
            keys: vec![],
            priorities: vec![1.0; 17 << 20],
        };
        // (The server answers before the client finished sending, so the client may see a reset.)
        assert!(r.update_priorities(huge).await.is_err());
        let e = r
            .sample(SampleRequest {
                batch_size: 0,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), proto::tonic::Code::InvalidArgument, "{e}");
        let st = r.stats(StatsRequest {}).await.unwrap().into_inner();
        (s.refused_by_code, st)
    })
}

/// Runs `ip` with `args`; `Err` with its stderr on failure.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| e.to_string())?;
    if out.status.success() {
        Ok(())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).trim().to_string())
    }
}

/// Two network namespaces joined by a veth pair; removed on drop.
struct Netns {
    a: String,
    b: String,
}

impl Netns {
    fn create() -> Result<Netns, String> {
        let id = std::process::id() % 10_000;
        let n = Netns {
            a: format!("ubrl-a-{id}"),
            b: format!("ubrl-b-{id}"),
        };
        ip(&["netns", "add", &n.a])?;
        ip(&["netns", "add", &n.b])?;
        let (va, vb) = (format!("ubrla{id}"), format!("ubrlb{id}"));
        ip(&[
            "link", "add", &va, "netns", &n.a, "type", "veth", "peer", "name", &vb, "netns", &n.b,
        ])?;
        for (ns, dev, addr) in [(&n.a, &va, "10.77.0.1/24"), (&n.b, &vb, "10.77.0.2/24")] {
            ip(&["-n", ns, "addr", "add", addr, "dev", dev])?;
            ip(&["-n", ns, "link", "set", dev, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(n)
    }

    fn exec(&self, ns: &str, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(program);
        c
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.a]);
        let _ = ip(&["netns", "del", &self.b]);
    }
}

/// Replay and learner in one network namespace, an actor in another: everything crosses the veth
/// pair over gRPC, TLS and a bearer token (the actor pushes with `--replay-grpc`). Skipped, saying so,
/// where creating namespaces is not permitted.
#[test]
fn actors_in_another_network_namespace_train_over_grpc() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = match Netns::create() {
        Ok(n) => n,
        Err(e) => {
            let why = format!("cannot create network namespaces here ({e}); needs CAP_SYS_ADMIN and iproute2");
            cli::skip_test("actors_in_another_network_namespace_train_over_grpc", &why);
            return;
        }
    };
    let before = iceoryx2_artefacts();
    let c = Cluster::new("netns", 2000);
    let token = "netns-secret";
    // The token crosses the veth pair, so every link is TLS (a certificate for the server's address).
    let tls = c.dir.join("tls");
    let made = Command::new("bash")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/tls/make-certs.sh"))
        .arg(&tls)
        .arg("10.77.0.1")
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let server_tls = |cmd: &mut Command| {
        cmd.arg("--tls-cert")
            .arg(tls.join("server.pem"))
            .arg("--tls-key")
            .arg(tls.join("server.key"));
    };
    let ca = tls.join("ca.pem");
    let mut replay_cmd = ns.exec(&ns.a, &bin("replay"));
    replay_cmd.arg("serve");
    server_tls(&mut replay_cmd);
    let replay = Proc::spawn(
        replay_cmd
            .args([
                "--grpc-addr",
                "10.77.0.1:50061",
                "--token",
                token,
                "--ipc-service",
                &c.service,
            ])
            .arg("--config")
            .arg(&c.replay_cfg),
    );
    replay.wait_line("replay ready", Duration::from_secs(30));
    let mut learner_cmd = ns.exec(&ns.a, &bin("learner"));
    learner_cmd.arg("serve");
    server_tls(&mut learner_cmd);
    let learner = Proc::spawn(
        learner_cmd
            .arg("--tls-ca")
            .arg(&ca)
            .args(["--run", "r", "--runs-dir"])
            .arg(c.dir.join("runs"))
            .arg("--config")
            .arg(&c.run_cfg)
            .args([
                "--replay",
                "10.77.0.1:50061",
                "--listen",
                "10.77.0.1:50062",
                "--token",
                token,
            ]),
    );
    learner.wait_line("learner listening on 10.77.0.1:50062", Duration::from_secs(30));
    // Without the token the actor is refused.
    let refused = Proc::spawn(
        ns.exec(&ns.b, &bin("actor"))
            .args([
                "--id",
                "5",
                "--learner",
                "10.77.0.1:50062",
                "--replay-grpc",
                "10.77.0.1:50061",
            ])
            .arg("--tls-ca")
            .arg(&ca)
            .args(["--connect-timeout", "3"]),
    );
    let (st, log) = refused.wait(Duration::from_secs(30));
    assert!(!st.success() && log.contains("bearer token"), "{log}");
    let actor = Proc::spawn(
        ns.exec(&ns.b, &bin("actor"))
            .args([
                "--id",
                "0",
                "--learner",
                "10.77.0.1:50062",
                "--replay-grpc",
                "10.77.0.1:50061",
            ])
            .arg("--tls-ca")
            .arg(&ca)
            .args(["--token", token]),
    );
    let (st, log) = learner.wait(Duration::from_secs(300));
    assert!(st.success(), "learner: {log}");
    let (st, log) = actor.wait(Duration::from_secs(30));
    assert!(st.success(), "actor: {log}");
    assert_eq!(c.stages().len(), 2);
    replay.signal(libc::SIGTERM);
    let (st, log) = replay.wait(Duration::from_secs(20));
    assert!(st.success(), "{log}");
    // The only actor pushed over gRPC from the other namespace: everything inserted came that way.
    let inserted = stopped_count(&log, "inserted");
    assert!(
        inserted >= 2_000,
        "only {inserted} transitions arrived over gRPC: {log}"
    );
    assert_eq!(lost_in(&log), 0, "{log}");
    drop(ns);
    assert_no_leftovers(&before);
    std::fs::remove_dir_all(&c.dir).unwrap();
}

/// One row of the fault matrix: what the replay service received and kept, and what the final
/// stage holds against what was due.
struct FaultRow {
    fault: &'static str,
    received: u64,
    inserted: u64,
    lost: u64,
    duplicates: u64,
    updates_due: u64,
    updates: u64,
    shortfall: u64,
    /// Transitions the final actors sent again to a restarted replay service.
    resent: u64,
    /// What `learner_restarts` restarts can cost at most ([`shortfall_bound`]).
    shortfall_bound: u64,
}

/// The processes of one fault row.
struct Live {
    replay: Proc,
    learner: Proc,
    actors: Vec<Proc>,
    /// Extra actor arguments (the gRPC transport, when the row uses it).
    extra: Vec<String>,
    learner_restarts: u64,
}

/// Run a 3,000-frame job with two actors (over gRPC with `grpc`) and a replay service that
/// snapshots every 500 inserts, apply `fault` once 600 frames are in, let the run finish, and
/// report the row.
fn fault_row(fault: &'static str, grpc: bool, apply: impl FnOnce(&mut Cluster, &mut Live)) -> FaultRow {
    let mut c = Cluster::new(&format!("fault-{}", fault.replace(' ', "-")), 3000);
    let replay = c.replay(&strs(&c.snapshot_args(false)));
    let learner = c.learner(&[]);
    let extra: Vec<String> = if grpc {
        vec!["--replay-grpc".into(), c.replay_addr.clone()]
    } else {
        Vec::new()
    };
    let actors: Vec<Proc> = (0..2).map(|i| c.actor(i, &strs(&extra))).collect();
    let mut live = Live {
        replay,
        learner,
        actors,
        extra,
        learner_restarts: 0,
    };
    c.wait_frames(600, Duration::from_secs(120));
    apply(&mut c, &mut live);
    let (st, log) = live.learner.wait(Duration::from_secs(300));
    assert!(st.success(), "{fault}: learner: {log}");
    let mut resent = 0;
    for a in live.actors {
        let (st, log) = a.wait(Duration::from_secs(60));
        assert!(st.success(), "{fault}: actor: {log}");
        resent += summary(&log)["resent"].as_u64().unwrap();
    }
    let s = c.stats();
    let m = algo::stage::Stage::load_meta(c.stages().last().unwrap()).unwrap();
    let log = stop_replay(live.replay);
    let row = FaultRow {
        fault,
        received: s.received_ipc + s.received_grpc,
        inserted: s.inserted,
        lost: lost_in(&log),
        duplicates: s.duplicates,
        updates_due: algo::config::updates_due(&m.run, m.frames),
        updates: m.updates,
        shortfall: m.update_shortfall,
        resent,
        shortfall_bound: shortfall_bound(&m.run, live.learner_restarts),
    };
    std::fs::remove_dir_all(&c.dir).unwrap();
    row
}

// Each kill reaps the process before its successor starts: its ports, sockets and shared memory
// are gone by then, so no fixed sleep is needed.
fn kill_and_restart_actor(c: &mut Cluster, l: &mut Live) {
    l.actors[1].signal(libc::SIGKILL);
    l.actors[1].reap(Duration::from_secs(10));
    l.actors[1] = c.actor(1, &strs(&l.extra));
}

fn kill_and_restart_learner(c: &mut Cluster, l: &mut Live) {
    l.learner.signal(libc::SIGKILL);
    l.learner.reap(Duration::from_secs(10));
    l.learner = c.learner(&[]);
    l.learner_restarts += 1;
}

/// SIGKILL the replay service once a snapshot exists and restart it, restored, on the same
/// address: it holds at least the snapshot's 500 records before any actor resends.
fn kill_and_restore_replay(c: &mut Cluster, l: &mut Live) {
    wait_file(&c.snapshot(), Duration::from_secs(30));
    l.replay.signal(libc::SIGKILL);
    l.replay.reap(Duration::from_secs(10));
    l.replay = c.replay(&strs(&c.snapshot_args(true)));
    let restored = c.stats();
    assert!(restored.size >= 500, "{restored:?}");
}

fn wait_first_stage(c: &Cluster) {
    let t0 = Instant::now();
    while c.stages().is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no stage written");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The fault matrix: each fault on its own run, one table. Targets: nothing lost from live actors,
/// no duplicate inserted (retries are counted, never stored twice), and the final stage's updates
/// equal to what was due or the shortfall recorded in its meta.json.
#[test]
fn fault_matrix() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let rows = vec![
        fault_row("none", false, |_, _| {}),
        fault_row("iceoryx2 actor killed", false, kill_and_restart_actor),
        fault_row("grpc actor killed", true, kill_and_restart_actor),
        fault_row("learner killed before stage 1", false, kill_and_restart_learner),
        fault_row("learner killed after stage 1", false, |c, l| {
            wait_first_stage(c);
            kill_and_restart_learner(c, l)
        }),
        fault_row("replay killed, restored", false, kill_and_restore_replay),
        fault_row("replay killed, grpc actors", true, kill_and_restore_replay),
        fault_row("actor and learner killed", false, |c, l| {
            wait_first_stage(c);
            l.actors[1].signal(libc::SIGKILL);
            l.actors[1].reap(Duration::from_secs(10));
            kill_and_restart_learner(c, l);
            l.actors[1] = c.actor(1, &strs(&l.extra));
        }),
        fault_row("replay and learner killed", false, |c, l| {
            l.learner.signal(libc::SIGKILL);
            l.learner.reap(Duration::from_secs(10));
            kill_and_restore_replay(c, l);
            l.learner = c.learner(&[]);
            l.learner_restarts += 1;
        }),
        fault_row("actor stopped 3 s", false, |_, l| {
            l.actors[1].signal(libc::SIGSTOP);
            std::thread::sleep(Duration::from_secs(3));
            l.actors[1].signal(libc::SIGCONT);
        }),
    ];
    let mut table =
        "fault                          received  inserted  lost  dups  resent  updates due / done / shortfall (bound)\n".to_string();
    for r in &rows {
        table += &format!(
            "{:<30} {:>8} {:>9} {:>5} {:>5} {:>7}  {} / {} / {} ({})\n",
            r.fault,
            r.received,
            r.inserted,
            r.lost,
            r.duplicates,
            r.resent,
            r.updates_due,
            r.updates,
            r.shortfall,
            r.shortfall_bound
        );
    }
    println!("{table}");
    for r in &rows {
        assert_eq!(r.lost, 0, "{}\n{table}", r.fault);
        assert!(r.inserted + r.duplicates <= r.received, "{}\n{table}", r.fault);
        assert_eq!(r.updates + r.shortfall, r.updates_due, "{}\n{table}", r.fault);
        assert!(r.shortfall <= r.shortfall_bound, "{}\n{table}", r.fault);
        assert!(r.inserted >= 3000, "{}\n{table}", r.fault);
    }
    for r in &rows[..3] {
        assert_eq!((r.duplicates, r.shortfall), (0, 0), "{}\n{table}", r.fault);
    }
    assert_no_leftovers(&before);
}

/// `GET /metrics` as a plain HTTP/1.1 client: (status code, body).
fn scrape(addr: &str, token: Option<&str>) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    let auth = token
        .map(|t| format!("authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    write!(s, "GET /metrics HTTP/1.1\r\nhost: x\r\n{auth}connection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    (out[9..12].parse().unwrap(), out)
}

/// The value of an unlabelled sample `name` in a scrape.
fn sample(body: &str, name: &str) -> Option<f64> {
    body.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

/// Sum of every labelled sample of `name` (e.g. rejected by every reason).
/// The value of the series `key` (a name with its labels, as the exposition writes it), or 0.
fn metric(body: &str, key: &str) -> f64 {
    body.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse::<f64>().ok())
        .unwrap_or(0.0)
}

fn sum_labelled(body: &str, name: &str) -> f64 {
    body.lines()
        .filter(|l| l.starts_with(&format!("{name}{{")))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

fn metrics_addr(p: &Proc, who: &str) -> String {
    let line = p.wait_line(&format!("{who} metrics on http://"), Duration::from_secs(30));
    line.split("http://")
        .nth(1)
        .unwrap()
        .trim_end_matches("/metrics")
        .to_string()
}

#[test]
fn metrics_endpoints_serve_the_documented_names_and_guard_their_address() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let mut c = Cluster::new("metrics", 4000);
    let replay = c.replay(&["--metrics", "127.0.0.1:0"]);
    let raddr = metrics_addr(&replay, "replay");
    let learner = c.learner(&["--metrics", "127.0.0.1:0"]);
    let laddr = metrics_addr(&learner, "learner");
    assert!(
        raddr.starts_with("127.0.0.1:") && laddr.starts_with("127.0.0.1:"),
        "{raddr} {laddr}"
    );
    let actor = c.actor(0, &[]);
    // Mid-run: wait until the learner has trained, then scrape both.
    let t0 = Instant::now();
    let (r1, l1) = loop {
        let (rc, r) = scrape(&raddr, None);
        let (lc, l) = scrape(&laddr, None);
        assert_eq!((rc, lc), (200, 200), "{r}\n{l}");
        if sample(&l, "ubrl_learner_updates_total").unwrap_or(0.0) > 0.0 || t0.elapsed() > Duration::from_secs(120) {
            break (r, l);
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    for name in [
        "ubrl_replay_received_total{transport=\"ipc\"}",
        "ubrl_replay_inserted_total",
        "ubrl_replay_rejected_total{reason=\"non_finite\"}",
        "ubrl_replay_lost_total",
        "ubrl_replay_duplicates_total",
        "ubrl_replay_sampled_total",
        "ubrl_replay_buffer_size",
        "ubrl_replay_actor_next_seq{actor=\"0\"}",
        "ubrl_replay_actor_last_message_age_seconds{actor=\"0\"}",
        "ubrl_replay_refused_total{code=\"unauthenticated\"}",
        "ubrl_replay_limiter_insert_holds_total",
        "ubrl_replay_limiter_sample_waits_total",
        "ubrl_replay_sample_seconds_bucket",
    ] {
        assert!(r1.contains(name), "replay metrics lack {name}:\n{r1}");
    }
    for name in [
        "ubrl_learner_updates_total",
        "ubrl_learner_version",
        "ubrl_learner_frames",
        "ubrl_learner_stages_written_total",
        "ubrl_learner_subscribers 1",
        "ubrl_learner_actors",
        "ubrl_learner_update_seconds_bucket",
        "ubrl_learner_batch_wait_seconds_bucket",
        "ubrl_learner_batch_rows_total",
        "ubrl_learner_next_rows_total{network=\"target\"}",
        "ubrl_learner_next_rows_total{network=\"online\"}",
        "ubrl_learner_publish_seconds_bucket",
    ] {
        assert!(l1.contains(name), "learner metrics lack {name}:\n{l1}");
    }
    // Every subscriber is sent the whole online ensemble and count table each time.
    let part = |p: &str| metric(&l1, &format!("ubrl_learner_weights_bytes{{part=\"{p}\"}}"));
    assert!(part("ensemble") > 10_000.0 && part("counts") > 0.0, "{l1}");
    // Each network runs on at most the batch's next states, the online one on at most the target's.
    let rows = |label: &str| metric(&l1, &format!("ubrl_learner_next_rows_total{{network=\"{label}\"}}"));
    let batch_rows = metric(&l1, "ubrl_learner_batch_rows_total");
    assert!(
        batch_rows > 0.0 && rows("online") <= rows("target") && rows("target") <= batch_rows,
        "{l1}"
    );
    // Garbage through shared memory: the rejected counter moves, the service keeps running.
    let rejected0 = sum_labelled(&r1, "ubrl_replay_rejected_total");
    let st = Command::new(bin("replay"))
        .args(["synth", "--actor-id", "777", "--count", "16", "--garbage-every", "2"])
        .args(["--ipc-service", &c.service])
        .status()
        .unwrap();
    assert!(st.success());
    let t0 = Instant::now();
    let r2 = loop {
        let (_, r) = scrape(&raddr, None);
        if sum_labelled(&r, "ubrl_replay_rejected_total") >= rejected0 + 8.0 || t0.elapsed() > Duration::from_secs(20) {
            break r;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        sum_labelled(&r2, "ubrl_replay_rejected_total") >= rejected0 + 8.0,
        "{r2}"
    );
    assert!(sample(&r2, "ubrl_replay_inserted_total") > sample(&r1, "ubrl_replay_inserted_total"));
    let (st, log) = learner.wait(Duration::from_secs(300));
    assert!(st.success(), "{log}");
    let _ = actor.wait(Duration::from_secs(60));
    replay.signal(libc::SIGTERM);
    let _ = replay.wait(Duration::from_secs(30));

    // Not loopback: refused without a token; with one, every scrape must carry it.
    let runs = c.dir.join("refused").display().to_string();
    for (who, args) in [
        (
            "replay",
            vec!["serve", "--metrics", "0.0.0.0:0", "--grpc-addr", "127.0.0.1:0"],
        ),
        (
            "learner",
            vec![
                "serve",
                "--run",
                "x",
                "--runs-dir",
                &runs,
                "--metrics",
                "0.0.0.0:0",
                "--listen",
                "127.0.0.1:0",
            ],
        ),
    ] {
        let out = Command::new(bin(who))
            .args(&args)
            .env_remove("UBRL_TOKEN")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("token"), "{who}: {err}");
    }
    let svc = format!("{}-token", c.service);
    let guarded = Proc::spawn(
        Command::new(bin("replay"))
            .args([
                "serve",
                "--grpc-addr",
                "127.0.0.1:0",
                "--metrics",
                "0.0.0.0:0",
                "--ipc-service",
                &svc,
                // Plain HTTP on a non-loopback address: allowed only when asked for.
                "--insecure",
            ])
            .env("UBRL_TOKEN", "sesame"),
    );
    let port = metrics_addr(&guarded, "replay").rsplit(':').next().unwrap().to_string();
    let at = format!("127.0.0.1:{port}");
    assert_eq!(scrape(&at, None).0, 401);
    assert_eq!(scrape(&at, Some("wrong")).0, 401);
    let (code, body) = scrape(&at, Some("sesame"));
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("ubrl_metrics_refused_total 2"), "{body}");
    guarded.signal(libc::SIGTERM);
    let (st, log) = guarded.wait(Duration::from_secs(30));
    assert!(st.success(), "{log}");
    assert!(!log.contains("sesame"), "the token must not appear in the log:\n{log}");
    std::fs::remove_dir_all(&c.dir).unwrap();
    assert_no_leftovers(&before);
}
