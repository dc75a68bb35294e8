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
