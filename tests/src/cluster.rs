//! One distributed run as real processes on loopback: a `replay serve`, a `learner serve` and
//! `actor`s, each started (and restarted on the same address) by the tests and the chaos run.

use crate::{bin, tmp, Proc};
use proto::replay::{StatsReply, StatsRequest};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// A small, fast run: narrow network, `frames` budget, a stage every 1,000 frames.
pub fn small_run(frames: u64) -> String {
    format!("frames = {frames}\nstage_every = 1000\nlearning_starts = 300\ncapacity = 50000\nbatch_size = 32\nhidden = 32\n")
}

/// The folder, configs, iceoryx2 service and addresses of one run.
pub struct Cluster {
    pub dir: PathBuf,
    pub service: String,
    pub run_cfg: PathBuf,
    pub replay_cfg: PathBuf,
    /// Set by the first start of each service; restarts reuse it.
    pub replay_addr: String,
    pub learner_addr: String,
}

impl Cluster {
    /// A run of [`small_run`]`(frames)` in a fresh temporary folder.
    pub fn new(tag: &str, frames: u64) -> Cluster {
        Cluster::with_run(tag, &small_run(frames))
    }

    /// A run with `run_toml` as its run config; the replay's config is derived from it.
    pub fn with_run(tag: &str, run_toml: &str) -> Cluster {
        Cluster::with_run_in(tmp(tag), tag, run_toml)
    }

    /// [`Cluster::with_run`] with every file of the run under `dir` (a small filesystem, say).
    pub fn with_run_in(dir: PathBuf, tag: &str, run_toml: &str) -> Cluster {
        std::fs::create_dir_all(&dir).unwrap();
        let run_cfg = dir.join("run.toml");
        std::fs::write(&run_cfg, run_toml).unwrap();
        let out = Command::new(bin("learner"))
            .args(["replay-config", "--run", "r", "--runs-dir"])
            .arg(dir.join("runs"))
            .arg("--config")
            .arg(&run_cfg)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let replay_cfg = dir.join("replay.toml");
        std::fs::write(&replay_cfg, &out.stdout).unwrap();
        Cluster {
            service: format!("ubrl/test/{}/{tag}", std::process::id()),
            dir,
            run_cfg,
            replay_cfg,
            replay_addr: String::new(),
            learner_addr: String::new(),
        }
    }

    fn addr_or_any(a: &str) -> String {
        if a.is_empty() {
            "127.0.0.1:0".to_string()
        } else {
            a.to_string()
        }
    }

    /// Start `replay serve` (on its earlier address, if any) and wait until it is ready.
    pub fn replay(&mut self, extra: &[&str]) -> Proc {
        let addr = Self::addr_or_any(&self.replay_addr);
        let p = Proc::spawn(
            Command::new(bin("replay"))
                .args([
                    "serve",
                    "--grpc-addr",
                    &addr,
                    "--ipc-service",
                    &self.service,
                    "--config",
                ])
                .arg(&self.replay_cfg)
                .args(extra),
        );
        let line = p.wait_line("replay ready: grpc ", Duration::from_secs(30));
        self.replay_addr = line
            .split("grpc ")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .unwrap()
            .to_string();
        p
    }

