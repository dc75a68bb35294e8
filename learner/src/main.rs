//! `learner`: single-process training (`train`), the distributed learner (`serve`) and the ensemble
//! benchmark (`bench`). Flag parsing only; the work is in the library.

use algo::config::RunConfig;
use algo::net::{BackendKind, DeviceSpec};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(name = "learner", version, about = "UBRL ensemble learner")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

/// Run identity and configs, shared by `train` and `serve`.
#[derive(clap::Args)]
struct RunArgs {
    /// Run name (output under --runs-dir/NAME).
    #[arg(long)]
    run: String,
    /// Frames to collect (overrides the run config).
    #[arg(long)]
    frames: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Stage checkpoint interval in frames (overrides the run config).
    #[arg(long)]
    stage_every: Option<u64>,
    /// Updates per collected frame (overrides the run config).
    #[arg(long)]
    replay_ratio: Option<f64>,
    /// Diagnostic: every actor cycles the first K evaluation episodes of --seed (in the case world
    /// the first K cases of the evaluation order), so `eval ... --episodes K --seed S` evaluates
    /// exactly the training set; 0 = ordinary training (the case world cycles its whole library).
    #[arg(long, value_name = "K")]
    repeat_cases: Option<u64>,
    /// The learner's arithmetic, native or candle (overrides the run config; a run may resume
    /// on the other, its checkpoints are the same).
    #[arg(long)]
    backend: Option<BackendKind>,
    /// Where the candle backend runs: cpu, or cuda:N in a --features learner/cuda build
    /// (overrides the run config).
    #[arg(long)]
    device: Option<DeviceSpec>,
    /// Training config (TOML, fields of RunConfig); default: the latest stage's, else built in.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Scenario config (TOML); default: the latest stage's, else built in.
    #[arg(long)]
    scenario_config: Option<PathBuf>,
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
}

