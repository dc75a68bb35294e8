//! `deploy/run-local.sh --preset paper` end to end on a tiny budget, with the binaries this test run
//! built: replay service, learner (on the candle backend, so that backend is exercised across real
//! processes: served weights, stages, resumable checkpoints) and an actor over iceoryx2 and
//! loopback gRPC, then every `eval` step the preset runs (held-out worlds included) and REPORT.md.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tfevents::{event_files, read_scalars, Scalar};
use ubrl_tests::{assert_no_leftovers, bin, free_port, iceoryx2_artefacts, tiny_run_config, tmp};

/// The tests compare /dev/shm before and after, so they run one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// `deploy/run-local.sh ARGS --config TINY` with this test run's binaries, its own ports and
/// service, and the runs folder under the folder it returns (named `name`).
fn script(name: &str, args: &[&str]) -> (Command, PathBuf) {
    let dir = tmp(name);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    for b in ["learner", "replay", "actor", "eval"] {
        bin(b);
    }
    let mut c = Command::new("bash");
    c.arg(root.join("deploy/run-local.sh"))
        .args(args)
        .env("UBRL_BIN_DIR", bin("learner").parent().unwrap())
        .env("UBRL_RUNS_DIR", dir.join("runs"))
        .env("UBRL_REPLAY_PORT", free_port().to_string())
        .env("UBRL_LEARNER_PORT", free_port().to_string())
        .env("UBRL_IPC_SERVICE", format!("ubrl/test/{}/{name}", std::process::id()))
        .arg("--config")
        .arg(tiny_run_config(&dir));
    (c, dir)
}

#[test]
fn the_paper_preset_runs_end_to_end_on_a_tiny_budget() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let (mut cmd, dir) = script(
        "run-local",
        &["1", "--preset", "paper", "--frames", "2000", "--stage-every", "1000"],
    );
    let out = cmd
        .args(["--episodes", "40", "--run", "tiny", "--backend", "candle"])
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
    // The follower evaluated the stages as they came (the first one while training ran, unless
    // training outran its 5 s poll), and what it remembered is what a fresh evaluation gives,
    // episode for episode.
    assert!(log.contains("follow: stage 00001000 evaluated in"), "{log}");
    let fresh = Command::new(bin("eval"))
        .args(["stages", "--episodes", "40", "--run"])
        .arg(&run)
        .arg("--json")
        .arg(dir.join("fresh.json"))
        .output()
        .unwrap();
    assert!(fresh.status.success(), "{}", String::from_utf8_lossy(&fresh.stderr));
    let fresh: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("fresh.json")).unwrap()).unwrap();
    for (followed, fresh) in rows.iter().zip(fresh.as_array().unwrap()) {
        for policy in ["baseline", "drl", "ubrl"] {
            for field in ["outcomes", "hash_digest"] {
                assert_eq!(followed[policy][field], fresh[policy][field], "{policy} {field}");
            }
        }
        assert_eq!(followed["ubrl_rl_share"], fresh["ubrl_rl_share"]);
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
    let learner_log = std::fs::read_to_string(run.join("logs/learner.err")).unwrap();
    assert!(learner_log.contains("learner backend: candle on cpu"), "{learner_log}");
    let meta = json("stages/00002000/meta.json");
    assert_eq!(meta["run"]["backend"], "candle", "{meta}");
    assert!(log.contains("replay metrics on http://127.0.0.1:"), "{log}");
    assert!(log.contains("learner metrics on http://127.0.0.1:"), "{log}");
    check_curves(&run);
    std::fs::remove_dir_all(&dir).unwrap();
    assert_no_leftovers(&before);
}

