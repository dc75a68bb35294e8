//! `learner`: benchmarks of the ensemble (and, with the training issue, `train`). Flag parsing only.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use learner::net::{Ensemble, NetConfig, TargetMode, TrainBatch, TrainConfig};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(name = "learner", version, about = "UBRL ensemble learner")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Single-process training: simulated actors, the replay buffer and the learner in one process;
    /// writes a stage checkpoint every `stage_every` frames under runs/<NAME>/stages/.
    Train {
        /// Run name (output under --runs-dir/NAME).
        #[arg(long)]
        run: String,
        /// Frames to collect (overrides the run config).
        #[arg(long)]
        frames: Option<u64>,
        /// Simulated actors (overrides the run config).
        #[arg(long)]
        actors: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Stage checkpoint interval in frames (overrides the run config).
        #[arg(long)]
        stage_every: Option<u64>,
        /// Updates per collected frame (overrides the run config).
        #[arg(long)]
        replay_ratio: Option<f64>,
        /// Training config (TOML, fields of RunConfig).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Scenario config (TOML).
        #[arg(long)]
        scenario_config: Option<PathBuf>,
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
    },
    /// Update-step throughput (E=10, 4 FC layers, H=256, B=64, Double DQN + Adam) and batch-1
    /// all-heads inference latency.
    Bench {
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Seconds to measure each figure.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[arg(long, default_value_t = 256)]
        hidden: usize,
        #[arg(long, default_value_t = 64)]
        batch: usize,
    },
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Train {
            run,
            frames,
            actors,
            seed,
            stage_every,
            replay_ratio,
            config,
            scenario_config,
            runs_dir,
        } => {
            let mut rc = match &config {
                Some(p) => toml::from_str::<learner::train::RunConfig>(
                    &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
                )
                .with_context(|| format!("parsing {}", p.display()))?,
                None => Default::default(),
            };
            if let Some(v) = frames {
                rc.frames = v;
            }
            if let Some(v) = actors {
                rc.actors = v;
            }
            if let Some(v) = seed {
                rc.seed = v;
            }
            if let Some(v) = stage_every {
                rc.stage_every = v;
            }
            if let Some(v) = replay_ratio {
                rc.replay_ratio = v;
            }
            let sc = match &scenario_config {
                Some(p) => actor::Config::load(p).with_context(|| format!("loading {}", p.display()))?,
                None => actor::Config::default(),
            };
            let dir = runs_dir.join(&run);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let pb = indicatif::ProgressBar::new(rc.frames);
            pb.set_style(
                indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} frames {per_sec} eta {eta} | {msg}")
                    .unwrap(),
            );
            let t0 = Instant::now();
            let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
            let stages = learner::train::train(&sc, &rc, &dir, |p| {
                if !tty && p.frames.is_multiple_of(10_000) {
                    eprintln!(
                        "frames {} updates {} episodes {} recent success {:.1}% RL acting {:.1}% ({:.0} s)",
                        p.frames,
                        p.updates,
                        p.episodes,
                        100.0 * p.recent_success,
                        100.0 * p.rl_share,
                        t0.elapsed().as_secs_f64()
                    );
                }
                pb.set_position(p.frames);
                pb.set_message(format!(
                    "{} updates ({:.0}/s), {} episodes, recent success {:.1}%, RL acting {:.1}%",
                    p.updates,
                    p.updates as f64 / t0.elapsed().as_secs_f64(),
                    p.episodes,
                    100.0 * p.recent_success,
                    100.0 * p.rl_share
                ));
            })?;
            pb.finish();
            println!(
                "trained {} frames in {:.1} s; {} stages under {}",
                rc.frames,
                t0.elapsed().as_secs_f64(),
                stages.len(),
                dir.join("stages").display()
            );
            Ok(())
        }
        Cmd::Bench {
            json,
            seconds,
            hidden,
            batch,
        } => {
            let cfg = NetConfig {
                heads: 10,
                hidden,
                obs_dim: 16,
                n_actions: 8,
            };
            let train = TrainConfig {
                target_mode: TargetMode::Double,
                ..Default::default()
            };
            let mut net = Ensemble::new(cfg, train, 0)?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let batches: Vec<TrainBatch> = (0..16)
                .map(|_| TrainBatch {
                    states: (0..batch * 16).map(|_| rng.gen()).collect(),
                    next_states: (0..batch * 16).map(|_| rng.gen()).collect(),
                    actions: (0..batch).map(|_| rng.gen_range(0..8)).collect(),
                    rewards: (0..batch).map(|_| rng.gen()).collect(),
                    dones: vec![false; batch],
                    next_baseline_actions: (0..batch).map(|_| rng.gen_range(0..8)).collect(),
                    masks: (0..batch).map(|_| rng.gen::<u16>() & 0x3ff).collect(),
                    weights: vec![1.0; batch],
                })
                .collect();
            for b in batches.iter().take(3) {
                net.step(b)?;
            }
            let t0 = Instant::now();
            let mut n = 0;
            while t0.elapsed() < Duration::from_secs_f64(seconds) {
                net.step(&batches[n % batches.len()])?;
                n += 1;
            }
            let updates_per_s = n as f64 / t0.elapsed().as_secs_f64();
            println!("ensemble update E=10 H={hidden} B={batch} (double DQN + Adam): {updates_per_s:.1} updates/s");
            let x: Vec<f32> = (0..16).map(|_| rng.gen()).collect();
            for _ in 0..100 {
                net.q(&x)?;
            }
            let t0 = Instant::now();
            let mut k = 0;
            while t0.elapsed() < Duration::from_secs_f64(seconds.min(3.0)) {
                std::hint::black_box(net.q(&x)?);
                k += 1;
            }
            let infer_us = t0.elapsed().as_secs_f64() * 1e6 / k as f64;
            println!("batch-1 inference, all heads: {infer_us:.1} us");
            if let Some(p) = json {
                let v = serde_json::json!({"updates_per_s": updates_per_s, "infer_batch1_us": infer_us,
                    "heads": 10, "hidden": hidden, "batch": batch, "threads": std::thread::available_parallelism().map_or(1, |n| n.get())});
                std::fs::write(&p, serde_json::to_vec_pretty(&v)?)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
    }
}
