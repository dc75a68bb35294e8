//! The `learner` binary end to end: config errors are clear, `replay-config` derives the replay
//! service's settings from the run config.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_learner");

fn tmp(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("ubrl-learner-cli-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn replay_config_follows_the_run_config() {
    let d = tmp("rc");
    std::fs::write(
        d.join("run.toml"),
        "replay_ratio = 0.25\nbatch_size = 32\ncapacity = 5000\nalpha = 0.6\n",
    )
    .unwrap();
    let out = Command::new(BIN)
        .args(["replay-config", "--run", "x", "--runs-dir"])
        .arg(&d)
        .arg("--config")
        .arg(d.join("run.toml"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    for want in [
        "capacity = 5000",
        "alpha = 0.6",
        "samples_per_insert = 8",
        "obs_dim = 19",
        "n_heads = 10",
    ] {
        assert!(text.contains(want), "{want:?} missing from:\n{text}");
    }
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn bad_configs_and_options_are_refused_clearly() {
    let d = tmp("bad");
    std::fs::write(d.join("run.toml"), "frames = 10\nwobble = 3\n").unwrap();
    let out = Command::new(BIN)
        .args(["train", "--run", "x", "--runs-dir"])
        .arg(&d)
        .arg("--config")
        .arg(d.join("run.toml"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("wobble"), "{err}");
    // A non-loopback weight stream without a token is refused before anything starts.
    let out = Command::new(BIN)
        .args(["serve", "--run", "x", "--runs-dir"])
        .arg(&d)
        .args(["--listen", "0.0.0.0:0"])
        .env_remove("UBRL_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("requires a token"), "{err}");
    assert!(!d.join("x").exists(), "a refused serve created its run folder");
    std::fs::remove_dir_all(d).unwrap();
}
