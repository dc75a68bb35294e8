//! The container image and Docker Compose, with real containers on the Docker Engine: the image
//! builds `FROM scratch` from this test run's binaries and runs every binary without a shell; the
//! compose project trains across containers over TLS (local actors on shared memory, a remote actor
//! on another network over gRPC) while the remote actor's container is killed and restarted, cut
//! off its network for 10 s, and the learner's container is killed and restarted; then `eval`
//! writes the report. Nothing lost from live actors, nothing stored twice, the update shortfall
//! recorded, and every container, network and volume gone afterwards. Skipped, with the reason
//! printed, only where no Docker daemon answers.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};
use ubrl_tests::{bin, tiny_run_config, tmp};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"))
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn ok(cmd: &mut Command) -> String {
    let o = run(cmd);
    assert!(o.status.success(), "{cmd:?} failed:\n{}", text(&o));
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

/// Why container tests cannot run here, if they cannot.
fn no_docker() -> Option<String> {
    match Command::new("docker")
        .args(["version", "-f", "{{.Server.Version}}"])
        .output()
    {
        Err(e) => Some(format!("no docker client ({e})")),
        Ok(o) if !o.status.success() => Some(format!("no Docker daemon answers: {}", text(&o).trim())),
        Ok(_) => None,
    }
}

/// `docker compose` (v2) or `docker-compose` (v1), whichever is here.
fn compose_cmd() -> Vec<String> {
    let v2 = Command::new("docker").args(["compose", "version"]).output();
    if v2.is_ok_and(|o| o.status.success()) {
        vec!["docker".into(), "compose".into()]
    } else {
        vec!["docker-compose".into()]
    }
}

/// An image built from this test run's binaries; removed on drop.
struct Image(String);

impl Image {
    fn build(tag: &str) -> Image {
        let bins = bin("learner").parent().unwrap().to_path_buf();
        let ctx = tmp(&format!("image-{tag}"));
        ok(Command::new("bash")
            .arg(root().join("deploy/container/assemble.sh"))
            .arg(&bins)
            .arg(&ctx));
        let name = format!("ubrl-test-{}-{tag}:latest", std::process::id());
        ok(Command::new("docker")
            .args(["build", "-q", "-t", &name, "-f"])
            .arg(ctx.join("Containerfile"))
            .arg(&ctx));
        let _ = std::fs::remove_dir_all(&ctx);
        Image(name)
    }
}

impl Drop for Image {
    fn drop(&mut self) {
        let _ = Command::new("docker").args(["rmi", "-f", &self.0]).output();
    }
}

#[test]
fn the_image_is_from_scratch_and_runs_every_binary() {
    if let Some(why) = no_docker() {
        cli::skip_test("the_image_is_from_scratch_and_runs_every_binary", &why);
        return;
    }
    let image = Image::build("scratch");
    let entry = ok(Command::new("docker").args(["image", "inspect", "-f", "{{json .Config.Entrypoint}}", &image.0]));
    assert_eq!(entry, r#"["/bin/learner"]"#);
    for b in ["replay", "learner", "actor", "eval"] {
        let v = ok(Command::new("docker")
            .args(["run", "--rm", "--network", "none", "--entrypoint"])
            .arg(format!("/bin/{b}"))
            .args([&image.0, "--version"]));
        assert!(v.starts_with(b), "{b}: {v}");
    }
    // No shell, nothing else: only what assemble.sh put there.
    let sh = run(Command::new("docker").args([
        "run",
        "--rm",
        "--network",
        "none",
        "--entrypoint",
        "/bin/sh",
        &image.0,
        "-c",
        "true",
    ]));
    assert!(!sh.status.success(), "the image has a shell");
    // The case library evaluates inside (the scenario configs and the font are in the image).
    let out = ok(Command::new("docker")
        .args([
            "run",
            "--rm",
            "--network",
            "none",
            "--entrypoint",
            "/bin/eval",
            &image.0,
        ])
        .args([
            "--config",
            "/etc/ubrl/scenario-cases.toml",
            "baseline",
            "--episodes",
            "4",
            "--threads",
            "1",
        ]));
    assert!(out.contains("success"), "{out}");
}

/// A compose project on deploy/compose.yaml; `down -v` on drop.
struct Project {
    name: String,
    env: Vec<(String, String)>,
    dc: Vec<String>,
}

impl Project {
    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(&self.dc[0]);
        c.args(&self.dc[1..])
            .args(["-p", &self.name, "-f"])
            .arg(root().join("deploy/compose.yaml"))
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    }

    fn id(&self, service: &str) -> String {
        ok(&mut self.cmd(&["ps", "-q", service]))
    }

    fn state(&self, id: &str) -> (String, i64) {
        let s = ok(Command::new("docker").args(["inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", id]));
        let (st, code) = s.split_once(' ').unwrap();
        (st.to_string(), code.parse().unwrap())
    }

    /// Wait for a container to exit; its exit code.
    fn wait_exit(&self, id: &str, limit: Duration) -> i64 {
        let t0 = Instant::now();
        loop {
            let (st, code) = self.state(id);
            if st == "exited" {
                return code;
            }
            if t0.elapsed() > limit {
                panic!("{id} still {st} after {limit:?}:\n{}\n{}", logs(id), self.all_logs());
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// The replay service's Stats, asked from inside its container (the token and CA are there).
    fn stats(&self) -> serde_json::Value {
        let out = ok(Command::new("docker").args([
            "exec",
            &self.id("replay"),
            "/bin/replay",
            "stats",
            "--addr",
            "localhost:50051",
        ]));
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"))
    }

    /// Every service's last log lines (what a failure report needs).
    fn all_logs(&self) -> String {
        let mut out = String::new();
        for s in ["replay", "learner", "actor-0", "actor-1", "remote-actor-0"] {
            let id = self.id(s);
            // Repeated retry warnings say nothing new: keep the other lines.
            let all = text(&run(Command::new("docker").args(["logs", &id])));
            let mut kept: Vec<&str> = all.lines().filter(|l| !l.contains("push failed")).collect();
            let skipped = all.lines().count() - kept.len();
            kept.drain(..kept.len().saturating_sub(30));
            out += &format!(
                "--- {s} ({:?}, {skipped} retry warnings left out):\n{}\n",
                self.state(&id),
                kept.join("\n")
            );
        }
        out
    }

    fn network(&self, which: &str) -> String {
        let prefix = format!("{}_{which}", self.name);
        let nets = ok(Command::new("docker").args(["network", "ls", "--format", "{{.Name}}"]));
        nets.lines()
            .find(|n| *n == prefix || *n == format!("{}-{which}", self.name))
            .unwrap_or_else(|| panic!("no network {prefix} in {nets}"))
            .to_string()
    }

    fn leftovers(&self) -> String {
        let label = format!("label=com.docker.compose.project={}", self.name);
        let c = ok(Command::new("docker").args(["ps", "-aq", "--filter", &label]));
        let n = ok(Command::new("docker").args(["network", "ls", "-q", "--filter", &label]));
        let v = ok(Command::new("docker").args(["volume", "ls", "-q", "--filter", &label]));
        format!("{c}{n}{v}")
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        let _ = self.cmd(&["down", "-v", "--remove-orphans", "-t", "5"]).output();
    }
}

fn logs(id: &str) -> String {
    let o = run(Command::new("docker").args(["logs", "--tail", "40", id]));
    text(&o)
}

/// One row of the container fault table.
struct Row {
    fault: &'static str,
    received: u64,
    grpc: u64,
    inserted: u64,
    lost: u64,
    duplicates: u64,
    due: u64,
    done: u64,
    shortfall: u64,
    trained_s: f64,
}

/// What a fault does to a running project once 600 transitions are in.
type Fault = fn(&Project);

fn kill_and_start(p: &Project, service: &str) {
    let id = p.id(service);
    let kill = run(Command::new("docker").args(["kill", &id]));
    assert!(
        kill.status.success(),
        "docker kill {service}: {}\n{}",
        text(&kill),
        p.all_logs()
    );
    ok(Command::new("docker").args(["start", &id]));
}

fn cut_remote_actor(p: &Project) {
    let (net, remote) = (p.network("remote"), p.id("remote-actor-0"));
    ok(Command::new("docker").args(["network", "disconnect", &net, &remote]));
    std::thread::sleep(Duration::from_secs(10));
    ok(Command::new("docker").args(["network", "connect", &net, &remote]));
}

/// Decisions each row trains for: long enough that a fault applied at 600 lands mid-run on a fast
/// machine (6,000 took about 10 s here, and a loaded `docker exec` poll could arrive after the end).
const FRAMES: u64 = 18_000;

/// A fresh compose project on a `FRAMES`-decision run (three stages): `fault` once 600
/// transitions are in, then the run to its end; with `evaluate`, `up eval` afterwards as a user
/// would (the finished learner exits 0 at once, then eval writes the report).
fn fault_row(image: &Image, tag: &str, fault: &'static str, apply: Fault, evaluate: bool) -> Row {
    let dir = tmp(&format!("compose-{tag}"));
    let secrets = dir.join("secrets");
    ok(Command::new("bash")
        .arg(root().join("deploy/tls/make-certs.sh"))
        .arg(&secrets));
    let run_cfg = tiny_run_config(&dir);
    let runs = dir.join("runs");
    std::fs::create_dir_all(&runs).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let p = Project {
        name: format!("ubrltest{}{tag}", std::process::id()),
        env: vec![
            ("UBRL_IMAGE".into(), image.0.clone()),
            ("UBRL_RUN".into(), "c".into()),
            ("UBRL_FRAMES".into(), FRAMES.to_string()),
            ("UBRL_STAGE_EVERY".into(), (FRAMES / 3).to_string()),
            ("UBRL_EVAL_EPISODES".into(), "40".into()),
            ("UBRL_RUN_CONFIG".into(), s(&run_cfg)),
            ("UBRL_RUNS".into(), s(&runs)),
            ("UBRL_SECRETS".into(), s(&secrets)),
        ],
        dc: compose_cmd(),
    };
    let t0 = Instant::now();
    ok(&mut p.cmd(&[
        "up",
        "-d",
        "--no-color",
        "replay",
        "learner",
        "actor-0",
        "actor-1",
        "remote-actor-0",
    ]));
    let t = Instant::now();
    loop {
        let got = p.stats()["inserted"].as_u64().unwrap();
        if got >= 600 {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(180),
            "{fault}: only {got} inserted:\n{}",
            logs(&p.id("learner"))
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    apply(&p);
    let learner = p.id("learner");
    assert_eq!(
        p.wait_exit(&learner, Duration::from_secs(400)),
        0,
        "{fault}: learner:\n{}",
        logs(&learner)
    );
    for a in ["actor-0", "actor-1", "remote-actor-0"] {
        let id = p.id(a);
        assert_eq!(
            p.wait_exit(&id, Duration::from_secs(120)),
            0,
            "{fault}: {a}:\n{}",
            logs(&id)
        );
    }
    let trained_s = t0.elapsed().as_secs_f64();
    let stats = p.stats();
    let run_dir = runs.join("c");
    if evaluate {
        let up = run(&mut p.cmd(&["up", "--no-color", "eval"]));
        assert!(up.status.success(), "{}", text(&up));
        let eval = p.id("eval");
        assert_eq!(
            p.wait_exit(&eval, Duration::from_secs(600)),
            0,
            "eval:\n{}",
            logs(&eval)
        );
        assert!(logs(&learner).contains("is finished"), "{}", logs(&learner));
        let report = std::fs::read_to_string(run_dir.join("REPORT.md")).unwrap();
        assert!(report.contains("## The paper's claims"), "{report}");
        assert!(run_dir.join("stages.json").is_file());
    }
    let replay = p.id("replay");
    ok(Command::new("docker").args(["stop", "-t", "60", &replay]));
    let replay_log = logs(&replay);
    let lost = replay_log
        .lines()
        .find(|l| l.contains("replay stopped"))
        .and_then(|l| l.split(", ").find(|w| w.ends_with(" lost")))
        .and_then(|w| w.trim_end_matches(" lost").parse::<u64>().ok())
        .unwrap_or_else(|| panic!("{fault}: no stop line:\n{replay_log}"));
    let stages = algo::stage::stage_dirs(&run_dir);
    assert_eq!(stages.len(), 3, "{fault}: three stages, the last at {FRAMES} frames");
    let m = algo::stage::Stage::load_meta(stages.last().unwrap()).unwrap();
    let n = |k: &str| stats[k].as_u64().unwrap();
    let row = Row {
        fault,
        received: n("received_ipc") + n("received_grpc"),
        grpc: n("received_grpc"),
        inserted: n("inserted"),
        lost,
        duplicates: n("duplicates"),
        due: algo::config::updates_due(&m.run, m.frames),
        done: m.updates,
        shortfall: m.update_shortfall,
        trained_s,
    };
    let name = p.name.clone();
    drop(p);
    let probe = Project {
        name,
        env: vec![],
        dc: compose_cmd(),
    };
    assert_eq!(
        probe.leftovers(),
        "",
        "{fault}: containers, networks or volumes left behind"
    );
    std::mem::forget(probe);
    // The containers ran as root: their files are removable by this (root) test.
    let _ = std::fs::remove_dir_all(&dir);
    row
}

#[test]
fn compose_trains_across_containers_through_kills_and_a_network_cut() {
    if let Some(why) = no_docker() {
        cli::skip_test("compose_trains_across_containers_through_kills_and_a_network_cut", &why);
        return;
    }
    let image = Image::build("compose");
    let rows = [
        fault_row(
            &image,
            "a",
            "remote actor's container killed, restarted",
            |p| kill_and_start(p, "remote-actor-0"),
            true,
        ),
        fault_row(
            &image,
            "l",
            "learner's container killed, restarted",
            |p| kill_and_start(p, "learner"),
            false,
        ),
        fault_row(
            &image,
            "n",
            "remote actor cut off its network 10 s",
            cut_remote_actor,
            false,
        ),
    ];
    let mut table = "fault                                        received (gRPC)  inserted  lost  dups  updates due / done / shortfall  trained\n".to_string();
    for r in &rows {
        table += &format!(
            "{:<44} {:>8} ({:>4}) {:>9} {:>5} {:>5}  {} / {} / {}  {:.0} s\n",
            r.fault, r.received, r.grpc, r.inserted, r.lost, r.duplicates, r.due, r.done, r.shortfall, r.trained_s
        );
    }
    println!("{table}");
    for r in &rows {
        assert_eq!(r.lost, 0, "{}\n{table}", r.fault);
        assert!(r.grpc > 0, "the remote actor delivered nothing\n{table}");
        assert!(
            r.inserted + r.duplicates <= r.received && r.inserted >= FRAMES,
            "{}\n{table}",
            r.fault
        );
        assert_eq!(r.done + r.shortfall, r.due, "{}\n{table}", r.fault);
    }
    // Only a killed learner costs updates (those since its last stage); actors' faults cost none.
    for r in [&rows[0], &rows[2]] {
        assert_eq!((r.duplicates, r.shortfall), (0, 0), "{}\n{table}", r.fault);
    }
}
