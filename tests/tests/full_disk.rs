//! A full disk under a running job: the run's stages, the replay's snapshots, the learner's
//! TensorBoard curve and `eval`'s outputs all live on a small tmpfs that the test fills up once the
//! first stage is in. Every failed write must say which path and why, leave nothing half-written
//! that looks complete, keep the previous stage and snapshot loadable, and let training go on and
//! write the next stage once there is room again. Needs root (mount); elsewhere it says it skipped.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use ubrl_tests::cluster::{lost_in, stop_replay, strs, Cluster};
use ubrl_tests::{assert_no_leftovers, bin, iceoryx2_artefacts, tmp, Proc};

/// A tmpfs mounted for the test, unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(at).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        Ok(Tmpfs(at.to_path_buf()))
    }

    /// Write a filler file until the filesystem refuses (ENOSPC); returns its path.
    fn fill(&self) -> PathBuf {
        let p = self.0.join("filler");
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&p).unwrap();
        let chunk = vec![0u8; 64 << 10];
        loop {
            if let Err(e) = f.write_all(&chunk) {
                assert_eq!(e.raw_os_error(), Some(libc::ENOSPC), "{e}");
                break;
            }
        }
        // Finish on single bytes, so not even a small file fits.
        while f.write_all(&[0]).is_ok() {}
        p
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// Wait until `p`'s log has a line containing every one of `pats`; returns that line.
fn wait_log_line(p: &Proc, pats: &[&str], limit: Duration) -> String {
    let t0 = Instant::now();
    loop {
        if let Some(l) = p
            .log
            .lock()
            .unwrap()
            .iter()
            .find(|l| pats.iter().all(|q| l.contains(q)))
        {
            return l.clone();
        }
        assert!(
            t0.elapsed() < limit,
            "no line with {pats:?} within {limit:?}:\n{}",
            p.tail(30)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Files under `dir` whose name ends in `.tmp` (a half-written file left behind).
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(temporaries(&p));
        } else if p.to_string_lossy().ends_with(".tmp") {
            out.push(p);
        }
    }
    out
}

#[test]
fn a_full_disk_fails_writes_clearly_keeps_what_was_written_and_training_goes_on() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        cli::skip_test("a_full_disk_fails_writes_clearly", "mounting a tmpfs needs root");
        return;
    }
    let base = tmp("full-disk");
    let disk = match Tmpfs::mount(&base.join("disk"), "16m") {
        Ok(d) => d,
        Err(e) => {
            cli::skip_test(
                "a_full_disk_fails_writes_clearly",
                &format!("cannot mount a tmpfs: {e}"),
            );
            return;
        }
    };
    let before = iceoryx2_artefacts();
    let mut c = Cluster::with_run_in(disk.0.join("job"), "full-disk", &ubrl_tests::cluster::small_run(4000));
    let replay = c.replay(&strs(&c.snapshot_args(false)));
    let learner = c.learner(&["--tb-every", "20"]);
    let actors: Vec<Proc> = (0..2).map(|i| c.actor(i, &[])).collect();

    // The first stage and a snapshot are in: fill the disk.
    let t0 = Instant::now();
    while c.stages().is_empty() || !c.snapshot().is_file() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no stage or snapshot written");
        std::thread::sleep(Duration::from_millis(20));
    }
    let filler = disk.fill();
    let good_stage = c.stages().last().unwrap().clone();

    // Both writers say what they could not write, and why, and keep going.
    let stage_err = wait_log_line(
        &learner,
        &["was not written", "No space left on device"],
        Duration::from_secs(120),
    );
    let snap_err = wait_log_line(
        &replay,
        &["snapshot failed", "No space left on device"],
        Duration::from_secs(120),
    );
    assert!(
        stage_err.contains(&c.run_dir().join("stages").display().to_string()),
        "{stage_err}"
    );
    assert!(snap_err.contains(&c.snapshot().display().to_string()), "{snap_err}");
    // The curve (a point every 20 updates) met the full disk too; training went on without it.
    let tb_err = wait_log_line(
        &learner,
        &["tensorboard curve stopped", "No space left"],
        Duration::from_secs(10),
    );
    // What was written before stays loadable, and nothing half-written is left to look complete.
    algo::stage::Stage::load(&good_stage).unwrap();
    let (buffer, _) = replay_core::snapshot::decode(&std::fs::read(c.snapshot()).unwrap()).unwrap();
    assert!(buffer.len() >= 500);
    for d in std::fs::read_dir(c.run_dir().join("stages")).unwrap().flatten() {
        let listed = d.path().join("meta.json").is_file();
        assert!(
            !listed || algo::stage::Stage::load(&d.path()).is_ok(),
            "{}",
            d.path().display()
        );
    }

    // Room again: training went on, and the next stage is written; the run ends normally.
    std::fs::remove_file(&filler).unwrap();
    let (st, log) = learner.wait(Duration::from_secs(300));
    assert!(st.success(), "learner: {log}");
    for a in actors {
        let (st, log) = a.wait(Duration::from_secs(60));
        assert!(st.success(), "actor: {log}");
    }
    let stages = c.stages();
    assert_eq!(stages.last().unwrap().file_name().unwrap(), "00004000");
    for s in &stages {
        algo::stage::Stage::load(s).unwrap();
    }
    // Every folder under stages/ is a complete stage: the failed attempts left nothing behind.
    let folders = std::fs::read_dir(c.run_dir().join("stages")).unwrap().count();
    assert_eq!(folders, stages.len(), "{stages:?}");
    let log = stop_replay(replay);
    assert_eq!(lost_in(&log), 0, "{log}");

    // eval's outputs on a full disk: a clear error naming the file, no half-written output.
    let filler = disk.fill();
    let out = Command::new(bin("eval"))
        .args(["stages", "--run"])
        .arg(c.run_dir())
        .args(["--episodes", "1", "--threads", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "eval wrote to a full disk?");
    assert!(
        err.contains("No space left on device") && err.contains(&c.run_dir().display().to_string()),
        "{err}"
    );
    assert_eq!(temporaries(&disk.0), Vec::<PathBuf>::new());
    std::fs::remove_file(&filler).unwrap();
    let eval_err = err.lines().find(|l| l.contains("cannot write")).unwrap_or("");
    println!("full disk:\nlearner: {stage_err}\ncurve: {tb_err}\nreplay: {snap_err}\neval: {eval_err}");
    assert_no_leftovers(&before);
    drop(disk);
    std::fs::remove_dir_all(&base).unwrap();
}
