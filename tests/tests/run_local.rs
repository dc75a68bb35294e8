//! `deploy/run-local.sh --preset paper` end to end on a tiny budget, with the binaries this test run
//! built: replay service, learner and an actor over iceoryx2 and loopback gRPC, then every `eval`
//! step the preset runs (held-out worlds included) and REPORT.md.

use std::path::Path;
use std::process::Command;
use ubrl_tests::{assert_no_leftovers, bin, iceoryx2_artefacts, tmp};

/// A port that was free a moment ago (the script binds it right after).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn the_paper_preset_runs_end_to_end_on_a_tiny_budget() {
    let before = iceoryx2_artefacts();
    let dir = tmp("run-local");
    let bins = bin("learner").parent().unwrap().to_path_buf();
    for b in ["replay", "actor", "eval"] {
        bin(b);
    }
    let run_cfg = dir.join("run.toml");
    std::fs::write(
        &run_cfg,
        "learning_starts = 300\ncapacity = 20000\nbatch_size = 32\nhidden = 32\n",
    )
    .unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let out = Command::new("bash")
        .arg(root.join("deploy/run-local.sh"))
        .args(["1", "--preset", "paper", "--frames", "2000", "--stage-every", "1000"])
        .args(["--episodes", "40", "--run", "tiny", "--config"])
        .arg(&run_cfg)
        .env("UBRL_BIN_DIR", &bins)
        .env("UBRL_RUNS_DIR", dir.join("runs"))
        .env("UBRL_REPLAY_PORT", free_port().to_string())
        .env("UBRL_LEARNER_PORT", free_port().to_string())
        .env(
            "UBRL_IPC_SERVICE",
            format!("ubrl/test/{}/run-local", std::process::id()),
        )
        .output()
        .unwrap();
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{log}");
    assert!(log.contains("preset paper"), "{log}");
    let run = dir.join("runs/tiny");
    let json = |name: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(run.join(name)).unwrap_or_else(|e| panic!("{name}: {e}\n{log}"))).unwrap()
    };
    let rows = json("stages.json");
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2, "a stage at 1,000 and at 2,000 decisions");
    for row in rows {
        assert!(row["error"].is_null(), "{row}");
        assert_eq!(row["baseline"]["episodes"].as_u64(), Some(40));
        assert_eq!(row["ubrl"]["groups"].as_array().unwrap().len(), 4, "{row}");
    }
    assert_eq!(json("stages_jitter1.json").as_array().unwrap().len(), 2);
    let open = json("stages_open.json");
    assert!(
        open[0]["baseline"]["groups"].is_null(),
        "open traffic has no case groups"
    );
    let report = std::fs::read_to_string(run.join("REPORT.md")).unwrap();
    assert!(report.contains("## The paper's claims"), "{report}");
    assert!(log.contains(" 0 lost"), "{log}");
    std::fs::remove_dir_all(&dir).unwrap();
    assert_no_leftovers(&before);
}