/// Stopped by SIGTERM (as by Ctrl-C) while two actors push, the script stops every child and
/// leaves no iceoryx2 segment behind, without the dead-node cleanup `assert_no_leftovers` does
/// first: the actors get their signal grace to stop (killed during it, an actor left its segments).
#[test]
fn a_stopped_run_leaves_no_shared_memory_behind() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let (mut cmd, dir) = script(
        "run-local-stopped",
        &["2", "--preset", "paper", "--frames", "500000", "--run", "stopped"],
    );
    let mut child = cmd
        .env("UBRL_EVAL_FOLLOW", "off")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let training = lines.by_ref().map_while(Result::ok).find(|l| {
        l.strip_prefix("frames ")
            .and_then(|r| r.split('/').next()?.parse::<u64>().ok())
            .is_some_and(|f| f >= 3000)
    });
    assert!(training.is_some(), "the run never reached 3,000 frames");
    // SAFETY: signalling the child this test started.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(t.elapsed() < Duration::from_secs(40), "the script did not stop");
        std::thread::sleep(Duration::from_millis(100));
    }
    let left: Vec<String> = iceoryx2_artefacts().difference(&before).cloned().collect();
    assert!(left.is_empty(), "left behind: {left:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Stopped by SIGTERM once training is over and the evaluation runs, the script stops at once and
/// takes the evaluation with it. (While `tail -f` showed the evaluation's log in the foreground,
/// bash held the trap until the whole evaluation had ended, minutes later.)
#[test]
fn a_run_stopped_during_its_evaluation_stops_with_it() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx2_artefacts();
    let args: Vec<&str> = "1 --preset open --frames 1000 --episodes 100000 --run evalterm"
        .split(' ')
        .collect();
    let (mut cmd, dir) = script("run-local-evalterm", &args);
    let run = ubrl_tests::Proc::spawn(&mut cmd);
    run.wait_line("training took", Duration::from_secs(300));
    let evals = || processes_naming(&dir.join("runs/evalterm"), "eval");
    assert!(
        !evals().is_empty(),
        "no evaluation was running after training; log:\n{}",
        run.tail(40)
    );
    run.signal(libc::SIGTERM);
    let t = Instant::now();
    let (_, log) = run.wait(Duration::from_secs(60));
    assert!(
        t.elapsed() < Duration::from_secs(25),
        "the script took {:?} to stop; log:\n{log}",
        t.elapsed()
    );
    for end in ["evaluation took", "the evaluation failed"] {
        assert!(!log.contains(end), "the evaluation ended by itself; log:\n{log}");
    }
    let left = evals();
    assert!(left.is_empty(), "evaluation processes left running: {left:?}");
    std::fs::remove_dir_all(&dir).unwrap();
    assert_no_leftovers(&before);
}

/// Processes whose executable is named `exe` and whose command line names `path`.
fn processes_naming(path: &Path, exe: &str) -> Vec<u32> {
    let want = path.to_string_lossy().into_owned();
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            comm.trim() == exe && String::from_utf8_lossy(&cmdline).contains(&want)
        })
        .collect()
}

/// Every point of a process's curve, by tag.
fn curve(dir: &Path) -> BTreeMap<String, Vec<Scalar>> {
    let files = event_files(dir);
    assert!(!files.is_empty(), "no event file in {}", dir.display());
    let mut by_tag: BTreeMap<String, Vec<Scalar>> = BTreeMap::new();
    for f in files {
        for s in read_scalars(&f).unwrap_or_else(|e| panic!("{e}")) {
            by_tag.entry(s.tag.clone()).or_default().push(s);
        }
    }
    by_tag
}

/// The learner, the actor and eval each wrote their documented tags, on a monotone frame axis.
fn check_curves(run: &Path) {
    let tb = run.join("tb");
    let expect: [(&str, &[&str]); 3] = [
        (
            "learner",
            &[
                "learner/loss",
                "learner/loss_head/0",
                "learner/loss_head/9",
                "learner/abs_td",
                "learner/mean_q",
                "learner/q_head_variance",
                "learner/grad_norm",
                "learner/updates_per_s",
                "learner/replay_size",
                "learner/samples_per_insert",
                "learner/version",
                "learner/count_cells",
            ],
        ),
        (
            "actor-0",
            &[
                "actor/success_rate",
                "actor/collision_rate",
                "actor/stuck_rate",
                "actor/episode_length",
                "actor/rl_share",
                "actor/frames_per_s",
                "actor/version_lag",
            ],
        ),
        (
            "eval",
            &[
                "eval/success/baseline",
                "eval/success/drl",
                "eval/success/ubrl",
                "eval/drl_activation",
                "eval/ubrl_minus_baseline",
                "eval/ubrl_minus_baseline_lo95",
                "eval_jitter1/success/ubrl",
                "eval_open/success/ubrl",
            ],
        ),
    ];
    for (process, tags) in expect {
        let c = curve(&tb.join(process));
        for tag in tags {
            let pts = c
                .get(*tag)
                .unwrap_or_else(|| panic!("{process}: no {tag}; tags {:?}", c.keys()));
            assert!(
                pts.windows(2).all(|w| w[0].step <= w[1].step),
                "{process} {tag}: steps go back"
            );
            // Actors may overshoot the 2,000-decision budget by a push or so before they hear of it.
            assert!(
                pts.iter().all(|p| p.step <= 2000 + 200 && p.value.is_finite()),
                "{process} {tag}: {:?}",
                pts.iter().map(|p| (p.step, p.value)).collect::<Vec<_>>()
            );
        }
    }
    let eval = curve(&tb.join("eval"));
    let steps: Vec<i64> = eval["eval/success/ubrl"].iter().map(|p| p.step).collect();
    assert_eq!(steps, vec![1000, 2000], "one eval point per stage, at its frame count");
    let learner = curve(&tb.join("learner"));
    assert!(learner["learner/loss"].len() >= 5, "{:?}", learner["learner/loss"]);
}