impl RunArgs {
    /// The run folder and its configs: files and flags first, then what the latest stage records
    /// (when `recorded`), then the built-in defaults.
    fn load(&self, recorded: bool) -> Result<(PathBuf, RunConfig, sim::Config)> {
        let dir = self.runs_dir.join(&self.run);
        let meta = if recorded {
            algo::stage::stage_dirs(&dir)
                .last()
                .map(|d| algo::stage::Stage::load_meta(d))
                .transpose()
                .map_err(anyhow::Error::msg)?
        } else {
            None
        };
        let mut rc = match &self.config {
            Some(p) => toml::from_str::<RunConfig>(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("parsing {}", p.display()))?,
            None => meta.as_ref().map(|m| m.run.clone()).unwrap_or_default(),
        };
        if let Some(v) = self.frames {
            rc.frames = v;
        }
        if let Some(v) = self.seed {
            rc.seed = v;
        }
        if let Some(v) = self.stage_every {
            rc.stage_every = v;
        }
        if let Some(v) = self.replay_ratio {
            rc.replay_ratio = v;
        }
        if let Some(v) = self.repeat_cases {
            rc.repeat_cases = v;
        }
        if let Some(v) = self.backend {
            rc.backend = v;
        }
        if let Some(v) = self.device {
            rc.device = v;
        }
        let sc = match &self.scenario_config {
            Some(p) => files::load_scenario(p).with_context(|| format!("loading {}", p.display()))?,
            None => meta.as_ref().map(|m| m.scenario.clone()).unwrap_or_default(),
        };
        rc.validate().context("run config")?;
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok((dir, rc, sc))
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Single-process training: simulated actors, the replay buffer and the learner in one process;
    /// writes a stage checkpoint every `stage_every` frames under runs/<NAME>/stages/.
    Train {
        #[command(flatten)]
        cfg: RunArgs,
        /// Simulated actors (overrides the run config).
        #[arg(long)]
        actors: Option<usize>,
        /// Continue the run from its latest stage (with the configs that stage records).
        #[arg(long)]
        resume: bool,
        /// Stop after the stage at this many frames (schedules still follow the full budget).
        #[arg(long)]
        stop_at: Option<u64>,
        /// A TensorBoard point (runs/NAME/tb/learner) every this many updates; 0 = no curves.
        #[arg(long, default_value_t = algo::curves::DEFAULT_EVERY)]
        tb_every: u64,
    },
    /// The distributed learner: samples from the replay service, trains, streams weights to actors,
    /// writes stages, resumes from the latest stage, stops at the frame budget.
    Serve {
        #[command(flatten)]
        cfg: RunArgs,
        /// The replay service's gRPC address.
        #[arg(long, default_value = proto::rpc::DEFAULT_REPLAY_ADDR)]
        replay: String,
        /// Weight-stream listen address (non-loopback needs --token).
        #[arg(long, default_value = proto::rpc::DEFAULT_LEARNER_ADDR)]
        listen: std::net::SocketAddr,
        #[command(flatten)]
        auth: proto::args::Token,
        #[command(flatten)]
        tls: proto::args::TlsServer,
        #[command(flatten)]
        tls_client: proto::args::TlsClient,
        /// Publish weights at most this often (milliseconds).
        #[arg(long, default_value_t = 1000)]
        publish_every_ms: u64,
        /// Give up after the replay service has been unreachable this long (seconds).
        #[arg(long, default_value_t = 60.0)]
        replay_timeout: f64,
        /// Stop with the error when a stage cannot be written (a full disk), instead of logging
        /// it and trying the next stage.
        #[arg(long)]
        stop_on_write_error: bool,
        /// A TensorBoard point (runs/NAME/tb/learner) every this many updates; 0 = no curves.
        #[arg(long, default_value_t = algo::curves::DEFAULT_EVERY)]
        tb_every: u64,
        /// Serve Prometheus metrics at http://ADDR/metrics (off unless given; non-loopback needs
        /// --token, which every scrape must then present).
        #[arg(long)]
        metrics: Option<std::net::SocketAddr>,
    },
    /// Print the replay service config (TOML) a distributed run needs: the run's capacity and α,
    /// and a samples-per-insert limit equal to replay_ratio × batch_size so actors cannot outrun
    /// the learner.
    ReplayConfig {
        #[command(flatten)]
        cfg: RunArgs,
        /// Write it to this file (atomically) instead of stdout: containers have no shell to redirect.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Print the frame count of every complete stage of a run (one per line, in order; nothing
    /// when it has none): the one rule of what a stage is, for scripts.
    Stages {
        /// Run folder (the one holding `stages/`).
        #[arg(long)]
        dir: PathBuf,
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
        /// Backends to measure side by side with native on the default learner's update,
        /// comma-separated (native, candle).
        #[arg(long, value_delimiter = ',', default_value = "native")]
        backend: Vec<BackendKind>,
        /// Where the candle backend runs: cpu, or cuda:N in a --features learner/cuda build.
        #[arg(long, default_value = "cpu")]
        device: DeviceSpec,
        /// The JAX peer benchmark to run in the same table (../shared/peers/jax_ensemble.py).
        #[arg(long)]
        jax: Option<PathBuf>,
        /// The Python that runs --jax (one with jax and optax installed).
        #[arg(long, default_value = "python3")]
        python: PathBuf,
        /// Also measure the default learner on batches whose next states the target and online
        /// networks run on at these shares (TARGET,ONLINE, as a run's learner/next_rows curves
        /// report them), against batches where they run on every one.
        #[arg(long, value_delimiter = ',')]
        next_rows: Option<Vec<f64>>,
    },
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Train {
            cfg,
            actors,
            resume,
            stop_at,
            tb_every,
        } => train(
            cfg,
            actors,
            algo::train::TrainOptions {
                resume,
                stop_at,
                tb_every,
            },
        ),
        Cmd::Serve {
            cfg,
            replay,
            listen,
            auth,
            tls,
            tls_client,
            publish_every_ms,
            replay_timeout,
            tb_every,
            metrics,
            stop_on_write_error,
        } => {
            let opts = learner::serve::ServeOptions {
                replay,
                replay_link: tls_client.link(&auth)?,
                listen,
                token: auth.resolve()?,
                tls: tls.load()?,
                insecure: auth.insecure,
                publish_every: Duration::from_millis(publish_every_ms),
                replay_timeout: Duration::from_secs_f64(replay_timeout),
                tb_every,
                metrics,
                stop_on_write_error,
                ..Default::default()
            };
            serve(cfg, opts)
        }
        Cmd::ReplayConfig { cfg, out } => {
            cli::default_sigpipe();
            let (_, rc, sc) = cfg.load(true)?;
            let text = toml::to_string(&learner::replay_config::replay_config(&rc, &sc))
                .context("serialising the replay config")?;
            match out {
                Some(p) => {
                    files::write_atomic(&p, text.as_bytes())?;
                    println!("wrote {}", p.display());
                }
                None => print!("{text}"),
            }
            Ok(())
        }
        Cmd::Stages { dir } => {
            cli::default_sigpipe();
            for d in algo::stage::stage_dirs(&dir) {
                println!(
                    "{}",
                    algo::stage::Stage::load_meta(&d).map_err(anyhow::Error::msg)?.frames
                );
            }
            Ok(())
        }
        Cmd::Bench {
            json,
            seconds,
            hidden,
            batch,
            backend,
            device,
            jax,
            python,
            next_rows,
        } => {
            cli::default_sigpipe();
            let say = &mut |line| println!("{line}");
            let r = learner::bench::run(hidden, batch, seconds, say)?;
            let mut v = r.json(hidden, batch);
            if let Some(shares) = next_rows {
                let [t, o] = shares[..] else {
                    bail!(
                        "--next-rows takes two shares, TARGET,ONLINE (got {} numbers)",
                        shares.len()
                    );
                };
                let (all, run) = learner::bench::next_rows_saving(hidden, batch, seconds / 3.0, (t, o))?;
                println!(
                    "the default learner (bounded target) with next states run at shares target {t:.3}, online {o:.3}: \
                     {run:.1} updates/s, against {all:.1} on every next state ({:.3}x), alternating windows",
                    run / all
                );
                v["next_rows"] = serde_json::json!({"target_share": t, "online_share": o,
                    "updates_per_s_all_rows": all, "updates_per_s_run_rows": run});
            }
            let side: Vec<(BackendKind, DeviceSpec)> = backend
                .iter()
                .filter(|&&k| k != BackendKind::Native)
                .map(|&k| (k, device))
                .collect();
            if !side.is_empty() || jax.is_some() {
                let all: Vec<_> = std::iter::once((BackendKind::Native, DeviceSpec::Cpu))
                    .chain(side)
                    .collect();
                let mut rows = learner::bench::backends(hidden, batch, seconds / 3.0, &all, say)?;
                if let Some(script) = jax {
                    let row = learner::bench::jax_peer(&python, &script, hidden, batch).map_err(anyhow::Error::msg)?;
                    println!(
                        "backend {:<16} (its own script, same shapes): {:.1} updates/s; batch-1 inference {:.1} us",
                        row.name, row.updates_per_s, row.infer_batch1_us
                    );
                    rows.push(row);
                }
                let base = rows[0].updates_per_s;
                for row in &rows[1..] {
                    println!("native / {}: {:.2}x updates/s", row.name, base / row.updates_per_s);
                }
                for row in &rows {
                    println!(
                        "{:<16} {:>7.1} updates/s  {:>6.1} GFLOP/s  {:>5.1}% of the {:.1} GFLOP/s peak",
                        row.name,
                        row.updates_per_s,
                        row.gflops,
                        100.0 * row.gflops / r.peak_gflops[1],
                        r.peak_gflops[1]
                    );
                }
                v["backends"] = serde_json::to_value(&rows)?;
            }
            if let Some(p) = json {
                let bytes = serde_json::to_vec_pretty(&v)?;
                std::fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
    }
}

/// `learner train`: single-process training with a progress bar (a log line every 10k frames off a terminal).
fn train(cfg: RunArgs, actors: Option<usize>, opts: algo::train::TrainOptions) -> Result<()> {
    let (dir, mut rc, sc) = cfg.load(opts.resume)?;
    if let Some(v) = actors {
        rc.actors = v;
    }
    let pb = indicatif::ProgressBar::new(rc.frames);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} frames {per_sec} eta {eta} | {msg}").unwrap(),
    );
    let t0 = Instant::now();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let stages = algo::train::train(&sc, &rc, &dir, opts, |p| {
        if !tty && p.frames.is_multiple_of(10_000) {
            eprintln!(
                    "frames {} updates {} episodes {} recent success {:.1}% RL acting {:.1}% IS weight {:.3} grad {:.1e} |TD| {:.3} ({:.0} s)",
                    p.frames,
                    p.updates,
                    p.episodes,
                    100.0 * p.recent_success,
                    100.0 * p.rl_share,
                    p.diag.mean_weight,
                    p.diag.grad_norm,
                    p.diag.mean_abs_td,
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

/// `learner serve`: the distributed learner until its budget (or SIGINT/SIGTERM).
fn serve(cfg: RunArgs, opts: learner::serve::ServeOptions) -> Result<()> {
    cli::init_tracing();
    // Refuse bad options before anything is created on disk.
    opts.validate()?;
    let (dir, rc, sc) = cfg.load(true)?;
    // An orchestrator restarts a Job until it exits 0: a finished run is success, not an error.
    if let Some(last) = algo::stage::stage_dirs(&dir).last() {
        let frames = algo::stage::Stage::load_meta(last).map_err(anyhow::Error::msg)?.frames;
        if frames >= rc.frames {
            println!(
                "learner: run {} is finished (its last stage holds {frames} frames, budget {}); nothing to train",
                dir.display(),
                rc.frames
            );
            return Ok(());
        }
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    let t0 = Instant::now();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = Instant::now();
    let running = learner::serve::start(&sc, &rc, &dir, &opts, stop).context("learner")?;
    // Scripts wait for this line before starting actors.
    println!("learner listening on {}", running.addr());
    if let Some(m) = running.metrics_url() {
        println!("learner metrics on {m}");
    }
    let refusals = running.refusals();
    let stages = running
        .run(|p| {
            let line = format!(
                "frames {}/{} ({:.0}/s) | updates {} ({:.0}/s) | version lag {} | recent success {} | {} actors | IS weight {:.3} grad {:.1e}",
                p.frames,
                p.frames_budget,
                p.frames_per_s,
                p.updates,
                p.updates_per_s,
                p.max_lag().map_or("-".into(), |l| l.to_string()),
                p.recent_success().map_or("-".into(), |s| format!("{:.1}%", 100.0 * s)),
                p.actors.len(),
                p.diag.mean_weight,
                p.diag.grad_norm
            );
            if tty {
                eprint!("\r\x1b[2K{line}");
            } else if last_line.elapsed() >= Duration::from_secs(2) {
                last_line = Instant::now();
                eprintln!("{line}");
            }
        })
        .context("learner")?;
    if tty {
        eprintln!();
    }
    let refused: Vec<String> = refusals
        .by_code()
        .into_iter()
        .filter(|(_, n)| *n > 0)
        .map(|(c, n)| format!("{n} {c}"))
        .collect();
    println!(
        "learner done in {:.1} s: {} stages under {}; refused calls: {}",
        t0.elapsed().as_secs_f64(),
        stages.len(),
        dir.join("stages").display(),
        if refused.is_empty() {
            "none".into()
        } else {
            refused.join(", ")
        }
    );
    Ok(())
}
