//! `eval`: evaluate driving policies on seeded episodes, dump the planner's candidates for one decision,
//! and benchmark the simulator. Flag parsing and output only; the work is in the `eval` library.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use eval::{run_parallel, Report};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "eval",
    version,
    about = "Evaluate UBRL driving policies on the T-junction scenario"
)]
struct Cli {
    /// Scenario config (TOML); defaults are built in.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum RulePolicy {
    /// The lattice planner: cheapest candidate that passes constant-velocity collision checks, else brake.
    Baseline,
    /// Privileged reference: checks candidates against the true future of a cloned world.
    Oracle,
}

#[derive(Subcommand)]
enum Cmd {
    /// Success / collision / stuck rates of a rule-based policy over seeded episodes.
    Baseline {
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_enum, default_value = "baseline")]
        policy: RulePolicy,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Dump the lattice candidates of one decision (the baseline drives until then).
    Trajectories {
        /// Episode seed (used as is, not derived).
        #[arg(long)]
        seed: u64,
        /// Decision index to dump (0 = the first decision).
        #[arg(long, default_value_t = 0)]
        step: u32,
        #[arg(long)]
        json: PathBuf,
    },
    /// Baseline, DRL and UBRL on the same seeds for every stage checkpoint of a run.
    Stages {
        /// Run folder (the one holding `stages/`).
        #[arg(long)]
        run: PathBuf,
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// UBRL's P_o threshold.
        #[arg(long, default_value_t = 0.5)]
        p_thres: f32,
        /// UBRL's training-count threshold.
        #[arg(long, default_value_t = 40)]
        n_thres: u32,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Also write the table as JSON here (default: <run>/stages.json).
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Single-thread baseline decisions per second, planning and physics included.
    Bench {
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn load_scenario(path: Option<&Path>) -> Result<sim::Scenario> {
    let cfg = match path {
        Some(p) => sim::Config::load(p).with_context(|| format!("loading scenario config {}", p.display()))?,
        None => sim::Config::default(),
    };
    Ok(sim::Scenario::new(cfg))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
    Ok(())
}

fn progress(n: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(n as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} episodes, {per_sec}, eta {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let sc = load_scenario(cli.config.as_deref())?;
    match cli.cmd {
        Cmd::Baseline {
            episodes,
            seed,
            policy,
            json,
            threads,
        } => {
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let threads = threads
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
                .max(1);
            let name = match policy {
                RulePolicy::Baseline => "baseline",
                RulePolicy::Oracle => "oracle",
            };
            let pb = progress(episodes, name);
            let t0 = Instant::now();
            let results = match policy {
                RulePolicy::Baseline => run_parallel(&sc, seed, episodes, threads, || sim::Baseline, || pb.inc(1)),
                RulePolicy::Oracle => run_parallel(&sc, seed, episodes, threads, || sim::Oracle, || pb.inc(1)),
            };
            pb.finish_and_clear();
            let report = Report::new(name, seed, &results, t0.elapsed().as_secs_f64());
            print!("{}", report.render());
            if let Some(p) = json {
                write_json(&p, &report)?;
                println!("wrote {}", p.display());
            }
        }
        Cmd::Trajectories { seed, step, json } => {
            let dump = eval::dump_trajectories(&sc, seed, step)?;
            write_json(&json, &dump)?;
            println!(
                "decision {} of seed {}: {} candidates, baseline picks {}; wrote {}",
                dump.step,
                seed,
                dump.candidates.len(),
                dump.baseline_action,
                json.display()
            );
        }
        Cmd::Stages {
            run,
            episodes,
            seed,
            p_thres,
            n_thres,
            threads,
            json,
        } => {
            let threads = threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let params = learner::ubrl::UbrlParams { p_thres, n_thres };
            let rows = eval::stages::evaluate(&run, episodes, seed, threads, params, |what| progress(episodes, what))?;
            print!("{}", eval::stages::render(&rows));
            let out = json.unwrap_or_else(|| run.join("stages.json"));
            write_json(&out, &rows)?;
            println!("wrote {}", out.display());
        }
        Cmd::Bench { seconds, json } => {
            if !(seconds.is_finite() && seconds > 0.0) {
                bail!("--seconds must be positive, got {seconds}");
            }
            let b = eval::bench_decisions(&sc, seconds);
            println!(
                "baseline decisions: {:.0} per second on one thread ({} decisions, {} episodes, {:.2} s)",
                b.decisions_per_s, b.decisions, b.episodes, b.seconds
            );
            if let Some(p) = json {
                write_json(&p, &b)?;
                println!("wrote {}", p.display());
            }
        }
    }
    Ok(())
}
