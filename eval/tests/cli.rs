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

/// Train a tiny run (16 hidden units) into `run_dir`; returns its stage folders.
fn train_tiny(
    scenario: &sim::Config,
    run_dir: &std::path::Path,
    frames: u64,
    stage_every: u64,
    learning_starts: u64,
) -> Vec<PathBuf> {
    let run = algo::config::RunConfig {
        frames,
        stage_every,
        learning_starts,
        capacity: 10_000,
        hidden: 16,
        ..Default::default()
    };
    algo::train::train(scenario, &run, run_dir, algo::train::TrainOptions::default(), |_| {}).unwrap()
}

/// Run eval, insisting that it succeeds; its stdout.
fn eval_ok(args: &[&str]) -> String {
    let out = eval(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// A fresh temporary folder `tag` holding a tiny run trained in `run/`: (folder, run folder).
fn tiny_run(
    tag: &str,
    scenario: &sim::Config,
    frames: u64,
    stage_every: u64,
    learning_starts: u64,
) -> (PathBuf, PathBuf) {
    let d = tmpdir(tag);
    let run_dir = d.join("run");
    let _ = std::fs::remove_dir_all(&run_dir);
    train_tiny(scenario, &run_dir, frames, stage_every, learning_starts);
    (d, run_dir)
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
    assert!(
        err.contains("invalid config: planner.n must lie in [1, 32], got 0"),
        "{err}"
    );

    std::fs::write(&cfg, "[planner]\nspeed = 3\n").unwrap();
    let out = eval(&["--config", cfg.to_str().unwrap(), "baseline", "--episodes", "1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown field `speed`"));

    let out = eval(&["--config", d.join("missing.toml").to_str().unwrap(), "bench"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read config"));

    let out = eval(&["baseline", "--episodes", "0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--episodes must be at least 1"));

    // A flag that would be ignored is refused: stage commands evaluate the run's own scenario.
    let out = eval(&[
        "--config",
        cfg.to_str().unwrap(),
        "stages",
        "--run",
        d.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("has no effect here"));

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

#[test]
fn stages_reports_every_stage_with_the_count_table_and_survives_a_corrupt_one() {
    let (d, run_dir) = tiny_run("stages", &sim::Config::default(), 600, 300, 100);
    let stages = algo::stage::stage_dirs(&run_dir);
    assert_eq!(stages.len(), 2);
    // Truncate the first stage's tensors: it is reported, the second still evaluates.
    let f = stages[0].join("ensemble.safetensors");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..64]).unwrap();
    let out = eval(&[
        "stages",
        "--run",
        d.join("run").to_str().unwrap(),
        "--episodes",
        "12",
        "--threads",
        "2",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows = read_json(&d.join("run/stages.json"));
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert!(
        rows[0]["error"].as_str().unwrap().contains("safetensors"),
        "{}",
        rows[0]
    );
    let r = &rows[1];
    assert!(r["error"].is_null());
    for k in ["baseline", "drl", "ubrl"] {
        assert_eq!(r[k]["episodes"].as_u64(), Some(12), "{k}: {r}");
    }
    let share = r["rb_counted_share"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share));
    assert!(r["count_cells"].as_u64().unwrap() > 0);
    assert!(r["count_queries_per_s"].as_f64().unwrap() > 0.0);
    std::fs::remove_dir_all(d).unwrap();
}

/// The whole reproduction pipeline on a tiny run: stages, both sweeps, cases, render and report.
#[test]
fn reproduction_pipeline_writes_tables_plots_and_checked_claims() {
    let (d, run_dir) = tiny_run("pipeline", &sim::Config::default(), 900, 300, 100);
    let r = run_dir.to_str().unwrap();
    let ok = eval_ok;
    ok(&["stages", "--run", r, "--episodes", "16", "--threads", "2"]);
    let rows = read_json(&run_dir.join("stages.json"));
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 3);
    // The paired design: the baseline is evaluated once, so every stage compares with the same
    // per-seed outcomes, and the paired difference is consistent with the two rates.
    for row in rows {
        assert_eq!(row["baseline"]["outcomes"], rows[0]["baseline"]["outcomes"]);
        let diff = row["ubrl_vs_baseline"]["diff"].as_f64().unwrap();
        let rates = row["ubrl"]["success_rate"].as_f64().unwrap() - row["baseline"]["success_rate"].as_f64().unwrap();
        assert!((diff - rates).abs() < 1e-12, "{diff} vs {rates}");
        assert!(row["ubrl_vs_baseline"]["lo95_one_sided"].as_f64().unwrap() <= diff + 1e-12);
    }
    let csv = std::fs::read_to_string(run_dir.join("stages.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    ok(&[
        "sweep",
        "--run",
        r,
        "--param",
        "p_thres",
        "--values",
        "0,0.5,1",
        "--episodes",
        "16",
        "--stage",
        "300,last",
    ]);
    let sw = read_json(&run_dir.join("sweep_p_thres.json"));
    let srows = sw["rows"].as_array().unwrap();
    assert_eq!(srows.len(), 6);
    for row in srows {
        let v = row["value"].as_f64().unwrap();
        if v == 1.0 {
            // p_thres = 1: exactly the baseline's episodes, and no RL decision at all.
            assert_eq!(row["identical_to_baseline"], true, "{row}");
            assert_eq!(row["rl_share"].as_f64(), Some(0.0));
            assert_eq!(row["ubrl"]["outcomes"], sw["baseline"]["outcomes"]);
        }
    }
    ok(&[
        "sweep",
        "--run",
        r,
        "--param",
        "n_thres",
        "--values",
        "0,40,100000000",
        "--episodes",
        "16",
    ]);
    let sw = read_json(&run_dir.join("sweep_n_thres.json"));
    let last = sw["rows"].as_array().unwrap().last().unwrap().clone();
    assert_eq!(last["identical_to_baseline"], true, "{last}");
    // Re-binned counts: step 1 is the trained table itself, so it decides exactly as n_thres = 40
    // did above; a step that does not divide the 20 bins is refused by name.
    ok(&[
        "sweep",
        "--run",
        r,
        "--param",
        "vehicle_step",
        "--values",
        "1,2",
        "--episodes",
        "16",
    ]);
    let vs = read_json(&run_dir.join("sweep_vehicle_step.json"));
    let vrows = vs["rows"].as_array().unwrap();
    assert_eq!(vrows.len(), 2);
    assert_eq!(vrows[0]["ubrl"]["outcomes"], sw["rows"][1]["ubrl"]["outcomes"], "{vs}");
    assert_eq!(vrows[1]["value"].as_f64(), Some(2.0));
    let out = eval(&[
        "sweep",
        "--run",
        r,
        "--param",
        "vehicle_step",
        "--values",
        "3",
        "--episodes",
        "4",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("vehicle_step must be a positive divisor of bins"), "{err}");
    let text = ok(&["calibrate", "--run", r, "--episodes", "12"]);
    assert!(text.contains("mean G"), "{text}");
    let cal = read_json(&run_dir.join("calibrate.json"));
    let cal = cal.as_array().unwrap();
    assert_eq!(cal.len(), 3);
    for row in cal {
        for d in ["baseline", "drl"] {
            let c = &row[d];
            assert_eq!(c["episodes"], 12, "{c}");
            let binned: u64 = c["bins"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b["states"].as_u64().unwrap())
                .sum();
            assert_eq!(binned, c["states"].as_u64().unwrap());
            let (q, g, b) = (
                c["mean_q"].as_f64().unwrap(),
                c["mean_return"].as_f64().unwrap(),
                c["bias"].as_f64().unwrap(),
            );
            assert!((q - g - b).abs() < 1e-9 && (0.0..=1.0).contains(&g));
        }
        // The baseline drives the same seeds at every stage, so its episodes (and returns) agree.
        assert_eq!(row["baseline"]["states"], cal[0]["baseline"]["states"]);
        assert_eq!(row["baseline"]["mean_return"], cal[0]["baseline"]["mean_return"]);
    }
    let text = ok(&["deviations", "--run", r, "--episodes", "4", "--every", "10"]);
    assert!(text.contains("prefers a deviation"), "{text}");
    let dv = read_json(&run_dir.join("deviations.json"));
    let states = dv["states"].as_u64().unwrap();
    let g = dv["groups"].as_array().unwrap();
    let pairs = |k: usize| g[k]["pairs"].as_u64().unwrap();
    assert!(states > 0 && pairs(0) + pairs(1) == states, "{dv}");
    // Every (state, action) pair is in exactly one of the first four groups.
    let n_act = sim::Config::default().n_actions() as u64;
    let split: u64 = (0..4).map(pairs).sum();
    assert_eq!(split, states * n_act, "{dv}");
    let pref = dv["q_prefers_deviation"].as_u64().unwrap();
    let parts: u64 = ["truly_better", "equal", "truly_worse"]
        .iter()
        .map(|k| dv[k].as_u64().unwrap())
        .sum();
    assert_eq!(parts, pref);
    let text = ok(&["cases", "--run", r, "--episodes", "40"]);
    assert!(text.contains("count group"), "{text}");
    let cases = read_json(&run_dir.join("cases.json"));
    for c in cases["cases"].as_array().unwrap() {
        assert_eq!(c["stages"].as_array().unwrap().len(), 3, "{c}");
        let tv = c["pair"]["true_value"].as_f64().unwrap();
        assert!(tv == 0.0 || tv == 1.0);
    }
    let svg = d.join("ep.svg");
    let seed = sim::episode_seed(0, 1).to_string();
    let text = ok(&[
        "render",
        "--run",
        r,
        "--seed",
        &seed,
        "--policy",
        "ubrl",
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert!(text.contains("decisions"), "{text}");
    let body = std::fs::read_to_string(&svg).unwrap();
    assert!(body.starts_with("<svg") && body.trim_end().ends_with("</svg>"));
    let rec = read_json(&svg.with_extension("json"));
    assert!(!rec["frames"].as_array().unwrap().is_empty());
    ok(&["report", "--run", r]);
    let report = std::fs::read_to_string(run_dir.join("REPORT.md")).unwrap();
    for n in 1..=6 {
        assert!(report.contains(&format!("\n| {n} | ")), "claim {n} missing:\n{report}");
    }
    assert!(report.contains("## Q calibration"), "{report}");
    assert!(
        report.contains("## One deviation") && report.contains("| baseline's action, baseline goes |"),
        "{report}"
    );
    let claims = read_json(&run_dir.join("claims.json"));
    let claims = claims.as_array().unwrap();
    assert_eq!(claims.len(), 6);
    // Every input exists, so every claim gets a verdict; claim 4 is about p_thres = 1 ≡ baseline and
    // the monotone activation, which the sweep above checks directly.
    for c in claims {
        assert_ne!(c["verdict"], "not_checked", "{c}");
    }
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn sweep_and_render_refuse_bad_input() {
    let d = tmpdir("badsweep");
    let out = eval(&[
        "sweep",
        "--run",
        d.to_str().unwrap(),
        "--param",
        "p_thres",
        "--values",
        "0.5",
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no stage"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = eval(&["sweep", "--run", d.to_str().unwrap(), "--param", "bogus"]);
    assert!(!out.status.success());
    let out = eval(&["report", "--run", d.to_str().unwrap()]);
    // A report over an empty folder is written, with every claim marked not checked.
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let claims = read_json(&d.join("claims.json"));
    assert!(claims.as_array().unwrap().iter().all(|c| c["verdict"] == "not_checked"));
    std::fs::remove_dir_all(d).unwrap();
}

/// The case world through eval: every case once by default (refusing more), per-group results,
/// p_thres = 1 reproducing the baseline case for case, and the two held-out worlds.
#[test]
fn the_case_library_is_evaluated_per_group_and_on_held_out_worlds() {
    let d = tmpdir("library");
    let run_dir = d.join("run");
    let _ = std::fs::remove_dir_all(&run_dir);
    let cfg_path = d.join("cases.toml");
    std::fs::write(
        &cfg_path,
        "[scenario]\nkind = \"cases\"\n[sim]\ndecision_dt = 0.5\nsubsteps = 5\n",
    )
    .unwrap();
    let c = cfg_path.to_str().unwrap();
    let out = eval(&["--config", c, "baseline", "--episodes", "2000"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("exceeds the case library (1320 cases)"));
    let out = eval(&["--config", c, "library", "--out", d.join("lib.toml").to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lib = sim::CaseLibrary::from_toml(&std::fs::read_to_string(d.join("lib.toml")).unwrap()).unwrap();
    assert_eq!(lib, sim::CaseLibrary::paper());

    train_tiny(&files::load_scenario(&cfg_path).unwrap(), &run_dir, 600, 300, 100);
    let r = run_dir.to_str().unwrap();
    let ok = eval_ok;
    ok(&["stages", "--run", r, "--episodes", "40", "--threads", "2"]);
    let rows = read_json(&run_dir.join("stages.json"));
    let row = &rows.as_array().unwrap()[1];
    for k in ["baseline", "drl", "ubrl"] {
        let groups = row[k]["groups"].as_array().unwrap();
        let sizes: Vec<u64> = groups.iter().map(|g| g["vehicles"].as_u64().unwrap()).collect();
        assert_eq!(sizes, vec![1, 2, 3, 5], "{k}: every group in the first 40 cases");
        let n: u64 = groups.iter().map(|g| g["episodes"].as_u64().unwrap()).sum();
        assert_eq!(n, 40);
    }
    ok(&[
        "sweep",
        "--run",
        r,
        "--param",
        "p_thres",
        "--values",
        "1",
        "--episodes",
        "40",
    ]);
    let sw = read_json(&run_dir.join("sweep_p_thres.json"));
    let one = &sw["rows"].as_array().unwrap()[0];
    assert_eq!(one["identical_to_baseline"], true, "{one}");
    assert_eq!(one["ubrl"]["outcomes"], sw["baseline"]["outcomes"]);
    ok(&["stages", "--run", r, "--episodes", "20", "--world", "jitter:3"]);
    let j = read_json(&run_dir.join("stages_jitter3.json"));
    assert_eq!(j.as_array().unwrap()[0]["baseline"]["episodes"].as_u64(), Some(20));
    ok(&["stages", "--run", r, "--episodes", "6", "--world", "open"]);
    let o = read_json(&run_dir.join("stages_open.json"));
    assert!(
        o.as_array().unwrap()[0]["baseline"]["groups"].is_null(),
        "open traffic has no groups"
    );
    let out = eval(&["stages", "--run", r, "--world", "maze"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown world"));
    // `eval q`: the heads at a hand-given observation, and a wrong length refused by name.
    let obs = vec!["0.5"; 19].join(",");
    let qj = d.join("q.json");
    ok(&["q", "--run", r, "--obs", &obs, "--json", qj.to_str().unwrap()]);
    let q = read_json(&qj);
    let heads = q["heads"].as_array().unwrap();
    assert_eq!(heads.len(), 10);
    assert!(heads.iter().all(|h| h.as_array().unwrap().len() == 8));
    assert!(q["greedy"].as_u64().unwrap() < 8 && q["n_t"].as_array().unwrap().len() == 8);
    let out = eval(&["q", "--run", r, "--obs", "0.5,0.5"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--obs has 2 numbers; this stage's observation has 19"));
    std::fs::remove_dir_all(d).unwrap();
}

/// A stage whose count table is empty (no update yet): `eval cases` labels no pair "high" and no
/// empty group prints a negative zero.
#[test]
fn cases_on_an_empty_count_table_has_no_high_pair() {
    let (d, run_dir) = tiny_run("empty-counts", &sim::Config::default(), 200, 200, 1000);
    let out = eval(&["cases", "--run", run_dir.to_str().unwrap(), "--episodes", "5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(!text.contains("-0.0"), "{text}");
    let c = read_json(&run_dir.join("cases.json"));
    let names: Vec<&str> = c["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, vec!["zero"], "{c}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("no terminal pair with a high count"));
    std::fs::remove_dir_all(d).unwrap();
}

/// `eval heldout` over every kind of world (a library file included) with two remedies and a
/// reference run, `eval flips` with the gates forced open, and a malformed library file refused by
/// its entry.
#[test]
fn heldout_worlds_remedies_and_flips_on_a_tiny_library_run() {
    let d = tmpdir("heldout");
    let run_dir = d.join("run");
    let _ = std::fs::remove_dir_all(&run_dir);
    let mut cfg = sim::Config::default();
    cfg.scenario.kind = sim::WorldKind::Cases;
    (cfg.sim.decision_dt, cfg.sim.substeps) = (0.5, 5);
    train_tiny(&cfg, &run_dir, 600, 300, 100);
    let r = run_dir.to_str().unwrap();
    let mut lib = sim::CaseLibrary::paper();
    lib.cases.truncate(12);
    let file = d.join("my-cases.toml");
    std::fs::write(&file, lib.to_toml()).unwrap();
    let worlds = format!("trained,open-attentive,slow:25,{}", file.display());
    let out = eval_ok(&[
        "heldout",
        "--run",
        r,
        "--worlds",
        &worlds,
        "--remedies",
        "none,guard,guard+var:0.05",
        "--episodes",
        "12",
        "--p-thres",
        "1",
        "--reference",
        r,
    ]);
    assert!(out.contains("wrote"), "{out}");
    let h = read_json(&run_dir.join("heldout.json"));
    let ws = h["worlds"].as_array().unwrap();
    assert_eq!(ws.len(), 4);
    for w in ws {
        assert_eq!(w["episodes"].as_u64(), Some(12), "{}", w["world"]);
        assert!(w["reference"]["report"]["success"]["rate"].is_number());
        for st in w["stages"].as_array().unwrap() {
            let v = st["ubrl"].as_array().unwrap();
            assert_eq!(v.len(), 3);
            for u in v {
                // p_thres = 1: every remedy is the baseline, episode for episode.
                assert_eq!(
                    u["report"]["outcomes"], w["baseline"]["outcomes"],
                    "{} {}",
                    w["world"], u["remedy"]
                );
                assert_eq!(u["rl_share"].as_f64(), Some(0.0));
            }
        }
    }
    assert!(std::fs::read_to_string(run_dir.join("heldout.md"))
        .unwrap()
        .contains("| slow:25 |"));
    eval_ok(&["report", "--run", r]);
    let report = std::fs::read_to_string(run_dir.join("REPORT.md")).unwrap();
    assert!(report.contains("## Held-out worlds and remedies") && report.contains("guard+var:0.05"));
    assert!(eval(&["heldout", "--run", r, "--remedies", "magic"])
        .stderr
        .starts_with(b"Error: unknown remedy"));

    // Flips with the gates open: every RL decision listed with its counts and counterfactual.
    eval_ok(&[
        "flips",
        "--run",
        r,
        "--world",
        "open",
        "--episodes",
        "10",
        "--p-thres",
        "0",
        "--n-thres",
        "0",
        "--draw",
        "2",
    ]);
    let f = read_json(&run_dir.join("flips_00000600_open.json"));
    assert!(f["rl_decisions"].as_u64().unwrap() > 0, "{f}");
    let eps = f["episodes_with_rl"].as_array().unwrap();
    let listed: usize = eps.iter().map(|e| e["decisions"].as_array().unwrap().len()).sum();
    assert_eq!(listed as u64, f["rl_decisions"].as_u64().unwrap());
    let dec = &eps[0]["decisions"][0];
    for k in ["n_rl", "n_rb", "counterfactual", "planner_collides_rl", "var_q_rl"] {
        assert!(!dec[k].is_null(), "{k} in {dec}");
    }
    let csv = std::fs::read_to_string(run_dir.join("flips_00000600_open.csv")).unwrap();
    assert_eq!(csv.lines().count(), listed + 1);
    let lost = f["lost"].as_u64().unwrap() as usize;
    let svgs = std::fs::read_dir(&run_dir)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().ends_with(".svg"))
        .count();
    assert_eq!(svgs, lost.min(2));

    // A library file with a bad entry is refused by that entry, and nothing is written.
    lib.cases[5].vehicles[0].speed = -3.0;
    std::fs::write(&file, lib.to_toml()).unwrap();
    let out = eval(&["stages", "--run", r, "--world", file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("case 5") && err.contains("speed"),
        "{err}"
    );
    assert!(!run_dir.join("stages_file_my-cases.json").exists());
    std::fs::remove_dir_all(d).unwrap();
}
