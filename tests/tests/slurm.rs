//! `deploy/slurm/train.sbatch` on a real single-node Slurm (munged, slurmctld and slurmd from
//! Debian's packages, started here by `deploy/slurm/local-cluster.sh`): a tiny run is submitted,
//! preempted with SIGTERM once its first stage exists, requeues itself, resumes from that stage and
//! the replay snapshot, finishes, and writes its report. Skipped, with the reason printed, where
//! Slurm is not installed or this is not root.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use ubrl_tests::{bin, free_port, tiny_run_config, tmp};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Two free consecutive ports (slurmctld, slurmd).
fn free_pair() -> u16 {
    loop {
        let p = free_port();
        if p < 65535 && std::net::TcpListener::bind(("0.0.0.0", p + 1)).is_ok() {
            return p;
        }
    }
}

fn skip_reason() -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("slurmd needs root".into());
    }
    for b in ["munged", "slurmctld", "slurmd", "sbatch", "scontrol"] {
        let found = std::env::var_os("PATH")
            .map(|p| {
                std::env::split_paths(&p)
                    .chain([PathBuf::from("/usr/sbin")])
                    .any(|d| d.join(b).is_file())
            })
            .unwrap_or(false);
        if !found {
            return Some(format!(
                "{b} is not installed (apt-get install slurm-wlm munge; .ci/run does)"
            ));
        }
    }
    None
}

/// The private cluster; stopped on drop.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(root().join("deploy/slurm/local-cluster.sh"))
            .arg("stop")
            .arg(&self.dir)
            .output();
    }
}

impl Cluster {
    fn slurm(&self, prog: &str) -> Command {
        let mut c = Command::new(prog);
        c.env("SLURM_CONF", &self.conf).env(
            "PATH",
            format!("/usr/sbin:/usr/bin:{}", std::env::var("PATH").unwrap_or_default()),
        );
        c
    }

    fn job_state(&self, id: &str) -> String {
        let out = self.slurm("scontrol").args(["show", "job", id]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        text.split_whitespace()
            .find_map(|w| w.strip_prefix("JobState="))
            .unwrap_or("UNKNOWN")
            .to_string()
    }
}

#[test]
fn sbatch_trains_is_requeued_on_sigterm_resumes_and_reports() {
    if let Some(why) = skip_reason() {
        cli::skip_test("sbatch_trains_is_requeued_on_sigterm_resumes_and_reports", &why);
        return;
    }
    let dir = tmp("slurm");
    let cdir = dir.join("cluster");
    let start = Command::new("bash")
        .arg(root().join("deploy/slurm/local-cluster.sh"))
        .arg("start")
        .arg(&cdir)
        .env("UBRL_SLURM_PORT", free_pair().to_string())
        .output()
        .unwrap();
    let c = Cluster {
        conf: cdir.join("slurm.conf"),
        dir: cdir,
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&start.stdout),
        String::from_utf8_lossy(&start.stderr)
    );
    if !start.status.success() {
        // Installed but unable to run here (no munge socket, a sandbox without the privileges).
        println!("SKIPPED: the single-node Slurm did not start: {text}");
        return;
    }
    let run_cfg = tiny_run_config(&dir);
    let runs = dir.join("runs");
    let bins = bin("learner").parent().unwrap().to_path_buf();
    let t0 = Instant::now();
    let out = c
        .slurm("sbatch")
        .args(["--parsable", "--output"])
        .arg(dir.join("job-%j.out"))
        .arg(root().join("deploy/slurm/train.sbatch"))
        .current_dir(root())
        .env("UBRL_BIN_DIR", &bins)
        .env("UBRL_RUNS_DIR", &runs)
        .env("UBRL_RUN", "s")
        .env("UBRL_FRAMES", "3000")
        .env("UBRL_STAGE_EVERY", "1000")
        .env("UBRL_LOCAL_ACTORS", "1")
        .env("UBRL_EVAL_EPISODES", "30")
        .env("UBRL_RUN_CONFIG", &run_cfg)
        .env("UBRL_REPLAY_PORT", free_port().to_string())
        .env("UBRL_LEARNER_PORT", free_port().to_string())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let id = String::from_utf8_lossy(&out.stdout)
        .trim()
        .split(';')
        .next()
        .unwrap()
        .to_string();
    let run = runs.join("s");
    let job_log = || std::fs::read_to_string(dir.join(format!("job-{id}.out"))).unwrap_or_default();
    // Preempt it once its first stage is written: SIGTERM to the batch script, as Slurm sends
    // before the time limit (--signal=B:TERM@120) or on preemption.
    while algo::stage::stage_dirs(&run).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "no stage: {}\n{}",
            c.job_state(&id),
            job_log()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let sig = c
        .slurm("scancel")
        .args(["--batch", "--signal=TERM", &id])
        .output()
        .unwrap();
    assert!(sig.status.success(), "{}", String::from_utf8_lossy(&sig.stderr));
    // The requeued job starts again once its old credential expires (10 s on this cluster).
    loop {
        let st = c.job_state(&id);
        if [
            "COMPLETED",
            "FAILED",
            "CANCELLED",
            "TIMEOUT",
            "NODE_FAIL",
            "OUT_OF_MEMORY",
        ]
        .contains(&st.as_str())
        {
            assert_eq!(st, "COMPLETED", "{}", job_log());
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(900),
            "job still {st}:\n{}",
            job_log()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    let wall = t0.elapsed();
    let log = job_log();
    assert!(log.contains("requeueing"), "{log}");
    let stages = algo::stage::stage_dirs(&run);
    assert_eq!(stages.len(), 3, "{log}");
    // The second start resumed (a restart count of 1) and the replay service restored its snapshot.
    let logs: Vec<String> = std::fs::read_dir(run.join("logs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert!(logs.iter().any(|l| l.ends_with("-1")), "{logs:?}");
    let replay2 = std::fs::read_to_string(run.join(format!("logs/{id}-1/replay.log"))).unwrap();
    assert!(
        replay2.contains("restored from snapshot") && replay2.contains(" 0 lost"),
        "{replay2}"
    );
    let report = std::fs::read_to_string(run.join("REPORT.md")).unwrap();
    assert!(report.contains("## The paper's claims"), "{report}");
    println!(
        "slurm: sbatch → 3 stages and REPORT.md in {:.0} s, one requeue on SIGTERM",
        wall.as_secs_f64()
    );
    drop(c);
    let _ = std::fs::remove_dir_all(&dir);
}