    /// [`Cluster::learner`], or `None` when it found the run already finished (its last stage
    /// at the budget) and exited.
    pub fn learner_unless_finished(&mut self, extra: &[&str]) -> Option<Proc> {
        let mut p = self.spawn_learner(extra);
        let t0 = Instant::now();
        loop {
            let found = |pat: &str| p.log.lock().unwrap().iter().find(|l| l.contains(pat)).cloned();
            if let Some(line) = found("learner listening on ") {
                self.learner_addr = line.rsplit(' ').next().unwrap().to_string();
                return Some(p);
            }
            if found("is finished").is_some() {
                let (st, log) = p.reap(Duration::from_secs(30));
                assert!(st.success(), "{log}");
                return None;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "learner did not start:\n{}",
                p.tail(30)
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Start `learner serve` (on its earlier address, if any) and wait until it listens.
    pub fn learner(&mut self, extra: &[&str]) -> Proc {
        let p = self.spawn_learner(extra);
        let line = p.wait_line("learner listening on ", Duration::from_secs(30));
        self.learner_addr = line.rsplit(' ').next().unwrap().to_string();
        p
    }

    fn spawn_learner(&self, extra: &[&str]) -> Proc {
        let listen = Self::addr_or_any(&self.learner_addr);
        Proc::spawn(
            Command::new(bin("learner"))
                .args(["serve", "--run", "r", "--runs-dir"])
                .arg(self.dir.join("runs"))
                .arg("--config")
                .arg(&self.run_cfg)
                .args([
                    "--replay",
                    &self.replay_addr,
                    "--listen",
                    &listen,
                    "--publish-every-ms",
                    "200",
                ])
                .args(extra),
        )
    }

    /// Start actor `id` against the learner (pushing over iceoryx2 unless `extra` says gRPC).
    pub fn actor(&self, id: u32, extra: &[&str]) -> Proc {
        Proc::spawn(
            Command::new(bin("actor"))
                .args([
                    "--id",
                    &id.to_string(),
                    "--learner",
                    &self.learner_addr,
                    "--ipc-service",
                    &self.service,
                ])
                .args(extra),
        )
    }

    /// The run folder the learner writes its stages under.
    pub fn run_dir(&self) -> PathBuf {
        self.dir.join("runs/r")
    }

    pub fn stages(&self) -> Vec<PathBuf> {
        algo::stage::stage_dirs(&self.run_dir())
    }

    /// The replay service's `Stats`, or why not (it may be down or restarting).
    pub fn try_stats(&self) -> Result<StatsReply, String> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let call = async {
                let mut c = replay::client::connect(&self.replay_addr, None)
                    .await
                    .map_err(|e| e.to_string())?;
                c.stats(StatsRequest {}).await.map_err(|e| e.to_string())
            };
            match tokio::time::timeout(Duration::from_secs(5), call).await {
                Ok(r) => r.map(|r| r.into_inner()),
                Err(_) => Err("no Stats answer within 5 s".into()),
            }
        })
    }

    pub fn stats(&self) -> StatsReply {
        self.try_stats().unwrap()
    }

    /// Wait until the service has inserted `n` transitions; returns the count.
    pub fn wait_frames(&self, n: u64, limit: Duration) -> u64 {
        let t0 = Instant::now();
        loop {
            let s = self.stats().inserted;
            if s >= n {
                return s;
            }
            assert!(t0.elapsed() < limit, "only {s} of {n} frames within {limit:?}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// `--snapshot FILE --snapshot-every 500`, plus `--restore` for a restart.
    pub fn snapshot_args(&self, restore: bool) -> Vec<String> {
        let mut a = vec![
            "--snapshot".into(),
            self.snapshot().display().to_string(),
            "--snapshot-every".into(),
            "500".into(),
        ];
        if restore {
            a.push("--restore".into());
        }
        a
    }

    pub fn snapshot(&self) -> PathBuf {
        self.dir.join("replay.snap")
    }
}

/// The most updates a run's final stage can lack after `learner_restarts` restarts of its learner:
/// each restart forgoes the batches its predecessor drew after the last stage, at most one stage
/// interval of updates plus the batches in flight (the one training, the prefetched one, and the
/// replay limiter's tolerance). A learner that trained nothing after a restart exceeds it.
pub fn shortfall_bound(run: &algo::config::RunConfig, learner_restarts: u64) -> u64 {
    let window = (run.stage_every as f64 * run.replay_ratio).ceil() as u64;
    learner_restarts * (window + IN_FLIGHT_BATCHES)
}

const IN_FLIGHT_BATCHES: u64 = 4;

/// `&[String]` as `&[&str]` for argument lists.
pub fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// SIGTERM the replay service and return its log (it must exit cleanly).
pub fn stop_replay(p: Proc) -> String {
    p.signal(libc::SIGTERM);
    let (st, log) = p.wait(Duration::from_secs(20));
    assert!(st.success(), "replay exit {st:?}: {log}");
    log
}

pub fn lost_in(log: &str) -> u64 {
    stopped_count(log, "lost")
}

/// A count from the replay's final line ("replay stopped: S stored, I inserted, X sampled, L lost, ...").
pub fn stopped_count(log: &str, what: &str) -> u64 {
    let l = log
        .lines()
        .find(|l| l.contains("replay stopped"))
        .expect("replay's final line");
    let suffix = format!(" {what}");
    l.split(", ")
        .map(|p| p.rsplit(": ").next().unwrap_or(p))
        .find(|p| p.ends_with(&suffix))
        .and_then(|p| p.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no `{what}` count in {l:?}"))
}

/// Wait until `p` is a file (a snapshot, a stage's meta) or panic after `limit`.
pub fn wait_file(p: &Path, limit: Duration) {
    let t0 = Instant::now();
    while !p.is_file() {
        assert!(t0.elapsed() < limit, "{} not written within {limit:?}", p.display());
        std::thread::sleep(Duration::from_millis(50));
    }
}
