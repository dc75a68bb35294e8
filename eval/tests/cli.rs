//! End-to-end tests of the `eval` binary: real processes, real files.

use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Output};

fn eval(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_eval"))
        .args(args)
        .output()
        .expect("eval runs")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ubrl-eval-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read_json(p: &PathBuf) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn baseline_report_json_and_determinism() {
    let d = tmpdir("baseline");
    let (a, b) = (d.join("a.json"), d.join("b.json"));
    let out = eval(&[
        "baseline",
        "--episodes",
        "30",
        "--seed",
        "3",
        "--threads",
        "2",
        "--json",
        a.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("success") && text.contains("Wilson"), "{text}");
    let out = eval(&[
        "baseline",
        "--episodes",
        "30",
        "--seed",
        "3",
        "--threads",
        "1",
        "--json",
        b.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let (ja, jb) = (read_json(&a), read_json(&b));
    assert_eq!(ja["episodes"], 30);
    let total = ja["success_rate"].as_f64().unwrap()
        + ja["collision_rate"].as_f64().unwrap()
        + ja["stuck_rate"].as_f64().unwrap();
    assert!((total - 1.0).abs() < 1e-12);
    for k in ["success", "collision", "stuck"] {
        assert_eq!(ja[k], jb[k], "{k} differs between thread counts");
    }
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn oracle_policy_runs() {
    let d = tmpdir("oracle");
    let p = d.join("o.json");
    let out = eval(&[
        "baseline",
        "--policy",
        "oracle",
        "--episodes",
        "4",
        "--json",
        p.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(read_json(&p)["policy"], "oracle");
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn trajectories_dump_is_consistent() {
    let d = tmpdir("traj");
    let p = d.join("t.json");
    let out = eval(&[
        "trajectories",
        "--seed",
        "5",
        "--step",
        "10",
        "--json",
        p.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let j = read_json(&p);
    let cands = j["candidates"].as_array().unwrap();
    assert_eq!(cands.len(), 8);
    let chosen = j["baseline_action"].as_u64().unwrap() as usize;
    assert!(chosen < 8);
    for (i, c) in cands.iter().enumerate() {
        assert_eq!(c["index"].as_u64().unwrap() as usize, i);
        for k in [
            "cost",
            "collides",
            "lat_bc",
            "lat_coeffs",
            "lon_bc",
            "lon_coeffs",
            "T",
            "samples",
        ] {
            assert!(!c[k].is_null(), "candidate {i} lacks {k}");
        }
        let t_end = c["T"].as_f64().unwrap();
        let coeffs: Vec<f64> = c["lat_coeffs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let pos = |t: f64| coeffs.iter().rev().fold(0.0, |acc, &k| acc * t + k);
        // The lateral polynomial meets its recorded boundary conditions.
        assert!((pos(0.0) - c["lat_bc"][0]["p"].as_f64().unwrap()).abs() < 1e-9);
        if i < 7 {
            assert!((pos(t_end) - c["lat_bc"][1]["p"].as_f64().unwrap()).abs() < 1e-9);
        }
        let samples = c["samples"].as_array().unwrap();
        assert_eq!(samples.len(), 61);
        for k in ["t", "x", "y", "s", "d", "v"] {
            assert!(samples[30][k].is_number(), "sample lacks {k}");
        }
    }
    assert_eq!(
        cands[chosen]["collides"], false,
        "the baseline's choice passes its own check, or is the brake"
    );
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn bench_reports_decisions_per_second() {
    let d = tmpdir("bench");
    let p = d.join("b.json");
    let out = eval(&["bench", "--seconds", "0.3", "--json", p.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(read_json(&p)["decisions_per_s"].as_f64().unwrap() > 0.0);
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn bad_input_gives_clear_errors() {
    let d = tmpdir("bad");
    let cfg = d.join("bad.toml");
    std::fs::write(&cfg, "[planner]\nn = 0\n").unwrap();
    let out = eval(&["--config", cfg.to_str().unwrap(), "baseline", "--episodes", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("invalid config: planner.n must be at least 1"), "{err}");

    std::fs::write(&cfg, "[planner]\nspeed = 3\n").unwrap();
    let out = eval(&["--config", cfg.to_str().unwrap(), "baseline", "--episodes", "1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown field `speed`"));

    let out = eval(&["--config", d.join("missing.toml").to_str().unwrap(), "bench"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read config"));

    let out = eval(&["baseline", "--episodes", "0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--episodes must be at least 1"));

    let out = eval(&[
        "trajectories",
        "--seed",
        "1",
        "--step",
        "100000",
        "--json",
        d.join("t.json").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("before decision 100000"));
    std::fs::remove_dir_all(d).unwrap();
}
